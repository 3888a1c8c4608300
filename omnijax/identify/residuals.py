"""The residuals of identification: kinematic (wheel odometry against the tracked pose) and dynamic
(wrench balance in weak/impulse form), prepared on the host once and evaluated in one jitted pass.

**Kinematic stream (pins r_i and the clock offset).** The pose samples are cut into consecutive
blocks of ``kinematic_window`` seconds (0, the default: one block, the whole log). Inside a block the body path is dead-reckoned from the
wheel angles (resampled onto the pose clock with the time offset δ = joint clock minus pose
clock, as ``omnijax.signals.resample`` and ``omnijax.synthetic`` define it; differentiable in δ): the
body-frame increments ``K⁺(r) Δθ`` integrated along exact arcs give the path P_j in the frame of
the block's start. The block's start pose is a nuisance eliminated in closed form (variable
projection): its heading φ₀ is the mean of φ_j − P_φ,j, its position the mean of
q_j − R(φ₀) P_j. The residuals are q_j − (c + R(φ₀) P_j) and φ_j − (φ₀ + P_φ,j). The wheel angles
are the regressor and the noisy pose the response, so noise in the pose does not bias r_i (no
errors in variables, unlike differentiating the pose); long blocks use many samples per
nuisance, which is what makes r_i precise.

**Dynamic stream (pins M, J, η, J_w, b).** The body wrench balance (``dynamics.py``)

    A diag(1/ρ) (T − (M g η/N) tanh(ω/ε) − b ω − J_w ω̇) = B (ν̇ + ω × ν),    ν = K⁺(r) ω,

is compared in wrench space, where the null-space torques of N > 3 robots vanish. With
``dynamic = "impulse"`` (default) it is multiplied by a smooth test function ψ_k (a sin² bump
over ``dynamic_window`` seconds, windows overlapping by half) and integrated; by parts
∫ψ ω̇ = −∫ψ' ω, so no signal is differentiated and every measured signal enters through
integrals that average its noise:

    A diag(1/ρ) (∫ψT − (Mgη/N) ∫ψ tanh(ω/ε) − b ∫ψω + J_w ∫ψ'ω) − B (−K⁺∫ψ'ω + ∫ψ (ω × ν)).

With ``dynamic = "savgol"`` the same equation is evaluated per sample on Savitzky–Golay smoothed
wheel speeds, torques and differentiated wheel speeds (ψ is then a sampling: the same formula
with ∫ψT -> T̃, ∫ψ'ω -> −ω̇̃). The body motion comes from the wheels (precise encoders) rather
than from differentiating the tracked pose: that is the errors-in-variables trap of DESIGN.md.

Every term is linear in a per-window moment of the measured signals that does not depend on the
parameters (∫ψT, ∫ψ tanh(ω/ε), ∫ψω, ∫ψ'ω, ∫ψ ωωᵀ), so the moments are computed once on the
host and the dynamic residual costs O(N²) per window.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from omnijax._ops import inverse_3x3
from omnijax.dynamics import STANDARD_GRAVITY
from omnijax.kinematics import integrate_twist
from omnijax.robot import Robot, effective_geometry, wrench_matrix
from omnijax.signals import resample, savgol_coeffs
from omnijax.identify import transforms

__all__ = ["Layout", "Data", "build_layout", "unpack", "prepare", "residuals", "residuals_and_jacobian"]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static description of the parameter vector θ: entries (name, size, transform) in order."""

    entries: tuple[tuple[str, int, str], ...]
    n_wheels: int

    @property
    def size(self) -> int:
        return sum(size for _, size, _ in self.entries)

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size, _ in self.entries:
            out[name] = slice(start, start + size)
            start += size
        return out

    def scalar_names(self) -> list[str]:
        names = []
        for name, size, _ in self.entries:
            names.extend([name] if size == 1 else [f"{name}[{i}]" for i in range(size)])
        return names

    def owners(self) -> list[str]:
        """The parameter name owning each entry of θ."""
        return [name for name, size, _ in self.entries for _ in range(size)]

    def kinds(self) -> np.ndarray:
        return np.array([kind for _, size, kind in self.entries for _ in range(size)])


def build_layout(spec_parameters: dict, robot: Robot) -> Layout:
    """The layout of θ for a spec's parameters (per-wheel or shared) on ``robot``."""
    n = robot.n_wheels
    entries = []
    for name, p in spec_parameters.items():
        size = n if p.per_wheel else 1
        if name == "time_offset":
            kind = transforms.IDENTITY
        else:
            value = np.asarray(getattr(robot, name), float)
            # A parameter held at 0 (e.g. no viscous friction) cannot live in log space.
            kind = transforms.LOG if (p.free or np.all(value > 0)) else transforms.IDENTITY
        entries.append((name, size, kind))
    return Layout(tuple(entries), n)


def unpack(theta, layout: Layout, geometry: dict):
    """(robot, time_offset) from θ (P,) and the fixed geometry (traceable)."""
    values = {}
    for (name, size, kind), sl in zip(layout.entries, layout.slices().values()):
        values[name] = transforms.to_physical(kind, theta[sl])
    n = layout.n_wheels

    def per_wheel(v):
        return jnp.broadcast_to(v, (n,))

    robot = Robot(
        wheel_position=geometry["wheel_position"],
        wheel_angle=geometry["wheel_angle"],
        wheel_radius=per_wheel(values["wheel_radius"]),
        roller_angle=geometry["roller_angle"],
        mass=values["mass"][0],
        inertia=values["inertia"][0],
        rolling_friction=per_wheel(values["rolling_friction"]),
        wheel_inertia=per_wheel(values["wheel_inertia"]),
        viscous_friction=per_wheel(values["viscous_friction"]),
        friction_width=geometry["friction_width"],
    )
    return robot, values["time_offset"][0]


def _wrench_geometry(robot: Robot):
    _, rho, _ = effective_geometry(robot)
    a = wrench_matrix(robot)  # (3, N)
    k = a.T / rho[:, None]  # (N, 3) wheel Jacobian
    k_pinv = inverse_3x3(k.T @ k) @ k.T  # (3, N)
    return a, rho, k_pinv


def residuals(theta, data: dict, layout: Layout):
    """Unweighted residuals at θ: (kinematic (B, m, 3) [m, m, rad], dynamic (W, 3) [N·s, N·s, N·m·s]).

    Masked samples and windows give exact zeros.
    """
    robot, offset = unpack(theta, layout, data["geometry"])
    a, rho, k_pinv = _wrench_geometry(robot)

    # --- kinematic
    kin_t = data["kin_time"]
    n_blocks, m = kin_t.shape
    if n_blocks:
        angles = resample(data["wheel_time"], data["wheel_angle"], kin_t.reshape(-1), offset=offset, method="cubic")
        angles = angles.reshape(n_blocks, m, -1)
        increments = jnp.einsum("bjn,kn->bjk", jnp.diff(angles, axis=1), k_pinv)
        path = integrate_twist(jnp.zeros((n_blocks, 3)), increments)  # (B, m, 3)
        w = data["kin_mask"]
        count = jnp.maximum(jnp.sum(w, axis=1), 1.0)
        q = data["kin_pose"]
        phi0 = jnp.sum(w * (q[..., 2] - path[..., 2]), axis=1) / count
        cos, sin = jnp.cos(phi0)[:, None], jnp.sin(phi0)[:, None]
        px = cos * path[..., 0] - sin * path[..., 1]
        py = sin * path[..., 0] + cos * path[..., 1]
        ex, ey = q[..., 0] - px, q[..., 1] - py
        cx = jnp.sum(w * ex, axis=1) / count
        cy = jnp.sum(w * ey, axis=1) / count
        kin = jnp.stack([ex - cx[:, None], ey - cy[:, None], q[..., 2] - path[..., 2] - phi0[:, None]], axis=-1)
        # kin_out: the samples whose residuals count (kin_mask, but for a validation's held-out part).
        kin = kin * data["kin_out"][..., None]
    else:
        kin = jnp.zeros((0, m, 3), theta.dtype)

    # --- dynamic (moments precomputed on the host)
    n = layout.n_wheels
    if data["dyn_torque"].shape[0]:
        rolling = robot.mass * STANDARD_GRAVITY * robot.rolling_friction / n
        ground = (
            data["dyn_torque"]
            - rolling * data["dyn_friction"]
            - robot.viscous_friction * data["dyn_speed"]
            + robot.wheel_inertia * data["dyn_dspeed"]
        ) / rho  # (W, N)
        wheel_wrench = ground @ a.T  # (W, 3)
        dtwist = data["dyn_dspeed"] @ k_pinv.T  # ∫ψ'ν (W, 3)
        second = jnp.einsum("in,wnm,jm->wij", k_pinv, data["dyn_second"], k_pinv)  # ∫ψ ν νᵀ
        coriolis = jnp.stack([-second[:, 2, 1], second[:, 2, 0], jnp.zeros_like(second[:, 0, 0])], axis=-1)
        inertia = jnp.stack([robot.mass, robot.mass, robot.inertia])
        body = inertia * (-dtwist + coriolis)
        dyn = (wheel_wrench - body) * data["dyn_mask"][:, None]
    else:
        dyn = jnp.zeros((0, 3), theta.dtype)
    return kin, dyn


def _with_jacobian(theta, data, layout):
    """Residuals and their Jacobians, forward mode: one tangent per parameter, in one pass.

    The kinematic residuals depend only on the radii and the clock offset, so their tangents
    are pushed for those entries alone (the others' columns are zeros).
    """
    p = theta.shape[0]
    kin_index = np.array([i for i, owner in enumerate(layout.owners()) if owner in ("wheel_radius", "time_offset")])

    kin, dyn = residuals(theta, data, layout)

    def tangent(part):
        def push(direction):
            return jax.jvp(lambda th: residuals(th, data, layout)[part], (theta,), (direction,))[1]
        return push

    eye = jnp.eye(p, dtype=theta.dtype)
    jd = jax.vmap(tangent(1), out_axes=-1)(eye)
    jk_sub = jax.vmap(tangent(0), out_axes=-1)(eye[kin_index])
    jk = jnp.zeros(kin.shape + (p,), theta.dtype).at[..., kin_index].set(jk_sub)
    return (kin, dyn), (jk, jd)


# Compiled once per problem shape (array shapes and the static layout): a second fit of a log of
# the same shape reuses it.
residuals_and_jacobian = jax.jit(_with_jacobian, static_argnames=("layout",))
residuals_jit = jax.jit(residuals, static_argnames=("layout",))


# ---------------------------------------------------------------------------------- host side


@dataclasses.dataclass
class Data:
    """Host-prepared arrays (numpy float64) and what the reports need about them."""

    arrays: dict
    kin_block_time: np.ndarray  # (B,) s, start time of each kinematic block (pose clock)
    dyn_window_time: np.ndarray  # (W,) s, centre time of each dynamic window (wheel clock)
    dyn_psi2: np.ndarray  # (W,) s², Σ (ψ Δt)²: the torque-noise gain of each window
    kin_dof: float  # degrees of freedom per coordinate left by the block nuisances
    notes: list


def _kinematic_blocks(pose_time, pose, wheel_time, window, offset_guess, max_gap):
    n = len(pose_time)
    dt = float(np.median(np.diff(pose_time)))
    # window 0: one block, the whole log (its start pose the only nuisance).
    m = n if window <= 0 else max(3, int(round(window / dt)))
    m = min(m, n)
    n_blocks = n // m
    t = pose_time[: n_blocks * m].reshape(n_blocks, m)
    q = pose[: n_blocks * m].reshape(n_blocks, m, 3)
    wheel_t = t + offset_guess
    # Valid where the wheel stream covers the time (with a margin for the offset's search) and
    # has no gap around it: interpolating wheel angles across a gap would invent motion.
    margin = 0.02
    mask = (wheel_t >= wheel_time[0] + margin) & (wheel_t <= wheel_time[-1] - margin)
    gaps = np.nonzero(np.diff(wheel_time) > max_gap)[0]
    for g in gaps:
        mask &= ~((wheel_t >= wheel_time[g] - margin) & (wheel_t <= wheel_time[g + 1] + margin))
    # A block with too few valid samples carries no information beyond its nuisance.
    mask[np.sum(mask, axis=1) < 3] = False
    return t, q, mask.astype(float)


def _impulse_windows(wheel_time, torque, speed, width, window, max_gap):
    n = len(wheel_time)
    dt = float(np.median(np.diff(wheel_time)))
    m = max(8, int(round(window / dt)))  # samples per window span (window covers m intervals)
    hop = max(1, m // 4)
    starts = np.arange(0, n - m, hop)
    idx = starts[:, None] + np.arange(m + 1)[None, :]  # (W, m+1)
    t = wheel_time[idx]
    ta, tb = t[:, :1], t[:, -1:]
    span = tb - ta
    s = (t - ta) / span
    # ψ = sin⁴(πs): ψ, ψ' and ψ'' vanish at both ends, so the trapezoid sums below are O(h⁴)
    # accurate (with sin², ψ'' ≠ 0 at the ends leaves an O(h²) error, measured 0.4 % on M at
    # 30 samples a window); shifted by a quarter window the bumps sum to a constant.
    psi = np.sin(np.pi * s) ** 4
    dpsi = 4 * np.pi / span * np.sin(np.pi * s) ** 3 * np.cos(np.pi * s)
    # Trapezoid weights on the actual times (ψ vanishes at both ends).
    h = np.diff(t, axis=1)
    weight = np.zeros_like(t)
    weight[:, :-1] += h / 2
    weight[:, 1:] += h / 2
    wp, wdp = psi * weight, dpsi * weight
    T, w = torque[idx], speed[idx]
    arrays = dict(
        dyn_torque=np.einsum("wj,wjn->wn", wp, T),
        dyn_friction=np.einsum("wj,wjn->wn", wp, np.tanh(w / width)),
        dyn_speed=np.einsum("wj,wjn->wn", wp, w),
        dyn_dspeed=np.einsum("wj,wjn->wn", wdp, w),
        dyn_second=np.einsum("wj,wjn,wjm->wnm", wp, w, w),
    )
    valid = np.all(h <= max_gap, axis=1) & np.all(np.isfinite(T), axis=(1, 2)) & np.all(np.isfinite(w), axis=(1, 2))
    for key in arrays:
        arrays[key] = np.where(valid.reshape((-1,) + (1,) * (arrays[key].ndim - 1)), arrays[key], 0.0)
    arrays["dyn_mask"] = valid.astype(float)
    return arrays, t.mean(axis=1), np.sum(wp**2, axis=1)


def _savgol_samples(wheel_time, torque, speed, width, window, max_gap):
    n = len(wheel_time)
    dt = float(np.median(np.diff(wheel_time)))
    m = max(5, int(round(window / dt)) | 1)
    half = m // 2
    smooth = savgol_coeffs(m, 3, 0, dt)
    deriv = savgol_coeffs(m, 3, 1, dt)
    hop = max(1, half)
    centres = np.arange(half, n - half, hop)
    idx = centres[:, None] + np.arange(-half, half + 1)[None, :]
    T, w = torque[idx], speed[idx]
    # savgol_coeffs are correlation coefficients over the window, oldest sample first.
    ts = np.einsum("j,wjn->wn", smooth, T)
    ws = np.einsum("j,wjn->wn", smooth, w)
    dws = np.einsum("j,wjn->wn", deriv, w)
    arrays = dict(
        dyn_torque=ts,
        dyn_friction=np.tanh(ws / width),
        dyn_speed=ws,
        dyn_dspeed=-dws,
        dyn_second=ws[:, :, None] * ws[:, None, :],
    )
    h = np.diff(wheel_time[idx], axis=1)
    valid = np.all(h <= max_gap, axis=1) & np.all(np.isfinite(T), axis=(1, 2)) & np.all(np.isfinite(w), axis=(1, 2))
    for key in arrays:
        arrays[key] = np.where(valid.reshape((-1,) + (1,) * (arrays[key].ndim - 1)), arrays[key], 0.0)
    arrays["dyn_mask"] = valid.astype(float)
    return arrays, wheel_time[centres], np.full(len(centres), float(np.sum(smooth**2)))


def wheel_speed_signal(joints) -> np.ndarray:
    """(T, N) rad/s: the logged wheel speeds, or differences of the angles where speeds are missing."""
    speed = np.asarray(joints.velocity, float)
    if speed.size and np.all(np.isfinite(speed)):
        return speed
    derived = np.gradient(np.asarray(joints.position, float), np.asarray(joints.time, float), axis=0)
    return np.where(np.isfinite(speed), speed, derived)


def prepare(log, robot: Robot, method, torque_scale, offset_guess: float = 0.0) -> Data:
    """Host preprocessing of a log into the arrays of :func:`residuals` (numpy float64).

    Arguments:
        log: an ``omnijax.logs.Log``.
        robot: the initial robot (its geometry and friction width are used).
        method: a ``MethodSpec``.
        torque_scale: (N,) factor from the logged effort to N·m (1, or the torque constant).
        offset_guess: s, wheel (joint) clock minus pose clock, to decide which pose samples the wheel
            stream covers.
    """
    notes = []
    joints, pose = log.joints, log.pose
    n = robot.n_wheels
    wheel_time = np.asarray(joints.time, float)
    wheel_angle = np.asarray(joints.position, float)
    if not np.all(np.isfinite(wheel_angle)):
        wheel_angle = np.concatenate([np.zeros((1, n)), np.cumsum(
            0.5 * (wheel_speed_signal(joints)[1:] + wheel_speed_signal(joints)[:-1]) * np.diff(wheel_time)[:, None], axis=0)])
        notes.append("wheel angles missing: integrated the wheel speeds instead")
    speed = wheel_speed_signal(joints)
    dt_w = float(np.median(np.diff(wheel_time)))
    max_gap = 3.0 * dt_w
    width = float(np.asarray(robot.friction_width))
    geometry = dict(
        wheel_position=np.asarray(robot.wheel_position, float),
        wheel_angle=np.asarray(robot.wheel_angle, float),
        roller_angle=np.asarray(robot.roller_angle, float),
        friction_width=np.asarray(width),
    )
    if pose is not None and len(pose.time) >= 3:
        kin_t, kin_q, kin_mask = _kinematic_blocks(
            np.asarray(pose.time, float), np.asarray(pose.pose, float), wheel_time,
            method.kinematic_window, offset_guess, max_gap)
    else:
        kin_t, kin_q, kin_mask = np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    effort = np.asarray(joints.effort, float)
    has_torque = effort.size and np.mean(np.isfinite(effort)) > 0.5
    if has_torque:
        torque = effort * np.asarray(torque_scale, float)
        build = _impulse_windows if method.dynamic == "impulse" else _savgol_samples
        dyn, dyn_time, psi2 = build(wheel_time, torque, speed, width, method.dynamic_window, max_gap)
    else:
        dyn = dict(dyn_torque=np.zeros((0, n)), dyn_friction=np.zeros((0, n)), dyn_speed=np.zeros((0, n)),
                   dyn_dspeed=np.zeros((0, n)), dyn_second=np.zeros((0, n, n)), dyn_mask=np.zeros(0))
        dyn_time, psi2 = np.zeros(0), np.zeros(0)
    arrays = dict(geometry=geometry, wheel_time=wheel_time, wheel_angle=wheel_angle,
                  kin_time=kin_t, kin_pose=kin_q, kin_mask=kin_mask, kin_out=kin_mask.copy(), **dyn)
    counts = kin_mask.sum(axis=1)
    used = counts > 0
    kin_dof = float(np.sum(counts[used] - 1)) / max(float(np.sum(counts[used])), 1.0)
    return Data(arrays=arrays, kin_block_time=kin_t[:, 0] if len(kin_t) else np.zeros(0),
                dyn_window_time=dyn_time, dyn_psi2=psi2, kin_dof=kin_dof, notes=notes)
