"""Capability sweeps: which layout reaches what under its actuator limits, in one compiled call.

The model is the sweep's (:mod:`omnijax.sweep.core`, the same coefficients): at every sample of
a trajectory, wheel i turns at ω = K ν and needs the motor torque T = L + b ω + C tanh(ω/ε),
with L = G a − J_w K (ω_z × ν) its inertial part, b the viscous friction and C = M g η_i / N
the rolling friction.

**Limits** (:class:`DriveLimits`) are a wheel-speed bound |ω| ≤ ω_max and *torque–speed lines*
|T + c ω| ≤ B on every wheel: a torque limit (c = 0, B = max_torque), a motor current limit
(c = 0, B = η G k_t i_max) and the supply voltage of a DC motor (``omnijax.actuators``: the
voltage R i + k_e G ω with i = T/(η G k_t) gives c = η k_t k_e G²/R, B = η G k_t V/R, the stall
torque; back-EMF acts as viscous friction). :func:`drive_limits` builds them from
:class:`~omnijax.sweep.core.Limits` and an :class:`~omnijax.actuators.Actuator`.

**Speed scale** (:func:`capability`). Time-stretching a trajectory, q_s(t) = q(s t), keeps every
pose and multiplies the rates by s and the accelerations by s², so on the same samples::

    ω(s) = s ω,    T(s) = s² L + s b ω + C tanh(s ω / ε)    (ω, L at s = 1).

The trajectory's largest feasible scale s* is the first s at which a limit is reached as s grows
from 0, so every scale in [0, s*] is feasible (s* < 1: the trajectory as given misses a limit).
The wheel speed gives s ≤ ω_max / max|ω| exactly. For a line, with σ = sgn ω, each sample and
wheel has u(s) = σ (T(s) + c ω s) = ℓ s² + v s + C tanh(w s), ℓ = σ L, v = (b + c)|ω|,
w = |ω|/ε, and its first crossing is the first s with |u(s)| ≥ B:

- ℓ ≥ 0: u' > 0, u rises from 0 and crosses B once;
- ℓ < 0: u is concave with u(0) = 0, so it rises to a peak at s_m and then falls to −∞: it
  either reaches B before s_m, or it falls through −B (after s_m). Where friction alone
  exceeds B at low scales and braking takes it back (u ≥ B on [s₁, s₁'], |u| < B again
  until s₂), the first crossing is s₁: the scales in (s₁', s₂) are feasible but not reached
  without passing an infeasible one.

So a sample has crossed at s iff |u(s)| ≥ B, or s ≥ s_m and u(s_m) ≥ B. That test is monotone
in s, and so is its "any" over the samples and wheels of a trajectory: s* is found by one
bisection per trajectory and limit on it (:data:`BISECTION_MARGIN` steps beyond the dtype's
mantissa bits, geometric while the bracket spans more than a factor 2), between the closed-form
bounds min_k low_k ≤ s* ≤ min_k high_k, with (a = |ℓ|)

- low: the root of a s² + (v + C w) s = B and of a s² + v s = B − C (|tanh x| ≤ min(x, 1));
- high (ℓ ≥ 0): the root of ℓ s² + v s = B, and atanh(B/C)/w where C > B (u ≥ either part);
- high (ℓ < 0): the larger root of ℓ s² + v s + C = −B (u ≤ that, so it is below −B there).

s_m (ℓ < 0) is found per sample by the same bisection on u' = 0, between
max(v/(2a), 2(v + Cw)/(2a + √(4a² + 4Cw³(v + Cw)))) (sech² x ≥ 1 − x²) and (v + Cw)/(2a)
(sech² ≤ 1), to half the mantissa bits (u is flat at its peak: that puts u(s_m) within rounding
of the peak value). An error in s_m matters only where the peak touches B to within it. Every
step is branch-free elementwise work reduced over the samples, for every robot × trajectory pair
in one jitted, vmapped call; without rolling friction (C = 0) the bounds meet and the bisection
has nothing left to do.

**Acceleration scale**: the largest factor s_a on the accelerations a = R(φ)ᵀq̈ at the
trajectory's own speeds: T = s_a G a + h (h: the rest, + c ω for a line), linear in s_a, so
per sample s_a ≤ (B − sgn(g) h)/|g| with g = G a; 0 where the speeds alone exceed a line or
the wheel-speed bound. (A headroom measure: such a trajectory is not time-consistent.)

**Envelopes** (:func:`envelopes`), per direction of travel θ in the body frame
(ν = v (cos θ, sin θ, 0), so ω_z × ν = 0): the top speed (the first v where a wheel reaches
ω_max or a line at constant speed: the crossing above with ℓ = 0), the top yaw rate, the
acceleration along θ from rest (min_i B / |g_i|) and, on a grid of speeds up to the top speed,
the acceleration and the braking deceleration along θ (closed forms, as the acceleration scale):
the robot's torque–speed envelope through its motors. A frictionless robot's top speed along θ
is ω_max / max_i |K_i · (cos θ, sin θ, 0)|; a voltage line's alone, with b = 0, is the motor's
no-load speed V/(k_e G) over the same row.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from omnijax import sharding
from omnijax.actuators import Actuator
from omnijax.errors import InputError
from omnijax.robot import Robot
from omnijax.sweep.core import CPU_COMPILER_OPTIONS, Limits, checked_dtype, host_robots, trajectory_features, wheel_coefficients
from omnijax.sweep.trajectories import Trajectories

__all__ = [
    "CAPABILITY_METRICS",
    "ENVELOPE_METRICS",
    "BISECTION_MARGIN",
    "DriveLimits",
    "drive_limits",
    "first_crossing",
    "pair_capability",
    "CapabilityResult",
    "capability",
    "Envelope",
    "envelopes",
]

# name -> (unit, "min" if smaller is better else "max", description); per robot
CAPABILITY_METRICS: dict[str, tuple[str, str, str]] = {
    "speed_scale": ("1", "max", "min over trajectories of the largest time-scale s within the limits "
                    "(rates × s, accelerations × s²)"),
    "speed_scale_median": ("1", "max", "median over trajectories of that largest time-scale"),
    "top_speed": ("m/s", "max", "median over trajectories of s × the trajectory's peak planar speed"),
    "accel_scale": ("1", "max", "min over trajectories of the largest factor on the accelerations at "
                    "the trajectory's own speeds"),
}
ENVELOPE_METRICS: dict[str, tuple[str, str, str]] = {
    "speed_all_directions": ("m/s", "max", "the top speed in the worst direction of travel"),
    "speed_best_direction": ("m/s", "max", "the top speed in the best direction of travel"),
    "yaw_rate": ("rad/s", "max", "the top yaw rate turning on the spot"),
    "accel_all_directions": ("m/s²", "max", "the acceleration from rest in the worst direction"),
    "yaw_accel": ("rad/s²", "max", "the yaw acceleration from rest"),
}
# Bisection steps beyond the mantissa bits: the geometric steps that shrink a bracket spanning
# a factor R to a factor 2 take log2(log2 R), 10 for any R a float64 can hold (2^1024).
BISECTION_MARGIN = 12
SPEED_LIMIT = "wheel_speed"
ROOM_ULPS = 16  # envelopes: how far past a line (in ulps of B) a wheel at the top speed may sit
DEFAULT_MEMORY_BUDGET = 256 * 2**20  # bytes of per-sample arrays per robot chunk
# Per-sample arrays a chunk holds per (robot, trajectory, wheel, sample): ℓ and |ω|, and per
# line the peak s_m, whether it reaches B, and the bounds' temporaries.
_ARRAYS_PER_SAMPLE = 2
_ARRAYS_PER_LINE = 6


# ----------------------------------------------------------------------------- limits


@dataclasses.dataclass(frozen=True)
class DriveLimits:
    """What every wheel must keep to: |ω| ≤ max_wheel_speed and |T + c_j ω| ≤ B_j for each line j.

    Attributes:
        max_wheel_speed: rad/s (``inf``: none).
        names: (L,) the lines' names ("torque", "current", "voltage").
        damping: (L,) c_j, N·m·s/rad (0 for torque and current limits, the back-EMF for voltage).
        bound: (L,) B_j, N·m at the wheel.
    """

    max_wheel_speed: float = math.inf
    names: tuple[str, ...] = ()
    damping: tuple[float, ...] = ()
    bound: tuple[float, ...] = ()

    def __post_init__(self):
        if not (len(self.names) == len(self.damping) == len(self.bound)):
            raise InputError(f"limits: expected as many names, dampings and bounds, got "
                             f"{len(self.names)}, {len(self.damping)}, {len(self.bound)}")
        if not (self.max_wheel_speed > 0):
            raise InputError(f"limits.max_wheel_speed: expected a number > 0, got {self.max_wheel_speed!r}")
        for name, c, b in zip(self.names, self.damping, self.bound):
            if not (math.isfinite(c) and c >= 0):
                raise InputError(f"limits.{name}: expected a damping >= 0 N·m·s/rad, got {c!r}")
            if not (math.isfinite(b) and b > 0):
                raise InputError(f"limits.{name}: expected a finite bound > 0 N·m, got {b!r}")

    @property
    def limit_names(self) -> tuple[str, ...]:
        """Every limit, the wheel speed first: the index space of :attr:`CapabilityResult.binding`."""
        return (SPEED_LIMIT, *self.names)

    def to_dict(self) -> dict:
        """JSON-serialisable (``inf`` as None)."""
        speed = None if math.isinf(self.max_wheel_speed) else self.max_wheel_speed
        return {"max_wheel_speed": speed,
                "lines": [{"name": n, "damping": c, "bound": b}
                          for n, c, b in zip(self.names, self.damping, self.bound)]}


def _one_motor(actuator: Actuator, name: str) -> float:
    values = np.asarray(getattr(actuator, name), dtype=float).reshape(-1)
    if np.ptp(values) > 0:
        raise InputError(f"actuator.{name}: expected one motor for every wheel (the same value on each), "
                         f"got {values.tolist()}")
    return float(values[0])


def drive_limits(limits: Limits | None = None, actuator: Actuator | None = None, *,
                 max_current: float | None = None, max_voltage: float | None = None) -> DriveLimits:
    """The torque–speed lines of ``limits`` and a DC motor (module docstring), checked.

    Args:
        limits: wheel speed [rad/s] and torque [N·m] limits (default: none).
        actuator: the wheels' motor and gearbox, one motor type on every wheel; needed for
            ``max_current`` (kinds "current", "voltage", "duty") and for a voltage limit (kinds
            "voltage", "duty": k_t, R, k_e). A "duty" actuator's supply voltage is a voltage limit.
        max_current: A, motor current limit.
        max_voltage: V at the motor (the supply); with a "duty" actuator the smaller of it and
            its supply voltage counts.

    Raises:
        InputError: naming the argument, the expected and the actual.
    """
    limits = Limits() if limits is None else limits
    names, damping, bound = [], [], []
    if math.isfinite(limits.max_torque):
        names.append("torque"), damping.append(0.0), bound.append(float(limits.max_torque))
    for key, value in (("max_current", max_current), ("max_voltage", max_voltage)):
        if value is not None and not (isinstance(value, (int, float)) and value > 0 and not math.isnan(value)):
            raise InputError(f"limits.{key}: expected a number > 0, got {value!r}")
    if actuator is None:
        for key, value in (("max_current", max_current), ("max_voltage", max_voltage)):
            if value is not None:
                raise InputError(f"limits.{key}: needs a motor model (an actuator with a torque constant), got none")
        return DriveLimits(float(limits.max_wheel_speed), tuple(names), tuple(damping), tuple(bound))
    if not isinstance(actuator, Actuator):
        raise InputError(f"actuator: expected an omnijax.actuators.Actuator, got {type(actuator).__name__}")
    if actuator.kind == "torque" and max_current is not None:
        raise InputError("limits.max_current: needs an actuator of kind 'current', 'voltage' or 'duty' "
                         "(a torque constant), got kind 'torque'")
    if actuator.kind in ("torque", "current") and max_voltage is not None:
        raise InputError(f"limits.max_voltage: needs an actuator of kind 'voltage' or 'duty' (resistance and "
                         f"back-EMF), got kind {actuator.kind!r}")
    if actuator.kind == "torque":
        return DriveLimits(float(limits.max_wheel_speed), tuple(names), tuple(damping), tuple(bound))
    gain = (_one_motor(actuator, "efficiency") * _one_motor(actuator, "gear_ratio")
            * _one_motor(actuator, "torque_constant"))  # N·m at the wheel per A
    if max_current is not None and math.isfinite(max_current):
        names.append("current"), damping.append(0.0), bound.append(gain * float(max_current))
    if actuator.kind in ("voltage", "duty"):
        supply = [] if max_voltage is None else [float(max_voltage)]
        if actuator.kind == "duty":  # |duty| <= 1
            supply.append(float(np.asarray(actuator.supply_voltage)))
        if supply and math.isfinite(min(supply)):
            resistance = _one_motor(actuator, "resistance")
            back_emf = _one_motor(actuator, "back_emf") * _one_motor(actuator, "gear_ratio")  # V per wheel rad/s
            names.append("voltage"), damping.append(gain * back_emf / resistance)
            bound.append(gain * min(supply) / resistance)
    return DriveLimits(float(limits.max_wheel_speed), tuple(names), tuple(damping), tuple(bound))


# ----------------------------------------------------------------------------- the root


def _root(a, b, c):
    """The root s ≥ 0 of a s² + b s = c for a, b, c ≥ 0 (0 where c = 0, inf where a = b = 0 < c).

    Written 2c / (b + √(b² + 4ac)): no cancellation for b ≥ 0, and a = 0 gives c / b.
    """
    denominator = b + jnp.sqrt(b * b + 4.0 * a * c)
    safe = jnp.where(denominator > 0, denominator, 1.0)
    return jnp.where(c <= 0, 0.0, jnp.where(denominator > 0, 2.0 * c / safe, jnp.inf))


def _terms(inertial, omega, rolling, damping, bound, inverse_width):
    """(ℓ, v, w, C, B) of the crossing u(s) = ℓ s² + v s + C tanh(w s) against B (module docstring)."""
    # At ω = 0 the sign is free: take the one that makes ℓ ≥ 0 (u = |L| s², the rising kind).
    sign = jnp.where(omega != 0, jnp.sign(omega), jnp.where(inertial < 0, -1.0, 1.0))
    speed = jnp.abs(omega)
    return sign * inertial, damping * speed, speed * inverse_width, rolling, bound


def _u(terms, s):
    ell, v, w, c, _ = terms
    return ell * s * s + v * s + c * jnp.tanh(w * s)


def _bounds(terms):
    """Closed-form (low, high) with low ≤ the first crossing ≤ high, elementwise (inf, inf: never)."""
    ell, v, w, c, b = terms
    a = jnp.abs(ell)
    low = jnp.maximum(_root(a, v + c * w, b), _root(a, v, jnp.maximum(b - c, 0.0)))
    rising = ell >= 0
    strong = (c > b) & (w > 0)
    by_rolling = jnp.where(strong, jnp.arctanh(jnp.where(strong, b / jnp.where(c > 0, c, 1.0), 0.0))
                           / jnp.where(w > 0, w, 1.0), jnp.inf)
    high_rise = jnp.minimum(_root(jnp.where(rising, ell, 0.0), v, b), by_rolling)
    fall_a = jnp.where(rising, 1.0, a)
    high_fall = (v + jnp.sqrt(v * v + 4.0 * fall_a * (b + c))) / (2.0 * fall_a)
    return low, jnp.where(rising, high_rise, high_fall)


def _steps(dtype, steps):
    return int(jnp.finfo(dtype).nmant) + BISECTION_MARGIN if steps is None else int(steps)


def _bisect(crossed, low, high, steps):
    """The boundary in [low, high] of a monotone predicate (False below, True above): ``steps``
    bisections, at the geometric mean while high > 2 low > 0 (a wide bracket closes in
    log-log steps), else at the midpoint. Elementwise, branch-free; returns the upper end."""

    def body(_, state):
        low, high = state
        wide = (low > 0) & (high > 2.0 * low)
        middle = jnp.where(wide, jnp.sqrt(low) * jnp.sqrt(high), 0.5 * (low + high))
        above = crossed(middle)
        return jnp.where(above, low, middle), jnp.where(above, middle, high)

    return jax.lax.fori_loop(0, steps, body, (low, high))[1]


def _peak(terms, steps):
    """(s_m, u(s_m) ≥ B): u's peak for ℓ < 0 (inf, False where ℓ ≥ 0: u only rises)."""
    ell, v, w, c, b = terms
    falling = ell < 0
    a = jnp.where(falling, -ell, 1.0)
    cw = c * w
    high = (v + cw) / (2.0 * a)
    low = jnp.maximum(v / (2.0 * a), 2.0 * (v + cw) / (2.0 * a + jnp.sqrt(4.0 * a * a + 4.0 * cw * w * w * (v + cw))))
    low = jnp.minimum(low, high)

    def past_peak(s):  # u' ≤ 0
        tanh = jnp.tanh(w * s)
        return 2.0 * ell * s + v + cw * (1.0 - tanh * tanh) <= 0

    # The witness u(s_m) ≥ B is flat in s_m (u' = 0 there): s_m to half the mantissa bits puts
    # u(s_m) within rounding of the peak, so half the steps suffice.
    peak = _bisect(past_peak, low, high, steps // 2 + BISECTION_MARGIN // 2)
    reaches = falling & (_u(terms, peak) >= b)
    return jnp.where(falling, peak, jnp.inf), reaches


def _first_scale(terms, axes: tuple[int, ...], steps, rising: bool = False):
    """The first crossing, reduced (min) over ``axes`` of the broadcast terms: bisection on
    "some element has crossed" (module docstring). ``rising``: every ℓ is known to be ≥ 0
    (no peaks to find)."""
    terms = jnp.broadcast_arrays(*terms)
    low, high = _bounds(terms)
    if rising:
        peak, reaches = jnp.full_like(low, jnp.inf), jnp.zeros(low.shape, bool)
    else:
        peak, reaches = _peak(terms, steps)
    low = jnp.min(low, axis=axes) if axes else low
    high = jnp.min(high, axis=axes) if axes else high
    never = jnp.isinf(high)  # no element ever crosses (every high is a true upper bound)
    high_f = jnp.where(never, 1.0, high)
    low_f = jnp.minimum(jnp.where(never, 1.0, low), high_f)
    b = terms[4]

    def crossed(s):
        s = jnp.expand_dims(s, axes) if axes else s
        hit = (jnp.abs(_u(terms, s)) >= b) | (reaches & (s >= peak))
        return jnp.any(hit, axis=axes) if axes else hit

    return jnp.where(never, jnp.inf, _bisect(crossed, low_f, high_f, steps))


def first_crossing(inertial, omega, rolling, damping, bound, inverse_width, steps: int | None = None):
    """The first scale s ≥ 0 at which |s² L + s c ω + C tanh(s ω/ε)| reaches B (inf: never).

    Elementwise (all arguments broadcast); the bisection of the module docstring on each
    element alone. Returns the bisection's upper end: at most a few ulps past the root.

    Args:
        inertial: L, N·m at s = 1 (the s²-part of the torque).
        omega: ω, rad/s at s = 1.
        rolling: C ≥ 0, N·m (the smooth-sign part).
        damping: c ≥ 0, N·m·s/rad (viscous friction plus a line's back-EMF).
        bound: B > 0, N·m.
        inverse_width: 1/ε, s/rad.
        steps: bisections (default: the dtype's mantissa bits + :data:`BISECTION_MARGIN`).

    >>> import jax.numpy as jnp
    >>> float(first_crossing(jnp.array(2.0), jnp.array(0.0), 0.0, 0.0, 8.0, 20.0))  # 2 s² = 8
    2.0
    """
    arrays = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (inertial, omega, rolling, damping, bound, inverse_width)))
    return _first_crossing_jit(*arrays, steps=_steps(arrays[0].dtype, steps))


@functools.partial(jax.jit, static_argnames="steps")
def _first_crossing_jit(inertial, omega, rolling, damping, bound, inverse_width, steps):
    return _first_scale(_terms(inertial, omega, rolling, damping, bound, inverse_width), (), steps)


# ----------------------------------------------------------------------------- the kernel


def _wheel_rows(coefficients, features):
    """ω (N, T), L (N, T) and the acceleration part G a (N, T) of one robot on one trajectory."""
    k, g = coefficients["speed"], coefficients["torque"]
    omega = k[:, 0:1] * features[0] + k[:, 1:2] * features[1] + k[:, 2:3] * features[2]
    accel = g[:, 0:1] * features[3] + g[:, 1:2] * features[4] + g[:, 2:3] * features[5]
    coriolis = g[:, 3:4] * features[6] + g[:, 4:5] * features[7]
    return omega, accel + coriolis, accel


def pair_capability(coefficients, features, max_speed, damping, bound, steps: int | None = None):
    """One robot on one trajectory: per-limit speed scales (1 + L,), per-line acceleration scales
    (L,) and the trajectory's peak planar speed () m/s.

    Args:
        coefficients: of one robot (:func:`~omnijax.sweep.core.wheel_coefficients`).
        features: (9, T) of one trajectory (:func:`~omnijax.sweep.core.trajectory_features`).
        max_speed: () rad/s; damping, bound: (L,) the lines (:class:`DriveLimits`).
        steps: bisections (default: mantissa bits + :data:`BISECTION_MARGIN`).
    """
    omega, inertial, accel = _wheel_rows(coefficients, features)
    rolling = coefficients["rolling"][:, None]
    viscous = coefficients["viscous"][:, None]
    inverse_width = coefficients["inverse_width"]
    peak_omega = jnp.max(jnp.abs(omega))
    by_speed = jnp.where(peak_omega > 0, max_speed / jnp.where(peak_omega > 0, peak_omega, 1.0), jnp.inf)
    line_c = damping[:, None, None]
    line_b = bound[:, None, None]
    terms = _terms(inertial, omega, rolling, viscous + line_c, line_b, inverse_width)  # (L, N, T)
    line_scales = _first_scale(terms, (1, 2), _steps(omega.dtype, steps))
    # Acceleration scale: |s g + h| ≤ B, h the torque at the trajectory's speeds without G a.
    rest = inertial - accel + rolling * jnp.tanh(omega * inverse_width) + (viscous + line_c) * omega
    magnitude = jnp.abs(accel)
    per_sample = jnp.where(jnp.abs(rest) > line_b, 0.0,
                           jnp.where(magnitude > 0, (line_b - jnp.sign(accel) * rest)
                                     / jnp.where(magnitude > 0, magnitude, 1.0), jnp.inf))
    accel_scales = jnp.min(per_sample, axis=(1, 2), initial=jnp.inf)
    accel_scales = jnp.where(peak_omega > max_speed, 0.0, accel_scales)
    planar = jnp.sqrt(features[0] ** 2 + features[1] ** 2)
    return jnp.concatenate([by_speed[None], line_scales]), accel_scales, jnp.max(planar)


def _capability_chunk(robot, mask, pose, rate, accel, dt, max_speed, damping, bound):
    features = trajectory_features(Trajectories(pose, rate, accel, dt))
    coefficients = jax.vmap(wheel_coefficients)(robot, mask)
    per_trajectory = jax.vmap(lambda c, f: pair_capability(c, f, max_speed, damping, bound), (None, 0))
    return jax.vmap(lambda c: per_trajectory(c, features))(coefficients)


# On CPU with the sweep's compiler options (omnijax.sweep.core.CPU_COMPILER_OPTIONS): XLA:CPU's
# classic emitters compile this kernel in 1.6 s of CPU time against 2.4 s for the default ones
# (4 robots × 32 trajectories × 1001 samples, float32), and run it as fast.
_CAPABILITY_KERNELS = {False: jax.jit(_capability_chunk),
                       True: jax.jit(_capability_chunk, compiler_options=CPU_COMPILER_OPTIONS)}


def _run_capability(platform, args):
    """The chunk kernel, with the CPU options where the devices are CPUs and this jaxlib takes them."""
    global _CPU_OPTIONS_REJECTED
    cpu = platform == "cpu" and not _CPU_OPTIONS_REJECTED
    try:
        return _CAPABILITY_KERNELS[cpu](*args)
    except jax.errors.JaxRuntimeError as error:
        if not cpu or "compile option" not in str(error):
            raise
        _CPU_OPTIONS_REJECTED = True
        return _CAPABILITY_KERNELS[False](*args)


_CPU_OPTIONS_REJECTED = False


# ----------------------------------------------------------------------------- the driver


def _limits(limits) -> DriveLimits:
    if limits is None:
        return DriveLimits()
    if isinstance(limits, Limits):
        return drive_limits(limits)
    if not isinstance(limits, DriveLimits):
        raise InputError(f"limits: expected a DriveLimits or a Limits, got {type(limits).__name__}")
    return limits


@dataclasses.dataclass(frozen=True)
class CapabilityResult:
    """Largest feasible scales of every robot × trajectory pair (numpy, robot order as given).

    Attributes:
        limit_scales: (R, n, 1 + L) the speed scale each limit alone allows, in the order of
            ``limit_names`` (the wheel speed first).
        speed_scale: (R, n) s*, the minimum over the limits.
        binding: (R, n) int, the index in ``limit_names`` of the limit that sets s* (−1: no
            limit is ever reached, s* = inf: a trajectory at rest, or no limits).
        accel_scale: (R, n) the largest factor on the accelerations at the trajectory's speeds.
        top_speed: (R, n) m/s, s* × the trajectory's peak planar speed (0 for a trajectory
            that does not translate).
        peak_speed: (n,) m/s, each trajectory's peak planar speed as given.
        limit_names: ("wheel_speed", *the lines' names).
        limits: the :class:`DriveLimits` checked.
        metrics: name -> (R,), the per-robot summaries of :data:`CAPABILITY_METRICS`.
        seconds: wall time (compilation included); devices: the mesh size.
    """

    limit_scales: np.ndarray
    speed_scale: np.ndarray
    binding: np.ndarray
    accel_scale: np.ndarray
    top_speed: np.ndarray
    peak_speed: np.ndarray
    limit_names: tuple[str, ...]
    limits: DriveLimits
    metrics: dict[str, np.ndarray]
    seconds: float
    devices: int

    @property
    def n_robots(self) -> int:
        """R."""
        return int(self.speed_scale.shape[0])

    def binding_counts(self) -> list[dict[str, int]]:
        """Per robot: how many trajectories each limit binds."""
        return [{name: int(np.sum(row == index)) for index, name in enumerate(self.limit_names)}
                for row in self.binding]

    def best(self, metric: str = "speed_scale", top: int = 10) -> np.ndarray:
        """Indices of the ``top`` best robots by a :data:`CAPABILITY_METRICS` metric (ties: lower index)."""
        if metric not in CAPABILITY_METRICS:
            raise InputError(f"metric: expected one of {sorted(CAPABILITY_METRICS)}, got {metric!r}")
        values = np.asarray(self.metrics[metric], dtype=float)
        key = values if CAPABILITY_METRICS[metric][1] == "min" else -values
        return np.argsort(key, kind="stable")[: int(top)]


def _summaries(speed_scale, accel_scale, top_speed) -> dict[str, np.ndarray]:
    return {
        "speed_scale": np.min(speed_scale, axis=1),
        "speed_scale_median": np.median(speed_scale, axis=1),
        "top_speed": np.median(top_speed, axis=1),
        "accel_scale": np.min(accel_scale, axis=1),
    }


def capability(
    robots: Robot | Sequence[Robot],
    trajectories: Trajectories,
    *,
    limits: DriveLimits | Limits | None = None,
    mask=None,
    dtype=None,
    mesh=None,
    chunk_robots: int | None = None,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
) -> CapabilityResult:
    """The largest feasible speed and acceleration scales of every robot on every trajectory.

    One jitted call per chunk of robots (all of them unless ``chunk_robots`` or the default
    memory budget splits them), the robot axis sharded over the mesh as in
    :func:`~omnijax.sweep.core.evaluate`.

    Args:
        robots: a stacked Robot (leaves with a leading axis R) or a list of robots of any
            wheel counts (padded with :func:`~omnijax.sweep.core.pad_robots`).
        trajectories: n trajectories of T samples.
        limits: :class:`DriveLimits` (or a :class:`~omnijax.sweep.core.Limits`; default none).
        mask: (R, N) bool for a stacked padded robot.
        dtype: float32 (default) or float64 (needs ``jax.enable_x64``).
        mesh: a 1-D device mesh for the robot axis (default: every device).
        chunk_robots: robots per call (default: from ``memory_budget``), rounded up to a
            multiple of the mesh size.
        memory_budget: bytes of per-sample arrays per call (ℓ, |ω| and per line the peaks).

    Returns:
        a :class:`CapabilityResult`.

    >>> from omnijax import omni
    >>> from omnijax.sweep import Limits, from_generator
    >>> import jax.numpy as jnp
    >>> line = from_generator(lambda p, t: jnp.stack([0.5 * p * t**2, 0 * t, 0 * t]), jnp.array([1.0]), 2.0, 0.01)
    >>> result = capability([omni(4, 0.05, 0.2, 10.0)], line, limits=Limits(max_wheel_speed=40.0))
    >>> round(float(result.speed_scale[0, 0]), 4)  # 40 rad/s / (2 m/s / 0.05 m): wheels 1, 3 roll along x
    1.0
    """
    start = time.perf_counter()
    dtype = checked_dtype(dtype)
    limits = _limits(limits)
    if not isinstance(trajectories, Trajectories):
        raise InputError(f"trajectories: expected a Trajectories, got {type(trajectories).__name__}")
    if chunk_robots is not None and not (isinstance(chunk_robots, int) and chunk_robots >= 1):
        raise InputError(f"chunk_robots: expected an integer >= 1, got {chunk_robots!r}")
    host, mask = host_robots(robots, mask, dtype)
    n_robots = mask.shape[0]
    mesh = sharding.batch_mesh() if mesh is None else mesh
    devices = sharding.mesh_size(mesh)
    platform = mesh.devices.flat[0].platform
    arrays = [np.asarray(getattr(trajectories, name), dtype) for name in ("pose", "rate", "accel")]
    shared = sharding.replicate((*arrays, np.asarray(trajectories.dt, dtype), np.asarray(limits.max_wheel_speed, dtype),
                                 np.asarray(limits.damping, dtype).reshape(-1), np.asarray(limits.bound, dtype).reshape(-1)),
                                mesh)
    per_robot = (trajectories.count * trajectories.samples * mask.shape[1] * np.dtype(dtype).itemsize
                 * (_ARRAYS_PER_SAMPLE + _ARRAYS_PER_LINE * max(len(limits.bound), 1)))
    size = chunk_robots or max(1, int(memory_budget) // per_robot)
    size = -(-int(size) // devices) * devices
    pieces = []
    for piece in sharding.chunk_slices(n_robots, size):
        chunk, count = sharding.pad_to_multiple(({k: v[piece] for k, v in host.items()}, mask[piece]), devices)
        fields, chunk_mask = sharding.shard_batch(chunk, mesh)
        out = sharding.gather(_run_capability(platform, (Robot(**fields), chunk_mask, *shared)))
        pieces.append(jax.tree.map(lambda x: x[:count], out))
    limit_scales = np.concatenate([p[0] for p in pieces]).astype(float)
    accel_lines = np.concatenate([p[1] for p in pieces]).astype(float)
    peak = np.asarray(pieces[0][2][0], dtype=float)
    speed_scale = np.min(limit_scales, axis=2)
    accel_scale = np.min(accel_lines, axis=2, initial=np.inf)
    moving = peak[None, :] > 0
    top_speed = np.where(moving, speed_scale * np.where(moving, peak[None, :], 1.0), 0.0)
    binding = np.where(np.isinf(speed_scale), -1, np.argmin(limit_scales, axis=2))
    return CapabilityResult(
        limit_scales=limit_scales,
        speed_scale=speed_scale,
        binding=binding,
        accel_scale=accel_scale,
        top_speed=top_speed,
        peak_speed=peak,
        limit_names=limits.limit_names,
        limits=limits,
        metrics=_summaries(speed_scale, accel_scale, top_speed),
        seconds=time.perf_counter() - start,
        devices=devices,
    )


# ----------------------------------------------------------------------------- envelopes


def _robot_envelope(coefficients, directions, fractions, max_speed, damping, bound):
    """One robot's envelope: top speed (D,), yaw rate (), accel from rest (D,), yaw accel (),
    speeds (D, S), accel and braking (D, S)."""
    k, g = coefficients["speed"], coefficients["torque"]
    rolling = coefficients["rolling"][:, None]
    viscous = coefficients["viscous"][:, None]
    inverse_width = coefficients["inverse_width"]
    cos, sin = jnp.cos(directions), jnp.sin(directions)
    per_speed = k[:, 0:1] * cos + k[:, 1:2] * sin  # (N, D): ω per m/s along θ
    per_accel = g[:, 0:1] * cos + g[:, 1:2] * sin  # (N, D): T per m/s² along θ
    line_c = damping[:, None, None]
    line_b = bound[:, None, None]

    # The first v at which a wheel reaches ω_max or a line at constant speed (ℓ = 0: u rises),
    # along every θ and turning on the spot (the last column) in one search.
    rates = jnp.concatenate([per_speed, k[:, 2:3]], axis=1)  # (N, D + 1)
    peak = jnp.max(jnp.abs(rates), axis=0)
    tops = jnp.where(peak > 0, max_speed / jnp.where(peak > 0, peak, 1.0), jnp.inf)
    if bound.shape[0]:
        terms = _terms(jnp.zeros_like(rates), rates, rolling, viscous + line_c, line_b, inverse_width)
        tops = jnp.minimum(tops, _first_scale(terms, (0, 1), _steps(rates.dtype, None), rising=True))
    speed, yaw_rate = tops[:-1], tops[-1]
    size = jnp.abs(per_accel)
    safe = jnp.where(size > 0, size, 1.0)
    from_rest = jnp.min(jnp.where(size > 0, line_b / safe, jnp.inf), axis=(0, 1), initial=jnp.inf)
    yaw_size = jnp.abs(g[:, 2])
    yaw_accel = jnp.min(jnp.where(yaw_size > 0, bound[:, None] / jnp.where(yaw_size > 0, yaw_size, 1.0), jnp.inf),
                        initial=jnp.inf)
    speeds = jnp.where(jnp.isfinite(speed), speed, jnp.nan)[:, None] * fractions  # (D, S)
    omega = per_speed[:, :, None] * speeds  # (N, D, S)
    rest = rolling[..., None] * jnp.tanh(omega * inverse_width) + (viscous[..., None] + line_c[..., None]) * omega
    sign = jnp.sign(per_accel)[:, :, None]
    # The grid's last point is the top speed, the bisection's upper end: its binding wheel sits
    # on the line to rounding, so a few ulps over it still count as on it (acceleration 0 there).
    room = line_b[..., None] * (1.0 + ROOM_ULPS * jnp.finfo(rest.dtype).eps) - jnp.abs(rest)
    size = size[:, :, None]
    safe = safe[:, :, None]
    # Lines are (L, 1, 1, 1) against (N, D, S): speeding up needs B − sgn(g) h, braking B + sgn(g) h.
    up = jnp.where(room < 0, 0.0, jnp.where(size > 0, jnp.maximum(line_b[..., None] - sign * rest, 0.0) / safe, jnp.inf))
    down = jnp.where(room < 0, 0.0, jnp.where(size > 0, jnp.maximum(line_b[..., None] + sign * rest, 0.0) / safe,
                                              jnp.inf))
    accel = jnp.min(up, axis=(0, 1), initial=jnp.inf)
    brake = jnp.min(down, axis=(0, 1), initial=jnp.inf)
    return speed, yaw_rate, from_rest, yaw_accel, speeds, accel, brake


_ENVELOPE_KERNEL = jax.jit(
    lambda robot, mask, directions, fractions, max_speed, damping, bound: jax.vmap(
        lambda r, m: _robot_envelope(wheel_coefficients(r, m), directions, fractions, max_speed, damping, bound)
    )(robot, mask)
)


@dataclasses.dataclass(frozen=True)
class Envelope:
    """Per direction of travel θ (body frame), what each robot reaches (numpy, robot order as given).

    Attributes:
        directions: (D,) rad, θ of the body-frame velocity (cos θ, sin θ) (0: along X_l).
        speed: (R, D) m/s, the top speed along θ at constant speed (no yaw).
        yaw_rate: (R,) rad/s, the top yaw rate on the spot.
        accel: (R, D) m/s², the acceleration along θ from rest.
        yaw_accel: (R,) rad/s², the yaw acceleration from rest.
        fractions: (S,) the speed grid as fractions of the top speed along each θ.
        speeds: (R, D, S) m/s, the grid (NaN where the top speed is unbounded).
        accel_at: (R, D, S) m/s², the acceleration along θ at each speed of the grid.
        brake_at: (R, D, S) m/s², the deceleration (braking) along θ at each speed.
        limits: the :class:`DriveLimits`.
        metrics: name -> (R,), the summaries of :data:`ENVELOPE_METRICS`.
        seconds: wall time (compilation included).
    """

    directions: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    accel: np.ndarray
    yaw_accel: np.ndarray
    fractions: np.ndarray
    speeds: np.ndarray
    accel_at: np.ndarray
    brake_at: np.ndarray
    limits: DriveLimits
    metrics: dict[str, np.ndarray]
    seconds: float = 0.0


def envelopes(
    robots: Robot | Sequence[Robot],
    *,
    limits: DriveLimits | Limits | None = None,
    directions: int = 72,
    speeds: int = 9,
    mask=None,
    dtype=None,
) -> Envelope:
    """The reachable twist and acceleration envelopes of every robot, per direction of travel.

    Args:
        robots: a stacked Robot or a list of robots (padded).
        limits: :class:`DriveLimits` or :class:`~omnijax.sweep.core.Limits`.
        directions: D directions θ = 2π j / D, j = 0 … D−1.
        speeds: S points of the speed grid, fractions 0 … 1 of the top speed along θ.
        mask: (R, N) bool for a stacked padded robot.
        dtype: float32 (default) or float64.

    >>> from omnijax import omni
    >>> from omnijax.sweep import Limits
    >>> env = envelopes([omni(4, 0.05, 0.2, 10.0)], limits=Limits(max_wheel_speed=40.0, max_torque=1.0), directions=4)
    >>> [round(float(v), 3) for v in env.speed[0]]  # 40 rad/s × 0.05 m: along x and y two wheels roll fully
    [2.0, 2.0, 2.0, 2.0]
    """
    start = time.perf_counter()
    dtype = checked_dtype(dtype)
    limits = _limits(limits)
    for name, value, least in (("directions", directions, 1), ("speeds", speeds, 2)):
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
            raise InputError(f"{name}: expected an integer >= {least}, got {value!r}")
    host, mask = host_robots(robots, mask, dtype)
    theta = 2.0 * np.pi * np.arange(directions) / directions
    fractions = np.linspace(0.0, 1.0, speeds)
    out = _ENVELOPE_KERNEL(Robot(**host), mask, theta.astype(dtype), fractions.astype(dtype),
                           np.asarray(limits.max_wheel_speed, dtype), np.asarray(limits.damping, dtype).reshape(-1),
                           np.asarray(limits.bound, dtype).reshape(-1))
    speed, yaw_rate, accel, yaw_accel, grid, accel_at, brake_at = (np.asarray(x, dtype=float) for x in out)
    metrics = {
        "speed_all_directions": np.min(speed, axis=1),
        "speed_best_direction": np.max(speed, axis=1),
        "yaw_rate": yaw_rate,
        "accel_all_directions": np.min(accel, axis=1),
        "yaw_accel": yaw_accel,
    }
    return Envelope(theta, speed, yaw_rate, accel, yaw_accel, fractions, grid, accel_at, brake_at, limits, metrics,
                    time.perf_counter() - start)
