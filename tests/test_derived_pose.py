"""omnijax.identify.derived: a pose computed from the wheel encoders is told from a tracker's.

The wheel-derived poses here are integrated by omnijax.kinematics.odometry from wheel angles
(the core model's own integrator, not the detector's mid-heading increments), the tracked ones
are the true motion plus white noise of a good motion-capture system.
"""

from __future__ import annotations

import numpy as np
import pytest

from omnijax.identify.derived import DERIVED_LIMIT, increment_agreement, is_derived
from omnijax.kinematics import odometry
from omnijax.robot import mecanum, omni

RATE = 100.0  # Hz
# The best motion capture at 100 Hz: 50 µm position and 0.2 mrad heading noise per sample.
MOCAP_POSITION_NOISE = 5e-5
MOCAP_HEADING_NOISE = 2e-4


def _wheel_motion(robot, seconds=20.0, seed=0):
    """Joint times and wheel angles of a smooth random drive, and the true pose at those times."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, 1 / RATE)
    twist = np.stack([sum(a * np.sin(f * t + p) for a, f, p in zip(rng.uniform(0.1, 0.4, 3), rng.uniform(0.3, 2, 3),
                                                                    rng.uniform(0, 6, 3))) for _ in range(3)], axis=1)
    from omnijax.kinematics import wheel_jacobian

    speeds = twist @ np.asarray(wheel_jacobian(robot)).T
    angles = np.concatenate([np.zeros((1, robot.n_wheels)), np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) / RATE, axis=0)])
    pose = np.asarray(odometry(robot, angles, np.array([0.3, -0.2, 0.1])))
    return t, angles, pose


@pytest.mark.parametrize("robot", [omni(3, 0.05, 0.2, 10.0), mecanum(0.2, 0.15, 0.05, 9.0)], ids=["omni3", "mecanum4"])
def test_odometry_of_the_same_wheels_is_derived_and_a_tracker_is_not(robot):
    t, angles, pose = _wheel_motion(robot)
    every_other = slice(0, None, 2)  # published at half the joint rate, at joint stamps
    agreement = increment_agreement(t[every_other], pose[every_other], t, angles)
    assert agreement["position"] < DERIVED_LIMIT / 10 and agreement["heading"] < DERIVED_LIMIT / 10
    assert is_derived(agreement)
    rng = np.random.default_rng(1)
    tracked = pose + rng.normal(size=pose.shape) * [MOCAP_POSITION_NOISE, MOCAP_POSITION_NOISE, MOCAP_HEADING_NOISE]
    agreement = increment_agreement(t, tracked, t, angles)
    assert agreement["position"] > 5 * DERIVED_LIMIT and agreement["heading"] > 5 * DERIVED_LIMIT
    assert not is_derived(agreement)


def test_odometry_with_other_radii_or_a_filters_heading_is_still_derived():
    # A controller's odometry with radii 3 % off, and a filter that integrates the wheels' body
    # velocity in a heading of its own (a gyro's, here the truth plus a drift): both move by a
    # linear map of the wheel-angle steps, which is what the regression finds.
    robot = omni(3, 0.05, 0.2, 10.0)
    t, angles, pose = _wheel_motion(robot.replace(wheel_radius=np.array([0.0515, 0.05, 0.049])))
    assert is_derived(increment_agreement(t, pose, t, angles))
    from omnijax.kinematics import integrate_twist, twist_estimator

    steps = np.diff(angles, axis=0) @ np.asarray(twist_estimator(robot)).T
    heading = np.concatenate([[0.1], 0.1 + np.cumsum(steps[:, 2])]) + 0.002 * t  # the filter's own heading
    fused = np.array(integrate_twist(np.array([0.3, -0.2, 0.1]), steps, headings=heading - 0.1))
    fused[:, 2] = heading
    agreement = increment_agreement(t, fused, t, angles)
    assert agreement["position"] < DERIVED_LIMIT and is_derived(agreement)


def test_too_little_motion_or_overlap_gives_no_verdict():
    robot = omni(3, 0.05, 0.2, 10.0)
    t, angles, pose = _wheel_motion(robot, seconds=0.05)
    assert increment_agreement(t, pose, t, angles) is None
    t, angles, pose = _wheel_motion(robot)
    assert increment_agreement(t + 100.0, pose, t, angles) is None  # no common span
    assert not is_derived(None)


def test_simulated_wheel_odometry_and_fused_pose_are_derived_the_tracker_is_not(tmp_path):
    # omnijax simulate's controller odometry (radii 3 % off) and its EKF-like fused pose (the
    # gyro's heading, the wheels' velocity, no absolute fix), read back from the written file.
    from omnijax import synthetic
    from omnijax.logs import read_log, write_log

    spec = {"duration_s": 8.0, "robot": {"wheel_radius": [0.05, 0.0504, 0.0497]}, "imu": {"rate_hz": 200.0},
            "wheel_odometry": {"wheel_radius_factor": 1.03}, "fused_pose": {}}
    log, _ = synthetic.make_log(spec, 5)
    path = write_log(tmp_path / "sensors.mcap", log)
    verdicts = {}
    for topic in ("/pose", "/wheel_odom", "/odometry/filtered"):
        read = read_log(path, {"pose_topic": topic})
        verdicts[topic] = is_derived(increment_agreement(read.pose.time, read.pose.pose, read.joints.time,
                                                         read.joints.position))
    assert verdicts == {"/pose": False, "/wheel_odom": True, "/odometry/filtered": True}
