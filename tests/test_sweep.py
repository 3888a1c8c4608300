"""Sweeps: the fused kernel against a loop over robots and trajectories with the core models.

Oracles: ``kinematics.wheel_speeds_world`` and ``dynamics.wheel_torques`` per robot and
trajectory with numpy reductions written apart (np.trapezoid, np.max, np.mean); the core models
of an unpadded robot for the masked padded one; closed forms for the trajectory families.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import mecanum, omni, wheel_speeds_world, wheel_torques
from omnijax.errors import InputError
from omnijax.robot import from_seed
from omnijax.sweep import (
    Limits,
    circles,
    concatenate,
    evaluate,
    figure_eights,
    from_poses,
    masked_wheel_speeds,
    masked_wheel_torques,
    pad_robots,
    sines,
    stack_robots,
    wheel_coefficients,
)

# float64 throughout (conftest): the kernel and the loop sum the same terms in another order,
# so they agree to a few ulps of the largest term; 1e-9 relative leaves room for T ~ 1e3 sums.
RTOL = 1e-9
# float32 kernel against the float64 loop: single-precision rounding of sums over ~1e3 samples.
RTOL32 = 2e-4
# Autodiff derivatives against closed forms: both exact, differences are rounding only.
DERIVATIVE_ATOL = 1e-10

DT = 0.02
DURATION = 1.0


def _robots():
    return [
        omni(3, 0.05, 0.2, 10.0, rolling_friction=0.01, wheel_inertia=1e-3, viscous_friction=0.02),
        mecanum(0.2, 0.15, 0.04, 8.0, wheel_inertia=2e-4, rolling_friction=0.003),
        from_seed([0.1, 1.9, 3.0, 4.4, 5.5], [0.2, 0.22, 0.18, 0.2, 0.21], [0.05, 0.051, 0.049, 0.05, 0.05], 12.0,
                  rolling_friction=[0.01, 0.0, 0.02, 0.01, 0.005], wheel_inertia=5e-4, viscous_friction=0.01),
    ]


@pytest.fixture(scope="module")
def trajectories():
    return concatenate([
        sines(3, DURATION, DT, seed=1),
        circles(2, DURATION, DT, heading="spin", seed=2),
        figure_eights(2, DURATION, DT, heading="tangent", period=(2.0, 4.0), seed=3),
    ])


def _loop_reference(robots, traj, limits):
    """Per-robot metrics by the core models and numpy, one robot and trajectory at a time."""
    out = {k: [] for k in ("peak_wheel_speed", "rms_wheel_speed", "peak_torque", "rms_torque", "energy",
                           "energy_max", "energy_absolute", "peak_power", "feasible_fraction")}
    for robot in robots:
        # The core models broadcast over (trajectory, sample); numpy reduces per trajectory.
        speeds = np.asarray(wheel_speeds_world(robot, traj.pose, traj.rate))
        torques = np.asarray(wheel_torques(robot, traj.pose, traj.rate, traj.accel))
        per = {k: [] for k in ("ps", "ss", "pt", "st", "e", "ea", "pp", "ok")}
        for w, t in zip(speeds, torques):
            p = np.sum(w * t, axis=-1)
            per["ps"].append(np.max(np.abs(w)))
            per["ss"].append(np.sum(w**2))
            per["pt"].append(np.max(np.abs(t)))
            per["st"].append(np.sum(t**2))
            per["e"].append(np.trapezoid(np.maximum(p, 0.0), dx=float(traj.dt)))
            per["ea"].append(np.trapezoid(np.sum(np.abs(w * t), axis=-1), dx=float(traj.dt)))
            per["pp"].append(np.max(p))
            per["ok"].append(per["ps"][-1] <= limits.max_wheel_speed and per["pt"][-1] <= limits.max_torque)
        count = traj.count * traj.samples * robot.n_wheels
        out["peak_wheel_speed"].append(max(per["ps"]))
        out["rms_wheel_speed"].append(math.sqrt(sum(per["ss"]) / count))
        out["peak_torque"].append(max(per["pt"]))
        out["rms_torque"].append(math.sqrt(sum(per["st"]) / count))
        out["energy"].append(np.mean(per["e"]))
        out["energy_max"].append(max(per["e"]))
        out["energy_absolute"].append(np.mean(per["ea"]))
        out["peak_power"].append(max(per["pp"]))
        out["feasible_fraction"].append(np.mean(per["ok"]))
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def limits(trajectories):
    return Limits(max_wheel_speed=12.0, max_torque=1.0)


@pytest.fixture(scope="module")
def reference(trajectories, limits):
    return _loop_reference(_robots(), trajectories, limits)


def test_mixed_wheel_counts_match_the_loop(trajectories, limits, reference):
    result = evaluate(_robots(), trajectories, limits=limits)
    for name, expected in reference.items():
        np.testing.assert_allclose(result.metrics[name], expected, rtol=RTOL, atol=1e-12, err_msg=name)
    # The limits split the set (else the feasibility check tests nothing).
    assert 0 < reference["feasible_fraction"].min() and reference["feasible_fraction"].max() < 1
    np.testing.assert_array_equal(result.meets_limits, reference["feasible_fraction"] == 1.0)


def test_chunked_equals_unchunked(trajectories, limits):
    robots = _robots()
    whole = evaluate(robots, trajectories, limits=limits, per_trajectory=True)
    pieces = evaluate(robots, trajectories, limits=limits, per_trajectory=True, chunk_robots=2)
    for name in whole.metrics:
        np.testing.assert_allclose(whole.metrics[name], pieces.metrics[name], rtol=RTOL, err_msg=name)
    for name in whole.per_trajectory:
        np.testing.assert_allclose(whole.per_trajectory[name], pieces.per_trajectory[name], rtol=RTOL, err_msg=name)
    assert whole.per_trajectory["peak_torque"].shape == (len(robots), trajectories.count)


def test_per_trajectory_matches_core(trajectories, limits):
    robots = _robots()
    result = evaluate(robots, trajectories, limits=limits, per_trajectory=True)
    for i, robot in enumerate(robots):
        for j in (0, trajectories.count - 1):
            w = np.asarray(wheel_speeds_world(robot, trajectories.pose[j], trajectories.rate[j]))
            t = np.asarray(wheel_torques(robot, trajectories.pose[j], trajectories.rate[j], trajectories.accel[j]))
            np.testing.assert_allclose(result.per_trajectory["peak_torque"][i, j], np.abs(t).max(), rtol=RTOL)
            np.testing.assert_allclose(result.per_trajectory["rms_wheel_speed"][i, j], np.sqrt(np.mean(w**2)), rtol=RTOL)


def test_masked_models_equal_the_unpadded_core():
    robots = _robots()
    padded, mask = pad_robots(robots, n_wheels=7)
    assert mask.sum(axis=1).tolist() == [3, 4, 5]
    traj = sines(1, DURATION, DT, seed=5)
    speeds = jax.jit(masked_wheel_speeds)
    torques = jax.jit(masked_wheel_torques)
    for i, robot in enumerate(robots):
        one = jax.tree.map(lambda leaf: leaf[i], padded)
        w = speeds(one, mask[i], traj.pose[0], traj.rate[0])
        t = torques(one, mask[i], traj.pose[0], traj.rate[0], traj.accel[0])
        n = robot.n_wheels
        np.testing.assert_allclose(w[:, :n], wheel_speeds_world(robot, traj.pose[0], traj.rate[0]), rtol=RTOL, atol=1e-12)
        np.testing.assert_allclose(t[:, :n], wheel_torques(robot, traj.pose[0], traj.rate[0], traj.accel[0]),
                                   rtol=RTOL, atol=1e-12)
        assert np.all(np.asarray(w[:, n:]) == 0.0) and np.all(np.asarray(t[:, n:]) == 0.0)
        c = wheel_coefficients(one, mask[i])
        assert np.all(np.asarray(c["speed"][n:]) == 0.0) and np.all(np.asarray(c["torque"][n:]) == 0.0)


def test_float32_kernel_keeps_its_dtype(trajectories, reference, limits):
    traj32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), trajectories)
    result = evaluate(_robots(), traj32, limits=limits, dtype=jnp.float32)
    for name in ("peak_torque", "rms_torque", "energy", "peak_wheel_speed"):
        assert result.metrics[name].dtype == np.float32
        np.testing.assert_allclose(result.metrics[name], reference[name], rtol=RTOL32, err_msg=name)


def test_best_ranks_feasible_first(trajectories, reference, limits):
    result = evaluate(_robots(), trajectories, limits=limits)
    order = result.best("peak_torque", top=3, feasible_only=False)
    np.testing.assert_array_equal(order, np.argsort(reference["peak_torque"], kind="stable"))
    feasible_first = result.best("peak_torque", top=3)
    ok = reference["feasible_fraction"] == 1.0
    assert list(ok[feasible_first]) == sorted(ok, reverse=True)
    with pytest.raises(InputError, match="metric"):
        result.best("torque")


def test_stacked_robot_equals_list(trajectories):
    robots = [omni(5, r, 0.2, 10.0, wheel_inertia=1e-3) for r in (0.04, 0.05, 0.06)]
    listed = evaluate(robots, trajectories)
    stacked = evaluate(stack_robots(robots), trajectories)
    for name in listed.metrics:
        np.testing.assert_allclose(listed.metrics[name], stacked.metrics[name], rtol=RTOL, err_msg=name)


def test_bad_inputs_name_the_argument(trajectories):
    with pytest.raises(InputError, match="mask"):
        evaluate(_robots(), trajectories, mask=np.ones((3, 5), bool))
    with pytest.raises(InputError, match="max_torque"):
        Limits(max_torque=-1.0)
    with pytest.raises(InputError, match="n_wheels"):
        pad_robots(_robots(), n_wheels=4)
    padded, mask = pad_robots(_robots())
    mask[0, 1:] = False
    with pytest.raises(InputError, match="at least 3 real wheels"):
        evaluate(padded, trajectories, mask=mask)


# ------------------------------------------------------------------ trajectories


def test_circle_derivatives_are_the_closed_form():
    traj = circles(3, DURATION, DT, radius=(0.5, 2.0), speed=(0.3, 1.0), heading="tangent", seed=4)
    speed = np.linalg.norm(np.asarray(traj.rate[..., :2]), axis=-1)
    accel = np.linalg.norm(np.asarray(traj.accel[..., :2]), axis=-1)
    # Constant speed v and centripetal acceleration v²/R; a tangent heading turns at v/R.
    np.testing.assert_allclose(speed, np.broadcast_to(speed[:, :1], speed.shape), atol=DERIVATIVE_ATOL)
    np.testing.assert_allclose(accel, np.broadcast_to(accel[:, :1], accel.shape), atol=DERIVATIVE_ATOL)
    radius = speed[:, 0] ** 2 / accel[:, 0]
    assert np.all((radius > 0.5 - 1e-9) & (radius < 2.0 + 1e-9))
    np.testing.assert_allclose(np.abs(np.asarray(traj.rate[..., 2])), (speed / radius[:, None]), atol=1e-9)
    np.testing.assert_allclose(np.asarray(traj.accel[..., 2]), 0.0, atol=DERIVATIVE_ATOL)
    distance = np.linalg.norm(np.asarray(traj.pose[..., :2]), axis=-1)  # the circle starts at the origin
    assert np.all(distance <= 2 * radius[:, None] + 1e-9)


def test_sines_derivatives_are_the_closed_form():
    from omnijax.sweep.trajectories import _sines_pose

    rng = np.random.default_rng(0)
    params = {"amplitude": rng.random((2, 3)), "frequency": rng.random((2, 3)), "phase": rng.random((2, 3))}
    t = 0.37
    angle = 2 * np.pi * params["frequency"] * t + params["phase"]
    omega = 2 * np.pi * params["frequency"]
    rate = np.sum(params["amplitude"] * omega * np.cos(angle), axis=0)
    accel = -np.sum(params["amplitude"] * omega**2 * np.sin(angle), axis=0)
    pose = lambda s: _sines_pose(jax.tree.map(jnp.asarray, params), s)
    got_rate = jax.jvp(pose, (jnp.asarray(t),), (jnp.asarray(1.0),))[1]
    got_accel = jax.jit(jax.jacfwd(jax.jacfwd(pose)))(jnp.asarray(t))
    np.testing.assert_allclose(got_rate, rate, atol=DERIVATIVE_ATOL)
    np.testing.assert_allclose(got_accel, accel, atol=DERIVATIVE_ATOL)
    # The family samples the same function with the same derivatives.
    traj = sines(2, DURATION, DT, seed=9)
    assert traj.pose.shape == (2, int(round(DURATION / DT)) + 1, 3)
    np.testing.assert_allclose(traj.pose[:, 0], 0.0, atol=1e-15)


def test_from_poses_is_exact_on_quadratics():
    t = np.arange(20) * DT
    coeff = np.array([[0.3, -1.2, 2.0], [0.5, 0.7, -0.4], [-0.2, 0.1, 3.0]])  # x, y, φ: c0 + c1 t + c2 t²
    poses = coeff[:, 0] + coeff[:, 1] * t[:, None] + coeff[:, 2] * t[:, None] ** 2
    traj = from_poses(poses, DT)
    np.testing.assert_allclose(traj.rate[0], coeff[:, 1] + 2 * coeff[:, 2] * t[:, None], atol=1e-9)
    np.testing.assert_allclose(traj.accel[0], np.broadcast_to(2 * coeff[:, 2], (20, 3)), atol=1e-6)
    with pytest.raises(InputError, match="poses"):
        from_poses(np.zeros((3, 3)), DT)


def test_cpu_compiler_options_do_not_change_results(trajectories, limits):
    from omnijax.sweep import core, trajectory_features

    padded, mask = pad_robots(_robots())
    args = (padded, mask, trajectory_features(trajectories), limits.max_wheel_speed, limits.max_torque)
    classic = core.chunk_kernel(platform="cpu")(*args)  # CPU_COMPILER_OPTIONS
    default = core.chunk_kernel(platform="other")(*args)  # XLA's default emitters
    for name in classic:
        np.testing.assert_allclose(classic[name], default[name], rtol=RTOL, err_msg=name)
