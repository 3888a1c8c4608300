"""The dynamic stream: the body's wrench balance against the wheel torques (pins M, J, η, J_w, b).

The balance of ``omnijax.dynamics`` in the body frame,

    A diag(1/ρ) (T − (M g η/N) tanh(ω/ε) − b ω − J_w ω̇) = B (ν̇ + ω × ν),    ν = K⁺(r) ω,

is compared in wrench space (``dynamics.torque_wrench``), where the internal (null-space)
torques of N > 3 robots vanish. With ``dynamic = "impulse"`` (default) it is multiplied by a
smooth test function ψ_k (a sin⁴ bump over ``dynamic_window`` seconds, windows overlapping by
three quarters) and integrated; by parts ∫ψ ω̇ = −∫ψ' ω = ∫ψ''θ and ∫ψω = −∫ψ'θ, so no signal
is differentiated and every measured signal enters through integrals that average its noise:

    A diag(1/ρ) (∫ψT − (Mgη/N) ∫ψ tanh(ω/ε) − b ∫ψω + J_w ∫ψ'ω) − B (−K⁺∫ψ'ω + ∫ψ (ω × ν)).

The linear moments ∫ψω and ∫ψ'ω are taken from the encoder angles θ (by parts), not from the
logged speeds: they are regressors of M, J, J_w and b, and noise in a regressor is errors in
variables, which attenuates its coefficient (see ``_impulse_windows``).

With ``dynamic = "savgol"`` the same balance is evaluated per sample on Savitzky–Golay smoothed
wheel speeds and torques and differentiated wheel speeds. Either way the body's motion comes
from the wheels (precise encoders) through the fitted radii, not from differentiating the
tracked pose (the errors-in-variables trap).

Every term is linear in a per-window moment of the measured signals (∫ψT, ∫ψ tanh(ω/ε), ∫ψω,
∫ψ'ω, ∫ψ ωωᵀ), computed once on the host; a residual costs O(N²) per window. Where the friction
width ε is free, ∫ψ tanh(ω/ε) is recomputed from the window's samples at every evaluation.

**Errors in variables in the friction.** tanh(ω/ε) is nonlinear: evaluated on noisy measured
speeds it averages to a flattened sign near ω = 0 (by the noise's size against ε), which biases
η and, through it, M and J. By default (``friction_speed = "angles"``) the sign is evaluated
on speeds differenced from the wheel angles over ``friction_baseline`` seconds (with Richardson's
correction of the difference's own smoothing, see :func:`friction_speeds`), where encoder
noise enters far less than a speed sensor's (``benchmarks/bench_identification.py`` measures
both). The second moment ∫ψ ωωᵀ keeps the measured speeds: their noise adds E[n nᵀ] ∫ψ to it,
which enters the Coriolis terms only through the yaw row's overlap with the translation rows of
K⁺ (zero for a symmetric layout).

**A free motor constant.** Where the torque is formed from the effort through a free gain g
(a torque constant, a resistance: ∂τ/∂u, ``actuators.wheel_torque``), the effort's noise enters
the balance multiplied by g. Held in N·s, it would be noise in a regressor of the free g,
errors in variables that attenuate it: with the mass weighed and k_t free, k_t came out
1.5 standard errors low (coverage 70 %) on 300 s logs, and J_w and J with it. So the noise
model holds the balance's noise fixed in effort units: it scales with g(θ)/g(θ̂), θ̂ where it
was estimated, which makes the fit a regression of the effort on the motion (the minimiser of
Σ |L⁻¹ r(θ) / g(θ)|²). The residuals keep their N·s; a fourth column carries g(θ) relative to
the spec's starting gain for the whitening, and is no channel.

Noise: a full 3×3 covariance of the window residuals (force x, force y, moment), estimated
from the residuals; windows overlap, so the sandwich covariance counts the correlation of
neighbouring windows in full, both from the windows' scores and from the residuals' pooled
autocovariances up to ``OVERLAP_HOPS + 2`` windows apart (``uncertainty.pooled_meat``; each
standard error the wider of the two).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.actuators import wheel_torque
from omnijax.dynamics import coriolis_of_second_moment, friction_torque, mass_matrix, smooth_sign, torque_wrench
from omnijax.identify import linalg
from omnijax.identify.kinematic import wheel_angle_signal
from omnijax.identify.parameters import ACTUATOR, GEOMETRY, TABLE
from omnijax.identify.streams import Channel, PrepareContext, Stream, bucket, pad_rows, register
from omnijax.kinematics import twist_estimator
from omnijax.robot import geometry_numpy
from omnijax.signals import savgol_coeffs

__all__ = ["DYNAMIC", "wheel_speed_signal", "friction_speeds", "auto_lag"]

# Impulse windows overlap their neighbours up to 3 hops (a quarter window each), SG samples up to 1.
OVERLAP_HOPS = {"impulse": 3, "savgol": 1}


def auto_lag(n):
    """Newey–West's bandwidth rule ⌊4 (n/100)^(2/9)⌋ for n scores, at least 1 (n may be traced)."""
    return jnp.maximum(1, jnp.floor(4.0 * (jnp.maximum(n, 1) / 100.0) ** (2.0 / 9.0))).astype(int)


def wheel_speed_signal(joints) -> np.ndarray:
    """(T, N) rad/s: the logged wheel speeds, or differences of the angles where speeds are missing."""
    speed = np.asarray(joints.velocity, float)
    if speed.size and np.all(np.isfinite(speed)):
        return speed
    derived = np.gradient(np.asarray(joints.position, float), np.asarray(joints.time, float), axis=0)
    return np.where(np.isfinite(speed), speed, derived)


def friction_speeds(time: np.ndarray, angle: np.ndarray, baseline: float) -> np.ndarray:
    """(T, N) rad/s: wheel speeds from the angles, differenced over ``baseline`` seconds.

    A central difference D_a = (θ(t+a) − θ(t−a)) / 2a is the mean speed over ±a, which is
    ω + a² ω''/6 + O(a⁴): near a speed reversal that shifts the friction's sign by a time of
    its own, a deterministic bias of η (measured −0.011 to −0.015 % of η on noise-free 10-minute
    logs with a = 0.02 s: half a standard error at 20 minutes, growing like √T in standard
    errors). Richardson's combination (9 D_a − D_3a)/8 cancels the a² term (leaving
    −0.075 a⁴ ω⁗; measured −0.0004 to −0.0011 % on the same logs) at 1.13× the noise of D_a
    alone: encoder noise σ_θ enters as 0.80 σ_θ / a. Here a = k Δt with k = round(baseline /
    (2 Δt)) ≥ 1 samples; within 3k samples of an end the plain D_a, one-sided (shorter) at the
    ends.

    Arguments:
        time: (T,) s, increasing.
        angle: (T, N) rad, the wheel angles (unwrapped).
        baseline: s, the span 2a of the inner difference.
    """
    n = len(time)
    dt = float(np.median(np.diff(time)))
    k = max(1, int(round(baseline / (2.0 * dt))))
    j = np.arange(n)

    def central(hops):
        hi, lo = np.minimum(j + hops, n - 1), np.maximum(j - hops, 0)
        return (angle[hi] - angle[lo]) / (time[hi] - time[lo])[:, None]

    inner = central(k)
    interior = ((j >= 3 * k) & (j + 3 * k <= n - 1))[:, None]
    return np.where(interior, (9.0 * inner - central(3 * k)) / 8.0, inner)


def _impulse_windows(wheel_time, torque, speed, angle, sign_speed, width, window, max_gap, free_width):
    n = len(wheel_time)
    dt = float(np.median(np.diff(wheel_time)))
    m = max(8, int(round(window / dt)))  # samples per window span (the window covers m intervals)
    hop = max(1, m // 4)
    starts = np.arange(0, n - m, hop)
    idx = starts[:, None] + np.arange(m + 1)[None, :]  # (W, m+1)
    t = wheel_time[idx]
    ta = t[:, :1]
    span = t[:, -1:] - ta
    s = (t - ta) / span
    # ψ = sin⁴(πs): ψ, ψ' and ψ'' vanish at both ends, so the trapezoid sums below are O(h⁴)
    # accurate (with sin², ψ'' ≠ 0 at the ends leaves an O(h²) error, measured 0.4 % on M at
    # 30 samples a window); shifted by a quarter window the bumps sum to a constant.
    psi = np.sin(np.pi * s) ** 4
    dpsi = 4 * np.pi / span * np.sin(np.pi * s) ** 3 * np.cos(np.pi * s)
    ddpsi = (np.pi / span) ** 2 * (12 * np.sin(np.pi * s) ** 2 * np.cos(np.pi * s) ** 2 - 4 * np.sin(np.pi * s) ** 4)
    h = np.diff(t, axis=1)
    weight = np.zeros_like(t)  # trapezoid weights on the actual times
    weight[:, :-1] += h / 2
    weight[:, 1:] += h / 2
    wp, wdp, wddp = psi * weight, dpsi * weight, ddpsi * weight
    T, w, ws = torque[idx], speed[idx], sign_speed[idx]
    # The linear speed moments by parts from the encoder angles: ∫ψω = −∫ψ'θ, ∫ψ'ω = −∫ψ''θ
    # (ψ and ψ' vanish at the ends). They multiply M, J and J_w, and a speed sensor's noise in
    # a regressor is errors in variables that attenuates them (measured: M −0.9 of its standard errors on 10-minute logs with 0.05 rad/s speed
    # noise from the logged speeds, −0.2 from the angles), where the encoders' noise (5e-4 rad)
    # enters 4× less than that speed noise in a 0.3 s window.
    theta = angle[idx] - angle[idx[:, :1]]  # from each window's start: the moments ignore a constant
    # The trapezoid sums of ψ''θ and ψ'θ leave Euler–Maclaurin's h⁴ term, −h⁴/720 [f''']: at the
    # ends f''' is 3ψ⁗ω resp. ψ⁗θ (ψ'' and ψ''' vanish there), with ψ⁗ = 24 (π/span)⁴. Uncorrected, ∫ψ''θ came out 3e-5 small
    # (three times the speeds' own sum's error), which the weakly determined J_w absorbs: +0.3 %
    # of it on noise-free logs, half its standard error at 20 minutes. With the correction the
    # error is O(h⁶) (2.6e-7 on a 1 Hz sine at 30 samples a window).
    end_term = (np.mean(h, axis=1, keepdims=True) * np.pi / span) ** 4  # (W, 1): h⁴ (π/T)⁴
    dspeed = -np.einsum("wj,wjn->wn", wddp, theta) - 0.1 * end_term * (ws[:, -1] - ws[:, 0])
    mean_speed = -np.einsum("wj,wjn->wn", wdp, theta) - end_term / 30.0 * theta[:, -1]
    arrays = dict(
        torque=np.einsum("wj,wjn->wn", wp, T),
        friction=np.einsum("wj,wjn->wn", wp, np.tanh(ws / width)),
        speed=mean_speed,
        dspeed=dspeed,
        second=np.einsum("wj,wjn,wjm->wnm", wp, w, w),
    )
    if free_width:
        arrays["friction_samples"] = ws
        arrays["friction_weights"] = wp
    valid = (np.all(h <= max_gap, axis=1) & np.all(np.isfinite(T), axis=(1, 2)) & np.all(np.isfinite(w), axis=(1, 2))
             & np.all(np.isfinite(theta), axis=(1, 2)))
    return arrays, valid, t.mean(axis=1), np.sum(wp**2, axis=1)


def _savgol_samples(wheel_time, torque, speed, angle, sign_speed, width, window, max_gap, free_width):
    n = len(wheel_time)
    dt = float(np.median(np.diff(wheel_time)))
    m = max(5, int(round(window / dt)) | 1)
    half = m // 2
    smooth = savgol_coeffs(m, 3, 0, dt)
    deriv = savgol_coeffs(m, 3, 1, dt)
    centres = np.arange(half, n - half, max(1, half))
    idx = centres[:, None] + np.arange(-half, half + 1)[None, :]
    T, w, ws = torque[idx], speed[idx], sign_speed[idx]
    # savgol_coeffs are correlation coefficients over the window, oldest sample first.
    smoothed = np.einsum("j,wjn->wn", smooth, w)
    sign_smoothed = np.einsum("j,wjn->wn", smooth, ws)
    arrays = dict(
        torque=np.einsum("j,wjn->wn", smooth, T),
        friction=np.tanh(sign_smoothed / width),
        speed=smoothed,
        dspeed=-np.einsum("j,wjn->wn", deriv, w),
        second=smoothed[:, :, None] * smoothed[:, None, :],
    )
    if free_width:
        arrays["friction_samples"] = sign_smoothed[:, None, :]
        arrays["friction_weights"] = np.ones((len(centres), 1))
    h = np.diff(wheel_time[idx], axis=1)
    valid = np.all(h <= max_gap, axis=1) & np.all(np.isfinite(T), axis=(1, 2)) & np.all(np.isfinite(w), axis=(1, 2))
    return arrays, valid, wheel_time[centres], np.full(len(centres), float(np.sum(smooth**2)))


SPIKE_NEIGHBOURS = 5  # samples on each side of the running median that judges a sample (0.1 s at 50 Hz)
# Robust standard deviations from the running median that make a sample a spike: a Gaussian
# sample is that far once in 5e8, so the data's own noise is left alone.
SPIKE_SIGMAS = 6.0


def replace_spikes(signal: np.ndarray, threshold: float = SPIKE_SIGMAS) -> tuple[np.ndarray, int]:
    """(signal with isolated spikes replaced, how many): a sample whose distance to the median of
    its 2·5 + 1 neighbours exceeds ``threshold`` robust standard deviations of those distances
    (1.4826 × their median, per column) is replaced by that median.

    Used with Huber's loss: a dynamic window integrates ~30 samples per wheel, so 1 % of spiky
    samples reaches most windows, and no loss on the windows' residuals can then tell the
    outliers from the data; at the sample level they stand out.
    """
    n = signal.shape[0]
    k = SPIKE_NEIGHBOURS
    if n < 2 * k + 1:
        return signal, 0
    padded = np.concatenate([np.repeat(signal[:1], k, axis=0), signal, np.repeat(signal[-1:], k, axis=0)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * k + 1, axis=0)  # (T, N, 2k+1)
    median = np.median(windows, axis=-1)
    distance = np.abs(signal - median)
    sigma = 1.4826 * np.median(distance, axis=0)
    spikes = distance > threshold * np.maximum(sigma, 1e-300)
    return np.where(spikes, median, signal), int(spikes.sum())


def wheel_torque_signal(spec, joints, n: int, extras: dict | None = None) -> np.ndarray:
    """(T, N) N·m: the joint states' efforts as wheel torques, through the spec's ``[torque]``
    actuator (``omnijax.actuators``; a voltage's back-EMF on the logged wheel speeds), with the
    fitted motor constants of ``extras`` (the fit's extras by parameter name) where it has any."""
    actuator = jax.tree.map(np.asarray, fitted_actuator(spec.torque.actuator(n), extras or {}))
    return np.asarray(wheel_torque(actuator, np.asarray(joints.effort, float), wheel_speed_signal(joints)), float)


def _prepare(context: PrepareContext):
    log, spec, robot = context.log, context.spec, context.robot
    joints = log.joints
    if joints is None or len(joints.time) < 16:
        return None
    effort = np.asarray(joints.effort, float)
    if not effort.size or np.mean(np.isfinite(effort)) <= 0.5:
        return None
    method = spec.method
    wheel_time = np.asarray(joints.time, float)
    n = robot.n_wheels
    # A freed motor constant: the windows integrate the raw effort (and ψ itself, for the offset),
    # and the torque is formed from those moments at every evaluation (it is affine in them).
    motor_free = any(name in context.free_names for name in ACTUATOR)
    torque = effort if motor_free else wheel_torque_signal(spec, joints, n)
    speed = wheel_speed_signal(joints)
    if method.loss == "huber":
        torque, replaced = replace_spikes(torque)
        if replaced:
            context.notes.append(f"Huber loss: replaced {replaced} wheel {'effort' if motor_free else 'torque'} "
                                 f"samples ({100.0 * replaced / torque.size:.2g} %) that stood out from their "
                                 f"neighbours by more than {SPIKE_SIGMAS:g} robust standard deviations, by their "
                                 "neighbours' median")
    if motor_free:
        torque = np.concatenate([torque, np.ones((len(torque), 1))], axis=1)
    angle, integrated = wheel_angle_signal(joints)
    if method.friction_speed == "angles" and not integrated:
        sign_speed = friction_speeds(wheel_time, angle, method.friction_baseline)
    else:
        sign_speed = speed
    dt = float(np.median(np.diff(wheel_time)))
    build = _impulse_windows if method.dynamic == "impulse" else _savgol_samples
    free_width = "friction_width" in context.free_names
    arrays, valid, window_time, psi2 = build(wheel_time, torque, speed, angle, sign_speed,
                                             float(robot.friction_width), method.dynamic_window, 3.0 * dt, free_width)
    if not valid.any():
        return None
    for key, value in arrays.items():
        arrays[key] = np.where(valid.reshape((-1,) + (1,) * (value.ndim - 1)), value, 0.0)
    if motor_free:
        moments = arrays.pop("torque")
        arrays["effort"], arrays["psi"] = moments[:, :n], moments[:, n]
    size = bucket(len(valid))
    data = {key: pad_rows(value, size, "zeros") for key, value in arrays.items()}
    valid = valid.astype(float)
    if motor_free:
        data["actuator"] = spec.torque.actuator(n)  # its held constants; the free ones come from θ
        data["gain_reference"] = np.asarray(effort_gain(jax.tree.map(np.asarray, data["actuator"])), float)
    data.update(
        time=pad_rows(window_time, size, "linear"),
        valid=pad_rows(valid, size, "zeros"),
        weight=pad_rows(valid, size, "zeros"),
        chunk=np.arange(size, dtype=np.int32),
        chunks=np.zeros(size),
        psi2=pad_rows(psi2, size, "zeros"),
    )
    return data


def fitted_actuator(actuator, extras: dict):
    """``actuator`` with the motor constants in ``extras`` (the fit's free ones, by parameter name) set."""
    fields = {TABLE[name].actuator: jnp.broadcast_to(value, jnp.shape(actuator.offset))
              for name, value in extras.items() if name in ACTUATOR}
    return dataclasses.replace(actuator, **fields)


def _torque_moment(data, extras):
    """∫ψτ (W, N) from the effort's moments: τ is affine in (u − u₀, ω), so ∫ψτ is τ of (∫ψu − u₀∫ψ, ∫ψω)."""

    actuator = fitted_actuator(data["actuator"], extras)
    shifted = data["effort"] - actuator.offset * data["psi"][:, None]
    return wheel_torque(dataclasses.replace(actuator, offset=jnp.zeros_like(actuator.offset)), shifted, data["speed"])


def effort_gain(actuator):
    """The torque per unit effort ∂τ/∂u (N·m per A, V or duty), its mean magnitude over the wheels ()."""
    unit = dataclasses.replace(actuator, offset=jnp.zeros_like(actuator.offset))
    ones = jnp.ones_like(actuator.offset)
    return jnp.mean(jnp.abs(wheel_torque(unit, ones, jnp.zeros_like(ones))))


def _residuals(data, point):
    robot = point.robot
    if "friction_samples" in data:  # the friction width is free: recompute the smooth sign's moment
        sign = jnp.sum(data["friction_weights"][..., None] * smooth_sign(data["friction_samples"], robot.friction_width),
                       axis=1)
    else:
        sign = data["friction"]
    friction = friction_torque(robot, sign, data["speed"])
    torque = _torque_moment(data, point.extras) if "effort" in data else data["torque"]
    wrench = torque_wrench(robot, torque - friction + robot.wheel_inertia * data["dspeed"])
    estimator = twist_estimator(robot)  # K⁺ (3, N)
    twist_rate = -linalg.rows_times(data["dspeed"], estimator)  # ∫ψ ν̇ = −∫ψ' ν
    # ∫ψ ν νᵀ = K⁺ (∫ψ ω ωᵀ) K⁺ᵀ; the Coriolis term needs its yaw row only.
    yaw_row = linalg.rows_times(jnp.swapaxes(data["second"], -1, -2), estimator[2:])[..., 0]  # (W, N)
    second = jnp.zeros(data["second"].shape[:-2] + (3, 3), yaw_row.dtype).at[..., 2, :].set(
        linalg.rows_times(yaw_row, estimator))
    inertial = (twist_rate + coriolis_of_second_moment(second)) * jnp.diagonal(mass_matrix(robot))
    residual = wrench - inertial
    if "effort" not in data:
        return residual
    gain = effort_gain(fitted_actuator(data["actuator"], point.extras)) / data["gain_reference"]
    return jnp.concatenate([residual, jnp.broadcast_to(gain, residual.shape[:-1] + (1,))], axis=-1)


def _whiten(raw, noise, data=None):
    white = linalg.triangular_solve(linalg.cholesky(noise["covariance"]), raw[..., :3])
    if raw.shape[-1] > 3:  # a free gain: the noise is fixed in effort units (module docstring)
        white = white * (noise["gain"] / raw[..., 3:])
    return white


def _estimate_noise(raw, data, noise):
    weight = data["weight"]
    count = jnp.maximum(jnp.sum(weight), 1.0)
    if raw.shape[-1] > 3:
        gain = jnp.sum(raw[:, 3] * weight) / count
        noise = dict(noise, gain=jnp.where(noise["estimate"], gain, noise["gain"]))
        raw = raw[:, :3]
    covariance = (raw * weight[:, None]).T @ raw / count
    covariance = 0.5 * (covariance + covariance.T)
    scale = jnp.maximum(jnp.diag(covariance), 1e-300)
    # A whisker of each variance on the diagonal keeps the factor finite for degenerate logs.
    covariance = covariance + 1e-10 * jnp.diag(scale)
    return dict(noise, covariance=jnp.where(noise["estimate"], covariance, noise["covariance"]))


def _initial_noise(context, data) -> dict:
    sigma = context.spec.noise.torque
    # "gain": where a motor constant is free, the gain g(θ)/g(start) at which the covariance holds
    # (a stated noise: at the spec's starting constants).
    if sigma is None:
        return {"covariance": np.eye(3), "estimate": np.array(True), "gain": np.array(1.0)}
    # White torque noise σ per wheel sample through the window's integral and the wrench map.
    a, rho = geometry_numpy(context.robot)
    valid = data["valid"] > 0
    psi2 = float(np.mean(data["psi2"][valid]))
    return {"covariance": psi2 * (a / rho**2) @ a.T * sigma**2, "estimate": np.array(False), "gain": np.array(1.0)}


def _lags(config, data):
    flat = OVERLAP_HOPS[config.dynamic]
    if config.hac_lag is not None:
        return config.hac_lag, 0
    return auto_lag(jnp.sum(data["valid"])), flat


DYNAMIC = register(Stream(
    name="dynamic",
    title="dynamic wrench balance (wheel torques against the motion)",
    needs="wheel torques",
    channels=(Channel("impulse_force", "N·s", (0, 1)), Channel("impulse_moment", "N·m·s", (2,))),
    owns=("mass", "inertia", "rolling_friction", "wheel_inertia", "viscous_friction", "friction_width", *ACTUATOR),
    depends_on=("mass", "inertia", "wheel_radius", "rolling_friction", "wheel_inertia", "viscous_friction",
                "friction_width", *GEOMETRY, *ACTUATOR),
    order=1,
    prepare=_prepare,
    residuals=_residuals,
    whiten=_whiten,
    estimate_noise=_estimate_noise,
    initial_noise=_initial_noise,
    lags=_lags,
    channel_noise=lambda noise: ((jnp.sqrt(jnp.mean(jnp.diag(noise["covariance"])[:2])), noise["estimate"]),
                                 (jnp.sqrt(noise["covariance"][2, 2]), noise["estimate"])),
    warm_start=True,
    padding={"time": "linear", "chunk": "edge"},
    # Windows overlap up to OVERLAP_HOPS rows: white sample noise correlates them that far, no further.
    independent_lag=lambda config: OVERLAP_HOPS[config.dynamic] + 1,
    pooled_lags=lambda config: OVERLAP_HOPS[config.dynamic] + 2,
))
