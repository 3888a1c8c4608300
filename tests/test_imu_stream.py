"""The IMU yaw stream (omnijax.identify.imu): the gyro fixes the radii where no pose is logged.

Logs from omnijax.synthetic with an [imu] table (its gyro is the simulated body's yaw rate plus
a bias and white noise, sampled on its own clock); the fit is told nothing about the IMU.
"""

from __future__ import annotations

import numpy as np
import pytest

from omnijax import synthetic
from omnijax.identify import fit, load_spec
from omnijax.identify.imu import IMU_YAW
from omnijax.identify.problem import build_problem
from omnijax.identify.streams import Point

ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.0503, "mass": 12.0,
         "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
GUESS = dict(ROBOT, wheel_radius=0.05, mass=11.0, inertia=0.25)
BIAS = 0.01  # rad/s: a MEMS gyro's, 10x the noise per window
# A unit test must not fail by chance: 3.5 standard errors (as test_identify_fit).
Z_LIMIT = 3.5


def _log(seed, **noise):
    spec = {"duration_s": 20.0, "robot": ROBOT, "imu": {"rate_hz": 200.0, "yaw_rate_bias_rad_s": BIAS, **noise},
            "log": {"write_pose": False}}
    return synthetic.make_log(spec, seed)


def test_residuals_vanish_at_the_truth_without_noise():
    log, _ = _log(1, gyro_noise_rad_s=0.0)
    spec = load_spec({"robot": ROBOT, "parameters": {"time_offset": {"free": False}}})
    prepared = build_problem(log, spec, streams=("imu_yaw",))
    data = prepared.problem.streams["imu_yaw"]
    raw = np.asarray(IMU_YAW.residuals(data, Point(robot=spec.robot, extras={}, values={})))[:, 0]
    valid = np.asarray(data["valid"]) > 0
    turned = np.abs(np.asarray(data["heading"])[valid]).mean()
    # what is left is the wheel-angle noise of the simulation (5e-4 rad per sample) through e:
    # against heading changes of ~1e-2 rad a window
    assert np.sqrt(np.mean(raw[valid] ** 2)) < 0.05 * turned
    wrong = spec.robot.replace(wheel_radius=np.full(3, 0.0503 * 1.02))
    raw_wrong = np.asarray(IMU_YAW.residuals(data, Point(robot=wrong, extras={}, values={})))[:, 0]
    assert np.sqrt(np.mean(raw_wrong[valid] ** 2)) > 3 * np.sqrt(np.mean(raw[valid] ** 2))


def test_gyro_and_torques_without_a_pose_give_the_radius_and_the_inertia():
    log, truth = _log(3)
    assert log.pose is None and log.imu is not None
    result = fit(log, load_spec({"robot": GUESS, "parameters": {"wheel_radius": {"per_wheel": False},
                                                                "time_offset": {"free": False}}}))
    assert result.converged, result.message
    for name, true in (("wheel_radius", 0.0503), ("mass", 12.0), ("inertia", 0.215)):
        p = result.parameter(name)
        assert p.identifiable and abs(p.value - true) < Z_LIMIT * p.standard_error, p
    assert not any("r–M–J" in w for w in result.identifiability.warnings)
    assert any(s.name == "imu_yaw" for s in result.residuals)


# float64 Cholesky of a 60x60 tridiagonal: agreement to rounding
WHITEN_RTOL = 1e-10


def test_whitening_is_the_cholesky_factor_of_the_ma1_covariance():
    """GLS whitening = L⁻¹ r / σ for Σ = σ² tridiag(ρ c_k, 1), c_k 0 across an unused row (numpy, dense)."""
    import jax.numpy as jnp

    from omnijax.identify.imu import _whiten

    rng = np.random.default_rng(3)
    k, sigma, rho = 60, 2e-4, -0.45
    weight = np.ones(k)
    weight[[17, 40, 41]] = 0.0  # gaps: the windows either side share no sample
    raw = rng.normal(size=k) * sigma
    got = np.asarray(_whiten(jnp.asarray(raw)[:, None], {"sigma": sigma, "rho": rho}, {"weight": jnp.asarray(weight)}))
    used = weight > 0
    neighbours = used[1:] & used[:-1]
    cov = np.eye(k) + np.diag(rho * neighbours, 1) + np.diag(rho * neighbours, -1)
    want = np.linalg.solve(np.linalg.cholesky(cov), raw) / sigma
    np.testing.assert_allclose(got[used, 0], want[used], rtol=WHITEN_RTOL)
    # independent MA(1) draws whiten to unit variance (a sanity check of the sign convention)
    theta = 0.6  # r_k = u_k − θ u_{k−1}: ρ = −θ / (1 + θ²)
    u = rng.normal(size=20001)
    draws = (u[1:] - theta * u[:-1]) / np.sqrt(1 + theta ** 2)
    white = np.asarray(_whiten(jnp.asarray(draws)[:, None], {"sigma": 1.0, "rho": -theta / (1 + theta ** 2)},
                               {"weight": jnp.ones(len(draws))}))[:, 0]
    assert abs(white.std() - 1.0) < 0.03 and abs(np.corrcoef(white[1:], white[:-1])[0, 1]) < 0.03


LEVER = [0.05, -0.03]  # m: the IMU ahead and right of the centre of mass


def test_the_accelerometer_gives_the_radius_and_the_imus_lever_arm():
    """Specific force at the lever arm against the wheels' motion (with a bias per axis, profiled)."""
    spec = {"duration_s": 12.0, "robot": ROBOT, "imu": {"rate_hz": 200.0, "yaw_rate_bias_rad_s": BIAS,
                                                        "lever_arm_m": LEVER, "accel_bias_m_s2": [0.1, -0.05]},
            "log": {"write_pose": False}}
    log, truth = synthetic.make_log(spec, 2)
    fit_spec = load_spec({"robot": GUESS, "parameters": {
        "time_offset": {"free": False}, "wheel_radius": {"per_wheel": False},
        "imu_lever_x": {"free": True}, "imu_lever_y": {"free": True}}})
    result = fit(log, fit_spec)
    assert "imu_accel" in {s.name for s in result.residuals}
    for name, true in (("wheel_radius", ROBOT["wheel_radius"]), ("imu_lever_x", LEVER[0]), ("imu_lever_y", LEVER[1])):
        p = result.parameter(name)
        assert p.identifiable and abs(p.value - true) < Z_LIMIT * p.standard_error, p
    # millimetres from 12 s of driving (1.1 mm: the five-point speeds' noise, 0.86 mm with central differences)
    assert result.parameter("imu_lever_x").standard_error < 1.5e-3


def test_the_accelerometers_wheel_speeds_are_exact_to_fourth_order():
    """The accelerometer stream's wheel speeds (five-point local polynomials of the encoder
    angles) against closed forms: exact on a quartic, 50x closer than a central difference."""
    from omnijax.identify.imu import wheel_speeds_near

    t = 0.0005 + 0.01 * np.arange(200)  # 100 Hz encoders
    angles = np.stack([0.3 * t**4 - t**3 + 2 * t, np.sin(2 * np.pi * 1.2 * t)], axis=1)
    at = np.array([0.1005, 0.1055, 0.73, 1.2345])  # on samples, midway, anywhere
    speed = wheel_speeds_near(at, t, angles)
    np.testing.assert_allclose(speed[:, 0], 1.2 * at**3 - 3 * at**2 + 2, atol=1e-10)
    w = 2 * np.pi * 1.2
    central = (np.sin(w * (at + 0.01)) - np.sin(w * (at - 0.01))) / 0.02
    error = np.abs(speed[:, 1] - w * np.cos(w * at))
    assert error.max() < 2e-5 and error.max() < np.abs(central - w * np.cos(w * at)).max() / 50
