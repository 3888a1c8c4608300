"""The twist stream: a measured body velocity against the wheels' (fixes the radii without a pose).

A body twist from a source independent of the wheels — visual or lidar odometry, an optical
flow sensor, a tracking camera, published as ``nav_msgs/Odometry`` twist or
``geometry_msgs/TwistStamped`` (``[log] twist_topic``; ``omnijax.logs``) — is compared at each
of its samples t_k with the twist the wheels give through the fitted kinematics:

    r_k = ν_k − K⁺(r) ω̄_k,    ω̄_k = (θ(t_k + h/2) − θ(t_k − h/2)) / h,

with θ the logged wheel angles (linear between joint samples) and h the twist's median sample
interval: the wheel speed over the interval the twist sample stands for, centred on it, from
the encoders (precise) rather than the logged speeds. The twist is taken to be stamped on the
joints' clock (as the robot's own computer stamps both) and expressed in the body frame at the
centre of mass. Its noise is one σ per channel (v_x, v_y, ω), estimated from the residuals;
neighbouring samples share an encoder reading, so the sandwich covariance counts lags by
Newey–West's rule.

**A twist from the wheels is no reference.** The drive controller's odometry publishes its
twist as K⁺(r_c) Δθ/Δt for its own radii r_c, and an EKF fed by it carries that velocity on:
fitted against it the radii come out as r_c, whatever they are. Such a twist is recognised as
a pose is (``omnijax.identify.derived``): each channel is regressed on the wheel-angle
increments between its own stamps, and where what the wheels leave is below
:data:`~omnijax.identify.derived.DERIVED_LIMIT` of the channel's size in v_x or v_y, the stream
is left out of the fit, with a warning (:func:`derived_twist_warning`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from omnijax.identify.derived import DERIVED_LIMIT
from omnijax.identify.dynamic import auto_lag
from omnijax.identify.kinematic import wheel_angle_signal, wheel_angles_at
from omnijax.identify.parameters import GEOMETRY
from omnijax.identify.streams import Channel, PrepareContext, Stream, bucket, pad_rows, register
from omnijax.kinematics import twist_estimator

__all__ = ["TWIST", "twist_agreement", "derived_twist_warning"]

MIN_SAMPLES = 20
DEFAULT_NOISE = (0.01, 0.01, 0.01)  # m/s, m/s, rad/s: the start before the residuals give their own
MOVING = 0.05  # of the channel's largest |value|: samples slower than this say nothing of a map


def twist_agreement(twist_time, twist, joint_time, wheel_angles) -> dict | None:
    """How closely each twist channel follows a linear map of the wheels' angle increments.

    Arguments:
        twist_time: (T,) s (joint clock); twist: (T, 3) [v_x m/s, v_y m/s, ω rad/s].
        joint_time: (S,) s; wheel_angles: (S, N) rad.

    Returns {"v_x", "v_y", "omega": the median |residual| of the least-squares map from the
    increments' rates (θ(t_k) − θ(t_{k−1}))/(t_k − t_{k−1}) over the median |value| where the
    robot moves}, or None with too few samples inside the joints' span.
    """
    inside = (twist_time > joint_time[0]) & (twist_time <= joint_time[-1])
    t, v = twist_time[inside], twist[inside]
    if len(t) < MIN_SAMPLES + 1:
        return None
    theta = wheel_angles_at(t, joint_time, wheel_angles)
    dt = np.diff(t)
    rate = np.diff(theta, axis=0) / dt[:, None]
    v = v[1:]
    out = {}
    for k, name in enumerate(("v_x", "v_y", "omega")):
        y = v[:, k]
        moving = np.abs(y) > MOVING * np.max(np.abs(y), initial=0.0)
        if moving.sum() < MIN_SAMPLES:
            out[name] = np.inf
            continue
        coefficients, *_ = np.linalg.lstsq(rate[moving], y[moving], rcond=None)
        left = y[moving] - rate[moving] @ coefficients
        out[name] = float(np.median(np.abs(left)) / np.median(np.abs(y[moving])))
    return out


def _is_derived(agreement) -> bool:
    return agreement is not None and min(agreement["v_x"], agreement["v_y"]) < DERIVED_LIMIT


def derived_twist_warning(log) -> str | None:
    """The warning for a log whose twist is computed from its wheel encoders, or None."""
    twist, joints = getattr(log, "twist", None), log.joints
    if twist is None or joints is None or len(joints.time) < 4:
        return None
    angle, _ = wheel_angle_signal(joints)
    agreement = twist_agreement(np.asarray(twist.time, float), np.asarray(twist.twist, float),
                                np.asarray(joints.time, float), angle)
    if not _is_derived(agreement):
        return None
    worst = min(agreement["v_x"], agreement["v_y"])
    return (f"the twist on {twist.topic or 'the twist channel'} is computed from the wheel encoders (what the wheels' "
            f"increments leave of it is {worst:.1e} of its size, an independent sensor's noise leaves > 1 %): "
            "wheel odometry, or a filter fed by it, cannot calibrate the wheels, so it is not used; give an "
            "independent twist (visual or lidar odometry), a pose, or an IMU for the radii")


def _prepare(context: PrepareContext):
    log = context.log
    twist, joints = getattr(log, "twist", None), log.joints
    if twist is None or joints is None or len(joints.time) < 4 or len(twist.time) < MIN_SAMPLES:
        return None
    t = np.asarray(twist.time, float)
    value = np.asarray(twist.twist, float)
    wheel_time = np.asarray(joints.time, float)
    angle, _ = wheel_angle_signal(joints)
    if _is_derived(twist_agreement(t, value, wheel_time, angle)):
        return None  # the warning comes from the report (derived_twist_warning)
    h = float(np.median(np.diff(t)))
    lo, hi = t - h / 2, t + h / 2
    valid = (lo >= wheel_time[0]) & (hi <= wheel_time[-1]) & np.all(np.isfinite(value), axis=1)
    if valid.sum() < MIN_SAMPLES:
        return None
    rate = np.where(valid[:, None], (wheel_angles_at(np.clip(hi, wheel_time[0], wheel_time[-1]), wheel_time, angle)
                                     - wheel_angles_at(np.clip(lo, wheel_time[0], wheel_time[-1]), wheel_time, angle)) / h,
                    0.0)
    k = bucket(len(t))
    valid = valid.astype(float)
    return {
        "time": pad_rows(t, k, "linear"),
        "twist": pad_rows(np.where(valid[:, None] > 0, value, 0.0), k, "zeros"),
        "wheel_rate": pad_rows(rate, k, "zeros"),
        "valid": pad_rows(valid, k, "zeros"),
        "weight": pad_rows(valid, k, "zeros"),
        "chunk": np.arange(k, dtype=np.int32),
        "chunks": np.zeros(k),
    }


def _residuals(data, point):
    estimator = twist_estimator(point.robot)  # K⁺ (3, N)
    return data["twist"] - data["wheel_rate"] @ estimator.T


def _whiten(raw, noise, data=None):
    return raw / noise["sigma"]


def _estimate_noise(raw, data, noise):
    weight = data["weight"]
    count = jnp.maximum(jnp.sum(weight), 1.0)
    sigma = jnp.maximum(jnp.sqrt(jnp.sum(weight[:, None] * raw ** 2, axis=0) / count), 1e-12)
    return dict(noise, sigma=jnp.where(noise["estimate"], sigma, noise["sigma"]))


def _initial_noise(context, data) -> dict:
    return {"sigma": np.asarray(DEFAULT_NOISE, float), "estimate": np.array(True)}


def _lags(config, data):
    if config.hac_lag is not None:
        return config.hac_lag, 0
    return auto_lag(jnp.sum(data["valid"])), 1  # neighbours share an encoder reading


TWIST = register(Stream(
    name="twist",
    title="twist (a measured body velocity against the wheels')",
    needs="body twist",
    channels=(Channel("twist_linear", "m/s", (0, 1)), Channel("twist_angular", "rad/s", (2,))),
    owns=(),
    depends_on=("wheel_radius", *GEOMETRY),
    order=3,
    prepare=_prepare,
    residuals=_residuals,
    whiten=_whiten,
    estimate_noise=_estimate_noise,
    initial_noise=_initial_noise,
    lags=_lags,
    channel_noise=lambda noise: ((jnp.sqrt(jnp.mean(noise["sigma"][:2] ** 2)), noise["estimate"]),
                                 (noise["sigma"][2], noise["estimate"])),
    absolute_scale=True,
    padding={"time": "linear"},
    independent_lag=lambda config: 2,
))
