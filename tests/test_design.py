"""omnijax.design: the information against finite differences, a numpy reference and the fit's own
odometry stream (its Jacobian, and the residual it leaves on a noise-free log); the optimiser; the
limits and the motors; specs; the closed-loop simulation; the CLI's files.

One tiny design (8 s, 7 sines per axis, a 10 Hz grid) serves every test, so the design step is
compiled once for the module.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax.errors import SpecError
from tests import reference

ROOT = Path(__file__).resolve().parent.parent
ITERATIONS = 8  # Adam steps of the module's design: enough to move, few to compile and run
RATE = 10.0  # Hz, the tiny design's grid (≥ 4 × its 1 Hz top frequency)

# Central differences of smooth residuals with a relative step of 1e-6: truncation ~1e-12 and
# round-off ~1e-16 |r| / 1e-6 of each entry, far below 1e-6 of the information's scale.
FD_RTOL = 1e-6
# The numpy reference differentiates the torques by central differences too (relative step 1e-6).
REFERENCE_RTOL = 1e-6
# The fit's odometry interpolates the wheel angles (cubic) and integrates exact arcs where the
# design integrates twists by the trapezoid rule on its own grid: the two paths' sensitivities
# differ at O(Δt²) of the motion's curvature, 1.1 % at most on this 100 Hz case (measured).
FIT_RTOL = 0.02
# The fit's odometry error at the truth, and the design's model of it, as fractions of the pose
# noise: with second-order steps what is left is the fit's cubic interpolation of the 100 Hz
# wheel angles onto the pose clock, (h³/48) ω̈ per sample (measured: 8e-8 m, 8e-5 of the
# noise; the design's integration error 5e-9 m).
ODOMETRY_FLOOR = 1e-3
# The closed loop (computed torque, kp 25, kd 10) holds each torque over a simulation step h
# while the body turns and speeds up under it, so it tracks the reference to O(h): measured
# 1.42e-3 (rad, the heading) at h = 1 ms and 3.55e-4 at 0.25 ms on this trajectory, 4.0× less
# for 4× smaller steps. The bound is twice the error measured at the spec's 1 ms.
TRACKING_AT_1MS = 3e-3

SPEC = """
simulation = "{root}/data/omni3.toml"
fit = "{root}/fitting/omni3.toml"
[trajectory]
duration_s = 8.0
min_frequency_hz = 0.25
max_frequency_hz = 1.0
ramp_s = 1.0
[limits]
max_wheel_speed_rad_s = 25.0
max_wheel_torque_nm = 1.1
max_speed_m_s = 0.8
max_accel_m_s2 = 2.5
max_rate_rad_s = 3.0
max_angular_accel_rad_s2 = 8.0
arena_x_m = [0.4, 1.6]
arena_y_m = [-1.1, 0.1]
[optimizer]
iterations = {iterations}
rate_hz = {rate}
[validation]
seeds = 0
"""


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("design") / "tiny.toml"
    path.write_text(SPEC.format(root=ROOT, iterations=ITERATIONS, rate=RATE))
    return path


@pytest.fixture(scope="module")
def spec(spec_path):
    from omnijax.design import load_spec

    return load_spec(spec_path)


@pytest.fixture(scope="module")
def trajectory(spec):
    """A fixed trajectory on the tiny basis: random coefficients of a moderate motion, a turn."""
    from omnijax.design import Trajectory

    k = len(spec.basis.frequencies)
    rng = np.random.default_rng(3)
    omega = 2 * np.pi * np.asarray(spec.basis.frequencies)
    scale = np.array([0.25, 0.25, 1.0])[:, None] / omega / math.sqrt(k)
    return Trajectory(jnp.asarray(rng.normal(size=(3, k)) * scale), jnp.asarray(rng.normal(size=(3, k)) * scale),
                      jnp.asarray(0.5, jnp.float64), spec.basis)


@pytest.fixture(scope="module")
def design(spec):
    from omnijax.design import from_spec

    return from_spec(spec)


def test_states_start_at_rest_and_are_their_own_derivatives(trajectory):
    from omnijax.design import states
    from omnijax.design.trajectory import sine_form

    t = jnp.linspace(0.0, trajectory.basis.duration, 41)
    q, dq, ddq = states(trajectory, t)
    np.testing.assert_allclose(q[0], trajectory.basis.centre, atol=1e-15)
    np.testing.assert_allclose(dq[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(ddq[0], 0.0, atol=1e-15)
    h = 1e-5
    # away from the fade-in's ends (t = 0 and ramp_s), where W's third derivative jumps and
    # central differences are only O(h)
    t = jnp.linspace(0.013, trajectory.basis.duration - 0.013, 41)
    q, dq, ddq = states(trajectory, t)
    plus, minus = states(trajectory, t + h), states(trajectory, t - h)
    # central differences: O(h²) ≈ 1e-10 of the derivatives' size
    np.testing.assert_allclose((plus[0] - minus[0]) / (2 * h), dq, rtol=0, atol=1e-8)
    np.testing.assert_allclose((plus[1] - minus[1]) / (2 * h), ddq, rtol=0, atol=1e-7)
    # the simulator's form: Σ A sin(2πft + ψ) is the design's Σ a sin + b cos
    form = sine_form(trajectory)
    tt = np.asarray(t)[:, None, None]
    as_sines = np.sum(form["amp"] * np.sin(2 * np.pi * form["freq"] * tt + form["phase"]), axis=-1)
    ours = np.asarray(trajectory.sine) @ np.sin(2 * np.pi * np.outer(form["freq"][0], np.asarray(t))) \
        + np.asarray(trajectory.cosine) @ np.cos(2 * np.pi * np.outer(form["freq"][0], np.asarray(t)))
    np.testing.assert_allclose(as_sines, ours.T, atol=1e-14)


_COMPILED = {}


def _information(spec, trajectory, rate):
    """The information, jitted once for the module."""
    if "information" not in _COMPILED:
        from omnijax.design.information import information

        _COMPILED["information"] = jax.jit(information, static_argnames="rate_hz")
    return np.asarray(_COMPILED["information"](spec.problem, trajectory, rate_hz=rate))


def test_information_is_jacobian_product_by_finite_differences(spec, trajectory):
    from omnijax.design import information as inf

    problem = spec.problem
    t = inf.time_grid(trajectory.basis.duration, RATE)
    along = inf.motion(trajectory, t)
    p = len(problem.nominal)
    h = 1e-6
    steps = np.concatenate([np.eye(p), -np.eye(p)]) * h  # (2P, P): every central difference in one call
    both = jax.jit(jax.vmap(lambda z: (inf.kinematic_residuals(problem, along, t, z).reshape(-1),
                                       inf.dynamic_residuals(problem, along, z).reshape(-1))))
    kin, dyn = (np.asarray(r) for r in both(jnp.asarray(steps)))
    jk, jd = ((r[:p] - r[p:]).T / (2 * h) for r in (kin, dyn))
    expected = problem.rates.pose_hz / RATE * jk.T @ jk + problem.rates.joint_hz / RATE * jd.T @ jd
    got = _information(spec, trajectory, RATE)
    index = problem.free_indices
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))[np.ix_(index, index)]
    np.testing.assert_allclose(got[np.ix_(index, index)] / scale, expected[np.ix_(index, index)] / scale,
                               rtol=0, atol=FD_RTOL)


def test_dynamic_information_matches_the_numpy_reference(spec, trajectory):
    """For the inertial and friction parameters (which leave the kinematics alone), the wrench
    stream of a 3-wheel robot holds exactly the information of white torque noise on each wheel:
    Σ_t (∂T/∂p)ᵀ (∂T/∂p) / σ², with T the numpy reference's inverse dynamics (world frame, pinv)."""
    from omnijax.design import states
    from omnijax.design.information import time_grid

    problem = spec.problem
    robot = problem.robot
    t = time_grid(trajectory.basis.duration, RATE)
    q, dq, ddq = (np.asarray(a) for a in states(trajectory, jnp.asarray(t)))
    names = problem.layout.scalar_names()
    picked = ["mass", "inertia", "rolling_friction", "wheel_inertia"]
    rows = []
    for name in picked:
        value = float(problem.nominal[names.index(name)])
        step = 1e-6 * value

        def torques(v):
            changed = dataclasses.replace(robot, **{name: jnp.full(np.shape(getattr(robot, name)), v)})
            return np.stack([reference.wheel_torques(changed, q[k], dq[k], ddq[k]) for k in range(len(t))])

        rows.append((torques(value + step) - torques(value - step)) / (2 * step) * float(problem.scale[names.index(name)]))
    jac = np.stack(rows, axis=-1)  # (T, N, 4)
    expected = np.einsum("tnp,tnq->pq", jac, jac) / problem.noise.torque**2 * problem.rates.joint_hz / RATE
    idx = [names.index(n) for n in picked]
    got = _information(spec, trajectory, RATE)[np.ix_(idx, idx)]
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    np.testing.assert_allclose(got / scale, expected / scale, rtol=0, atol=REFERENCE_RTOL)


def test_kinematic_information_matches_the_fits_odometry_stream(spec, trajectory):
    """The radii and clock-offset block of the design's odometry information against the fit's own
    kinematic stream (``omnijax.identify``: cubic resampling, exact arcs) on the noise-free log."""
    from omnijax.design import information as inf
    from omnijax.design import states
    from omnijax.identify import objective
    from omnijax.identify.problem import build_problem
    from omnijax.kinematics import wheel_speeds
    from omnijax.frames import world_to_body
    from omnijax.logs import JointStates, Log, PoseTrack

    problem = spec.problem
    rate = problem.rates.pose_hz
    with jax.enable_x64(True):
        # the log: poses at 100 Hz, wheel angles integrated on a 2 kHz grid then sampled at 100 Hz
        fine = np.arange(int(trajectory.basis.duration * 2000)) / 2000.0
        q, dq, _ = states(trajectory, jnp.asarray(fine))
        speed = np.asarray(wheel_speeds(problem.robot, world_to_body(q, dq)))
        angle = np.concatenate([np.zeros((1, speed.shape[1])), np.cumsum(0.5 * (speed[1:] + speed[:-1]) / 2000.0, 0)])
        every = int(2000 / rate)
        t = fine[::every]
        offset = float(spec.simulation["clock"]["offset_s"])
        # the joints half a millisecond after the poses, as the simulator samples them: a pose
        # stamp that falls exactly on a joint stamp sits on the interpolation's clip, where JAX
        # splits the derivative of clip(s, 0, 1) in two and the fit's offset Jacobian halves
        joints = JointStates(fine[1::every] + offset, angle[1::every], speed[1::every],
                             np.zeros_like(speed[1::every]), tuple(spec.simulation["robot"]["joint_names"]))
        log = Log(joints, PoseTrack(t, np.asarray(q)[::every]))
        fit = spec.fit
        fit = dataclasses.replace(fit, method=dataclasses.replace(fit.method, offset_search=0.0, kinematic_window=0.0),
                                  parameters=dict(fit.parameters, time_offset=dataclasses.replace(
                                      fit.parameters["time_offset"], initial=offset)))
        built = build_problem(log, fit).problem
        layout = built.config.layout
        truth = dict(zip(layout.scalar_names(), problem.nominal))
        x = jnp.asarray(layout.to_internal(np.array([truth[n] for n in layout.scalar_names()])))
        noise = {"position": np.float64(problem.noise.pose_position), "heading": np.float64(problem.noise.pose_heading),
                 "estimate": np.array([False, False])}
        built = built.replace(streams={"kinematic": built.streams["kinematic"]}, noise={"kinematic": noise},
                              config=dataclasses.replace(built.config, streams=("kinematic",)))
        _, h_fit, _, terms = jax.jit(objective.linearize)(built, x, {"kinematic": jnp.asarray(True)})
        grid = inf.time_grid(trajectory.basis.duration, rate)
        jac = inf.jacobians(problem, trajectory, rate_hz=rate)[0]  # compiled once: the design's final step reuses it
    h_design = np.asarray(jac.T @ jac)
    names = problem.layout.scalar_names()
    picked = [n for n in names if n.startswith("wheel_radius") or n == "time_offset"]
    idx = [names.index(n) for n in picked]
    # the fit's internal units: log radii (relative, as the design's) and the offset in s
    to_design = np.array([1.0 if n.startswith("wheel_radius") else float(problem.scale[names.index(n)]) for n in picked])
    fit_block = np.asarray(h_fit)[np.ix_(idx, idx)] * np.outer(to_design, to_design)
    design_block = h_design[np.ix_(idx, idx)]
    scale = np.sqrt(np.outer(np.diag(fit_block), np.diag(fit_block)))
    np.testing.assert_allclose(design_block / scale, fit_block / scale, rtol=0, atol=FIT_RTOL)
    # what the fit's odometry leaves at the truth on this noise-free log, and the design's model of
    # it, are both negligible against the pose noise: the second-order steps of both
    # (kinematics.second_order_increments) leave the integration's error at (pose interval)³
    # (constant-twist steps left 3 % of the noise here, which the design reproduced within 2 %)
    kept = np.asarray(built.streams["kinematic"]["valid"])[:len(grid)] > 0
    raw = np.asarray(terms["kinematic"]["raw"])[:len(grid)][kept]
    ours = inf.odometry_error(problem, trajectory)[kept] * np.array([problem.noise.pose_position] * 2
                                                                  + [problem.noise.pose_heading])
    raw, ours = raw - raw.mean(axis=0), ours - ours.mean(axis=0)
    assert np.abs(raw[:, :2]).max() < ODOMETRY_FLOOR * problem.noise.pose_position
    assert np.abs(ours[:, :2]).max() < ODOMETRY_FLOOR * problem.noise.pose_position


def test_the_optimiser_raises_log_det_within_the_limits(spec, design):
    from omnijax.design import states
    from omnijax.design.optimize import criterion, fine_grid

    final = criterion(spec.problem, jnp.asarray(_information(spec, design.trajectory, RATE)), "d")
    assert float(final) < design.criterion_history[0] - 0.05  # log det / F up by more than 0.05
    assert np.all(np.isfinite(design.history))
    # every limit on the fine grid, recomputed with the numpy reference
    limits, robot = spec.limits, spec.problem.robot
    t = fine_grid(design.trajectory.basis)[::3]
    q, dq, ddq = (np.asarray(a) for a in states(design.trajectory, jnp.asarray(t)))
    speed = np.stack([reference.wheel_speeds_world(robot, q[k], dq[k]) for k in range(len(t))])
    torque = np.stack([reference.wheel_torques(robot, q[k], dq[k], ddq[k]) for k in range(len(t))])
    assert np.abs(speed).max() <= limits.max_wheel_speed
    assert np.abs(torque).max() <= limits.max_wheel_torque
    assert np.hypot(dq[:, 0], dq[:, 1]).max() <= limits.max_speed
    assert np.hypot(ddq[:, 0], ddq[:, 1]).max() <= limits.max_accel
    assert np.abs(dq[:, 2]).max() <= limits.max_rate
    assert np.abs(ddq[:, 2]).max() <= limits.max_angular_accel
    assert limits.arena_x[0] <= q[:, 0].min() and q[:, 0].max() <= limits.arena_x[1]
    assert limits.arena_y[0] <= q[:, 1].min() and q[:, 1].max() <= limits.arena_y[1]
    assert max(design.worst.values()) <= 1.0
    # the predicted errors are the inverse information's
    names = spec.problem.layout.scalar_names()
    index = spec.problem.free_indices
    cov = np.linalg.inv(design.information[np.ix_(index, index)])
    for k, i in enumerate(index):
        name = names[i]
        assert design.noise_standard_errors[name] == pytest.approx(math.sqrt(cov[k, k]) * spec.problem.scale[i], rel=1e-9)
        # the fit's sandwich adds the odometry error's scores to the noise's: never smaller
        assert design.standard_errors[name] >= design.noise_standard_errors[name] * (1 - 1e-9)


def test_a_too_fast_trajectory_is_scaled_into_the_limits(spec, trajectory):
    from omnijax.design.optimize import feasible_scale

    fast = dataclasses.replace(trajectory, sine=trajectory.sine * 8.0, cosine=trajectory.cosine * 8.0)
    factor, worst = feasible_scale(spec.limits, spec.problem.robot, fast, margin=0.01)
    assert 0.0 < factor < 1.0
    assert max(worst.values()) <= 0.99 + 1e-9
    # the largest factor: a little more breaks a limit
    _, over = feasible_scale(spec.limits, spec.problem.robot,
                             dataclasses.replace(fast, sine=fast.sine * factor * 1.001, cosine=fast.cosine * factor * 1.001,
                                                 spin=fast.spin * factor * 1.001), margin=0.0)
    assert max(over.values()) > 0.99


@pytest.mark.parametrize("edit, message", [
    ({"limits": {"max_speed": 1.0}}, r"\[limits\] max_speed: unknown key"),
    ({"limits": {"max_speed_m_s": -1.0}}, r"\[limits\] max_speed_m_s: expected a number > 0, got -1.0"),
    ({"limits": {"arena_x_m": [2.0, 3.0]}}, r"\[trajectory\] start_pose: expected a start inside the arena"),
    ({"limits": {"max_current_a": 5.0}}, r"\[limits\] max_current_a: expected an actuator of source"),
    ({"objective": {"criterion": "e"}}, r"\[objective\] criterion: expected 'd'"),
    ({"objective": {"criterion": "a", "parameters": ["viscous_friction"]}}, r"\[objective\] parameters: expected parameters the fit frees"),
    ({"optimizer": {"rate_hz": 2.0}}, r"\[optimizer\] rate_hz: expected a grid of at least 4"),
    ({"trajectory": {"min_frequency_hz": 2.0, "max_frequency_hz": 1.0}}, r"max_frequency_hz: expected a number >= min"),
    ({"fit": "missing.toml"}, r"fit: expected an existing file"),
    ({"wheel": 3}, r"wheel: unknown key"),
    ({"limits": {"torque_reserve_nm": 1.1}}, r"\[limits\] torque_reserve_nm: expected a reserve < max_wheel_torque_nm"),
    ({"limits": {"torque_reserve_nm": -0.1}}, r"\[limits\] torque_reserve_nm: expected a number >= 0"),
])
def test_spec_errors_name_the_key(spec_path, edit, message):
    import tomllib

    from omnijax.design import parse_spec

    raw = tomllib.loads(spec_path.read_text())
    for key, value in edit.items():
        if isinstance(value, dict):
            raw.setdefault(key, {}).update(value)
        else:
            raw[key] = value
    with pytest.raises(SpecError, match=message):
        parse_spec(raw, source="s.toml", base=spec_path.parent)


def test_motor_limits_read_through_the_actuator_with_the_reserve(spec, trajectory):
    """Current, voltage and duty written out by hand from the DC motor's equations (i = T / (η G k_t),
    V = R i + k_e G ω), with a torque reserve added at its worst sign."""
    from omnijax.actuators import make_actuator
    from omnijax.design import Limits, states
    from omnijax.design.limits import ratios
    from omnijax.dynamics import wheel_torques
    from omnijax.kinematics import wheel_speeds_world

    kt, gear, eff, resistance, kemf, supply, reserve = 0.02, 10.0, 0.8, 0.5, 0.021, 24.0, 0.05
    t = np.linspace(0.0, 8.0, 50)
    q, dq, ddq = states(trajectory, jnp.asarray(t))
    robot = spec.problem.robot
    torque = np.asarray(wheel_torques(robot, q, dq, ddq))
    speed = np.asarray(wheel_speeds_world(robot, q, dq))
    current = make_actuator("current", 3, torque_constant=kt, gear_ratio=gear, efficiency=eff)
    got = ratios(Limits(max_current=4.0, max_wheel_torque=1.0, actuator=current, torque_reserve=reserve), robot,
                 trajectory, t)
    np.testing.assert_allclose(got["current"], (np.abs(torque) + reserve) / (eff * gear * kt) / 4.0, rtol=1e-12)
    np.testing.assert_allclose(got["wheel_torque"], np.abs(torque) + reserve, rtol=1e-12)
    duty = make_actuator("duty", 3, torque_constant=kt, gear_ratio=gear, efficiency=eff, resistance=resistance,
                         back_emf=kemf, supply_voltage=supply, direction=-1)
    got = ratios(Limits(max_voltage=12.0, max_duty=0.9, actuator=duty, torque_reserve=reserve), robot, trajectory, t)
    # a reversed motor (direction −1) turns both the current and the back-EMF: |V| is the same
    volts = np.abs(torque / (eff * gear * kt) * resistance + kemf * gear * speed) + reserve / (eff * gear * kt) * resistance
    np.testing.assert_allclose(got["voltage"], volts / 12.0, rtol=1e-12)
    np.testing.assert_allclose(got["duty"], volts / supply / 0.9, rtol=1e-12)


def test_commanded_torques_drop_the_internal_ones():
    """For 4 wheels the commanded part of a torque keeps its body wrench and loses the null space."""
    from omnijax import omni
    from omnijax.design.validate import commanded_torques
    from omnijax.dynamics import torque_wrench

    robot = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), omni(4, 0.06, 0.25, 15.0))
    rng = np.random.default_rng(0)
    torques = rng.normal(size=(20, 4))
    got = commanded_torques(robot, torques)
    np.testing.assert_allclose(np.asarray(torque_wrench(robot, jnp.asarray(got))),
                               np.asarray(torque_wrench(robot, jnp.asarray(torques))), atol=1e-12)
    # what is dropped moves nothing, and the commanded part is the smallest with that wrench
    np.testing.assert_allclose(np.asarray(torque_wrench(robot, jnp.asarray(torques - got))), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(got * (torques - got), axis=1), 0.0, atol=1e-12)


def test_the_closed_loop_simulation_tracks_the_designed_reference(spec, trajectory):
    """The simulated run follows the designed reference (its analytic poses) to the closed loop's
    O(h) lag: a reference other than the design's (a phase or a sign off) would leave an error of
    the motion's size (tenths of a metre or radian here)."""
    from omnijax.design import states
    from omnijax.design.validate import simulate, simulation_spec

    clean = simulation_spec(spec.simulation, trajectory)
    clean["noise"] = {key: (0 if key == "encoder_counts_per_rev" else 0.0) for key in clean["noise"]}
    (log, _), = simulate(clean, trajectory, [0])
    assert len(log.pose.time) == int(trajectory.basis.duration * spec.simulation["rates"]["pose_hz"])
    q, _, _ = states(trajectory, jnp.asarray(log.pose.time))
    np.testing.assert_allclose(log.pose.pose, np.asarray(q), rtol=0, atol=TRACKING_AT_1MS)


def test_cli_writes_the_reference_plot_and_report(spec_path, spec, design, tmp_path, capsys):
    from mcap_ros2.reader import read_ros2_messages

    from omnijax.cli import main
    from omnijax.logs import read_log

    out = tmp_path / "out"
    assert main(["design", str(spec_path), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "wheel_inertia" in printed and "limits (largest value / limit)" in printed
    for name in ("reference.csv", "reference.mcap", "design.png", "design.json"):
        assert (out / name).stat().st_size > 0
    body = json.loads((out / "design.json").read_text())
    names = spec.problem.layout.scalar_names()
    assert set(body["predicted"]) == {names[i] for i in spec.problem.free_indices}
    # the same spec, the same design (the CLI ran the module's design again)
    assert body["predicted"]["mass"]["standard_error"] == pytest.approx(design.standard_errors["mass"], rel=1e-9)
    header = (out / "reference.csv").read_text().splitlines()[0].split(",")
    table = dict(zip(header, np.loadtxt(out / "reference.csv", delimiter=",", skiprows=1).T))
    log = read_log(out / "reference.mcap")
    np.testing.assert_allclose(log.pose.pose[:, :2], np.stack([table["x_m"], table["y_m"]], axis=1), atol=1e-8)
    joints = spec.simulation["robot"]["joint_names"]
    speeds = np.stack([table[f"wheel_speed_rad_s[{name}]"] for name in joints], axis=1)
    np.testing.assert_allclose(log.joints.velocity, speeds, rtol=1e-8, atol=1e-8)
    twist = np.array([[m.ros_msg.twist.twist.linear.x, m.ros_msg.twist.twist.linear.y, m.ros_msg.twist.twist.angular.z]
                      for m in read_ros2_messages(str(out / "reference.mcap"), topics=["/odom"])])
    np.testing.assert_allclose(twist, np.stack([table["vx_m_s"], table["vy_m_s"], table["omega_rad_s"]], axis=1),
                               atol=1e-8)
    # a second run into the same folder replaces a design's outputs; a folder of other files is refused
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert main(["design", str(spec_path), "--out", str(tmp_path / "other"), "--quiet"]) == 2
    assert "holds files that are not a design's outputs" in capsys.readouterr().err
