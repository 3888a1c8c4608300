"""Free-run validation: the fitted model rolled out open-loop from measured states, against the log.

The fit's residuals compare the model with the log over short stretches (an odometry window
aligned by its own start pose, a wrench balance over a fraction of a second). A model can fit
those and still not *predict* the robot: a missing term the other parameters absorb, a geometry
that is off, slip. This check asks the question a user of the model asks. From a measured state
at t₀ — the tracked pose there and the body twist of the logged wheel speeds, ν₀ = K⁺(r) ω(t₀) —
the forward dynamics (``omnijax.simulate``, RK4) are integrated under the logged wheel torques
alone, for horizons h of 0.5, 1, 2 and 5 s, and the predicted pose and wheel speeds at t₀ + h
are compared with the log's. The torque held over each step [t_k, t_k+1) is the mean of its two
ends' samples (a logged torque sample is centred on its instant).

**Next to what the noise alone gives.** A perfect model misses too: its start state and every
torque it is driven with are measured with noise. To first order the prediction error is

    e = A δq₀ + B δν₀ + Σ_k C_k δT_k − δy,

with A, B, C_k the rollout's Jacobians (taken by automatic differentiation through it), δq₀
the pose noise at the start (σ_xy, σ_φ: the kinematic stream's estimates), δν₀ = K⁺ δω the
wheel-speed noise mapped to the twist, δT_k the torque noise of each sample and δy the
noise of the measurement compared with. Its covariance Σ = A Σ_q Aᵀ + B Σ_ν Bᵀ + Σ_k C_k Σ_T C_kᵀ
+ Σ_y is what the noise alone would give. The wheel-speed and torque noise are measured from
the log without any model: the variance of third differences of each wheel's signal over 20
(the sum of the squared coefficients 1, −3, 3, −1), which a signal sampled well above its
bandwidth leaves to its noise (the spec's ``[noise] torque`` replaces the torque's). Fast real
content in the torques counts as noise there, which only makes the check more lenient.

The check's number, per horizon and channel (pose position, pose heading, wheel speeds), is
√(mean over starts of eᵀ Σ⁻¹ e / dim): 1 when the model predicts as well as its inputs
allow. It fails when both that number and the same without the start that misses most are
over :data:`FREE_RUN_LIMIT`: a model that is wrong misses at every start, while one start
can miss alone where the linearised noise is not the whole story — near a wheel's zero
crossing the smooth friction is stiff (its slope is 1/ε), and a prediction that reaches zero
a few tens of milliseconds before the log does stays there while the log's wheel still turns
(on 1 of 34 clean mecanum logs: eᵀΣ⁻¹e/dim = 54 at one start and one horizon, about 1 at the
others).
Starts are the longest horizon apart (the predictions do not share a torque sample), where
both streams run without a gap over the whole horizon; a log too short for :data:`MIN_STARTS`
such starts at 5 s is checked over the horizons it allows (a 15 s log: 0.5, 1 and 2 s).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.frames import wrap_angle
from omnijax.identify.kinematic import stream_gaps
from omnijax.identify.streams import BUCKET_QUANTUM, bucket
from omnijax.kinematics import twist_estimator, wheel_jacobian
from omnijax.rollout import _rk4_body

__all__ = ["HORIZONS", "FREE_RUN_LIMIT", "MIN_STARTS", "Rollouts", "starts_bucket", "third_difference_noise",
           "free_run", "free_run_ahead", "prepare", "kernel", "records"]

HORIZONS = (0.5, 1.0, 2.0, 5.0)  # s
# Errors twice what the noise alone gives (rms; eᵀΣ⁻¹e/dim of 4): over 4 or more starts a
# right model stays below it (the mean of 3 × 4 unit χ² exceeds 4 once in ~10⁴).
FREE_RUN_LIMIT = 2.0
MIN_STARTS = 4  # fewer independent predictions than this: no verdict
# m, rad, rad/s: the least noise a measurement is taken to have, below any sensor's resolution
# and above the integrator's rounding (a noise-free simulated log is judged against this).
RESOLUTION = 1e-6
UNIFORM = 0.25  # a joint step this far from the median (as a fraction of it) breaks a prediction's stretch
CHANNELS = (("pose_position", "m"), ("pose_heading", "rad"), ("wheel_speed", "rad/s"))


def third_difference_noise(signal: np.ndarray, time: np.ndarray) -> np.ndarray:
    """(N,) the white-noise standard deviation of each column of ``signal`` (T, N), from third
    differences between gaps: var(x_{k+3} − 3x_{k+2} + 3x_{k+1} − x_k) / 20."""
    signal = np.asarray(signal, float)
    pieces = np.split(np.arange(len(time)), stream_gaps(np.asarray(time, float)) + 1)
    diffs = [np.diff(signal[p], n=3, axis=0) for p in pieces if len(p) > 3]
    if not diffs:
        return np.zeros(signal.shape[1])
    d = np.concatenate(diffs)
    d = d[np.all(np.isfinite(d), axis=1)]
    if not len(d):
        return np.zeros(signal.shape[1])
    scale = np.maximum(np.max(np.abs(d), axis=0), np.finfo(float).tiny)  # squares of absurd values stay finite
    return scale * np.sqrt(np.mean((d / scale) ** 2, axis=0) / 20.0)


def _starts(joint_time, pose_time, offset, span_steps):
    """Joint indices k₀ where [t_k₀, t_k₀ + (span_steps + 1) dt] has every joint sample, at a
    regular step, and no gap in the pose."""
    n = len(joint_time)
    last = n - span_steps - 2
    if last < 0:
        return np.zeros(0, int)
    # Not even one joint sample may be missing: the rollout steps by samples, and a lost one
    # would shift every later torque and comparison by a step.
    steps = np.diff(joint_time)
    dt = float(np.median(steps))
    joint_gap = np.zeros(n, bool)
    joint_gap[:-1] = np.abs(steps - dt) > UNIFORM * dt
    irregular = np.concatenate([[0], np.cumsum(joint_gap)])  # steps g < k that are irregular, O(1) per window
    candidates = []
    k = 0
    pose_gaps = stream_gaps(pose_time)
    gap_lo, gap_hi = pose_time[pose_gaps], pose_time[pose_gaps + 1]
    while k <= last:
        t0 = joint_time[k] - offset
        t1 = joint_time[k + span_steps + 1] - offset
        window_ok = irregular[k + span_steps + 1] == irregular[k]  # no irregular step between g and g + 1 inside
        inside = t0 >= pose_time[0] and t1 <= pose_time[-1]
        crosses = np.any((gap_hi > t0) & (gap_lo < t1))
        if window_ok and inside and not crosses:
            candidates.append(k)
            k += span_steps + 1
        else:
            k += 1
    return np.asarray(candidates, int)


def _pose_at(pose_time, pose, t):
    """Linear interpolation of the pose (x, y, unwrapped φ) at times ``t``."""
    return np.stack([np.interp(t, pose_time, pose[:, j]) for j in range(3)], axis=-1)


def _kernel(robot, pose0, speed0, samples, dt, steps, pose_var, speed_var, torque_var):
    """Predictions (S, H, 3 + N) at the horizon steps and their noise-alone covariances (S, H, 3 + N, 3 + N).

    Shapes: pose0 (S, 3), speed0 (S, N), samples (S, L + 2, N) the torque samples from k₀;
    steps: static tuple of H step counts ≤ L; pose_var (3,), speed_var (N,), torque_var (N,).

    The covariance is propagated along the rollout (one forward pass, no reverse sweep): with
    the step's Jacobians F = ∂x_{k+1}/∂x_k (6 × 6, x = (q, ν)) and G = ∂x_{k+1}/∂u_k (6 × N) for
    the held torque u_k = (T_k + T_{k+1})/2, the error δx_{k+1} = F δx_k + G/2 (e_k + e_{k+1})
    shares the sample noise e_k with the step before, so the pass carries C_k = Cov(δx_k, e_k):
    P_{k+1} = F P Fᵀ + F C (G/2)ᵀ + (G/2) Cᵀ Fᵀ + 2 (G/2) Σ_T (G/2)ᵀ, C_{k+1} = (G/2) Σ_T.
    """
    jacobian = wheel_jacobian(robot)  # (N, 3)
    estimator = twist_estimator(robot)  # (3, N)
    sigma_t = jnp.diag(torque_var)
    pick = jnp.asarray(steps)

    def advance(x, u):
        pose, twist = _rk4_body(robot, x[:3], x[3:], u, dt)
        return jnp.concatenate([pose, twist])

    def step(carry, u):
        x, p, c = carry
        f, g = jax.jacfwd(advance, argnums=(0, 1))(x, u)
        half = 0.5 * g
        cross = f @ c @ half.T
        p_next = f @ p @ f.T + cross + cross.T + 2.0 * half @ sigma_t @ half.T
        return (advance(x, u), p_next, half @ sigma_t), (x, p)

    def one(q0, w0, torque_samples):
        nu0 = estimator @ w0
        x0 = jnp.concatenate([q0, nu0])
        p0 = jnp.zeros((6, 6), x0.dtype).at[:3, :3].set(jnp.diag(pose_var)).at[3:, 3:].set(
            (estimator * speed_var) @ estimator.T)
        held = 0.5 * (torque_samples[1:] + torque_samples[:-1])
        _, (xs, ps) = jax.lax.scan(step, (x0, p0, jnp.zeros((6, w0.shape[0]), x0.dtype)), held)
        x, p = xs[pick], ps[pick]  # (H, 6), (H, 6, 6)
        out = jnp.concatenate([x[:, :3], x[:, 3:] @ jacobian.T], axis=-1)
        # the outputs (q, J ν) are linear in the state: their covariance is L P Lᵀ
        lift = jnp.zeros((3 + jacobian.shape[0], 6), x0.dtype).at[:3, :3].set(jnp.eye(3)).at[3:, 3:].set(jacobian)
        cov = lift @ p @ lift.T + jnp.diag(jnp.concatenate([pose_var, speed_var]))
        return out, cov

    return jax.vmap(one)(pose0, speed0, samples)


_PROGRAMS: dict = {}


def kernel(steps: tuple):
    """The rollout for these horizon steps as a function of (robot, *``Rollouts.args``): one log's
    (predictions, covariances), to jit, or to vmap over a stack of logs (``fit_many`` does)."""
    return lambda robot, *arrays: _kernel(robot, *arrays[:4], steps, *arrays[4:])


def _program(steps: tuple):
    """The kernel for these horizon steps, through the fit's traced-program cache."""
    from omnijax.identify import programs

    if steps not in _PROGRAMS:
        _PROGRAMS[steps] = programs.cached(f"free_run_{'_'.join(map(str, steps))}", kernel(steps))
    return _PROGRAMS[steps]


class Rollouts(NamedTuple):
    """One log's free run, prepared on the host (:func:`prepare`): ``kernel(steps)(robot, *args)``
    runs it, :func:`records` reads its outputs."""

    steps: tuple  # the horizons' step counts (static: the kernel's shape)
    args: tuple  # the kernel's arrays after the robot (starts padded by ``starts_bucket``)
    starts: np.ndarray  # the starts' joint-sample indices (unpadded)
    horizons: tuple  # s, those the log allows
    measured: tuple  # (t, speed, pose_time, poses): what the predictions are compared with


def starts_bucket(n: int) -> int:
    """The padded number of starts for ``n``: the next power of two up to the streams' smallest
    bucket, their ladder (``streams.bucket``) beyond.

    The rollout's cost is linear in its starts (measured 3.2 ms for 4, 50 ms for 64 on a 10 s
    log), and a short log has a handful: padding them to the streams' 64 rows made the free
    run most of a short fit's time. Powers of two keep the programs few (4, 8, 16, 32, 64).

    >>> [starts_bucket(n) for n in (4, 5, 11, 64, 65)]
    [4, 8, 16, 64, 128]
    """
    n = max(int(n), MIN_STARTS)
    if n > BUCKET_QUANTUM:
        return bucket(n)
    return 1 << (n - 1).bit_length()


def prepare(offset: float, joints: dict, pose: dict, pose_noise: tuple[float, float], torque_noise=None,
            horizons=HORIZONS) -> Rollouts | None:
    """The log's :class:`Rollouts` (arguments as for :func:`free_run`), or None when it has too few starts."""
    t = np.asarray(joints["time"], float)
    speed = np.asarray(joints["speed"], float)
    torque = np.asarray(joints["torque"], float)
    pose_time = np.asarray(pose["time"], float)
    poses = np.asarray(pose["pose"], float).copy()
    if len(t) < 8 or len(pose_time) < 2 or not np.all(np.isfinite(torque)) or not np.all(np.isfinite(speed)):
        return None
    poses[:, 2] = np.unwrap(poses[:, 2])
    dt = float(np.median(np.diff(t)))
    # The longest horizons the log allows: a short log is checked over the shorter ones only.
    horizons = tuple(sorted(horizons))
    while horizons:
        steps = tuple(int(round(h / dt)) for h in horizons)
        span = max(steps)
        starts = _starts(t, pose_time, offset, span)
        if len(starts) >= MIN_STARTS:
            break
        horizons = horizons[:-1]
    if not horizons:
        return None
    n = speed.shape[1]
    speed_sigma = third_difference_noise(speed, t)
    torque_sigma = (np.full(n, float(torque_noise)) if torque_noise is not None
                    else third_difference_noise(torque, t))
    size = starts_bucket(len(starts))
    padded = np.concatenate([starts, np.repeat(starts[-1:], size - len(starts))])
    window = padded[:, None] + np.arange(span + 2)[None, :]
    pose0 = _pose_at(pose_time, poses, t[padded] - offset)
    pose_var = np.maximum(np.array([pose_noise[0], pose_noise[0], pose_noise[1]]), RESOLUTION) ** 2
    # (clipped far above any sensor's noise: an absurd log's squares stay finite)
    speed_var, torque_var = (np.clip(v, RESOLUTION, 1e100) ** 2 for v in (speed_sigma, torque_sigma))
    args = (pose0, speed[padded], torque[window], np.float64(dt), pose_var, speed_var, torque_var)
    return Rollouts(steps, args, starts, horizons, (t, speed, pose_time, poses))


def free_run_ahead(robot, offset: float, joints: dict, pose: dict, torque_noise=None, horizons=HORIZONS):
    """The free-run program traced for a fit of this log (``robot`` may be abstract, ``offset``
    a guess); its compile thunk, or None (see ``programs.cached``'s ``ahead``)."""
    rollouts = prepare(offset, joints, pose, (1e-3, 1e-3), torque_noise, horizons)
    if rollouts is None:
        return None
    ahead = _program(rollouts.steps).ahead(robot, *rollouts.args)
    return None if ahead is None else ahead[1]


def free_run(robot, offset: float, joints: dict, pose: dict, pose_noise: tuple[float, float],
             torque_noise: float | None = None, horizons=HORIZONS) -> list[dict]:
    """The free-run predictions of the fitted model against the log (module docstring).

    Arguments:
        robot: the fitted robot (float64 leaves); offset: s, the fitted clock offset (joint
            clock minus pose clock).
        joints: dict of time (T,) s, speed (T, N) rad/s, torque (T, N) N·m (the wheel torques).
        pose: dict of time (P,) s, pose (P, 3) [m, m, rad] on the pose clock.
        pose_noise: (σ_xy m, σ_φ rad) of the tracked pose.
        torque_noise: N·m per torque sample, or None to measure it from the torques.
        horizons: s, the prediction horizons.

    Returns:
        One dict per horizon and channel: horizon_s, channel, unit, starts, rms (the
        predictions' error), floor (what the noise alone gives, rms), ratio (the module
        docstring's number: 1 for a model that is right) and ratio_without_worst (the same
        without the start that misses most).
        The horizons are the longest of ``horizons`` for which the log has :data:`MIN_STARTS`
        stretches without a gap (a 15 s log is checked 0.5, 1 and 2 s ahead); empty when it
        has not even that many for the shortest.
    """
    rollouts = prepare(offset, joints, pose, pose_noise, torque_noise, horizons)
    if rollouts is None:
        return []
    return records(rollouts, offset, *_program(rollouts.steps)(robot, *rollouts.args))


def records(rollouts: Rollouts, offset: float, out, cov) -> list[dict]:
    """:func:`free_run`'s rows from the kernel's outputs for ``rollouts`` (padded starts included)."""
    starts, horizons, steps = rollouts.starts, rollouts.horizons, rollouts.steps
    t, speed, pose_time, poses = rollouts.measured
    out, cov = np.asarray(out)[: len(starts)], np.asarray(cov)[: len(starts)]
    diverged = not (np.all(np.isfinite(out)) and np.all(np.isfinite(cov)))
    n = speed.shape[1]
    rows = []
    for h, (horizon, step) in enumerate(zip(horizons, steps)):
        at = starts + step
        measured = np.concatenate([_pose_at(pose_time, poses, t[at] - offset), speed[at]], axis=-1)
        error = out[:, h] - measured
        error[:, 2] = np.asarray(wrap_angle(error[:, 2]))
        for name, unit in CHANNELS:
            index = {"pose_position": [0, 1], "pose_heading": [2], "wheel_speed": list(range(3, 3 + n))}[name]
            e = error[:, index]
            sub = cov[:, h][:, index][:, :, index]
            dim = len(index)
            if diverged:  # a model whose rollout leaves the numbers (a mass near 0): no prediction at all
                rms = floor = ratio = rest = math.inf
            else:
                chi2 = np.maximum(np.einsum("si,si->s", e, np.linalg.solve(sub, e[..., None])[..., 0]), 0.0)
                rms, ratio = math.sqrt(np.mean(e**2)), math.sqrt(np.mean(chi2) / dim)
                # the same without the one start that misses most (see the module docstring)
                rest = math.sqrt((np.sum(chi2) - np.max(chi2)) / ((len(chi2) - 1) * dim))
                floor = math.sqrt(np.mean(np.trace(sub, axis1=1, axis2=2)) / dim)
            rows.append({"horizon_s": float(horizon), "channel": name, "unit": unit, "starts": int(len(starts)),
                            "rms": float(rms), "floor": float(floor), "ratio": float(ratio),
                            "ratio_without_worst": float(rest)})
    return rows
