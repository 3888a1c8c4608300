"""The IMU yaw stream: the gyro's heading change against the wheels' (fixes the radii without a pose).

A level IMU's z rate is the body's yaw rate wherever it sits on the body (a rigid body turns
as one). Over each window [t_a, t_b] of a few IMU samples the gyro's heading change is compared
with the wheels':

    r_k = ∫_{t_a}^{t_b} g_z dt − e · (θ(t_b) − θ(t_a)) − b_s (t_b − t_a),    e = (K⁺(r))_yaw,

with ∫ g_z dt by the trapezoid over the IMU samples with Gregory's end correction, θ the wheel angles at the window's ends
(linear between joint samples; the IMU is taken to be stamped on the joints' clock, as the
robot's own computer stamps both) and b_s the gyro's bias, one per stretch of
:data:`BIAS_STRETCH_S` (profiled out: the weighted least-squares value at every evaluation, so
it is no parameter of the fit and a drifting bias costs only its stretch). The wheels' yaw
row e depends on the radii over the wheel levers, so with the geometry known the gyro fixes
the radii's scale (the r–M–J ambiguity of a log without a pose) and, with torques, M and J.
Which combinations of per-wheel radii the heading alone cannot tell, the fit's
identifiability analysis reports.

Noise: neighbouring windows share their end sample, so the wheel angles' noise (encoder
noise and quantisation, e·n at each end) enters two neighbours with opposite signs and
telescopes over a run of windows, while the gyro's noise is nearly white. The residuals are
therefore an MA(1) sequence: variance σ² per window, correlation ρ between neighbours
(ρ → −½ where the encoders' noise dominates, as it does for a 4096-count encoder against a
2 mrad/s gyro). Both are estimated from the residuals (their lag-0 and lag-1 moments), and
the residuals are whitened by the exact Cholesky factor of that tridiagonal covariance
(generalised least squares, a recursion along the windows that restarts at every gap). A
sandwich on the raw windows instead would sum scores that nearly cancel, and its estimate
of the radii's variance scattered by factors of 30 from log to log.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.identify.kinematic import wheel_angle_signal
from omnijax.identify.parameters import GEOMETRY
from omnijax.identify.streams import Channel, PrepareContext, Stream, bucket, pad_rows, register
from omnijax.kinematics import twist_estimator

__all__ = ["IMU_YAW", "WINDOW_S", "BIAS_STRETCH_S"]

WINDOW_S = 0.1  # s per window: long enough to average the gyro's noise, short against the motion's changes
BIAS_STRETCH_S = 60.0  # s over which the gyro's bias counts as constant (MEMS drift: minutes)
MIN_WINDOWS = 20
DEFAULT_NOISE = 1e-3  # rad per window, the start before the residuals give their own


def _prepare(context: PrepareContext):
    log = context.log
    imu, joints = getattr(log, "imu", None), log.joints
    if imu is None or joints is None or len(imu.time) < 4 or len(joints.time) < 4:
        return None
    t = np.asarray(imu.time, float)
    rate = np.asarray(imu.angular_velocity, float)[:, 2]
    wheel_time = np.asarray(joints.time, float)
    angle, _ = wheel_angle_signal(joints)
    dt = float(np.median(np.diff(t)))
    m = max(1, int(round(WINDOW_S / dt)))
    edges = np.arange(0, len(t) - m, m)
    if len(edges) < MIN_WINDOWS:
        return None
    lo, hi = edges, edges + m
    index = lo[:, None] + np.arange(m + 1)[None, :]
    h = np.diff(t[index], axis=1)
    g = rate[index]
    heading = np.sum(0.5 * (g[:, 1:] + g[:, :-1]) * h, axis=1)
    # Gregory's end correction, −h²/12 (g'(t_b) − g'(t_a)) with g' by the end differences: the
    # trapezoid alone is short by (h²/12)·Δġ, which on a sine of frequency f is a fraction
    # (2πf h)²/12 of the turn (1e-4 at 1 Hz, 200 Hz): a bias in the radii several times their
    # standard error on a 30 s log, while the correction adds only ~h/12 of one sample's noise.
    heading = heading - ((g[:, -1] - g[:, -2]) * h[:, -1] - (g[:, 1] - g[:, 0]) * h[:, 0]) / 12.0
    inside = (t[lo] >= wheel_time[0]) & (t[hi] <= wheel_time[-1])
    valid = inside & np.all(h <= 3.0 * dt, axis=1) & np.all(np.isfinite(rate[index]), axis=1)
    if valid.sum() < MIN_WINDOWS:
        return None
    theta = lambda at: np.stack([np.interp(at, wheel_time, angle[:, i]) for i in range(angle.shape[1])], axis=1)
    turned = theta(t[hi]) - theta(t[lo])
    stretch = np.floor((t[lo] - t[lo][0]) / BIAS_STRETCH_S).astype(np.int32)
    n_stretch = int(stretch[-1]) + 1
    k = bucket(len(edges))
    valid = valid.astype(float)
    return {
        "time": pad_rows(0.5 * (t[lo] + t[hi]), k, "linear"),
        "heading": pad_rows(np.where(valid > 0, heading, 0.0), k, "zeros"),
        "turned": pad_rows(np.where(valid[:, None] > 0, turned, 0.0), k, "zeros"),
        "span": pad_rows(t[hi] - t[lo], k, "edge"),
        "stretch": pad_rows(stretch, k, "edge"),
        "stretches": np.zeros(bucket(n_stretch)),
        "valid": pad_rows(valid, k, "zeros"),
        "weight": pad_rows(valid, k, "zeros"),
        "chunk": np.arange(k, dtype=np.int32),
        "chunks": np.zeros(k),
    }


def _residuals(data, point):
    yaw_row = twist_estimator(point.robot)[2]  # (N,)
    raw = data["heading"] - data["turned"] @ yaw_row
    weight, span, stretch = data["weight"], data["span"], data["stretch"]
    n = data["stretches"].shape[0]
    # the bias of each stretch by weighted least squares on the spans, removed (profiled out)
    top = jax.ops.segment_sum(weight * span * raw, stretch, num_segments=n)
    bottom = jax.ops.segment_sum(weight * span * span, stretch, num_segments=n)
    bias = top / jnp.maximum(bottom, 1e-300)
    return (raw - bias[stretch] * span)[:, None]


RHO_LIMIT = 0.49  # |ρ| below ½ keeps the tridiagonal covariance positive definite (eigenvalues 1 + 2ρ cos)


def _neighbours(weight):
    """(K,) 1 where a row and the row before it are both used: their windows share an end sample."""
    used = weight > 0
    return jnp.concatenate([jnp.zeros(1, bool), used[1:] & used[:-1]])


def _whiten(raw, noise, data):
    # L D Lᵀ = tridiag(ρ c_k, 1) with c_k the neighbour flags: d_k = 1 − ρ² c_k / d_{k−1},
    # y_k = r_k − (ρ c_k / d_{k−1}) y_{k−1}, whitened y_k / √(d_k) / σ
    link = noise["rho"] * _neighbours(data["weight"]).astype(raw.dtype)

    def step(carry, inputs):
        d_prev, y_prev = carry
        r, c = inputs
        factor = c / d_prev  # c carries ρ: ρ c_k
        d = 1.0 - factor * c
        y = r - factor * y_prev
        return (d, y), y / jnp.sqrt(d)

    one = jnp.ones((), raw.dtype)
    _, white = jax.lax.scan(step, (one, jnp.zeros((), raw.dtype)), (raw[:, 0], link))
    return (white / noise["sigma"])[:, None]


def _estimate_noise(raw, data, noise):
    weight = data["weight"]
    n_stretch = jnp.sum(jax.ops.segment_sum(weight, data["stretch"], num_segments=data["stretches"].shape[0]) > 0)
    dof = jnp.maximum(jnp.sum(weight) - n_stretch, 1.0)
    r = raw[:, 0]
    variance = jnp.maximum(jnp.sum(weight * r ** 2) / dof, 1e-24)
    pairs = _neighbours(weight).astype(r.dtype)
    lag1 = jnp.sum(pairs[1:] * r[1:] * r[:-1]) / jnp.maximum(jnp.sum(pairs), 1.0)
    rho = jnp.clip(lag1 / variance, -RHO_LIMIT, RHO_LIMIT)
    return dict(noise, sigma=jnp.where(noise["estimate"], jnp.sqrt(variance), noise["sigma"]),
                rho=jnp.where(noise["estimate"], rho, noise["rho"]))


def _initial_noise(context, data) -> dict:
    return {"sigma": np.float64(DEFAULT_NOISE), "rho": np.float64(0.0), "estimate": np.array(True)}


def _lags(config, data):
    # the whitened windows are independent: no lag beyond the own row
    return (config.hac_lag if config.hac_lag is not None else 0), 0


IMU_YAW = register(Stream(
    name="imu_yaw",
    title="IMU yaw (the gyro's heading change against the wheels')",
    needs="IMU",
    channels=(Channel("imu_yaw", "rad", (0,)),),
    owns=(),
    depends_on=("wheel_radius", *GEOMETRY),
    order=2,
    prepare=_prepare,
    residuals=_residuals,
    whiten=_whiten,
    estimate_noise=_estimate_noise,
    initial_noise=_initial_noise,
    lags=_lags,
    channel_noise=lambda noise: ((noise["sigma"], noise["estimate"]),),
    absolute_scale=True,
    padding={"time": "linear", "span": "edge", "stretch": "edge"},
    independent_lag=lambda config: 2,
))
