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
    agreement = increment_agreement(t[every_other], pose[every_other], t, angles, robot)
    assert agreement["position"] < DERIVED_LIMIT / 10 and agreement["heading"] < DERIVED_LIMIT / 10
    assert is_derived(agreement)
    rng = np.random.default_rng(1)
    tracked = pose + rng.normal(size=pose.shape) * [MOCAP_POSITION_NOISE, MOCAP_POSITION_NOISE, MOCAP_HEADING_NOISE]
    agreement = increment_agreement(t, tracked, t, angles, robot)
    assert agreement["position"] > 5 * DERIVED_LIMIT and agreement["heading"] > 5 * DERIVED_LIMIT
    assert not is_derived(agreement)


def test_odometry_with_other_radii_is_not_mistaken_for_a_tracker_either():
    # A controller's odometry with radii 3 % off: the fitted radii follow it, and with them the
    # increments agree again; against the spec's radii they are 3 % off, which is "not derived".
    robot = omni(3, 0.05, 0.2, 10.0)
    t, angles, pose = _wheel_motion(robot.replace(wheel_radius=np.full(3, 0.0515)))
    assert is_derived(increment_agreement(t, pose, t, angles, robot.replace(wheel_radius=np.full(3, 0.0515))))
    assert increment_agreement(t, pose, t, angles, robot)["position"] == pytest.approx(0.03, rel=0.05)


def test_too_little_motion_or_overlap_gives_no_verdict():
    robot = omni(3, 0.05, 0.2, 10.0)
    t, angles, pose = _wheel_motion(robot, seconds=0.05)
    assert increment_agreement(t, pose, t, angles, robot) is None
    t, angles, pose = _wheel_motion(robot)
    assert increment_agreement(t + 100.0, pose, t, angles, robot) is None  # no common span
    assert not is_derived(None)
