"""The twist stream (omnijax.identify.twist): a measured body velocity fixes the radii without a pose.

The independent twist is the simulated body's velocity (the noise-free tracked pose
differentiated, rotated into the body frame) plus white noise of a visual odometry; the
derived one is omnijax.synthetic's drive-controller odometry, K⁺(r_c) Δθ/Δt of the logged angles.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from omnijax import synthetic
from omnijax.identify import fit, load_spec
from omnijax.identify.derived import DERIVED_LIMIT
from omnijax.identify.twist import twist_agreement
from omnijax.identify.kinematic import wheel_angle_signal
from omnijax.logs.types import TwistTrack

ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.0503, "mass": 12.0,
         "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
GUESS = dict(ROBOT, wheel_radius=0.05, mass=11.0, inertia=0.25)
VO_NOISE = 0.01  # m/s and rad/s per sample: a visual odometry's
# A unit test must not fail by chance: 3.5 standard errors (as test_identify_fit).
Z_LIMIT = 3.5
SPEC = {"robot": GUESS, "parameters": {"time_offset": {"free": False}}}


@pytest.fixture(scope="module")
def simulated():
    spec = {"duration_s": 12.0, "robot": ROBOT, "noise": {"pose_position_m": 0.0, "pose_angle_rad": 0.0},
            "wheel_odometry": {"wheel_radius_factor": 1.03}}
    return synthetic.make_log(spec, 4)


def _body_twist(log, truth, noise, seed=0):
    t, q = np.asarray(log.pose.time), np.asarray(log.pose.pose)
    dq = np.gradient(q, t, axis=0)
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    body = np.stack([c * dq[:, 0] + s * dq[:, 1], -s * dq[:, 0] + c * dq[:, 1], dq[:, 2]], axis=1)
    body = body + np.random.default_rng(seed).normal(size=body.shape) * noise
    return TwistTrack(t + truth["clock_offset_s"], body, "/vo/twist", "base_link")  # on the joints' clock


def test_an_independent_twist_gives_the_radii(simulated):
    log, truth = simulated
    log = dataclasses.replace(log, pose=None, twist=_body_twist(log, truth, VO_NOISE), extras=())
    result = fit(log, load_spec(SPEC))
    assert {"twist_linear", "twist_angular"} <= {s.name for s in result.residuals}
    for i, true in enumerate(np.broadcast_to(truth["robot"]["wheel_radius"], 3)):
        p = result.parameter(f"wheel_radius[{i}]")
        assert p.identifiable and abs(p.value - true) < Z_LIMIT * p.standard_error, p
    assert not any("r–M–J" in w or "computed from the wheel encoders" in w for w in result.identifiability.warnings)


def test_the_controllers_twist_is_recognised_and_not_used(simulated):
    log, truth = simulated
    odometry = next(track for track in log.extras if isinstance(track, TwistTrack))
    angle, _ = wheel_angle_signal(log.joints)
    derived = twist_agreement(np.asarray(odometry.time), np.asarray(odometry.twist), np.asarray(log.joints.time), angle)
    assert max(derived["v_x"], derived["v_y"]) < DERIVED_LIMIT / 10
    independent = _body_twist(log, truth, VO_NOISE)
    agreement = twist_agreement(np.asarray(independent.time), np.asarray(independent.twist),
                                np.asarray(log.joints.time), angle)
    assert min(agreement["v_x"], agreement["v_y"]) > 5 * DERIVED_LIMIT
    result = fit(dataclasses.replace(log, pose=None, twist=odometry, extras=()), load_spec(SPEC))
    assert not {"twist_linear", "twist_angular"} & {s.name for s in result.residuals}
    assert any("computed from the wheel encoders" in w for w in result.identifiability.warnings)
    # no absolute length left: the radii (and M, J through them) are reported without a number
    assert not result.parameter("wheel_radius[0]").identifiable
