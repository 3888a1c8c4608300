"""Evaluate many wheel layouts against many trajectories, reduced to what a designer asks.

For robot r and trajectory j, at every sample k, the wheel speeds and motor torques are those of
the core models (``kinematics.wheel_speeds_world``, ``dynamics.wheel_torques``: minimum-norm
forces, ρ_i f_i, smooth-sign rolling friction, viscous friction, wheel spin inertia)::

    ω = K ν,    T = G a − J_w K (ω_z × ν) + (M g η_i / N) tanh(ω/ε) + b ω,

with ν = R(φ)ᵀ q̇ the body twist, a = R(φ)ᵀ q̈ the inertial acceleration in body axes, K the wheel
Jacobian and G = diag(ρ) A⁺ B + diag(J_w) K. Everything that depends on the trajectory alone
(ν, a, ω_z × ν) is computed once per trajectory; everything that depends on the robot alone
(K, G, the friction coefficients) once per robot; the per-sample work is a few fused
multiply-adds per wheel, reduced over time inside one fused XLA kernel (a variadic
``lax.reduce``), so neither ω nor T is ever stored.

Reductions per (robot, trajectory), over the T samples and the active wheels:

- ``peak_wheel_speed`` max |ω_i| [rad/s]; ``rms_wheel_speed`` √(mean ω_i²) [rad/s];
- ``peak_torque`` max |T_i| [N·m]; ``rms_torque`` √(mean T_i²) [N·m];
- ``energy`` ∫ max(Σ_i T_i ω_i, 0) dt [J]: what the motors draw when regeneration is lost
  (braking power is not recovered); ``energy_absolute`` ∫ Σ_i |T_i ω_i| dt [J]: what they draw
  when no wheel can feed another (each braking wheel also costs); both by the trapezoid rule;
- ``peak_power`` max Σ_i T_i ω_i [W];
- ``feasible``: peak speed ≤ ``max_wheel_speed`` and peak torque ≤ ``max_torque``.

Per robot (over the trajectory set): peaks and ``energy_max`` are maxima over trajectories,
RMS values pool all samples, ``energy`` and ``energy_absolute`` are means per trajectory,
``feasible_fraction`` is the share of feasible trajectories and ``meets_limits`` whether all are.

Wheel counts may differ within a sweep: :func:`pad_robots` pads every robot to N_max wheels and
returns a mask. A masked wheel gets a zero column in the wrench matrix A (so A Aᵀ, hence the
minimum-norm forces A⁺ = Aᵀ(AAᵀ)⁻¹, are those of the active wheels alone, and the masked row of
A⁺ is zero), a zero row in K, zero friction, and it is left out of the RMS means and of N in
the rolling-friction normal force M g / N.

Memory stays bounded: robots go through the kernel in chunks (a host loop, whose size comes
from ``memory_budget``), each chunk's per-(robot, trajectory) reductions are reduced over
trajectories at once, and only per-robot results are kept (per-trajectory results on request).
The chunk's robot axis is sharded across a device mesh (:mod:`omnijax.sharding`). On CPU the
kernel is compiled with :data:`CPU_COMPILER_OPTIONS` (see :func:`chunk_kernel`).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from omnijax import sharding
from omnijax.cpu import xla_cpu_options
from omnijax.dynamics import fast_tanh
from omnijax.errors import InputError
from omnijax.frames import world_to_body
from omnijax.kinematics import inverse_3x3
from omnijax.robot import Robot, effective_geometry
from omnijax.sweep.trajectories import Trajectories

__all__ = [
    "Limits",
    "SweepResult",
    "METRICS",
    "pad_robots",
    "host_robots",
    "stack_robots",
    "wheel_coefficients",
    "masked_wheel_speeds",
    "masked_wheel_torques",
    "trajectory_features",
    "pair_metrics",
    "evaluate",
    "chunk_size",
    "chunk_kernel",
]

# name -> (unit, "min" if smaller is better else "max", description)
METRICS: dict[str, tuple[str, str, str]] = {
    "peak_wheel_speed": ("rad/s", "min", "max |ω_i| over wheels, samples and trajectories"),
    "rms_wheel_speed": ("rad/s", "min", "RMS of ω_i over active wheels, samples and trajectories"),
    "peak_torque": ("N·m", "min", "max |T_i| over wheels, samples and trajectories"),
    "rms_torque": ("N·m", "min", "RMS of T_i over active wheels, samples and trajectories"),
    "energy": ("J", "min", "mean over trajectories of ∫ max(Σ T_i ω_i, 0) dt"),
    "energy_max": ("J", "min", "max over trajectories of ∫ max(Σ T_i ω_i, 0) dt"),
    "energy_absolute": ("J", "min", "mean over trajectories of ∫ Σ |T_i ω_i| dt"),
    "peak_power": ("W", "min", "max of Σ T_i ω_i over samples and trajectories"),
    "feasible_fraction": ("1", "max", "share of trajectories within both limits"),
}

# Per-(robot, trajectory) reductions of the kernel, in its output order.
_PAIR = ("peak_wheel_speed", "sum_speed_sq", "peak_torque", "sum_torque_sq", "energy",
         "energy_absolute", "peak_power")
_FEATURES = 9  # ν (3), a (3), ω_z × ν (2), trapezoid weight (1)
DEFAULT_MEMORY_BUDGET = 256 * 2**20  # bytes per robot chunk of per-(robot, trajectory) results


@dataclasses.dataclass(frozen=True)
class Limits:
    """Actuator limits a layout must meet on every sample (``inf``: no limit).

    Attributes:
        max_wheel_speed: rad/s, on |ω_i|.
        max_torque: N·m, on |T_i|.
    """

    max_wheel_speed: float = math.inf
    max_torque: float = math.inf

    def __post_init__(self):
        for name in ("max_wheel_speed", "max_torque"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not math.isnan(value) and value > 0):
                raise InputError(f"limits.{name}: expected a number > 0, got {value!r}")


# ----------------------------------------------------------------------------- robots and masks


def stack_robots(robots: Sequence[Robot]) -> Robot:
    """One batched Robot (leading axis R) of robots with the same wheel count."""
    robots = list(robots)
    if not robots:
        raise InputError("robots: expected at least one robot, got none")
    counts = {r.n_wheels for r in robots}
    if len(counts) != 1:
        raise InputError(f"robots: stack_robots needs one wheel count, got {sorted(counts)}; use pad_robots")
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(x) for x in leaves]), *robots)


def _per_wheel(value, n) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (n,))


def pad_robots(robots: Sequence[Robot], n_wheels: int | None = None, dtype=None) -> tuple[Robot, np.ndarray]:
    """Pad robots of any wheel counts to N_max wheels: a stacked Robot and its wheel mask.

    Padded wheels sit at the centre with radius 1 m and zero inertia and friction; they are
    meaningful only together with the mask (every function of this module takes it). Per-wheel
    friction fields become (R, N_max) so that each wheel keeps its own value.

    Args:
        robots: unbatched robots, N_i ≥ 3 wheels each.
        n_wheels: N_max (default: the largest N_i).
        dtype: float dtype of the leaves (default: JAX's default float).

    Returns:
        (robot, mask): a Robot whose leaves have a leading axis R, and mask (R, N_max) bool,
        True for real wheels.

    >>> from omnijax import omni, mecanum
    >>> robot, mask = pad_robots([omni(3, 0.05, 0.2, 10.0), mecanum(0.2, 0.15, 0.05, 8.0)])
    >>> mask.astype(int).tolist()
    [[1, 1, 1, 0], [1, 1, 1, 1]]
    """
    robots = list(robots)
    if not robots:
        raise InputError("robots: expected at least one robot, got none")
    counts = [r.n_wheels for r in robots]
    n_max = max(counts) if n_wheels is None else int(n_wheels)
    if n_max < max(counts):
        raise InputError(f"n_wheels: expected >= the largest wheel count {max(counts)}, got {n_wheels}")
    dtype = np.dtype(jnp.asarray(0.0).dtype if dtype is None else dtype)
    columns = {name: [] for name in (
        "wheel_position", "wheel_angle", "wheel_radius", "roller_angle", "mass", "inertia",
        "rolling_friction", "wheel_inertia", "viscous_friction", "friction_width", "gravity")}
    mask = np.zeros((len(robots), n_max), dtype=bool)
    for index, (robot, n) in enumerate(zip(robots, counts)):
        pad = n_max - n
        mask[index, :n] = True
        wheel = lambda value, fill: np.concatenate([_per_wheel(value, n), np.full(pad, fill)])
        columns["wheel_position"].append(np.concatenate([np.asarray(robot.wheel_position, float), np.zeros((pad, 2))]))
        columns["wheel_angle"].append(wheel(robot.wheel_angle, 0.0))
        columns["wheel_radius"].append(wheel(robot.wheel_radius, 1.0))
        columns["roller_angle"].append(wheel(robot.roller_angle, 0.0))
        columns["wheel_inertia"].append(wheel(robot.wheel_inertia, 0.0))
        columns["rolling_friction"].append(wheel(robot.rolling_friction, 0.0))
        columns["viscous_friction"].append(wheel(robot.viscous_friction, 0.0))
        for name in ("mass", "inertia", "friction_width", "gravity"):
            columns[name].append(np.asarray(getattr(robot, name), float).reshape(()))
    stacked = Robot(**{name: np.stack(values).astype(dtype) for name, values in columns.items()})
    return stacked, mask


def host_robots(robots, mask, dtype):
    """(per-field host arrays with the robot axis first, mask (R, N) bool) of a stacked Robot
    (leaves of leading axis R, with an optional mask) or a list of robots (padded here).

    Per-wheel friction fields are expanded to (R, N) and the scalar fields to (R,), so that
    every leaf has the robot axis first. Raises InputError for a mask that does not fit.
    """
    if isinstance(robots, Robot):
        if np.ndim(robots.mass) != 1:
            raise InputError(f"robots: expected a stacked Robot with leaves of leading axis R, got mass shape {np.shape(robots.mass)}")
        robot = robots
        mask = _full_mask(robot) if mask is None else np.asarray(mask, dtype=bool)
    else:
        if mask is not None:
            raise InputError("mask: give a mask only with a stacked Robot; a list is padded here")
        robot, mask = pad_robots(robots, dtype=dtype)
    n_robots, n_wheels = mask.shape
    if np.shape(robot.wheel_radius) != (n_robots, n_wheels):
        raise InputError(f"mask: expected shape {np.shape(robot.wheel_radius)} (the robots' wheel shape), got {mask.shape}")
    if np.any(mask.sum(axis=1) < 3):
        raise InputError(f"mask: every robot needs at least 3 real wheels, got {mask.sum(axis=1).min()}")
    # Per-wheel friction fields are expanded so that every leaf has the robot axis first.
    host = {}
    for field in dataclasses.fields(Robot):
        value = np.asarray(getattr(robot, field.name), dtype=dtype)
        if field.name in ("rolling_friction", "viscous_friction"):
            if value.shape == (n_robots,):  # one value per robot (a stacked scalar field)
                value = value[:, None]
            value = np.broadcast_to(value, (n_robots, n_wheels))
        elif field.name in ("friction_width", "gravity"):
            value = np.broadcast_to(value, (n_robots,))
        host[field.name] = np.ascontiguousarray(value)
    return host, mask


def _full_mask(robot: Robot) -> np.ndarray:
    shape = np.shape(robot.wheel_radius)
    return np.ones(shape, dtype=bool)


# ----------------------------------------------------------------------------- the model, masked


def wheel_coefficients(robot: Robot, mask=None) -> dict[str, jax.Array]:
    """Per-robot constants of the sweep kernel, with masked wheels zeroed (one robot, unbatched).

    Args:
        robot: one robot (leaves unbatched), N wheels.
        mask: (N,) bool, True for real wheels (default: all).

    Returns:
        dict of ``speed`` K (N, 3) rad/s per unit twist; ``torque`` (N, 5) N·m per unit
        [a_x, a_y, a_z, (ω_z×ν)_x, (ω_z×ν)_y]; ``rolling`` (N,) N·m, M g η_i / N_active;
        ``viscous`` (N,) N·m·s/rad; ``inverse_width`` () s/rad, 1/ε; ``active`` () N_active.
    """
    beta, effective_radius, lever = effective_geometry(robot)
    dtype = effective_radius.dtype
    active = jnp.ones_like(effective_radius) if mask is None else jnp.asarray(mask).astype(dtype)
    matrix = jnp.stack([-jnp.sin(beta), jnp.cos(beta), lever], axis=-2) * active  # A (3, N)
    forces = (inverse_3x3(matrix @ matrix.T) @ matrix).T  # A⁺ (N, 3), zero rows where masked
    speed = matrix.T / effective_radius[:, None]  # K (N, 3)
    inertia = jnp.stack([robot.mass, robot.mass, robot.inertia])
    wheel_inertia = jnp.asarray(robot.wheel_inertia, dtype)
    linear = effective_radius[:, None] * forces * inertia + wheel_inertia[:, None] * speed
    torque = jnp.concatenate([linear, -wheel_inertia[:, None] * speed[:, :2]], axis=1)
    n_active = jnp.sum(active)
    rolling = robot.mass * robot.gravity * robot.rolling_friction / n_active * active
    viscous = jnp.broadcast_to(robot.viscous_friction, active.shape) * active
    return {
        "speed": speed,
        "torque": torque,
        "rolling": jnp.broadcast_to(rolling, active.shape),
        "viscous": viscous,
        "inverse_width": 1.0 / jnp.asarray(robot.friction_width, dtype),
        "active": n_active,
    }


def _body_features(pose, rate, accel):
    twist = world_to_body(pose, rate)
    inertial = world_to_body(pose, accel)
    coriolis = jnp.stack([-twist[..., 2] * twist[..., 1], twist[..., 2] * twist[..., 0]], axis=-1)
    return twist, inertial, coriolis


def masked_wheel_speeds(robot: Robot, mask, pose, pose_rate) -> jax.Array:
    """Wheel speeds (..., N) rad/s of a padded robot, zero on masked wheels (``wheel_speeds_world``).

    Args:
        robot: one (unbatched) padded robot; mask: (N,) bool.
        pose: (..., 3); pose_rate: (..., 3) world frame.
    """
    coefficients = wheel_coefficients(robot, mask)
    return jnp.einsum("...j,nj->...n", world_to_body(pose, pose_rate), coefficients["speed"])


def masked_wheel_torques(robot: Robot, mask, pose, pose_rate, pose_accel) -> jax.Array:
    """Motor torques (..., N) N·m of a padded robot, zero on masked wheels (``dynamics.wheel_torques``).

    Args:
        robot: one (unbatched) padded robot; mask: (N,) bool.
        pose, pose_rate, pose_accel: (..., 3) world frame [m, rad; /s; /s²].
    """
    c = wheel_coefficients(robot, mask)
    twist, inertial, coriolis = _body_features(pose, pose_rate, pose_accel)
    speeds = jnp.einsum("...j,nj->...n", twist, c["speed"])
    linear = jnp.einsum("...j,nj->...n", jnp.concatenate([inertial, coriolis], axis=-1), c["torque"])
    friction = c["rolling"] * fast_tanh(speeds * c["inverse_width"]) + c["viscous"] * speeds
    return linear + friction


def trajectory_features(trajectories: Trajectories) -> jax.Array:
    """Robot-independent per-sample quantities (n, 9, T): ν (3), a = R(φ)ᵀq̈ (3), ω_z × ν (2), w.

    w is the trapezoid weight (dt inside, dt/2 at both ends), so Σ_k w_k f_k ≈ ∫ f dt.
    """
    twist, inertial, coriolis = _body_features(trajectories.pose, trajectories.rate, trajectories.accel)
    samples = twist.shape[-2]
    dt = jnp.asarray(trajectories.dt, twist.dtype)
    weight = jnp.full((samples,), dt).at[0].set(0.5 * dt).at[-1].set(0.5 * dt)
    weight = jnp.broadcast_to(weight, twist.shape[:-1])[..., None]
    features = jnp.concatenate([twist, inertial, coriolis, weight], axis=-1)
    return jnp.swapaxes(features, -1, -2)


# ----------------------------------------------------------------------------- the kernel


def pair_metrics(coefficients: dict, features) -> jax.Array:
    """The 7 reductions (see ``_PAIR``) of one robot over one trajectory, fused over time.

    Args:
        coefficients: of one robot (:func:`wheel_coefficients`).
        features: (9, T) of one trajectory (:func:`trajectory_features`).

    Returns:
        (7,): peak |ω|, Σ ω², peak |T|, Σ T², ∫ max(P, 0) dt, ∫ Σ|T ω| dt, max P.
    """
    k, w = coefficients["speed"], coefficients["torque"]
    rolling, viscous, inverse_width = coefficients["rolling"], coefficients["viscous"], coefficients["inverse_width"]
    n_wheels = k.shape[0]
    speeds, torques = [], []
    # A Python loop over the (static) wheels keeps every product a (T,) vector: XLA fuses all of
    # it, with the reduction below, into one loop over samples.
    for i in range(n_wheels):
        omega = k[i, 0] * features[0] + k[i, 1] * features[1] + k[i, 2] * features[2]
        torque = (w[i, 0] * features[3] + w[i, 1] * features[4] + w[i, 2] * features[5]
                  + w[i, 3] * features[6] + w[i, 4] * features[7])
        torque = torque + rolling[i] * fast_tanh(omega * inverse_width) + viscous[i] * omega
        speeds.append(omega)
        torques.append(torque)
    peak_speed, peak_torque = jnp.abs(speeds[0]), jnp.abs(torques[0])
    speed_sq, torque_sq = speeds[0] ** 2, torques[0] ** 2
    power, power_abs = speeds[0] * torques[0], jnp.abs(speeds[0] * torques[0])
    for omega, torque in zip(speeds[1:], torques[1:]):
        peak_speed = jnp.maximum(peak_speed, jnp.abs(omega))
        peak_torque = jnp.maximum(peak_torque, jnp.abs(torque))
        speed_sq = speed_sq + omega**2
        torque_sq = torque_sq + torque**2
        power = power + omega * torque
        power_abs = power_abs + jnp.abs(omega * torque)
    weight = features[8]
    operands = (peak_speed, speed_sq, peak_torque, torque_sq, jnp.maximum(power, 0.0) * weight,
                power_abs * weight, power)
    zero = jnp.zeros((), features.dtype)
    inits = (zero, zero, zero, zero, zero, zero, jnp.asarray(-jnp.inf, features.dtype))

    def combine(a, b):
        return (jnp.maximum(a[0], b[0]), a[1] + b[1], jnp.maximum(a[2], b[2]), a[3] + b[3],
                a[4] + b[4], a[5] + b[5], jnp.maximum(a[6], b[6]))

    # One variadic reduce: XLA emits a single fused loop; separate reductions would each
    # materialise the shared ω and T arrays.
    return jnp.stack(jax.lax.reduce(operands, inits, combine, (0,)))


def _chunk(robot: Robot, mask, features, max_speed, max_torque):
    """Per-(robot, trajectory) reductions (R, n, 7) and per-robot summaries of one robot chunk."""
    coefficients = jax.vmap(wheel_coefficients)(robot, mask)
    pairs = jax.vmap(lambda c: jax.vmap(lambda f: pair_metrics(c, f))(features))(coefficients)
    samples = features.shape[-1]
    n_traj = features.shape[0]
    active = coefficients["active"]
    feasible = (pairs[..., 0] <= max_speed) & (pairs[..., 2] <= max_torque)
    summary = {
        "peak_wheel_speed": jnp.max(pairs[..., 0], axis=1),
        "rms_wheel_speed": jnp.sqrt(jnp.sum(pairs[..., 1], axis=1) / (n_traj * samples * active)),
        "peak_torque": jnp.max(pairs[..., 2], axis=1),
        "rms_torque": jnp.sqrt(jnp.sum(pairs[..., 3], axis=1) / (n_traj * samples * active)),
        "energy": jnp.mean(pairs[..., 4], axis=1),
        "energy_max": jnp.max(pairs[..., 4], axis=1),
        "energy_absolute": jnp.mean(pairs[..., 5], axis=1),
        "peak_power": jnp.max(pairs[..., 6], axis=1),
        "feasible_fraction": jnp.mean(feasible.astype(features.dtype), axis=1),
    }
    per_pair = {
        "peak_wheel_speed": pairs[..., 0],
        "rms_wheel_speed": jnp.sqrt(pairs[..., 1] / (samples * active[:, None])),
        "peak_torque": pairs[..., 2],
        "rms_torque": jnp.sqrt(pairs[..., 3] / (samples * active[:, None])),
        "energy": pairs[..., 4],
        "energy_absolute": pairs[..., 5],
        "peak_power": pairs[..., 6],
        "feasible": feasible,
    }
    return summary, per_pair


# XLA:CPU's newer (MLIR) fusion emitters compile the variadic time reduction of pair_metrics to
# scalar code; its classic emitters vectorise it: 2.6–3.4× the float32 throughput on this
# project's CPU, the same results to rounding (benchmarks/bench_sweep.py, tests/test_sweep.py).
# XLA:CPU also prefers 256-bit vectors by default; where the CPU has 512-bit ones (AVX-512) the
# arithmetic-bound kernel runs 1.2–1.3× faster with them. Whether it has them is detected when
# this module is imported (omnijax.cpu: /proc/cpuinfo, sysctl), never assumed: the 512-bit
# preference is asked for only where avx512f is found, and any other CPU (AVX2, NEON, or one
# whose flags cannot be read) keeps XLA's default width.
# The options are passed to these jitted functions only, and only when the sweep runs on CPU
# devices; nothing global changes.
CPU_COMPILER_OPTIONS = xla_cpu_options()


def _summary_only(*args):
    return _chunk(*args)[0]


_KERNELS = {
    (False, False): jax.jit(_summary_only),
    (True, False): jax.jit(_chunk),
    (False, True): jax.jit(_summary_only, compiler_options=CPU_COMPILER_OPTIONS),
    (True, True): jax.jit(_chunk, compiler_options=CPU_COMPILER_OPTIONS),
}


def chunk_kernel(per_trajectory: bool = False, platform: str | None = None):
    """The jitted chunk evaluation: (robot, mask, features, max_speed, max_torque) -> summaries.

    Args:
        per_trajectory: also return the per-(robot, trajectory) results.
        platform: the devices' platform ("cpu", "gpu", …; default: JAX's default backend);
            on "cpu" the kernel is compiled with :data:`CPU_COMPILER_OPTIONS`.
    """
    platform = jax.default_backend() if platform is None else platform
    cpu = platform == "cpu" and not _CPU_OPTIONS_REJECTED
    return _KERNELS[(bool(per_trajectory), cpu)]


_CPU_OPTIONS_REJECTED = False  # set if this jaxlib does not know CPU_COMPILER_OPTIONS


def _run_kernel(kernel, per_trajectory, args):
    """Call a chunk kernel; if XLA rejects the CPU options (another jaxlib), use the default one."""
    global _CPU_OPTIONS_REJECTED
    try:
        return kernel(*args)
    except jax.errors.JaxRuntimeError as error:
        if "compile option" not in str(error) or kernel is not _KERNELS[(bool(per_trajectory), True)]:
            raise
        _CPU_OPTIONS_REJECTED = True
        return _KERNELS[(bool(per_trajectory), False)](*args)


# ----------------------------------------------------------------------------- the driver


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Per-robot results of a sweep (numpy arrays, robot order as given).

    Attributes:
        metrics: name -> (R,) array, the names and units of :data:`METRICS`.
        meets_limits: (R,) bool, every trajectory within both limits.
        per_trajectory: None, or name -> (R, n) array (``peak_wheel_speed``, ``rms_wheel_speed``,
            ``peak_torque``, ``rms_torque``, ``energy``, ``energy_absolute``, ``peak_power``,
            ``feasible``) when asked for.
        n_trajectories, samples: n and T of the trajectory set.
        limits: the :class:`Limits` checked.
        seconds: wall time of the evaluation (compilation included).
        devices: how many devices the robot axis was sharded over.
    """

    metrics: dict[str, np.ndarray]
    meets_limits: np.ndarray
    per_trajectory: dict[str, np.ndarray] | None
    n_trajectories: int
    samples: int
    limits: Limits
    seconds: float
    devices: int

    @property
    def n_robots(self) -> int:
        """R, the number of robots."""
        return int(self.meets_limits.shape[0])

    def best(self, metric: str = "peak_torque", top: int = 10, feasible_only: bool = True) -> np.ndarray:
        """Indices of the ``top`` best robots by ``metric`` (ties: lower index first).

        With ``feasible_only``, robots that miss a limit on some trajectory rank after all
        that meet them.
        """
        if metric not in METRICS:
            raise InputError(f"metric: expected one of {sorted(METRICS)}, got {metric!r}")
        values = np.asarray(self.metrics[metric], dtype=float)
        key = values if METRICS[metric][1] == "min" else -values
        order = np.lexsort((key, ~self.meets_limits)) if feasible_only else np.argsort(key, kind="stable")
        return order[: int(top)]

    def to_dict(self) -> dict:
        """JSON-serialisable summary (lists of floats)."""
        return {
            "n_robots": self.n_robots,
            "n_trajectories": self.n_trajectories,
            "samples": self.samples,
            "limits": dataclasses.asdict(self.limits),
            "seconds": self.seconds,
            "devices": self.devices,
            "metrics": {name: np.asarray(v, float).tolist() for name, v in self.metrics.items()},
            "meets_limits": self.meets_limits.tolist(),
        }


def checked_dtype(dtype):
    """The sweep's float dtype (default: JAX's), refused unless float32, or float64 with 64-bit JAX enabled."""
    dtype = jnp.dtype(jnp.asarray(0.0).dtype if dtype is None else dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise InputError("dtype: float64 needs 64-bit JAX; run inside `with jax.enable_x64(True):`")
    if dtype not in (jnp.float32, jnp.float64):
        raise InputError(f"dtype: expected float32 or float64, got {dtype}")
    return dtype


def chunk_size(n_trajectories: int, memory_budget: int = DEFAULT_MEMORY_BUDGET, itemsize: int = 4,
               multiple: int = 1) -> int:
    """Robots per chunk so that its per-(robot, trajectory) arrays stay within ``memory_budget`` bytes.

    Each (robot, trajectory) pair holds about 16 numbers through the kernel and the summaries.
    """
    per_robot = 16 * max(int(n_trajectories), 1) * itemsize
    size = max(int(memory_budget) // per_robot, 1)
    size = max(size // multiple, 1) * multiple
    return size


def evaluate(
    robots: Robot | Sequence[Robot],
    trajectories: Trajectories,
    *,
    mask=None,
    limits: Limits | None = None,
    per_trajectory: bool = False,
    chunk_robots: int | None = None,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    mesh=None,
    dtype=None,
    progress: Callable[[int, int], None] | bool | None = None,
) -> SweepResult:
    """Evaluate every robot on every trajectory and reduce to per-robot design metrics.

    Args:
        robots: a stacked Robot (leaves with a leading axis R), or a list of robots of any
            wheel counts (padded with :func:`pad_robots`).
        trajectories: n trajectories of T samples (:mod:`omnijax.sweep.trajectories`).
        mask: (R, N) bool for a stacked padded robot (default: every wheel real).
        limits: actuator limits (default: none).
        per_trajectory: also return (R, n) per-trajectory results.
        chunk_robots: robots per chunk (default: from ``memory_budget``), rounded up to a
            multiple of the mesh size.
        memory_budget: bytes for one chunk's per-(robot, trajectory) arrays.
        mesh: a 1-D device mesh for the robot axis (default: ``sharding.batch_mesh()``, every
            device).
        dtype: float32 (default) or float64 (needs ``jax.enable_x64``).
        progress: ``True`` for a progress line on stderr, or a callable (done, total) robots.

    Returns:
        a :class:`SweepResult`.

    >>> from omnijax import omni
    >>> from omnijax.sweep import sines
    >>> result = evaluate([omni(3, 0.05, 0.2, 10.0), omni(4, 0.05, 0.2, 10.0)], sines(4, 2.0, 0.01))
    >>> result.n_robots, result.best("peak_torque", 1).tolist()
    (2, [1])
    """
    start = time.perf_counter()
    dtype = checked_dtype(dtype)
    limits = Limits() if limits is None else limits
    host, mask = host_robots(robots, mask, dtype)
    n_robots, n_wheels = mask.shape
    if not isinstance(trajectories, Trajectories):
        raise InputError(f"trajectories: expected a Trajectories, got {type(trajectories).__name__}")

    mesh = sharding.batch_mesh() if mesh is None else mesh
    devices = sharding.mesh_size(mesh)
    features = np.asarray(trajectory_features(jax.tree.map(lambda x: jnp.asarray(x, dtype), trajectories)))
    features = sharding.replicate(features, mesh)
    n_traj, samples = trajectories.count, trajectories.samples
    size = chunk_robots or chunk_size(n_traj, memory_budget, np.dtype(dtype).itemsize, devices)
    size = -(-int(size) // devices) * devices
    max_speed = np.asarray(limits.max_wheel_speed, dtype)
    max_torque = np.asarray(limits.max_torque, dtype)
    report = _progress_line if progress is True else (progress or None)
    kernel = chunk_kernel(per_trajectory, mesh.devices.flat[0].platform)

    summaries, pairs = [], []
    for piece in sharding.chunk_slices(n_robots, size):
        chunk = ({name: value[piece] for name, value in host.items()}, mask[piece])
        chunk, count = sharding.pad_to_multiple(chunk, devices)
        fields, chunk_mask = sharding.shard_batch(chunk, mesh)
        args = (Robot(**fields), chunk_mask, features, max_speed, max_torque)
        if per_trajectory:
            summary, per_pair = _run_kernel(kernel, True, args)
            pairs.append(jax.tree.map(lambda x: x[:count], sharding.gather(per_pair)))
        else:
            summary = _run_kernel(kernel, False, args)
        summaries.append(jax.tree.map(lambda x: x[:count], sharding.gather(summary)))
        if report:
            report(piece.stop, n_robots)
    if report is _progress_line:
        print(file=sys.stderr)
    metrics = {name: np.concatenate([s[name] for s in summaries]) for name in METRICS}
    per_traj = None
    if per_trajectory:
        per_traj = {name: np.concatenate([p[name] for p in pairs]) for name in pairs[0]}
    return SweepResult(
        metrics=metrics,
        meets_limits=metrics["feasible_fraction"] >= 1.0,
        per_trajectory=per_traj,
        n_trajectories=n_traj,
        samples=samples,
        limits=limits,
        seconds=time.perf_counter() - start,
        devices=devices,
    )


def _progress_line(done: int, total: int) -> None:
    print(f"\rsweep: {done}/{total} robots", end="", file=sys.stderr, flush=True)
