"""Simulated IMU, wheel odometry and fused pose: checked against the simulated motion itself.

Every log here has one sample layout (3 s, 1 ms steps, poses and IMU at 1 kHz, joints at
100 Hz, 4 wheels), so the rollout compiles once for the module; specs that differ only in
sensor settings or noise reuse it. Poses at every step, with no pose noise, are the true
trajectory the references below are computed from, with numpy, apart from the simulator.
"""

import copy
import json

import numpy as np
import pytest

from omnijax import synthetic
from omnijax.cli import main
from omnijax.errors import SpecError
from omnijax.logs import PoseTrack, TwistTrack, read_log
from omnijax.robot import effective_geometry

DT = 0.001
OFFSET = 0.004  # s, joint (and IMU) clock minus pose clock
LEVER = [0.12, -0.07]
BIAS_GYRO = 0.01
BIAS_ACCEL = [0.05, -0.03]
RAMP = 0.5
# The IMU's specific force against the second difference of the IMU point's true position,
# averaged over the two steps around each mid-step sample: the difference is the
# second difference's truncation error (h²/12 · a''''), largest during the quintic fade-in
# (measured 2e-4 m/s²; 4e-7 after it); allowed 5x. The two samples at the fade-in's end,
# where the reference's third derivative jumps, are left out.
FD_ACCEL_TOL = 1e-3
# The gyro's yaw rate against the heading's difference over the step it is centred in:
# truncation h²/24 · φ'''' (measured 6e-6 rad/s), allowed 5x.
FD_RATE_TOL = 3e-5
# The mid-step heading as the mean of the two around it: h²/8 · φ̈ with |φ̈| <= 8 rad/s²
# (measured 3.6e-7 rad), allowed 2x of that bound.
MID_YAW_TOL = 2e-6
# Wheel odometry from noise-free encoders against the true pose: the constant-twist arc per
# 10 ms sample accumulated over 3 s, and the true pose interpolated half-way between 1 ms
# samples (measured 2e-6 m, 4e-7 rad; a 0.5 mrad encoder noise gives 5e-5), allowed 5x.
ODOM_EXACT_TOL = 1e-5
# The fused heading with a noise-free biased gyro against true heading + bias·t: the
# trapezoid over the 1 kHz gyro, h²/12 · Δφ̈ accumulated (measured 1.6e-7 rad), allowed 6x.
FUSED_TOL = 1e-6
# A standard deviation estimated from n >= 2900 samples has relative error 1/sqrt(2n) = 1.3 %;
# allowed 5 of those.
STD_RTOL = 0.07

BASE = {
    "duration_s": 3.0,
    "sim_dt_s": DT,
    "seed": 3,
    "robot": {"layout": "mecanum", "half_length": 0.2, "half_width": 0.15,
              "wheel_radius": [0.05, 0.0502, 0.0499, 0.0503], "mass": 10.0, "inertia": 0.29,
              "rolling_friction": 2e-3, "wheel_inertia": 2.5e-4, "friction_width": 0.5},
    # the friction's tanh over ±0.5 rad/s: smooth enough for second differences at 1 kHz
    "drive": {"ramp_s": RAMP, "spin_rate_rad_s": 1.0, "max_rate_rad_s": 3.0, "max_angular_accel_rad_s2": 8.0,
              "max_accel_m_s2": 2.5},
    "rates": {"joint_hz": 100.0, "pose_hz": 1000.0},
    "noise": {"pose_position_m": 0.0, "pose_angle_rad": 0.0, "wheel_angle_rad": 0.0, "wheel_speed_rad_s": 0.0,
              "effort_nm": 0.0},
    "clock": {"offset_s": OFFSET},
    "imu": {"rate_hz": 1000.0, "lever_arm_m": LEVER, "yaw_rate_bias_rad_s": BIAS_GYRO,
            "accel_bias_m_s2": BIAS_ACCEL, "gyro_noise_rad_s": 0.0, "accel_noise_m_s2": 0.0,
            "orientation_noise_rad": 0.0, "orientation_offset_rad": 0.3},
    "wheel_odometry": {},
    "fused_pose": {"imu_weight": 1.0},
}


def _spec(**sections):
    spec = copy.deepcopy(BASE)
    for section, values in sections.items():
        spec.setdefault(section, {}).update(values)
    return spec


@pytest.fixture(scope="module")
def clean():
    return synthetic.make_log(_spec())


def _relative(origin, poses):
    """Poses (T, 3) in the frame of origin (3,)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = poses[:, :2] - origin[:2]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], poses[:, 2] - origin[2]])


def _true_at(log, t):
    """The true pose at true times t (the pose track is the noise-free state at every step)."""
    p = log.pose
    return np.column_stack([np.interp(t, p.time, p.pose[:, k]) for k in range(3)])


# ------------------------------------------------------------------------------ the IMU

def test_specific_force_is_the_second_derivative_of_the_imu_position(clean):
    log, truth = clean
    p, imu = log.pose.pose, log.imu
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    point = np.column_stack([p[:, 0] + c * LEVER[0] - s * LEVER[1], p[:, 1] + s * LEVER[0] + c * LEVER[1]])
    d2 = (point[2:] - 2 * point[1:-1] + point[:-2]) / DT**2  # at steps 1 .. n-2
    world = 0.5 * (d2[1:] + d2[:-1])  # at step k + ½, k = 1 .. n-3: where the IMU samples
    phi = 0.5 * (p[1:-2, 2] + p[2:-1, 2])
    body = np.column_stack([np.cos(phi) * world[:, 0] + np.sin(phi) * world[:, 1],
                            -np.sin(phi) * world[:, 0] + np.cos(phi) * world[:, 1]])
    measured = imu.linear_acceleration[1:-2, :2] - BIAS_ACCEL
    t_mid = log.pose.time[1:-2] + 0.5 * DT
    away = np.abs(t_mid - RAMP) > 2 * DT
    assert np.sqrt(np.mean(body**2)) > 0.5  # the test means something: the robot accelerates
    np.testing.assert_allclose(measured[away], body[away], rtol=0, atol=FD_ACCEL_TOL)
    # the lever arm matters here: the centre of mass's own acceleration is far off
    cm = (p[2:, :2] - 2 * p[1:-1, :2] + p[:-2, :2]) / DT**2
    assert np.abs(0.5 * (cm[1:] + cm[:-1])[away, 0] - world[away, 0]).max() > 50 * FD_ACCEL_TOL
    np.testing.assert_array_equal(imu.linear_acceleration[:, 2], truth["imu"]["gravity_m_s2"])


def test_gyro_orientation_and_stamps(clean):
    log, truth = clean
    p, imu = log.pose.pose, log.imu
    rate = np.diff(p[:, 2]) / DT  # centred on each step's middle, where the IMU samples
    n = rate.size
    np.testing.assert_allclose(imu.angular_velocity[:n, 2] - BIAS_GYRO, rate, rtol=0, atol=FD_RATE_TOL)
    assert not imu.angular_velocity[:, :2].any()
    # the orientation: the heading at the step's middle plus the IMU's yaw offset, up to whole turns
    turned = imu.yaw[:n] - (0.5 * (p[1:, 2] + p[:-1, 2]) + 0.3)
    np.testing.assert_allclose(turned - 2 * np.pi * np.round(turned[0] / (2 * np.pi)), 0.0, rtol=0,
                               atol=MID_YAW_TOL)
    np.testing.assert_allclose(imu.time, log.pose.time + 0.5 * DT + OFFSET, rtol=0, atol=1e-9)
    assert truth["sensor_parameters"] == {"imu_yaw_rate_bias": BIAS_GYRO, "imu_accel_bias": BIAS_ACCEL,
                                          "imu_lever_arm": LEVER, "imu_time_offset": 0.0}
    assert truth["imu"]["clock_offset_s"] == OFFSET


def test_imu_noise_is_white_with_the_spec_levels():
    """Noise on: the same motion (same seed), so noisy minus clean is exactly the noise."""
    noisy, _ = synthetic.make_log(_spec(imu={"gyro_noise_rad_s": 0.003, "accel_noise_m_s2": 0.04,
                                             "orientation_noise_rad": 0.002}))
    clean, _ = synthetic.make_log(_spec())
    gyro = noisy.imu.angular_velocity - clean.imu.angular_velocity
    accel = noisy.imu.linear_acceleration - clean.imu.linear_acceleration
    yaw = noisy.imu.yaw - clean.imu.yaw
    for values, sigma in ((gyro, 0.003), (accel, 0.04), (yaw[:, None], 0.002)):
        np.testing.assert_allclose(values.std(axis=0), sigma, rtol=STD_RTOL)
        assert np.abs(values.mean(axis=0)).max() < 5 * sigma / np.sqrt(len(values))
        lag1 = np.mean(values[1:] * values[:-1], axis=0) / values.var(axis=0)
        assert np.abs(lag1).max() < 5 / np.sqrt(len(values))


# ------------------------------------------------------------------------------ wheel odometry and fused pose

def test_wheel_odometry_reproduces_the_true_pose(clean):
    log, truth = clean
    odom = log.extra("/wheel_odom", PoseTrack)
    origin = np.array(truth["wheel_odometry"]["odom_origin_in_world"])
    true = _relative(origin, _true_at(log, odom.time - OFFSET))
    np.testing.assert_allclose(odom.pose, true, rtol=0, atol=ODOM_EXACT_TOL)
    # its twist is the increment of each step over its length
    twist = log.extra("/wheel_odom", TwistTrack)
    assert not twist.twist[0].any()
    c, s = np.cos(odom.pose[:-1, 2]), np.sin(odom.pose[:-1, 2])
    d = np.diff(odom.pose[:, :2], axis=0)  # each step in the frame it starts in:
    along = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    # the chord of an arc of Δφ ≤ 0.03 rad differs from its ν·Δt by ≤ Δφ/2 of it
    np.testing.assert_allclose(twist.twist[1:, :2] * 0.01, along, rtol=0, atol=0.02 * np.abs(along).max())
    np.testing.assert_allclose(twist.twist[1:, 2] * 0.01, np.diff(odom.pose[:, 2]), rtol=0, atol=1e-12)


def test_wheel_odometry_noise_is_the_encoder_noise():
    """Encoder noise and quantisation: the heading error is the yaw row of K⁺ times the angle
    error's difference from the first reading, its spread the one that predicts."""
    sigma, counts = 5e-4, 4096
    log, truth = synthetic.make_log(_spec(noise={"wheel_angle_rad": sigma, "encoder_counts_per_rev": counts}))
    odom = log.extra("/wheel_odom", PoseTrack)
    true = _relative(np.array(truth["wheel_odometry"]["odom_origin_in_world"]), _true_at(log, odom.time - OFFSET))
    error = odom.pose - true
    robot = synthetic.build_robot(synthetic.parse_spec(_spec()))
    _, rho, lever = (np.asarray(a, float) for a in effective_geometry(robot))
    beta = np.asarray(robot.wheel_angle + robot.roller_angle, float)
    jacobian = np.column_stack([-np.sin(beta), np.cos(beta), lever]) / rho[:, None]  # ω = K ν, written apart
    yaw_row = np.linalg.pinv(jacobian)[2]
    effective = np.sqrt(sigma**2 + (2 * np.pi / counts) ** 2 / 12)  # Gaussian + rounding
    # each reading's own error, about the first reading's (a constant offset of the whole path)
    predicted = np.linalg.norm(yaw_row) * effective
    np.testing.assert_allclose(error[1:, 2].std(), predicted, rtol=0.15)  # 300 samples: 4 % s.e., allowed ~4x
    # a position: a reading's own error through K⁺'s translation rows, plus the heading's
    # error carried over the path's extent; 5 of each (measured 6e-5 m against 2.8e-4 m)
    rows = np.linalg.norm(np.linalg.pinv(jacobian)[:2], axis=1).max() * effective
    extent = np.abs(true[:, :2]).max()
    assert np.abs(error[:, :2]).max() < 5 * (rows + predicted * extent)


def test_controller_radii_scale_the_odometry():
    """Radii 2 % too large in the controller: every increment, heading included, 2 % too large."""
    log, truth = synthetic.make_log(_spec(wheel_odometry={"wheel_radius_factor": 1.02}))
    odom = log.extra("/wheel_odom", PoseTrack)
    true = _relative(np.array(truth["wheel_odometry"]["odom_origin_in_world"]), _true_at(log, odom.time - OFFSET))
    np.testing.assert_allclose(odom.pose[:, 2], 1.02 * true[:, 2], rtol=0, atol=ODOM_EXACT_TOL)
    assert truth["wheel_odometry"]["wheel_radius"] == pytest.approx([1.02 * r for r in BASE["robot"]["wheel_radius"]])


def test_fused_heading_integrates_the_biased_gyro(clean):
    log, truth = clean
    fused = log.extra("/odometry/filtered", PoseTrack)
    t = fused.time - OFFSET
    true = _relative(np.array(truth["fused_pose"]["odom_origin_in_world"]), _true_at(log, t))
    np.testing.assert_allclose(fused.pose[:, 2] - true[:, 2], BIAS_GYRO * (t - t[0]), rtol=0, atol=FUSED_TOL)
    assert truth["fused_pose"]["correction_times_s"] == []


def test_fused_corrections_pull_toward_the_true_pose():
    gain = 0.25
    log, truth = synthetic.make_log(_spec(fused_pose={"correction_period_s": 0.5, "correction_gain": gain,
                                                      "correction_position_m": 0.0, "correction_angle_rad": 0.0}))
    fused = log.extra("/odometry/filtered", PoseTrack)
    t = fused.time - OFFSET
    error = fused.pose[:, 2] - _relative(np.array(truth["fused_pose"]["odom_origin_in_world"]), _true_at(log, t))[:, 2]
    times = truth["fused_pose"]["correction_times_s"]
    assert len(times) == 5  # 0.5, 1.0, ... 2.5 s
    for tc in times:
        j = int(np.flatnonzero(np.isclose(t, tc, atol=1e-9))[0])
        drift = BIAS_GYRO * (t[j] - t[j - 1])
        assert error[j] == pytest.approx((1 - gain) * (error[j - 1] + drift), abs=FUSED_TOL)


# ------------------------------------------------------------------------------ files, truth and the spec

def test_simulate_writes_every_stream_and_reads_back(tmp_path, clean):
    log, truth = clean
    spec_path = tmp_path / "s.toml"
    spec_path.write_text(_toml(_spec(log={"write_pose": False})))
    out = tmp_path / "run.mcap"
    assert main(["simulate", "--spec", str(spec_path), "--out", str(out)]) == 0
    written = json.loads((tmp_path / "run.truth.json").read_text())
    assert written["file"]["pose_topic"] is None
    assert written["file"]["odometry_topics"] == ["/wheel_odom", "/odometry/filtered"]
    assert [s["topic"] for s in written["streams"]] == ["/joint_states", "/imu/data", "/wheel_odom",
                                                         "/odometry/filtered"]
    got = read_log(out, pose_topic="/wheel_odom", twist_topic="/wheel_odom")
    digest = synthetic.signal_digest(got)["imu"]
    for field, value in written["signals"]["imu"].items():
        assert digest[field] == pytest.approx(value, rel=1e-12), field
    np.testing.assert_array_equal(got.imu.angular_velocity, log.imu.angular_velocity)
    np.testing.assert_array_equal(got.imu.linear_acceleration, log.imu.linear_acceleration)
    np.testing.assert_allclose(got.imu.time, log.imu.time, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.pose.pose, log.extra("/wheel_odom", PoseTrack).pose, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.twist.twist, log.extra("/wheel_odom", TwistTrack).twist)
    fused = read_log(out, pose_topic="/odometry/filtered")
    np.testing.assert_allclose(fused.pose.pose, log.extra("/odometry/filtered", PoseTrack).pose, rtol=0, atol=1e-12)


def _toml(spec: dict) -> str:
    """A two-level spec as TOML (JSON's numbers, strings, lists and booleans are TOML's)."""
    lines = []
    for key, value in spec.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {json.dumps(value)}")
    for key, value in spec.items():
        if isinstance(value, dict):
            lines.append(f"[{key}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in value.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("change, key", [
    ({"imu": {"rate_hz": 300.0}}, "imu.rate_hz"),
    ({"imu": {"lever_arm_m": [0.1]}}, "imu.lever_arm_m"),
    ({"imu": {"orientation": 1}}, "imu.orientation"),
    ({"imu": {"topic": ""}}, "imu.topic"),
    ({"imu": {"gyro": 1}}, "imu.gyro"),
    ({"wheel_odometry": {"wheel_radius_factor": [1.0, 1.0]}}, "wheel_odometry.wheel_radius_factor"),
    ({"wheel_odometry": {"topic": "/imu/data"}}, "wheel_odometry.topic"),
    ({"fused_pose": {"correction_gain": 0.0}}, "fused_pose.correction_gain"),
    ({"log": {"write_pose": "no"}}, "log.write_pose"),
])
def test_sensor_spec_errors_name_the_key(change, key):
    with pytest.raises(SpecError, match=rf"^{key}: "):
        synthetic.parse_spec(_spec(**change))


def test_fused_pose_needs_an_imu_unless_told_not_to_use_it():
    spec = _spec()
    del spec["imu"]
    with pytest.raises(SpecError, match=r"^fused_pose.imu_weight: .* no \[imu\] table"):
        synthetic.parse_spec(spec)
    del spec["fused_pose"]["imu_weight"]
    assert synthetic.parse_spec(spec)["fused_pose"]["imu_weight"] == 0.0  # the default without an IMU
    assert synthetic.parse_spec({"imu": {}, "fused_pose": {}})["fused_pose"]["imu_weight"] == 1.0


def test_a_spec_without_sensor_tables_is_unchanged():
    parsed = synthetic.parse_spec({"duration_s": 2.0})
    assert not set(parsed) & set(synthetic.SENSOR_SECTIONS) and "write_pose" not in parsed["log"]
    assert synthetic.parse_spec({"imu": {}})["imu"]["rate_hz"] == 200.0  # an empty table: every default
