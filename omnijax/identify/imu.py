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
of the radii's variance scattered by factors of 30 from log to log. The whitened windows'
sandwich is also formed from their pooled autocovariances (``Stream.pooled_lags``), each
standard error the wider of the two: on 100 gyro-only logs the radius's coverage went
88 → 90 % (sd/SE 1.09 → 1.03), and 94 → 96 % on 100 others.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.identify.kinematic import wheel_angle_signal, wheel_angles_at
from omnijax.identify.parameters import GEOMETRY
from omnijax.identify.streams import Channel, PrepareContext, Stream, bucket, pad_rows, register
from omnijax.kinematics import twist_estimator

__all__ = ["IMU_YAW", "IMU_ACCEL", "WINDOW_S", "BIAS_STRETCH_S", "whiten_ma1"]

WINDOW_S = 0.1  # s per window: long enough to average the gyro's noise, short against the motion's changes
BIAS_STRETCH_S = 60.0  # s over which the gyro's bias counts as constant (MEMS drift: minutes)
MIN_WINDOWS = 20
DEFAULT_NOISE = 1e-3  # rad per window, the start before the residuals give their own


def _windows(t):
    """(lo, hi, index (W, m+1), h (W, m), dt) of consecutive windows of WINDOW_S over IMU times
    ``t`` (each window's end sample the next one's start), or None with fewer than MIN_WINDOWS."""
    dt = float(np.median(np.diff(t)))
    m = max(1, int(round(WINDOW_S / dt)))
    lo = np.arange(0, len(t) - m, m)
    if len(lo) < MIN_WINDOWS:
        return None
    index = lo[:, None] + np.arange(m + 1)[None, :]
    return lo, lo + m, index, np.diff(t[index], axis=1), dt


def _window_integral(t, values, index):
    """(W, C) ∫ values dt over each window's samples ``index`` (W, m+1), values (T, C).

    The trapezoid with Gregory's end correction, −h²/12 (g'(t_b) − g'(t_a)) with g' by the end
    differences: the trapezoid alone is short by (h²/12)·Δġ, which on a sine of frequency f is a
    fraction (2πf h)²/12 of the integral (1e-4 at 1 Hz, 200 Hz): for the gyro, a bias in the
    radii several times their standard error on a 30 s log, while the correction adds only
    ~h/12 of one sample's noise.
    """
    g = values[index]
    h = np.diff(t[index], axis=1)[..., None]
    total = np.sum(0.5 * (g[:, 1:] + g[:, :-1]) * h, axis=1)
    return total - ((g[:, -1] - g[:, -2]) * h[:, -1] - (g[:, 1] - g[:, 0]) * h[:, 0]) / 12.0


def _window_rows(t, lo, hi, valid):
    """The rows every IMU stream's data has (time, the bias stretches, valid, weight, chunks), padded."""
    stretch = np.floor((t[lo] - t[lo][0]) / BIAS_STRETCH_S).astype(np.int32)
    k = bucket(len(lo))
    return k, {
        "time": pad_rows(0.5 * (t[lo] + t[hi]), k, "linear"),
        "stretch": pad_rows(stretch, k, "edge"),
        "stretches": np.zeros(bucket(int(stretch[-1]) + 1)),
        "valid": pad_rows(valid, k, "zeros"),
        "weight": pad_rows(valid, k, "zeros"),
        "chunk": np.arange(k, dtype=np.int32),
        "chunks": np.zeros(k),
    }


def _stretch_dof(data):
    """The residual degrees of freedom: used windows less one bias per stretch with any."""
    weight = data["weight"]
    n_stretch = jnp.sum(jax.ops.segment_sum(weight, data["stretch"], num_segments=data["stretches"].shape[0]) > 0)
    return jnp.maximum(jnp.sum(weight) - n_stretch, 1.0)


def _prepare(context: PrepareContext):
    log = context.log
    imu, joints = getattr(log, "imu", None), log.joints
    if imu is None or joints is None or len(imu.time) < 4 or len(joints.time) < 4:
        return None
    t = np.asarray(imu.time, float)
    rate = np.asarray(imu.angular_velocity, float)[:, 2]
    wheel_time = np.asarray(joints.time, float)
    angle, _ = wheel_angle_signal(joints)
    windows = _windows(t)
    if windows is None:
        return None
    lo, hi, index, h, dt = windows
    heading = _window_integral(t, rate[:, None], index)[:, 0]
    inside = (t[lo] >= wheel_time[0]) & (t[hi] <= wheel_time[-1])
    valid = inside & np.all(h <= 3.0 * dt, axis=1) & np.all(np.isfinite(rate[index]), axis=1)
    if valid.sum() < MIN_WINDOWS:
        return None
    turned = wheel_angles_at(t[hi], wheel_time, angle) - wheel_angles_at(t[lo], wheel_time, angle)
    valid = valid.astype(float)
    k, data = _window_rows(t, lo, hi, valid)
    return dict(data, heading=pad_rows(np.where(valid > 0, heading, 0.0), k, "zeros"),
                turned=pad_rows(np.where(valid[:, None] > 0, turned, 0.0), k, "zeros"),
                span=pad_rows(t[hi] - t[lo], k, "edge"))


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


def whiten_ma1(raw, sigma, rho, weight):
    """Residuals (K, C) whitened by the Cholesky factor of their MA(1) covariance, per column.

    Σ_c = σ_c² tridiag(ρ_c n_k, 1) with n_k = 1 where rows k−1 and k are both used
    (:func:`_neighbours`): L D Lᵀ has d_k = 1 − (ρ n_k)² / d_{k−1}, and the whitened row is
    (r_k − (ρ n_k / d_{k−1}) y_{k−1}) / √d_k / σ, a recursion that restarts at every gap.

    Arguments:
        raw: (K, C) residuals; sigma, rho: (C,) or () each column's σ and ρ (|ρ| < ½);
        weight: (K,) the rows used (> 0).
    """
    link = _neighbours(weight).astype(raw.dtype)[:, None] * jnp.broadcast_to(rho, raw.shape[1:])

    def step(carry, inputs):
        d_prev, y_prev = carry
        r, c = inputs
        factor = c / d_prev  # c carries ρ: ρ n_k
        d = 1.0 - factor * c
        y = r - factor * y_prev
        return (d, y), y / jnp.sqrt(d)

    start = (jnp.ones(raw.shape[1:], raw.dtype), jnp.zeros(raw.shape[1:], raw.dtype))
    _, white = jax.lax.scan(step, start, (raw, link))
    return white / sigma


def _whiten(raw, noise, data):
    return whiten_ma1(raw, noise["sigma"], noise["rho"], data["weight"])


def _ma1_noise(raw, weight, dof):
    """(σ (C,), ρ (C,)) of MA(1) residuals (K, C): the lag-0 and lag-1 moments over used rows."""
    variance = jnp.maximum(jnp.sum(weight[:, None] * raw ** 2, axis=0) / dof, 1e-24)
    pairs = _neighbours(weight).astype(raw.dtype)
    lag1 = jnp.sum(pairs[1:, None] * raw[1:] * raw[:-1], axis=0) / jnp.maximum(jnp.sum(pairs), 1.0)
    return jnp.sqrt(variance), jnp.clip(lag1 / variance, -RHO_LIMIT, RHO_LIMIT)


def _estimate_noise(raw, data, noise):
    sigma, rho = _ma1_noise(raw, data["weight"], _stretch_dof(data))
    return dict(noise, sigma=jnp.where(noise["estimate"], sigma[0], noise["sigma"]),
                rho=jnp.where(noise["estimate"], rho[0], noise["rho"]))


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
    # whitened, the windows are independent; lags 1-2 catch what the MA(1) model leaves
    pooled_lags=lambda config: 2,
))


# ------------------------------------------------------------------------------------------
# The accelerometer: the specific force at the IMU against the wheels' motion
# ------------------------------------------------------------------------------------------
#
# A level IMU at the lever arm ℓ (body frame, from the centre of mass) reads in its x, y axes
# (the body's) the specific force
#
#     f = a + α ẑ×ℓ − ω² ℓ + b,    a = ν̇ + ω ẑ×ν (the centre of mass's acceleration, body axes),
#
# with ν = K⁺(r) ω_w the body velocity from the wheel speeds, ω its yaw rate and b the
# accelerometer's bias (profiled per stretch, as the gyro's). Over each window [t_a, t_b]
# (those of the yaw stream) the mean of f by the trapezoid with Gregory's end correction is
# compared with the model's mean: ν̇ and α average to (ν(t_b) − ν(t_a))/T, and ω ẑ×ν and ω²
# are quadratic in the wheel speeds, so their means are K⁺ S K⁺ᵀ terms of the window's second
# moment S = mean ω_w ω_wᵀ over its IMU samples. The wheel speeds are the derivative of the
# local polynomial through the five encoder samples nearest each time (:func:`wheel_speeds_near`),
# not the logged speeds the dynamic stream reads: a speed noise shared by the two streams would
# correlate their residuals (measured: radius coverage 0.85 with the logged speeds, 100 logs).
# A central difference over one joint interval, the first form, is off by ω̈h²/6: a smooth error
# (noise-free residual rms 4.5e-4 m/s², 8e-5 with the polynomial) that moved the radius by 0.7
# of its standard error with the accelerometer and torques alone (100 simulated IMU-only 30 s
# logs: radius coverage 0.58, bias 1.7 s.e.; with the polynomial 0.89, 0.23 s.e.). The speeds'
# noise adds a constant E[n nᵀ] to S, which the bias absorbs. The wheel speeds at the window's
# ends are shared with its neighbours, so the residuals are MA(1) like the yaw stream's (ρ near
# −½: estimated at the −0.49 limit in most logs), whitened the same way (per axis).
# Accelerations in m/s² fix lengths absolutely: with no pose the accelerometer, like the gyro,
# gives the radii; the lever arm (``imu_lever_x``, ``imu_lever_y``) can be freed (the yaw
# acceleration and the turn rate tell it).

SPEED_POINTS = 5  # encoder samples per local polynomial: derivative error O(h⁴) (a central difference: ω̈h²/6)


def _local_weights(at, joint_time, derivative, points=SPEED_POINTS):
    """(nodes (Q, p), weights (Q, p)): the ``derivative``-th derivative at the times ``at`` (Q,)
    of the polynomial through the ``points`` joint samples nearest each (Lagrange weights)."""
    n = len(joint_time)
    right = np.clip(np.searchsorted(joint_time, at), 1, n - 1)
    nearest = np.where(at - joint_time[right - 1] <= joint_time[right] - at, right - 1, right)
    first = np.clip(nearest - points // 2, 0, n - points)
    nodes = first[:, None] + np.arange(points)[None, :]
    scale = float(np.median(np.diff(joint_time)))
    tau = (joint_time[nodes] - at[:, None]) / scale  # (Q, p), in joint intervals
    powers = tau[:, None, :] ** np.arange(points)[None, :, None]  # (Q, power, node)
    rhs = np.zeros((len(at), points, 1))
    rhs[:, derivative, 0] = math.factorial(derivative) / scale ** derivative
    return nodes, np.linalg.solve(powers, rhs)[..., 0]


def wheel_speeds_near(at, joint_time, angles, points=SPEED_POINTS):
    """(..., N) rad/s: the wheel speeds at the times ``at`` (...), the derivative of the
    polynomial through the ``points`` encoder samples nearest each time (host)."""
    at = np.asarray(at, float)
    nodes, weights = _local_weights(at.ravel(), joint_time, 1, points)
    return np.einsum("qp,qpn->qn", weights, angles[nodes]).reshape(at.shape + (angles.shape[1],))


def _prepare_accel(context: PrepareContext):
    log = context.log
    if not _accel_wanted(context):
        return None  # opt-in ([method] imu_acceleration, or a freed lever arm): see MethodSpec
    imu, joints = getattr(log, "imu", None), log.joints
    if imu is None or joints is None or len(imu.time) < 4 or len(joints.time) < 4:
        return None
    t = np.asarray(imu.time, float)
    force = np.asarray(imu.linear_acceleration, float)[:, :2]
    if not np.isfinite(force).any():
        return None
    wheel_time = np.asarray(joints.time, float)
    # Wheel speeds from the encoders, central differences over one joint interval: the dynamic
    # stream reads the logged speeds, and a speed noise shared by the two streams would
    # correlate their residuals, which each stream's covariance takes to be independent
    # (measured: radius coverage 0.85 with the logged speeds here, over 100 logs).
    angle, _ = wheel_angle_signal(joints)
    step = float(np.median(np.diff(wheel_time)))
    speed_at = lambda when: wheel_speeds_near(when, wheel_time, angle)
    windows = _windows(t)
    if windows is None:
        return None
    lo, hi, index, h, dt = windows
    reach = (SPEED_POINTS // 2 + 1) * step  # the encoder samples a speed's polynomial reads
    inside = (t[lo] - reach >= wheel_time[0]) & (t[hi] + reach <= wheel_time[-1])
    valid = inside & np.all(h <= 3.0 * dt, axis=1) & np.all(np.isfinite(force[index]), axis=(1, 2))
    if valid.sum() < MIN_WINDOWS:
        return None
    span = t[hi] - t[lo]
    mean_force = _window_integral(t, np.where(np.isfinite(force), force, 0.0), index) / span[:, None]
    change = (speed_at(t[hi]) - speed_at(t[lo])) / span[:, None]  # (W, N): mean wheel acceleration
    # the second moment of the wheel speeds over each window, on a grid of its own m + 1 instants
    grid = t[index]
    samples = speed_at(grid)
    weights = np.zeros_like(grid)
    weights[:, :-1] += h / 2
    weights[:, 1:] += h / 2
    second = np.einsum("wj,wjn,wjm->wnm", weights, samples, samples) / span[:, None, None]
    valid = valid.astype(float)
    k, data = _window_rows(t, lo, hi, valid)
    zero = lambda a: np.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)) > 0, a, 0.0)
    return dict(data, force=pad_rows(zero(mean_force), k, "zeros"), change=pad_rows(zero(change), k, "zeros"),
                second=pad_rows(zero(second), k, "zeros"))


def _accel_wanted(context: PrepareContext) -> bool:
    """Whether the fit uses the accelerometer: ``[method] imu_acceleration`` true or a freed lever arm."""
    return bool(context.spec.method.imu_acceleration) or any(
        name in context.free_names for name in ("imu_lever_x", "imu_lever_y"))


def _accel_residuals(data, point):
    estimator = twist_estimator(point.robot)  # K⁺ (3, N)
    rate = data["change"] @ estimator.T  # (W, 3): mean ν̇_x, ν̇_y, α
    # means of ω v_x, ω v_y, ω² from S: e S kᵀ with e the yaw row
    yaw_second = jnp.einsum("n,wnm->wm", estimator[2], data["second"])  # (W, N)
    products = yaw_second @ estimator.T  # (W, 3): mean ω v_x, ω v_y, ω²
    lever_x = point.extras.get("imu_lever_x", 0.0)
    lever_y = point.extras.get("imu_lever_y", 0.0)
    model_x = rate[:, 0] - products[:, 1] - rate[:, 2] * lever_y - products[:, 2] * lever_x
    model_y = rate[:, 1] + products[:, 0] + rate[:, 2] * lever_x - products[:, 2] * lever_y
    raw = data["force"] - jnp.stack([model_x, model_y], axis=-1)
    weight, stretch = data["weight"], data["stretch"]
    n = data["stretches"].shape[0]
    # the bias of each stretch (per axis), the weighted mean of the residuals there, removed
    top = jax.ops.segment_sum(weight[:, None] * raw, stretch, num_segments=n)
    bottom = jax.ops.segment_sum(weight, stretch, num_segments=n)
    return raw - (top / jnp.maximum(bottom, 1e-300)[:, None])[stretch]


def _accel_estimate_noise(raw, data, noise):
    sigma, rho = _ma1_noise(raw, data["weight"], _stretch_dof(data))
    return dict(noise, sigma=jnp.where(noise["estimate"], sigma, noise["sigma"]),
                rho=jnp.where(noise["estimate"], rho, noise["rho"]))


def _accel_initial_noise(context, data) -> dict:
    """The first noise level: the residuals' MA(1) moments at the spec's robot, less what a scale
    error of the radii leaves (per axis, the least-squares multiple of the model's signal).

    The fit runs its joint solve twice, the second time with the noise estimated at the first
    optimum: a first level far off weights the stream wrongly there, and the second solve
    starts from that optimum with a noise estimated where its residuals hold the first error.
    Measured with the accelerometer and torques alone over 100 simulated IMU-only 30 s logs: a
    fixed 0.05 m/s² (twice the stream's noise there) gave radius coverage 0.86 and bias 0.61
    s.e., this start 0.89 and 0.23 s.e. (with a formulation whose noise is 0.006 m/s², the
    fixed start left the radius 2–5 standard errors off: coverage 0.13)."""
    from omnijax.identify.streams import Point

    point = Point(robot=context.robot, extras={}, values={})
    raw = np.array(_accel_residuals(data, point))
    signal = np.asarray(data["force"]) - raw  # the model's weighted means (and the biases)
    weight = np.asarray(data["weight"])
    used = weight > 0
    for c in range(raw.shape[1]):
        x = signal[used, c] - signal[used, c].mean()
        raw[used, c] -= x * (x @ raw[used, c]) / max(x @ x, 1e-300)
    sigma, rho = _ma1_noise(jnp.asarray(raw), jnp.asarray(weight), _stretch_dof(data))
    return {"sigma": np.asarray(sigma), "rho": np.asarray(rho), "estimate": np.array(True)}


IMU_ACCEL = register(Stream(
    name="imu_accel",
    title="IMU acceleration (the accelerometer's specific force against the wheels' motion)",
    needs="IMU acceleration",
    channels=(Channel("imu_accel", "m/s²", (0, 1)),),
    owns=(),
    depends_on=("wheel_radius", *GEOMETRY, "imu_lever_x", "imu_lever_y"),
    order=2,
    prepare=_prepare_accel,
    residuals=_accel_residuals,
    whiten=_whiten,
    estimate_noise=_accel_estimate_noise,
    initial_noise=_accel_initial_noise,
    lags=_lags,
    channel_noise=lambda noise: ((jnp.sqrt(jnp.mean(noise["sigma"] ** 2)), noise["estimate"]),),
    absolute_scale=True,
    padding={"time": "linear", "stretch": "edge"},
    independent_lag=lambda config: 2,
))
