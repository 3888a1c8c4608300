"""The fit's pure core: the in-graph solver on problems with known minima, the dynamic stream
against noise-free motion from ``omnijax.simulate``, a stream added by one registry entry,
parameters whose truth is 0, fixed values with a stated uncertainty, and shared compiled code
for logs of similar length.

Simulated logs are 10 s of the 3-wheel robot of ``test_identify_fit`` with its spec: the same
shapes, so the compiled stages are shared with that module.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import omni, simulate, synthetic, wheel_speeds_world
from omnijax.errors import FitError, InputError
from omnijax.identify import adequacy, fit, fitting, load_spec, objective, register, unregister
from omnijax.identify.kinematic import KINEMATIC
from omnijax.identify.problem import build_problem
from omnijax.identify.solver import CONVERGED_STATUS, NON_FINITE, levenberg_marquardt
from omnijax.identify.streams import Channel
from omnijax.logs.types import JointStates, Log, PoseTrack

SIM_ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": [0.05, 0.0504, 0.0497],
             "mass": 12.0, "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
ROBOT_GUESS = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 11.0,
               "inertia": 0.25, "rolling_friction": 0.002, "wheel_inertia": 1e-4}
# A unit test must not fail by chance: 3.5 standard errors is a 1-in-2000 miss per parameter.
Z_LIMIT = 3.5


def _sim_log(seed, duration=10.0, **robot):
    spec = {"duration_s": duration, "robot": dict(SIM_ROBOT, **robot), "clock": {"offset_s": 0.004},
            "drive": {"spin_rate_rad_s": 0.8}}
    return synthetic.make_log(spec, seed)


# --------------------------------------------------------------------------------- the solver


def _solve(residual, x0, free=None, lower=None, upper=None, calls=None):
    x0 = jnp.asarray(x0, jnp.float64)
    p = x0.shape[0]
    free = jnp.ones(p, bool) if free is None else jnp.asarray(free)
    lower = jnp.full(p, -jnp.inf) if lower is None else jnp.asarray(lower, jnp.float64)
    upper = jnp.full(p, jnp.inf) if upper is None else jnp.asarray(upper, jnp.float64)

    def linearize(x):
        if calls is not None:
            jax.debug.callback(lambda: calls.append("jacobian"))
        r, jac = residual(x), jax.jacfwd(residual)(x)
        return 0.5 * r @ r, jac.T @ jac, jac.T @ r, r

    def cost(x):
        r = residual(x)
        return 0.5 * r @ r

    run = jax.jit(lambda x0: levenberg_marquardt(linearize, cost, x0, free, lower, upper, jnp.ones(p),
                                                 max_iterations=100, tolerance=1e-14))
    return run(x0)


def rosenbrock(x):
    return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_solver_finds_the_minimum_of_rosenbrock():
    with jax.enable_x64(True):
        solution = _solve(rosenbrock, [-1.2, 1.0])
    assert int(solution.status) in CONVERGED_STATUS
    np.testing.assert_allclose(solution.x, [1.0, 1.0], atol=1e-7)
    # The loop ends having linearised at the point it returns: aux is the residual there.
    np.testing.assert_allclose(solution.aux, rosenbrock(solution.x), atol=1e-12)


def test_solver_respects_bounds_and_the_free_mask():
    with jax.enable_x64(True):
        # x0 ≤ 0.5: the constrained minimum of Rosenbrock on that edge is x = (0.5, 0.25).
        bounded = _solve(rosenbrock, [-1.2, 1.0], upper=[0.5, jnp.inf])
        # x1 held at 2: the minimum over x0 of 100 (2 − x0²)² + (1 − x0)².
        held = _solve(rosenbrock, [0.5, 2.0], free=[True, False])
    np.testing.assert_allclose(bounded.x, [0.5, 0.25], atol=1e-7)
    assert float(held.x[1]) == 2.0
    grid = np.linspace(1.0, 2.0, 200001)
    best = grid[np.argmin(100 * (2 - grid**2) ** 2 + (1 - grid) ** 2)]
    assert float(held.x[0]) == pytest.approx(best, abs=1e-5)


def test_solver_takes_jacobians_at_accepted_points_only():
    calls = []
    with jax.enable_x64(True):
        solution = _solve(rosenbrock, [-1.2, 1.0], calls=calls)
        jax.block_until_ready(solution.x)
    # One Jacobian at the start and one after every accepted step, none at rejected trials.
    assert len(calls) == int(solution.iterations) + 1


def test_vmapped_solver_equals_each_solve_and_a_stopped_problem_does_not_try_steps():
    """Under vmap the solver's conds become selects for the whole batch: a problem that has
    stopped must neither move nor keep the batch in the damped-step loop (each try is a cost
    evaluation). The stopped one here starts where the cost is not finite, so none of its steps
    could ever be accepted: before the fix it held the batch for 12 tries per iteration."""
    starts = np.array([[np.nan, 1.0], [-1.2, 1.0]])
    p = starts.shape[1]
    evaluations = []

    def linearize(x):
        r, jac = rosenbrock(x), jax.jacfwd(rosenbrock)(x)
        return 0.5 * r @ r, jac.T @ jac, jac.T @ r, r

    def cost(x):
        jax.debug.callback(lambda x: evaluations.append(np.shape(x)), x)
        r = rosenbrock(x)
        return 0.5 * r @ r

    def solve(x0):
        return levenberg_marquardt(linearize, cost, x0, jnp.ones(p, bool), jnp.full(p, -jnp.inf),
                                   jnp.full(p, jnp.inf), jnp.ones(p), max_iterations=100, tolerance=1e-14)

    with jax.enable_x64(True):
        batch = jax.jit(jax.vmap(solve))(jnp.asarray(starts))
        jax.block_until_ready(batch.x)
        # a callback under vmap is called per row or once with the rows: count batched calls
        batched_tries = sum(shape[0] if len(shape) == 2 else 1 for shape in evaluations) / len(starts)
        singles = []
        for x0 in starts:
            evaluations.clear()
            singles.append(jax.block_until_ready(jax.jit(solve)(jnp.asarray(x0))))
        moving_tries = len(evaluations)  # the second problem's, alone
    for row, single in enumerate(singles):
        np.testing.assert_allclose(batch.x[row], single.x, rtol=0, atol=1e-12)  # NaN == NaN here
        assert int(batch.iterations[row]) == int(single.iterations)
        assert int(batch.status[row]) == int(single.status)
    assert int(singles[0].status) == NON_FINITE and int(singles[1].iterations) > 5
    # The batch tries no more steps than the moving problem takes alone (the stopped one's tries
    # cost nothing then).
    assert batched_tries <= moving_tries


# ------------------------------------------------------------------------- the dynamic stream


def _noise_free_log(robot, samples: int, pose_kept=None) -> Log:
    """``omnijax.simulate``'s motion under smooth torques, every 1 ms, as a log (pose rows ``pose_kept``).

    The torques are sampled finely: the impulse integrals (trapezoid on the samples) are then
    exact to O(dt²) of a torque the rollout holds constant over each step; the wheel angles are
    the speeds integrated by the trapezoid rule.
    """
    dt = 1e-3
    t = np.arange(samples) * dt
    torques = 0.3 * np.stack([np.sin(1.3 * t), np.sin(0.7 * t + 1.0), np.cos(0.9 * t)], axis=-1)
    poses, rates = simulate(robot, jnp.zeros(3), jnp.zeros(3), jnp.asarray(torques), dt)
    speeds = np.asarray(wheel_speeds_world(robot, poses, rates))
    angles = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * dt, axis=0)])
    kept = np.ones(samples, bool) if pose_kept is None else pose_kept(t)
    return Log(joints=JointStates(time=t, position=angles, velocity=speeds, effort=torques, names=("a", "b", "c")),
               pose=PoseTrack(time=t[kept], pose=np.asarray(poses)[kept]))


def test_dynamic_residual_vanishes_at_the_truth_on_noise_free_motion():
    """The impulse wrench balance of ``omnijax.dynamics`` holds on ``omnijax.simulate``'s own motion."""
    with jax.enable_x64(True):
        robot = omni(3, [0.05, 0.0504, 0.0497], 0.2, 12.0, inertia=0.215, rolling_friction=1e-3,
                     wheel_inertia=2e-4, viscous_friction=1e-3, dtype=jnp.float64)
        log = _noise_free_log(robot, 6000)
        spec = load_spec({"robot": dict(SIM_ROBOT, viscous_friction=1e-3),
                          "parameters": {"time_offset": {"free": False}, "viscous_friction": {"free": True}},
                          "method": {"friction_speed": "measured"}})
        problem = build_problem(log, spec).problem
        residual = np.asarray(jax.jit(lambda p, x: objective.raw_residuals(p, "dynamic", x))(problem, problem.x0))
        valid = problem.streams["dynamic"]["valid"] > 0
        wrench = problem.streams["dynamic"]["torque"][valid] / 0.05  # N·s, the scale of the balance's terms
    # The torque is held over each 1 ms step and sampled at its start: an O(dt) phase error of the
    # integrands, 1e-3 of the wrench scale; anything else (a wrong sign, a missing term) is O(1).
    assert np.max(np.abs(residual[valid])) < 2e-3 * np.max(np.abs(wrench))
    kinematic = np.asarray(jax.jit(lambda p, x: objective.raw_residuals(p, "kinematic", x))(problem, problem.x0))
    # The odometry takes each sample interval as an arc of constant twist, the angles integrate
    # the speeds by the trapezoid rule: O(dt²) per step, 8e-6 m over these 6 s at 1 ms — a hundred
    # times below any tracker's noise.
    assert np.max(np.abs(kinematic[problem.streams["kinematic"]["valid"] > 0])) < 2e-5  # m, rad


def test_friction_speeds_cancel_the_smoothing_of_the_difference():
    """The speeds the friction's sign is evaluated on: exact on a quartic angle (cubic speed) in
    the interior, where a plain central difference is off by a² ω''/6; on a sine within the
    a⁴ remainder's bound; plain central (one-sided at the very ends) within 3k samples of an end."""
    from omnijax.identify.dynamic import friction_speeds

    time = np.arange(400) * 0.01
    c = np.array([0.3, -1.2, 0.8, 0.25])
    angle = (c[0] * time + c[1] * time**2 + c[2] * time**3 + c[3] * time**4)[:, None]
    speed = c[0] + 2 * c[1] * time + 3 * c[2] * time**2 + 4 * c[3] * time**3
    curvature = 6 * c[2] + 24 * c[3] * time  # ω''
    got = friction_speeds(time, angle, 0.04)[:, 0]  # k = 2 samples, a = 0.02 s
    k, a = 2, 0.02
    interior = slice(3 * k, -3 * k)
    np.testing.assert_allclose(got[interior], speed[interior], rtol=0, atol=1e-10)
    plain = (angle[2 * k:, 0] - angle[:-2 * k, 0]) / (2 * a)
    np.testing.assert_allclose(plain - speed[k:-k], a**2 * curvature[k:-k] / 6, atol=1e-10)
    assert np.min(np.abs(plain - speed[k:-k])) > 1e-5  # so the exactness above is the correction's
    np.testing.assert_allclose(got[k:3 * k], plain[:2 * k], atol=1e-12)
    assert got[0] == pytest.approx((angle[k, 0] - angle[0, 0]) / (time[k] - time[0]))
    frequency = 2 * np.pi * 1.5
    sine = friction_speeds(time, np.sin(frequency * time)[:, None], 0.04)[:, 0]
    bound = 0.075 * a**4 * frequency**5 * 1.01  # |ω⁗| ≤ frequency⁵ for θ = sin(frequency t)
    assert np.max(np.abs(sine[interior] - frequency * np.cos(frequency * time[interior]))) < bound


def test_the_dynamic_streams_speed_moments_come_from_the_angles_not_a_noisy_speed_sensor():
    """∫ψω and ∫ψ'ω (regressors of M, J, J_w, b) are the encoder angles' by parts: speed-sensor
    noise leaves them unchanged (it would attenuate those parameters), and on noise-free motion
    they equal the speeds' moments to the quadrature's accuracy."""
    with jax.enable_x64(True):
        robot = omni(3, [0.05, 0.0504, 0.0497], 0.2, 12.0, inertia=0.215, rolling_friction=1e-3,
                     wheel_inertia=2e-4, dtype=jnp.float64)
        clean = _noise_free_log(robot, 3000)
        noisy_speeds = clean.joints.velocity + np.random.default_rng(5).normal(0.0, 0.5, clean.joints.velocity.shape)
        noisy = dataclasses.replace(clean, joints=dataclasses.replace(clean.joints, velocity=noisy_speeds))
        spec = load_spec({"robot": SIM_ROBOT, "parameters": {"time_offset": {"free": False}}})
        a = build_problem(clean, spec).problem.streams["dynamic"]
        b = build_problem(noisy, spec).problem.streams["dynamic"]
    for key in ("speed", "dspeed"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["second"], b["second"])  # the log's speeds did change
    # Against the speeds' own moments on the same windows (ψ and ψ' weights by the trapezoid):
    # the angles integrate the speeds by the trapezoid, so the two agree to O(dt²) of the motion.
    speeds_moment = _speed_moments(clean, spec)
    rows = len(speeds_moment)  # the stream's arrays are padded beyond its windows
    valid = a["valid"][:rows] > 0
    scale = np.max(np.abs(speeds_moment[valid]))
    assert valid.sum() > 20 and scale > 1e-3
    np.testing.assert_allclose(a["dspeed"][:rows][valid], speeds_moment[valid], atol=1e-4 * scale)


def test_the_angle_moments_are_exact_to_sixth_order_at_100_hz():
    """∫ψ'ω and ∫ψω from the angles at 100 Hz against fine quadratures of the closed-form speed:
    with the Euler–Maclaurin end term within 1e-6 of the moment's scale (without it the
    trapezoid of ψ''θ is 3e-5 off at 30 samples a window, ∫ψω's 1e-5)."""
    from omnijax.identify.dynamic import _impulse_windows

    time = np.arange(0.0, 3.0, 0.01)
    k = 2 * np.pi * np.array([0.6, 1.3, 2.1])
    phase = np.array([0.2, 1.1, -0.4])
    angle = np.sin(k * time[:, None] + phase) / k + 5.0  # an offset the moments ignore
    speed = np.cos(k * time[:, None] + phase)
    arrays, valid, _, _ = _impulse_windows(time, np.zeros_like(speed), speed, angle, speed, 0.05, 0.3, 0.03, False)
    assert valid.all()
    m = int(round(0.3 / 0.01))
    starts = np.arange(0, len(time) - m, m // 4)
    fine = np.linspace(0.0, 1.0, 20001)
    for key, weight in (("dspeed", lambda u, span: 4 * np.pi / span * np.sin(u) ** 3 * np.cos(u)),
                        ("speed", lambda u, span: np.sin(u) ** 4)):
        exact = []
        for start in starts:
            a, b = time[start], time[start + m]
            t = a + (b - a) * fine
            exact.append(np.trapezoid(weight(np.pi * fine, b - a)[:, None] * np.cos(k * t[:, None] + phase), t, axis=0))
        exact = np.array(exact)
        np.testing.assert_allclose(arrays[key], exact, rtol=0, atol=1e-6 * np.max(np.abs(exact)))


def _speed_moments(log, spec):
    """∫ψ'ω on the dynamic stream's windows, from the logged speeds (an independent form)."""
    t, w = np.asarray(log.joints.time), np.asarray(log.joints.velocity)
    dt = float(np.median(np.diff(t)))
    m = max(8, int(round(spec.method.dynamic_window / dt)))
    starts = np.arange(0, len(t) - m, max(1, m // 4))
    out = np.zeros((len(starts), w.shape[1]))
    for i, start in enumerate(starts):
        tt = t[start:start + m + 1]
        u = np.pi * (tt - tt[0]) / (tt[-1] - tt[0])
        dpsi = 4 * np.pi / (tt[-1] - tt[0]) * np.sin(u) ** 3 * np.cos(u)
        out[i] = np.trapezoid(dpsi[:, None] * w[start:start + m + 1], tt, axis=0)
    return out


def test_a_pose_gap_starts_a_new_odometry_segment():
    """Across a 1 s hole in the pose the odometry restarts: the residual still vanishes at the truth.

    Fitted as one block, the path's step across the hole is one constant-twist arc over a second
    of turning motion, centimetres off (issue: a 10 s gap gave radii of 0.017 m for 0.05 m).
    """
    with jax.enable_x64(True):
        robot = omni(3, [0.05, 0.0504, 0.0497], 0.2, 12.0, inertia=0.215, dtype=jnp.float64)
        log = _noise_free_log(robot, 5000, pose_kept=lambda t: ~((t > 2.0) & (t < 3.0)))  # 1 s of pose lost
        spec = load_spec({"robot": SIM_ROBOT, "parameters": {"time_offset": {"free": False}}})
        prepared = build_problem(log, spec)
        problem = prepared.problem
        data = problem.streams["kinematic"]
        valid = np.asarray(data["valid"]) > 0
        segment = np.asarray(data["segment"])[valid]
        kinematic = np.asarray(jax.jit(lambda p, x: objective.raw_residuals(p, "kinematic", x))(problem, problem.x0))
    assert len(np.unique(segment)) == 2
    assert any("gap" in note for note in prepared.notes)
    # As in the gap-free test above: O(dt²) arcs, 7e-6 m over these seconds; the unsegmented
    # step across the hole (the robot turns at up to 25 rad/s here) leaves 6e-2 m.
    assert np.max(np.abs(kinematic[valid])) < 2e-5  # m, rad


# ------------------------------------------------------------------------------ the registry


def test_a_new_stream_is_one_registry_entry():
    """A second pose stream (the same poses at other weights) needs nothing outside its definition."""
    log, truth = _sim_log(21)
    copy = dataclasses.replace(
        KINEMATIC, name="pose_copy", title="the tracked pose again", order=5, owns=(),
        channels=(Channel("copy_position", "m", (0, 1)), Channel("copy_heading", "rad", (2,))),
        initial_noise=lambda context, data: {"position": np.float64(4e-3), "heading": np.float64(4e-3),
                                             "estimate": np.array([True, True])})
    # (the registry is the point here: no validation, consistency or free run to compile twice)
    spec = load_spec({"robot": ROBOT_GUESS, "method": {"validation_fraction": 0.0, "consistency": False,
                                                       "free_run": False}})
    alone = fit(log, spec)
    register(copy)
    try:
        both = fit(log, spec)
    finally:
        unregister("pose_copy")
    names = [s.name for s in both.residuals]
    assert {"copy_position", "copy_heading", "pose_position", "pose_heading"} <= set(names)
    assert "the tracked pose again" in both.method
    # The same data counted twice as if independent: every radius's standard error shrinks by about
    # √2, somewhat more where the jackknife's leverage correction shrinks with the doubled information.
    for i in range(3):
        ratio = alone.parameter(f"wheel_radius[{i}]").standard_error / both.parameter(f"wheel_radius[{i}]").standard_error
        assert 1.2 < ratio < 2.0, (i, ratio)


# ----------------------------------------------------------------- honest weak parameters


@pytest.fixture(scope="module")
def zero_spin_inertia():
    return _sim_log(22, wheel_inertia=0.0)


@pytest.fixture(scope="module")
def zero_spin_inertia_fit(zero_spin_inertia):
    """The fit of that log with its torques as N·m, the reference of the actuator tests."""
    return fit(zero_spin_inertia[0], load_spec({"robot": ROBOT_GUESS}))


def test_a_zero_truth_is_estimated_near_zero_not_anchored(zero_spin_inertia, zero_spin_inertia_fit):
    _, truth = zero_spin_inertia
    result = zero_spin_inertia_fit
    spin = result.parameter("wheel_inertia")
    assert spin.identifiable and spin.standard_error is not None
    assert spin.value >= 0.0 and spin.value < Z_LIMIT * spin.standard_error
    if spin.value == 0.0:
        assert spin.bound == "lower"
        assert any("wheel_inertia is at its lower bound" in w for w in result.identifiability.warnings)
    for name in ("mass", "inertia", "rolling_friction"):
        p = result.parameter(name)
        assert abs(p.value - truth["robot"][name]) < Z_LIMIT * p.standard_error, p


def test_a_fixed_value_with_an_uncertainty_widens_what_depends_on_it(zero_spin_inertia):
    log, _ = zero_spin_inertia
    exact = fit(log, load_spec({"robot": dict(ROBOT_GUESS, wheel_inertia=0.0),
                                "parameters": {"wheel_inertia": {"free": False}}}))
    stated = fit(log, load_spec({"robot": dict(ROBOT_GUESS, wheel_inertia=0.0),
                                 "parameters": {"wheel_inertia": {"free": False, "uncertainty": 5e-5}}}))
    for name in ("mass", "inertia"):
        assert stated.parameter(name).value == pytest.approx(exact.parameter(name).value, rel=1e-9)
        assert stated.parameter(name).standard_error > 1.05 * exact.parameter(name).standard_error, name
    (dependency,) = stated.identifiability.dependencies
    assert dependency["fixed"] == "wheel_inertia" and dependency["uncertainty"] == 5e-5
    assert "mass" in dependency["shifts"]
    assert any(w.startswith("wheel_inertia is fixed at 0 ± 5e-05") for w in stated.identifiability.warnings)
    assert not exact.identifiability.dependencies


# ------------------------------------------------------------------------------ actuators


MOTOR = {"torque_constant": 0.025, "gear_ratio": [19.0, 19.0, 27.0], "efficiency": 0.85, "resistance": 1.3,
         "back_emf": 0.024, "supply_voltage": 24.0, "direction": [1.0, -1.0, 1.0]}


@pytest.mark.parametrize("source", ["current", "voltage", "duty"])
def test_the_same_torques_logged_as_motor_efforts_give_the_same_fit(zero_spin_inertia, zero_spin_inertia_fit,
                                                                     source):
    """A log whose efforts are motor currents, voltages or duties (through a gearbox, one motor
    mounted reversed) fits as the same log with the wheel torques themselves: the spec's
    ``[torque]`` table turns them back (``omnijax.actuators``, the back-EMF on the logged speeds)."""
    from omnijax.actuators import effort_for_torque
    from omnijax.identify.dynamic import wheel_speed_signal

    log, _ = zero_spin_inertia
    table = {k: v for k, v in MOTOR.items() if source != "current" or k in ("torque_constant", "gear_ratio",
                                                                              "efficiency", "direction")}
    if source == "voltage":
        table.pop("supply_voltage")
    spec = load_spec({"robot": ROBOT_GUESS, "torque": {"source": source, **table}})
    effort = effort_for_torque(spec.torque.actuator(3), np.asarray(log.joints.effort), wheel_speed_signal(log.joints))
    motor_log = dataclasses.replace(log, joints=dataclasses.replace(log.joints, effort=effort))
    as_torque = zero_spin_inertia_fit
    as_motor = fit(motor_log, spec)
    assert as_motor.converged
    for name in ("mass", "inertia", "rolling_friction"):
        assert as_motor.parameter(name).value == pytest.approx(as_torque.parameter(name).value, rel=1e-8), name


def test_a_simulated_duty_log_fits_with_its_motor_table():
    """``omnijax.synthetic`` writes PWM duties through the motor of its [effort] table (back-EMF at
    the true speeds); the fit, told the same motor in [torque], recovers the robot within its bars
    (the back-EMF then taken on the logged, noisy speeds)."""
    spec = {"duration_s": 10.0, "robot": dict(SIM_ROBOT, wheel_inertia=0.0), "clock": {"offset_s": 0.004},
            "drive": {"spin_rate_rad_s": 0.8}, "effort": {"source": "duty", **MOTOR}}
    log, truth = synthetic.make_log(spec, 31)
    assert truth["effort"]["source"] == "duty" and np.max(np.abs(log.joints.effort)) < 1.0  # duties, not N·m
    result = fit(log, load_spec({"robot": dict(ROBOT_GUESS, wheel_inertia=0.0), "torque": {"source": "duty", **MOTOR},
                                 "parameters": {"wheel_inertia": {"free": False}}}))
    assert result.converged
    for name in ("mass", "inertia"):
        p = result.parameter(name)
        assert abs(p.value - truth["robot"][name]) < Z_LIMIT * p.standard_error, (name, p.value, p.standard_error)


def test_a_current_log_without_its_torque_table_is_a_plain_warning(zero_spin_inertia, zero_spin_inertia_fit):
    """A motor current read as N·m (a forgotten [torque] table) scales M and J by 1 / (η G k_t):
    the fit still converges, so the report must say the numbers are implausible."""
    log, _ = zero_spin_inertia
    current = np.asarray(log.joints.effort) / (0.85 * 19.0 * 0.025)  # what a current sensor would log
    current_log = dataclasses.replace(log, joints=dataclasses.replace(log.joints, effort=current))
    forgotten = fit(current_log, load_spec({"robot": ROBOT_GUESS}))
    warned = [w for w in forgotten.identifiability.warnings if "check what the effort is" in w]
    assert warned and warned[0].startswith("mass = "), forgotten.identifiability.warnings
    assert "[torque] source = 'effort'" in warned[0]
    assert not [w for w in zero_spin_inertia_fit.identifiability.warnings if "check what the effort is" in w]


def test_logs_of_similar_length_share_the_compiled_fit():
    long, _ = _sim_log(23, duration=10.0)
    short, _ = _sim_log(24, duration=9.6)  # the same bucket of padded sizes
    spec = load_spec({"robot": ROBOT_GUESS})
    fit(long, spec)
    compiled = fitting.stage_program.cache_size()
    result = fit(short, spec)
    assert fitting.stage_program.cache_size() == compiled
    assert result.converged


# ------------------------------------------------------------------- no number where none is due


def test_a_robot_at_rest_is_refused_naming_what_it_cannot_tell(zero_spin_inertia):
    """At rest the fit once reported radii of 1.8 m and 2e-5 m as identifiable: now no number."""
    log = zero_spin_inertia[0]
    j = log.joints
    still = dataclasses.replace(log, joints=dataclasses.replace(
        j, position=np.full_like(j.position, 0.3) + 1e-4 * np.sin(j.time)[:, None],  # encoder jitter only
        velocity=np.zeros_like(j.velocity), effort=np.zeros_like(j.effort)))
    with pytest.raises(InputError, match=r"the wheels do not turn.*cannot tell any of mass, inertia, wheel_radius"):
        fit(still, load_spec({"robot": ROBOT_GUESS}))


def test_a_cost_that_is_not_finite_is_a_fit_error_naming_the_stage(zero_spin_inertia):
    """An effort of 3e196 (kept past the reader's outlier screen) overflows the dynamic cost: the
    fit says where it failed instead of reporting its start values (it once exited 0 or crashed)."""
    log = zero_spin_inertia[0]
    effort = log.joints.effort.copy()
    effort[400, 1] = 3e196
    bad = dataclasses.replace(log, joints=dataclasses.replace(log.joints, effort=effort), source="bad.mcap")
    with pytest.raises(FitError, match=r"bad.mcap: the fit failed in its dynamic stage: the cost is not finite"):
        fit(bad, load_spec({"robot": ROBOT_GUESS}))


# ----------------------------------------------------------------------- model-adequacy checks


def _failed(result, check):
    return {a["subject"] for a in result.adequacy if a["check"] == check and not a["passed"]}


def test_adequacy_checks_stay_quiet_on_a_log_from_the_model(zero_spin_inertia_fit):
    """Every check runs (per axis for the whiteness) and none fires on the model's own log."""
    result = zero_spin_inertia_fit
    kinds = {a["check"] for a in result.adequacy}
    assert {"whiteness", "split_halves", "fixed_pull", "plausibility"} <= kinds
    whiteness = {a["subject"]: a for a in result.adequacy if a["check"] == "whiteness"}
    assert set(whiteness) == {"pose_position (x)", "pose_position (y)", "pose_heading", "impulse_force (x)",
                              "impulse_force (y)", "impulse_moment"}
    assert whiteness["impulse_moment"]["lag"] == 4 and whiteness["pose_heading"]["lag"] == 1  # past the overlap
    assert [a for a in result.adequacy if not a["passed"]] == []
    # a 10 s log: its standard errors are said to be approximate (measured 10-40 % small there)
    assert "the log spans only 9.9 s: standard errors from so few independent windows are approximate" in result.message


@pytest.fixture(scope="module")
def spinning_wheels():
    return _sim_log(25)  # wheel spin inertia 2e-4 kg m², as SIM_ROBOT


def test_a_fixed_wheel_inertia_the_robot_lacks_is_named(spinning_wheels):
    """Leaving J_w out moved M and J by a few percent with no warning: the score test names it."""
    log, _ = spinning_wheels
    result = fit(log, load_spec({"robot": dict(ROBOT_GUESS, wheel_inertia=0.0),
                                 "parameters": {"wheel_inertia": {"free": False}}}))
    assert _failed(result, "fixed_pull") == {"wheel_inertia"}
    assert any(w.startswith("wheel_inertia is fixed at 0") and "pull it up" in w
               for w in result.identifiability.warnings)


def test_a_wrong_geometry_leaves_correlated_pose_residuals(spinning_wheels):
    log, _ = spinning_wheels
    result = fit(log, load_spec({"robot": dict(ROBOT_GUESS, wheel_distance=0.205)}))  # 5 mm off
    assert {"pose_position (x)", "pose_position (y)"} <= _failed(result, "whiteness")


def test_a_mass_that_changes_halfway_fails_the_split_halves(spinning_wheels):
    """A payload added halfway (the torques 30 % larger for the same motion in the second half)."""
    log, _ = spinning_wheels
    j = log.joints
    effort = np.where((j.time > j.time[len(j.time) // 2])[:, None], 1.3 * j.effort, j.effort)
    result = fit(dataclasses.replace(log, joints=dataclasses.replace(j, effort=effort)), load_spec({"robot": ROBOT_GUESS}))
    assert "mass" in _failed(result, "split_halves")
    assert any(w.startswith("mass is ") and "first half" in w for w in result.identifiability.warnings)
    # one mass for both halves predicts neither: the open-loop rollout misses the pose 2 s ahead
    # (a 25 s log has too few 5 s stretches: it is checked up to 2 s)
    assert "pose_position 2 s ahead" in _failed(result, "free_run")
    assert sum("run open-loop" in w for w in result.identifiability.warnings) == 1


def test_four_blocks_name_a_mass_that_changes_at_a_quarter(spinning_wheels):
    """A payload added after the first quarter: Cochran's Q over 4 blocks, on 3 degrees of freedom."""
    log, _ = spinning_wheels
    j = log.joints
    quarter = j.time[0] + 0.25 * (j.time[-1] - j.time[0])
    effort = np.where((j.time > quarter)[:, None], 1.3 * j.effort, j.effort)
    result = fit(dataclasses.replace(log, joints=dataclasses.replace(j, effort=effort)),
                 load_spec({"robot": ROBOT_GUESS, "method": {"consistency_blocks": 4, "free_run": False}}))
    records = {a["subject"]: a for a in result.adequacy if a["check"] == "split_blocks"}
    assert records["mass"]["blocks"] == 4 and not records["mass"]["passed"]
    assert records["mass"]["limit"] == pytest.approx(adequacy.chi2_limit(3, math.erfc(adequacy.SPLIT_Z / math.sqrt(2))))
    assert any(w.startswith("mass differs between the log's 4 blocks") for w in result.identifiability.warnings)
    assert not any(a["check"] in ("split_halves", "free_run") for a in result.adequacy)


def test_chi_square_tails_match_closed_forms():
    assert adequacy.chi2_sf(16.0, 1) == pytest.approx(math.erfc(4.0 / math.sqrt(2.0)), rel=1e-12)  # |z| > 4
    assert adequacy.chi2_sf(5.0, 2) == pytest.approx(math.exp(-2.5), rel=1e-12)
    assert adequacy.chi2_sf(7.815, 3) == pytest.approx(0.05, abs=1e-4)  # the table's 95 % point
    assert adequacy.chi2_limit(1, math.erfc(4.0 / math.sqrt(2.0))) == pytest.approx(16.0, rel=1e-9)


def test_a_prior_that_carries_the_estimate_is_named(spinning_wheels):
    """A prior 40× tighter than the log's own error on M: the number is the prior's, and it says so;
    the log's other parameters are not flagged."""
    log, _ = spinning_wheels
    result = fit(log, load_spec({"robot": ROBOT_GUESS,
                                 "parameters": {"mass": {"prior_mean": 12.0, "prior_sd": 1e-4}}}))
    shares = {a["subject"]: a for a in result.adequacy if a["check"] == "prior_share"}
    assert set(shares) == {"mass"} and not shares["mass"]["passed"] and shares["mass"]["value"] > 0.9
    assert any(w.startswith("mass: its prior carries") for w in result.identifiability.warnings)


def test_the_joint_solve_repeats_until_the_noise_settles(spinning_wheels):
    """fit_core re-estimates the noise after each joint solve and solves again until no stream's
    noise moves by NOISE_TOLERANCE: one more pass from its optimum moves the noise by less, and
    the change weighs an MA(1) ρ by the spectrum's low end 1 − 2|ρ| (slow to settle near ±½)."""
    change = fitting._noise_change
    base = {"s": {"sigma": np.float64(1.0), "rho": np.float64(-0.45), "estimate": np.array(True)}}
    moved = {"s": dict(base["s"], sigma=np.float64(1.002))}
    assert change(base, moved, 0) == pytest.approx(2e-3)
    assert change(base, {"s": dict(base["s"], rho=np.float64(-0.4501))}, 0) == pytest.approx(2e-3)
    log, _ = spinning_wheels
    with jax.enable_x64(True):
        problem = build_problem(log, load_spec({"robot": ROBOT_GUESS})).problem
        out = fitting.fit_core(problem)
        passes = int(out["joint_passes"])
        assert 2 <= passes < fitting.JOINT_PASSES and len(out["joint_iterations"]) == passes
        settled = problem.replace(noise=out["noise"])
        free = np.asarray(out["joint_free"])
        _, again = fitting.stage_program(settled, out["x"], fitting._use(settled, settled.config.streams), free,
                                         np.zeros_like(free), np.int32(problem.config.max_iterations), np.bool_(False))
        assert change(out["noise"], again, 0) < fitting.NOISE_TOLERANCE


def test_noise_that_does_not_settle_is_a_warning(spinning_wheels, monkeypatch):
    """Joint solves that end at the cap with the noise still moving say so (a tolerance of 0
    never settles: two passes, then the warning), and a fit that settled says nothing."""
    log, _ = spinning_wheels
    spec = load_spec({"robot": ROBOT_GUESS, "method": {"consistency": False, "free_run": False,
                                                       "validation_fraction": 0.0}})
    settled = fit(log, spec)
    monkeypatch.setattr(fitting, "NOISE_TOLERANCE", 0.0)
    monkeypatch.setattr(fitting, "JOINT_PASSES", 2)
    moving = fit(log, spec)
    said = [w for w in moving.identifiability.warnings if "still moving after 2 joint solves" in w]
    assert said and not any("still moving" in w for w in settled.identifiability.warnings)


def test_wrapped_wheel_angles_are_unwrapped_and_a_glitch_is_refused():
    """A driver's ±π-wrapped angles give the same problem as the unwrapped ones (with a note);
    a jump the logged speeds do not explain is an InputError naming the wheel and the time."""
    log, _ = _sim_log(11, duration=10.0)
    spec = load_spec({"robot": ROBOT_GUESS})
    angle = np.asarray(log.joints.position)
    wrapped = dataclasses.replace(log, joints=dataclasses.replace(log.joints, position=(angle + np.pi) % (2 * np.pi) - np.pi))
    with jax.enable_x64(True):
        plain, folded = build_problem(log, spec), build_problem(wrapped, spec)
    assert any("unwrapped" in note for note in folded.notes) and not any("unwrapped" in n for n in plain.notes)
    ours = dict(jax.tree_util.tree_flatten_with_path(folded.problem.streams)[0])
    for path, value in jax.tree_util.tree_flatten_with_path(plain.problem.streams)[0]:
        got, value = np.asarray(ours[path], float), np.asarray(value, float)
        if "wheel_angle" in jax.tree_util.keystr(path):  # the unwrapped angles start at the wrapped first one
            got = got - (got[0] - value[0])
        # a 2π fold and back loses ~1e-15 rad of each angle: the moments agree to rounding
        np.testing.assert_allclose(got, value, rtol=1e-9, atol=1e-9, err_msg=jax.tree_util.keystr(path))
    glitch = angle.copy()
    glitch[400:, 1] += 5.0
    with pytest.raises(InputError, match=r"wheel 1's angle jumps by 5\.\d+ rad .* t = 4\.000 s"):
        build_problem(dataclasses.replace(log, joints=dataclasses.replace(log.joints, position=glitch)), spec)
