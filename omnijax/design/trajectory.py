"""The designed reference: sums of sines in x, y and φ, faded in from rest, with a steady turn.

    q(t) = c + W(t) Σ_k (a_k sin 2πf_k t + b_k cos 2πf_k t) + s P(t) e_φ,

per axis (x, y in m, φ in rad), on frequencies f_k (Hz) shared by the axes; W is the quintic
fade-in from 0 to 1 over ``ramp`` seconds (W, W', W'' = 0 at t = 0), P = ∫₀ᵗ W a turn at unit
rate faded in with it, s the steady turn rate (rad/s). At t = 0 the robot is at rest at c.
This is the reference the closed-loop simulator of :mod:`omnijax.synthetic` tracks (its
``[drive]`` sines, with amplitude √(a² + b²) and phase atan2(b, a)), so a designed reference
is simulated exactly as designed.

The coefficients are a pytree (:class:`Trajectory`); the frequencies, centre, ramp and length
are static (:class:`Basis`). Rates and accelerations are analytic.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Basis", "Trajectory", "harmonics", "states", "sine_form"]


@dataclasses.dataclass(frozen=True)
class Basis:
    """The static part of a trajectory (hashable).

    Attributes:
        frequencies: (K,) Hz, the sines' frequencies, shared by x, y and φ.
        centre: (3,) [x m, y m, φ rad], the start pose c.
        ramp: s, the fade-in W's length (> 0).
        duration: s, the trajectory's length.
    """

    frequencies: tuple[float, ...]
    centre: tuple[float, float, float]
    ramp: float
    duration: float


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A designed reference (module docstring).

    Attributes:
        sine, cosine: (3, K) the coefficients a, b per axis [m, m, rad].
        spin: () rad/s, the steady turn s.
        basis: the static :class:`Basis`.
    """

    sine: Any
    cosine: Any
    spin: Any
    basis: Basis = dataclasses.field(metadata=dict(static=True))


def harmonics(duration: float, low: float, high: float) -> tuple[float, ...]:
    """The frequencies k / duration (Hz) within [low, high]: whole periods over the trajectory.

    >>> harmonics(10.0, 0.25, 0.6)
    (0.3, 0.4, 0.5, 0.6)
    """
    first, last = math.ceil(low * duration - 1e-9), math.floor(high * duration + 1e-9)
    return tuple(k / duration for k in range(max(first, 1), last + 1))


def _ramp(t, ramp):
    """Quintic fade-in W(t) from 0 to 1 over [0, ramp], and W', W''."""
    u = jnp.clip(t / ramp, 0.0, 1.0)
    w = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
    w1 = 30.0 * u**2 * (1.0 - u) ** 2 / ramp
    w2 = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / ramp**2
    return w, w1, w2


def _turn(t, ramp):
    """P(t) = ∫₀ᵗ W, and P' = W, P'' = W'."""
    u = jnp.clip(t / ramp, 0.0, 1.0)
    inside = ramp * u**4 * (2.5 - 3.0 * u + u**2)
    w, w1, _ = _ramp(t, ramp)
    return inside + jnp.maximum(t - ramp, 0.0), w, w1


def states(trajectory: Trajectory, t):
    """The reference pose, rate and acceleration at times t.

    Arguments:
        trajectory: a :class:`Trajectory`.
        t: (T,) s.

    Returns:
        (q, q̇, q̈), each (T, 3) [m, m, rad] per s⁰, s⁻¹, s⁻².

    >>> traj = Trajectory(jnp.zeros((3, 1)), jnp.zeros((3, 1)), jnp.asarray(1.0), Basis((0.5,), (0.0, 0.0, 0.0), 1.0, 4.0))
    >>> [float(v) for v in states(traj, jnp.array([3.0]))[1][0]]   # the turn at full rate after the ramp
    [0.0, 0.0, 1.0]
    """
    basis = trajectory.basis
    t = jnp.asarray(t)
    omega = 2.0 * jnp.pi * jnp.asarray(basis.frequencies, t.dtype)  # (K,)
    arg = omega * t[:, None]  # (T, K)
    sin, cos = jnp.sin(arg), jnp.cos(arg)
    a, b = trajectory.sine, trajectory.cosine  # (3, K)
    s0 = sin @ a.T + cos @ b.T
    s1 = (cos * omega) @ a.T - (sin * omega) @ b.T
    s2 = -((sin * omega**2) @ a.T + (cos * omega**2) @ b.T)
    w, w1, w2 = (v[:, None] for v in _ramp(t, basis.ramp))
    p0, p1, p2 = (v[:, None] for v in _turn(t, basis.ramp))
    turn = jnp.asarray([0.0, 0.0, 1.0], t.dtype) * trajectory.spin
    centre = jnp.asarray(basis.centre, t.dtype)
    q = centre + w * s0 + turn * p0
    dq = w1 * s0 + w * s1 + turn * p1
    ddq = w2 * s0 + 2.0 * w1 * s1 + w * s2 + turn * p2
    return q, dq, ddq


def sine_form(trajectory: Trajectory) -> dict:
    """The reference as :mod:`omnijax.synthetic` draws its drive: amplitude (3, K), frequency
    (3, K) Hz and phase (3, K) rad of Σ A sin(2πft + ψ) per axis, the centre (3,), the ramp (s) and
    the spin (rad/s); numpy float64 (host)."""
    a, b = np.asarray(trajectory.sine, float), np.asarray(trajectory.cosine, float)
    basis = trajectory.basis
    return {"amp": np.hypot(a, b), "freq": np.tile(np.asarray(basis.frequencies, float), (3, 1)),
            "phase": np.arctan2(b, a), "centre": np.asarray(basis.centre, float),
            "ramp": np.float64(basis.ramp), "spin": np.float64(trajectory.spin)}
