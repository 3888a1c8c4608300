"""The free-run check: the fitted model rolled out open-loop against the log.

Checked against what is independent of it: the predictions against ``omnijax.simulate`` driven
by the same held torques, the propagated covariance against the reverse-mode Jacobians of that
rollout (J Σ Jᵀ), the third-difference noise estimate against known white noise; and the check
itself quiet with the robot that made the log, loud with a robot 30 % heavier.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import simulate, synthetic
from omnijax.frames import body_to_world, world_to_body
from omnijax.identify import adequacy, freerun
from omnijax.identify.assemble import series_inputs
from omnijax.identify.spec import load_spec
from omnijax.kinematics import twist_estimator, wheel_jacobian

SIM_ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": [0.05, 0.0504, 0.0497],
             "mass": 12.0, "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
SECONDS = 22.0  # four starts 5 s apart, and the margins
# The kernel integrates with the same RK4 step as omnijax.simulate, in another program:
# agreement to rounding, amplified over 500 steps.
PREDICTION_ATOL = 1e-10
# Forward propagation and reverse-mode Jacobians are two orders of the same products.
COVARIANCE_RTOL = 1e-8
# The noise of n = 20 000 third differences: its variance estimate has relative spread √(2/n)·…;
# 3 % covers the signal's own small third differences too.
NOISE_RTOL = 0.03


@pytest.fixture(scope="module")
def simulated():
    spec = {"duration_s": SECONDS, "robot": SIM_ROBOT, "clock": {"offset_s": 0.004},
            "drive": {"spin_rate_rad_s": 0.8}}
    log, truth = synthetic.make_log(spec, 5)
    robot = jax.tree.map(np.asarray, synthetic.build_robot(synthetic.parse_spec(spec), jnp.float64))
    joints, pose = series_inputs(log, load_spec({"robot": {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2,
                                                           "wheel_radius": 0.05, "mass": 12.0}}), 3)
    return log, truth, robot, joints, pose


def _reference(robot, pose0, speed0, samples, dt, steps, pose_var, speed_var, torque_var):
    """Predictions through omnijax.simulate and their covariance as J Σ Jᵀ by reverse mode."""
    jacobian, estimator = wheel_jacobian(robot), twist_estimator(robot)
    pick = jnp.asarray(steps)

    def outputs(q0, nu0, torque_samples):
        held = 0.5 * (torque_samples[1:] + torque_samples[:-1])
        poses, rates = simulate(robot, q0, body_to_world(q0, nu0), held, dt)
        return jnp.concatenate([poses[pick], world_to_body(poses[pick], rates[pick]) @ jacobian.T], axis=-1)

    nu0 = estimator @ speed0
    dq, dnu, dtorque = jax.jacrev(outputs, argnums=(0, 1, 2))(pose0, nu0, samples)
    sigma_nu = (estimator * speed_var) @ estimator.T
    cov = (jnp.einsum("hai,i,hbi->hab", dq, pose_var, dq) + jnp.einsum("hai,ij,hbj->hab", dnu, sigma_nu, dnu)
           + jnp.einsum("hakn,n,hbkn->hab", dtorque, torque_var, dtorque))
    return outputs(pose0, nu0, samples), cov + jnp.diag(jnp.concatenate([pose_var, speed_var]))


def test_predictions_and_covariance_match_simulate_and_its_jacobians(simulated):
    _, _, robot, joints, _ = simulated
    steps = (20, 60)
    k0 = 300
    samples = joints["torque"][k0:k0 + 62]
    pose0 = np.array([0.9, -0.4, 0.5])
    speed0 = joints["speed"][k0]
    variances = (np.array([1e-6, 1e-6, 4e-6]), np.full(3, 4e-4), np.full(3, 2.5e-5))
    kernel = jax.jit(freerun._kernel, static_argnames="steps")
    out, cov = kernel(robot, pose0[None], speed0[None], samples[None], 0.01, steps, *variances)
    ref_out, ref_cov = jax.jit(_reference, static_argnames="steps")(robot, pose0, speed0, samples, 0.01, steps,
                                                                     *variances)
    np.testing.assert_allclose(out[0], ref_out, rtol=0, atol=PREDICTION_ATOL)
    np.testing.assert_allclose(cov[0], ref_cov, rtol=COVARIANCE_RTOL, atol=1e-18)


def test_third_differences_measure_white_noise_on_a_smooth_signal():
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 0.01
    smooth = np.stack([np.sin(0.7 * t), 3.0 * np.cos(0.2 * t)], axis=1)
    sigma = np.array([0.02, 0.005])
    noisy = smooth + sigma * rng.standard_normal(smooth.shape)
    t_gap = np.where(t > 100.0, t + 5.0, t)  # a gap: no difference spans it
    noisy_gap = np.where((t > 100.0)[:, None], noisy + 10.0, noisy)  # a step across the gap
    np.testing.assert_allclose(freerun.third_difference_noise(noisy_gap, t_gap), sigma, rtol=NOISE_RTOL)


def test_the_robot_that_made_the_log_predicts_it_and_a_heavier_one_does_not(simulated):
    log, truth, robot, joints, pose = simulated
    noise = (truth["noise"]["pose_position_m"], truth["noise"]["pose_angle_rad"])
    offset = truth["clock_offset_s"]
    runs = freerun.free_run(robot, offset, joints, pose, noise)
    assert {(r["horizon_s"], r["channel"]) for r in runs} == {
        (h, c) for h in freerun.HORIZONS for c in ("pose_position", "pose_heading", "wheel_speed")}
    assert all(r["starts"] == 4 for r in runs)
    # calibrated: the errors are what the noise gives (a spread of ±0.3 about 1 over 4 starts)
    assert all(0.3 < r["ratio"] < 1.6 for r in runs), [(r["horizon_s"], r["channel"], r["ratio"]) for r in runs]
    heavy = dataclasses.replace(robot, mass=np.asarray(1.3 * robot.mass))
    worse = {(r["horizon_s"], r["channel"]): r["ratio"] for r in freerun.free_run(heavy, offset, joints, pose, noise)}
    assert worse[(5.0, "pose_position")] > 3 * freerun.FREE_RUN_LIMIT
    assert worse[(1.0, "wheel_speed")] > freerun.FREE_RUN_LIMIT


def test_no_start_spans_a_gap_and_a_short_log_is_checked_over_shorter_horizons(simulated):
    _, truth, robot, joints, pose = simulated
    offset, t = truth["clock_offset_s"], joints["time"]
    cut = (t > 8.0) & (t < 11.0)  # a 3 s hole in the joint states
    holed = {key: value[~cut] for key, value in joints.items()}
    starts = freerun._starts(holed["time"], pose["time"], offset, 500)
    spans = [(holed["time"][k], holed["time"][k + 501]) for k in starts]
    assert len(starts) == 3 and all(not (a < 9.5 < b) for a, b in spans)
    # three 5 s starts are too few: the check runs 0.5, 1 and 2 s ahead, from starts 2 s apart
    runs = freerun.free_run(robot, offset, holed, pose, (1e-3, 2e-3))
    assert {r["horizon_s"] for r in runs} == {0.5, 1.0, 2.0} and runs[0]["starts"] >= freerun.MIN_STARTS
    short = {key: value[t < 1.5] for key, value in joints.items()}  # not even four 0.5 s stretches
    assert freerun.free_run(robot, offset, short, pose, (1e-3, 2e-3)) == []


def test_one_warning_names_each_channels_worst_horizon_and_a_diverging_model_says_so(simulated):
    _, truth, robot, joints, pose = simulated
    offset, noise = truth["clock_offset_s"], (1e-3, 2e-3)
    heavy = dataclasses.replace(robot, mass=np.asarray(1.3 * robot.mass))
    records, warnings = adequacy.free_run_checks(freerun.free_run(heavy, offset, joints, pose, noise))
    assert len(records) == 12 and len(warnings) == 1
    assert "misses the log: pose position " in warnings[0] and "(4 starts)" in warnings[0]
    assert warnings[0].count(" s ahead by ") == 3  # each channel once, at its worst horizon
    light = dataclasses.replace(robot, mass=np.asarray(1e-3), inertia=np.asarray(2e-5), wheel_inertia=np.zeros(3))
    records, warnings = adequacy.free_run_checks(freerun.free_run(light, offset, joints, pose, noise))
    assert not any(r["passed"] for r in records) and len(warnings) == 1 and "diverges" in warnings[0]


def test_one_start_alone_does_not_fail_the_check():
    """A prediction that meets a wheel's zero crossing off its time misses at that start only."""
    run = {"horizon_s": 2.0, "channel": "wheel_speed", "unit": "rad/s", "starts": 5, "rms": 0.16, "floor": 0.22}
    alone = dict(run, ratio=3.36, ratio_without_worst=0.9)
    everywhere = dict(run, ratio=3.36, ratio_without_worst=3.1)
    (record,), warnings = adequacy.free_run_checks([alone])
    assert record["passed"] and warnings == []
    (record,), warnings = adequacy.free_run_checks([everywhere])
    assert not record["passed"] and "wheel speed 2 s ahead by 0.16 rad/s rms, 3.36×" in warnings[0]
