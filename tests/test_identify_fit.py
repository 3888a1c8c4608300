"""fit(): recovery on the short sample, the result's contract, covariance sanity, frozen parameters,
no recompilation, identifiability (pure translation, no pose), Huber against outliers, and the
residual Jacobian against finite differences.

Logs: ``data/omni3_short.mcap`` read with ``omnijax.logs.read_log`` (15 s, 100 Hz) and short
simulated logs from ``omnijax.synthetic.make_log`` (10 s). Each distinct log shape compiles the
residual function once; the fixtures are module-scoped.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import synthetic
from omnijax.identify import fit, load_spec
from omnijax.identify import fitting, objective
from omnijax.identify.problem import build_problem
from omnijax.logs import read_log

ROOT = Path(__file__).resolve().parent.parent
SHORT = "omni3_short"
# Acceptance on the full samples is 2 standard errors (measured in benchmarks/); a unit test must
# not fail by chance, so it allows 3.5 (a 1-in-2000 event per parameter if the errors are true).
Z_LIMIT = 3.5
# Relative error limits of issue 4 (1 % for M, J, r_i; 5 % for η), doubled for a 15 s log.
RELATIVE = {"mass": 0.02, "inertia": 0.02, "wheel_radius": 0.02, "rolling_friction": 0.10}
SIM_SECONDS = 10.0
ROBOT_GUESS = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 11.0,
               "inertia": 0.25, "rolling_friction": 0.002, "wheel_inertia": 1e-4}
SIM_ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": [0.05, 0.0504, 0.0497],
             "mass": 12.0, "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}


def true_value(truth: dict, name: str) -> float:
    base = name.split("[")[0]
    if base == "time_offset":
        return truth["clock_offset_s"]
    value = truth["robot"][base]
    if isinstance(value, list):
        return value[int(name.split("[")[1].rstrip("]"))] if "[" in name else value[0]
    return value


@pytest.fixture(scope="module")
def short():
    path = ROOT / "data" / f"{SHORT}.mcap"
    if not path.is_file():
        pytest.skip("data/omni3_short.mcap not there")
    spec = load_spec(ROOT / "fitting" / f"{SHORT}.toml")
    log = read_log(path, spec.mapping)
    truth = json.loads((ROOT / "data" / f"{SHORT}.truth.json").read_text())
    return log, spec, truth, fit(log, spec)


def test_recovers_the_short_sample(short):
    _, _, truth, result = short
    assert result.converged, result.message
    for p in result.parameters:
        if not p.free:
            continue
        assert p.identifiable and p.standard_error is not None and p.standard_error > 0, p
        true = true_value(truth, p.name)
        z = (p.value - true) / p.standard_error
        assert abs(z) < Z_LIMIT, (p.name, p.value, true, p.standard_error)
        base = p.name.split("[")[0]
        if base in RELATIVE:
            assert abs(p.value / true - 1) < RELATIVE[base], (p.name, p.value, true)


def test_result_contract(short):
    log, spec, _, result = short
    body = json.loads(json.dumps(result.to_dict()))
    for key in ("parameters", "robot", "free_names", "covariance", "correlation", "covariance_method",
                "residuals", "identifiability", "converged", "iterations", "cost", "message", "method",
                "validation", "timings"):
        assert key in body, key
    assert "series" not in body
    n = log.joints.position.shape[1]
    names = [p.name for p in result.parameters]
    assert names[:2] == ["mass", "inertia"] and [f"wheel_radius[{i}]" for i in range(n)] == names[2:2 + n]
    assert result.estimate("mass") == result.parameters[0].value
    with pytest.raises(KeyError):
        result.estimate("colour")
    t = result.series["time"]
    for key in ("wheel_speed_measured", "wheel_speed_model", "torque_measured", "torque_model"):
        assert result.series[key].shape == (len(t), n), key
    assert {s.name for s in result.residuals} == {"pose_position", "pose_heading", "impulse_force", "impulse_moment"}
    for s in result.residuals:
        assert f"residual/{s.name}" in result.series
    val = result.validation
    assert val["fit_span_s"][1] == val["predict_span_s"][0]
    for stream in val["streams"].values():
        # Predicting the held-out part of a simulated log of the model itself: at the noise floor.
        assert 0.7 < stream["rms"] / stream["noise_floor"] < 1.4, val
    # The fitted robot holds the estimates.
    assert float(result.robot.mass) == pytest.approx(result.estimate("mass"), rel=1e-12)
    np.testing.assert_allclose(np.asarray(result.robot.wheel_radius),
                               [result.estimate(f"wheel_radius[{i}]") for i in range(n)], rtol=1e-12)


def test_covariance_sanity(short):
    result = short[3]
    cov = result.covariance
    free = [p for p in result.parameters if p.name in result.free_names]
    assert cov.shape == (len(free), len(free))
    np.testing.assert_allclose(cov, cov.T, rtol=1e-10, atol=0)
    assert np.min(np.linalg.eigvalsh(cov)) > 0
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [p.standard_error for p in free], rtol=1e-12)
    np.testing.assert_allclose(np.diag(result.correlation), 1.0, rtol=1e-12)
    assert np.all(np.abs(result.correlation) <= 1 + 1e-12)
    assert result.covariance_method.startswith("sandwich (leave-one-block-out scores), Newey–West")
    assert result.covariance_method.endswith("; the wider of that and pooled autocovariances to lag 5 (dynamic)")
    assert result.identifiability.rank == len(free)


def test_intervals_are_student_t_with_the_standard_errors_own_degrees_of_freedom(short):
    from scipy import special

    from omnijax.identify.report import format_summary

    log, spec, _, result = short
    body = json.loads(json.dumps(result.to_dict()))
    for p, entry in zip(result.parameters, body["parameters"]):
        if p.standard_error is None:
            assert p.degrees_of_freedom is None and p.interval_95 is None, p
            continue
        assert p.degrees_of_freedom >= 1.0, p
        t = special.stdtrit(p.degrees_of_freedom, 0.975)  # the normal quantile at unlimited freedom
        np.testing.assert_allclose(p.interval_95, [p.value - t * p.standard_error, p.value + t * p.standard_error],
                                   rtol=1e-9)
        assert entry["interval_95"] == pytest.approx(list(p.interval_95), rel=1e-12)
    # A short log's odometry is a few chunks of pose samples: the radii's errors rest on about that many
    # units, the masses' on the many dynamic windows' pooled autocovariances.
    chunks = int(np.sum(np.asarray(build_problem(log, spec).problem.streams["kinematic"]["chunks"]).size))
    radius = result.parameter("wheel_radius[0]")
    assert 2.0 <= radius.degrees_of_freedom <= chunks, (radius.degrees_of_freedom, chunks)
    assert result.parameter("mass").degrees_of_freedom > 10 * radius.degrees_of_freedom
    assert "95 % intervals: Student's t" in format_summary(result) and "wheel_radius[0] ν = " in format_summary(result)


def test_frozen_parameters_stay_fixed_and_no_recompilation(short):
    log, spec, _, _ = short
    before = fitting.stage_program.cache_size()
    frozen = dataclasses.replace(spec, parameters=dict(spec.parameters, mass=dataclasses.replace(
        spec.parameters["mass"], free=False)))
    result = fit(log, frozen)
    # Same log shape and parameter layout: the compiled stages are reused (the free mask is data).
    assert fitting.stage_program.cache_size() == before
    mass = result.parameter("mass")
    assert not mass.free and mass.standard_error is None
    assert mass.value == mass.initial == float(spec.robot.mass)
    assert "mass" not in result.free_names


def _sim_log(seed, **drive):
    spec = {"duration_s": SIM_SECONDS, "robot": SIM_ROBOT, "clock": {"offset_s": 0.004}, "drive": drive}
    return synthetic.make_log(spec, seed)


def test_pure_translation_leaves_inertia_unidentified():
    log, truth = _sim_log(7, amplitude_rad=0.0)
    # Without rotation J_w and M act alike on translation (docs/model.md: J_w shows through
    # ω × v), so hold J_w at a known value here: the test is about J.
    spec = load_spec({"robot": dict(ROBOT_GUESS, wheel_inertia=2e-4),
                      "parameters": {"wheel_inertia": {"free": False}}})
    result = fit(log, spec)
    inertia = result.parameter("inertia")
    assert inertia.free and not inertia.identifiable and inertia.standard_error is None
    assert result.converged, result.message
    assert any(w.startswith("inertia:") and "rotation" in w for w in result.identifiability.warnings)
    assert any("inertia" in d["direction"] for d in result.identifiability.unidentified)
    assert "inertia" not in result.free_names
    # The translation still pins the rest.
    for name in ("mass", "wheel_radius[0]", "rolling_friction"):
        p = result.parameter(name)
        assert p.identifiable and abs(p.value - true_value(truth, name)) < Z_LIMIT * p.standard_error, p


def test_no_pose_reports_the_scale_ambiguity():
    # Without a pose, scaling every r_i by s scales the body motion by s and M, J by 1/s², except
    # in the centripetal term ω × ν (∝ s²): a log that turns while it translates breaks the
    # ambiguity weakly. A pure translation leaves it exact.
    log, _ = _sim_log(8, amplitude_rad=0.0)
    log = dataclasses.replace(log, pose=None)
    spec = load_spec({"robot": ROBOT_GUESS, "parameters": {"time_offset": {"free": False}}})
    result = fit(log, spec)
    for name in ("mass", "inertia", "wheel_radius[0]"):
        p = result.parameter(name)
        assert not p.identifiable and p.standard_error is None, p
    assert any("r–M–J" in w for w in result.identifiability.warnings), result.identifiability.warnings


def test_huber_resists_torque_outliers():
    log, truth = _sim_log(9)
    rng = np.random.default_rng(0)
    effort = log.joints.effort.copy()
    spikes = rng.random(effort.shape) < 0.01  # 1 % of the samples
    effort[spikes] += rng.choice([-1.0, 1.0], spikes.sum()) * 2.0  # 2 N·m: 200× the noise
    bad = dataclasses.replace(log, joints=dataclasses.replace(log.joints, effort=effort))
    raw = {"robot": ROBOT_GUESS, "method": {"validation_fraction": 0.0}}
    plain = fit(bad, load_spec(raw))
    robust = fit(bad, load_spec(dict(raw, method={"validation_fraction": 0.0, "loss": "huber"})))
    true = true_value(truth, "mass")
    assert abs(robust.estimate("mass") / true - 1) < RELATIVE["mass"]
    assert abs(robust.estimate("mass") - true) < abs(plain.estimate("mass") - true)


def test_jacobian_matches_finite_differences():
    log, _ = _sim_log(10)
    spec = load_spec({"robot": ROBOT_GUESS})
    with jax.enable_x64(True):
        problem = build_problem(log, spec).problem
        x = jnp.asarray(problem.x0 + 0.01 * np.random.default_rng(1).standard_normal(len(problem.x0)))
        use = {name: jnp.asarray(True) for name in problem.config.streams}
        _, _, g, terms = jax.jit(objective.linearize)(problem, x, use)
        step = 1e-6  # in log units (relative) and s: central differences err O(step²) ≈ 1e-12
        whitened = jax.jit(lambda x: {n: objective.whitened(problem, n, x) for n in problem.config.streams})
        cost = jax.jit(lambda x: objective.cost(problem, x, use))
        r0 = whitened(x)
        for i in range(len(x)):
            e = jnp.zeros_like(x).at[i].set(step)
            plus, minus = whitened(x + e), whitened(x - e)
            fd_gradient = (cost(x + e) - cost(x - e)) / (2 * step)
            # The gradient Jᵀr: relative to its own scale (the cost is ~1e3-1e4, FD error ~1e-12 of that).
            assert float(g[i]) == pytest.approx(float(fd_gradient), rel=1e-5, abs=1e-7 * float(jnp.max(jnp.abs(g)))), i
            for name in problem.config.streams:
                derivative = (plus[name] - minus[name]) / (2 * step)
                # Score rows: Σ_d J r per chunk; check the full per-row Jacobian through one chunk sum.
                scores = jax.ops.segment_sum(jnp.sum(derivative * r0[name], axis=-1),
                                             problem.streams[name]["chunk"],
                                             num_segments=problem.streams[name]["chunks"].shape[0])
                # The cubic resampling is C¹ in the offset: its second derivative jumps at sample
                # times, where a central difference errs by O(step · jump); allow 1e-4 of the scale.
                scale = float(jnp.max(jnp.abs(scores))) + 1e-300
                np.testing.assert_allclose(terms[name]["scores"][:, i], scores, rtol=1e-5, atol=1e-4 * scale,
                                           err_msg=f"{name} {i}")


def test_a_log_with_another_wheel_count_is_an_input_error(short):
    from omnijax.errors import InputError

    log, spec, _, _ = short
    four = dataclasses.replace(log.joints, **{name: np.concatenate([getattr(log.joints, name)] * 2, axis=1)[:, :4]
                                              for name in ("position", "velocity", "effort")},
                               names=log.joints.names + ("extra",))
    with pytest.raises(InputError, match="the joint states have 4 wheels, the spec's robot has 3"):
        fit(dataclasses.replace(log, joints=four), spec)


def _odometry_pose_log(log, robot):
    """The short log with its pose replaced by the wheel odometry of ``robot`` at the pose's own stamps
    (a controller's /odom taken for a tracker): same shapes, so the fit reuses its programs."""
    from omnijax.kinematics import odometry

    joints = log.joints
    angles = np.stack([np.interp(log.pose.time, joints.time, joints.position[:, i])
                       for i in range(joints.position.shape[1])], axis=1)
    with jax.enable_x64(True):
        track = np.asarray(odometry(robot, angles - angles[0], jnp.asarray(log.pose.pose[0])))
    return dataclasses.replace(log, pose=dataclasses.replace(log.pose, pose=track))


# The odometry is sampled at the pose stamps by interpolating wheel angles logged 4 ms apart in
# phase: the fitted radii follow its radii to that interpolation, ~2e-5 relative here.
ODOMETRY_RADIUS_TOLERANCE = 2e-4


def test_a_pose_from_the_wheels_reports_no_radii(short):
    log, spec, _, result = short
    record = next(a for a in result.adequacy if a["check"] == "pose_source")
    assert record["passed"] and record["value"] > 10 * record["limit"]  # the sample's tracker: 0.1-0.2
    controller = spec.robot.replace(wheel_radius=np.asarray(spec.robot.wheel_radius) * 1.03)
    derived = fit(_odometry_pose_log(log, controller), spec)
    blind = [p for p in derived.parameters if p.name.startswith("wheel_radius") or p.name == "time_offset"]
    assert blind and all(not p.identifiable and p.standard_error is None for p in blind)
    assert not any(n.startswith("wheel_radius") or n == "time_offset" for n in derived.free_names)
    assert any("wheel odometry or a filter fed by it" in w and "cannot tell the wheel radii" in w
               for w in derived.identifiability.warnings)
    # declared a tracker: kept as the reference (the radii are the odometry's), and said
    kept = fit(_odometry_pose_log(log, controller), dataclasses.replace(spec, pose_source="tracker"))
    radius = kept.parameter("wheel_radius[0]")
    assert radius.identifiable and radius.value == pytest.approx(0.05 * 1.03, rel=ODOMETRY_RADIUS_TOLERANCE)
    assert any(w.startswith("the spec says the pose is an independent tracker") for w in kept.identifiability.warnings)


def test_pose_source_declared_and_checked_in_the_spec():
    from omnijax.errors import SpecError

    raw = {"robot": ROBOT_GUESS, "log": {"pose_source": "wheels", "joint_topic": "/joint_states"}}
    spec = load_spec(raw)
    assert spec.pose_source == "wheels" and "pose_source" not in spec.mapping
    with pytest.raises(SpecError, match=r"\[log\] pose_source: expected one of 'auto', 'tracker', 'wheels', got 'ekf'"):
        load_spec(dict(raw, log={"pose_source": "ekf"}))


def test_a_free_wheel_distance_is_fitted_from_a_wrong_start(short):
    # 2 cm too far out (0.22 m for 0.20): held, the radii and the inertia take up the lever's error;
    # freed, it comes back to the truth within its standard error.
    log, spec, truth, _ = short
    raw = {"robot": dict(ROBOT_GUESS, wheel_distance=0.22), "log": spec.mapping,
           "parameters": {"wheel_distance": {"free": True}}}
    result = fit(log, load_spec(raw))
    distance = result.parameter("wheel_distance")
    assert distance.identifiable and distance.unit == "m"
    assert abs(distance.value - 0.2) < Z_LIMIT * distance.standard_error, distance
    for name in ("mass", "inertia", "wheel_radius[1]"):
        p = result.parameter(name)
        assert abs(p.value - true_value(truth, name)) < Z_LIMIT * p.standard_error, p
    np.testing.assert_allclose(np.hypot(*np.asarray(result.robot.wheel_position).T), distance.value, rtol=1e-12)
