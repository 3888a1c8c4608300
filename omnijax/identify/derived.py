"""Is the "pose" the wheels' own odometry? A pose derived from the encoders cannot calibrate them.

The kinematic stream compares the tracked pose with the odometry of the logged wheel angles:
that is what fixes the wheel radii, and through the motion's scale M, J and the friction. A
robot without motion capture often logs its controller's wheel odometry (``/odom``), or a
filter fed by it, and a user takes it for the pose. Then the fit reproduces exactly the radii
the odometry was computed with, to standard errors of 1e-11 m, whatever the true radii are.

Such a pose is recognised by its increments: between two pose samples k, k+1 the pose moves,
in the body frame at the mid heading, by

    Δp_k = R(−(φ_k + φ_{k+1})/2) (p_{k+1} − p_k),    Δφ_k = φ_{k+1} − φ_k,

and odometry computed from the wheels moves by exactly K⁺(r_c) Δθ_k for the wheel-angle
increments Δθ_k = θ(t_{k+1} + o) − θ(t_k + o) (clock offset o), whatever radii r_c its software
used. A filter that integrates the wheels' velocity with a heading of its own (an EKF fusing
the gyro) moves by that too, in its own heading, which is the pose's. So Δp and Δφ are each
regressed on Δθ (N coefficients, least squares over the whole log), and what the wheels cannot
explain is compared with the increments: for an independent tracker it is at least its noise,
√2 σ per sample — > 1 % of a step for the best motion capture at 100 Hz (σ ≈ 50 µm, 5 mm a
step), ~20 % for the samples' 1 mm. For odometry of the same encoders it is the integration
scheme's rounding and the interpolation of the angles at the pose's stamps, ≤ 1e-3. A median
ratio under :data:`DERIVED_LIMIT` in position or in heading marks the pose as wheel-derived;
so does ``[log] pose_source = "wheels"``.

Measured on ``omnijax simulate`` logs (60 s, 3 wheels): the tracked pose 0.58 (position) and
0.33 (heading); the controller's odometry with radii 3 % off 1e-6 and 0; an EKF-like fused pose
(the gyro's heading) 1e-6 in position. A fused pose that an absolute fix pulls back every second
(gain 0.2) leaves 0.5 %, over the limit: it is no longer wheels alone, and the fit against it
found the true radii within 1 s.e. (with warnings on its residuals' correlation).
"""

from __future__ import annotations

import numpy as np

from omnijax.identify.kinematic import wheel_angles_at

__all__ = ["DERIVED_LIMIT", "POSE_SOURCES", "increment_agreement", "is_derived", "derived_warning"]

# Median |pose increment − wheel-odometry increment| / median |increment| below which the pose
# counts as computed from the wheel encoders: 5× under the best tracker's ratio (1 %, above),
# 20× over what integrating the same encoders another way leaves (≤ 1e-4, above).
DERIVED_LIMIT = 2e-3
POSE_SOURCES = ("auto", "tracker", "wheels")
# Increments over a gap (> this many median sample intervals) are left out: the pose may have
# been reset, and a long interval's odometry is not one straight step.
GAP_FACTOR = 2.0


def increment_agreement(pose_time, pose, joint_time, wheel_angles, offset: float = 0.0) -> dict | None:
    """How closely the pose's increments follow a linear map of the wheels' (module docstring).

    Arguments:
        pose_time: (T,) s, the pose samples' times (pose clock).
        pose: (T, 3) [x m, y m, φ rad], φ unwrapped.
        joint_time: (S,) s, the joint samples' times (joint clock).
        wheel_angles: (S, N) rad.
        offset: s, joint clock minus pose clock.

    Returns {"position": ratio, "heading": ratio, "pairs": count} (median of what the wheels'
    regression leaves, over the median increment, where the robot moves), or None when too few
    pairs move.
    """
    pose_time = np.asarray(pose_time, float)
    pose = np.asarray(pose, float)
    joint_time = np.asarray(joint_time, float)
    angles = np.asarray(wheel_angles, float)
    at = pose_time + offset
    inside = (at >= joint_time[0]) & (at <= joint_time[-1])
    if inside.sum() < 10:
        return None
    pose_time, pose, at = pose_time[inside], pose[inside], at[inside]
    theta = wheel_angles_at(at, joint_time, angles)
    turned = np.diff(theta, axis=0)  # (T-1, N)
    mid = 0.5 * (pose[1:, 2] + pose[:-1, 2])
    dx, dy = np.diff(pose[:, 0]), np.diff(pose[:, 1])
    body = np.stack([np.cos(mid) * dx + np.sin(mid) * dy, -np.sin(mid) * dx + np.cos(mid) * dy, np.diff(pose[:, 2])],
                    axis=1)
    dt = np.diff(pose_time)
    regular = (dt <= GAP_FACTOR * np.median(dt)) & np.all(np.isfinite(body), axis=1) & np.all(np.isfinite(turned), axis=1)
    if regular.sum() < 10 * turned.shape[1]:
        return None
    coefficients, *_ = np.linalg.lstsq(turned[regular], body[regular], rcond=None)
    left = body - turned @ coefficients
    out = {"pairs": int(regular.sum())}
    for key, size, deviation in (("position", np.hypot(body[:, 0], body[:, 1]), np.hypot(left[:, 0], left[:, 1])),
                                 ("heading", np.abs(body[:, 2]), np.abs(left[:, 2]))):
        typical = np.median(size[regular])
        moving = regular & (size > 0.5 * typical)
        if moving.sum() < 10 or not typical > 0:
            out[key] = None
            continue
        out[key] = float(np.median(deviation[moving]) / np.median(size[moving]))
    if out["position"] is None and out["heading"] is None:
        return None
    return out


def is_derived(agreement: dict | None) -> bool:
    """Whether :func:`increment_agreement`'s ratios mark the pose as computed from the wheels."""
    if agreement is None:
        return False
    return any(agreement[k] is not None and agreement[k] < DERIVED_LIMIT for k in ("position", "heading"))


def derived_warning(agreement: dict | None, declared: bool, radii_free: bool) -> str:
    """The plain words for a wheel-derived pose: what it cannot tell, and what the estimates rest on."""
    if declared:
        why = "the spec says the pose is derived from the wheels ([log] pose_source = \"wheels\")"
    else:
        parts = [f"{k} to {100 * agreement[k]:.2g} %" for k in ("position", "heading")
                 if agreement[k] is not None and agreement[k] < DERIVED_LIMIT]
        why = (f"the pose follows the wheels' odometry step by step ({' and '.join(parts)} of each step; an "
               f"independent tracker's noise alone is over {100 * DERIVED_LIMIT:.2g} %): it is wheel odometry or "
               "a filter fed by it, not an independent reference")
    radii = ("so it cannot tell the wheel radii: they are not reported (the fit only finds the radii the "
             "odometry was computed with)" if radii_free else
             "so it adds nothing on the wheel radii, which are held at the spec's values")
    return (f"{why}, {radii}, nor the clock offset between the joints and the pose; mass, inertia and friction "
            "are found in the odometry's length scale and are only as right as the radii it used. Log an "
            "independent pose (motion capture, a lidar localisation) to calibrate the radii, or fix them "
            "([parameters.wheel_radius] free = false) with their uncertainty")
