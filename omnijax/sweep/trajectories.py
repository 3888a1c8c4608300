"""Trajectory sets for sweeps: world poses sampled in time with their exact rates and accelerations.

A :class:`Trajectories` holds n trajectories of T samples each, on one clock of step ``dt``.
Generated trajectories (:func:`from_generator` and the families built on it: :func:`sines`,
:func:`circles`, :func:`figure_eights`) are functions ``pose(params, t)`` of time; their rates
and accelerations are *exact* derivatives of that function, taken by forward-mode automatic
differentiation (``jax.jvp`` twice), not finite differences. Sampled poses without a generator
(:func:`from_poses`) get second-order finite differences, documented there.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import InputError

__all__ = [
    "Trajectories",
    "time_grid",
    "from_generator",
    "from_poses",
    "sines",
    "circles",
    "figure_eights",
    "concatenate",
    "HEADINGS",
]

HEADINGS = ("fixed", "tangent", "spin")
GENERATOR_BATCH_SAMPLES = 2**16  # samples derived at once by from_generator  # heading modes of circles and figure-eights


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectories:
    """n trajectories sampled at T times ``k dt`` (k = 0 … T−1), in the world frame.

    Attributes:
        pose: (n, T, 3) [x m, y m, φ rad].
        rate: (n, T, 3) [ẋ m/s, ẏ m/s, φ̇ rad/s].
        accel: (n, T, 3) [ẍ m/s², ÿ m/s², φ̈ rad/s²].
        dt: () s, the sample step.
    """

    pose: Any
    rate: Any
    accel: Any
    dt: Any

    @property
    def count(self) -> int:
        """n, the number of trajectories."""
        return int(np.shape(self.pose)[0])

    @property
    def samples(self) -> int:
        """T, the samples per trajectory."""
        return int(np.shape(self.pose)[1])

    def __getitem__(self, index) -> "Trajectories":
        """The trajectories ``index`` (an int keeps a batch axis of 1)."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1)
        return Trajectories(self.pose[index], self.rate[index], self.accel[index], self.dt)


def time_grid(duration: float, dt: float) -> np.ndarray:
    """Sample times (T,) s: ``k dt`` for k = 0 … round(duration/dt) (both ends included)."""
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt: expected a step > 0 s, got {dt!r}")
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"duration: expected a length > 0 s, got {duration!r}")
    steps = int(round(duration / dt))
    if steps < 2:
        raise InputError(f"duration: expected at least 2 steps of dt = {dt} s, got {duration} s")
    return np.arange(steps + 1) * dt


def from_generator(generator: Callable, params: Any, duration: float, dt: float, dtype=None) -> Trajectories:
    """Sample ``generator(p, t) -> pose (3,)`` for every p in ``params``, with exact derivatives.

    Rates and accelerations are the first and second time derivatives of ``generator`` by
    forward-mode autodiff (``jax.jvp`` nested), exact to rounding.

    Args:
        generator: pure JAX function of one parameter pytree (unbatched) and a scalar time t [s]
            returning the world pose (3,) [m, m, rad].
        params: pytree whose leaves have a leading axis n (one set of parameters per trajectory).
        duration: s; dt: s (the times are :func:`time_grid`).
        dtype: float dtype of the samples (default: JAX's default float).

    >>> import jax.numpy as jnp
    >>> line = lambda p, t: jnp.stack([p * t**2, 0.0 * t, 0.0 * t])
    >>> traj = from_generator(line, jnp.array([1.0]), 1.0, 0.5)
    >>> traj.accel[0, :, 0].tolist()  # d²(t²)/dt² = 2
    [2.0, 2.0, 2.0]
    """
    dtype = jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)
    times = jnp.asarray(time_grid(duration, dt), dtype)
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype), params)

    def one(p, t):
        position = lambda s: generator(p, s)
        rate_of = lambda s: jax.jvp(position, (s,), (jnp.ones_like(s),))[1]
        pose, rate = jax.jvp(position, (t,), (jnp.ones_like(t),))
        accel = jax.jvp(rate_of, (t,), (jnp.ones_like(t),))[1]
        return pose, rate, accel

    # lax.map over batches of trajectories bounds the memory of the nested derivatives
    # (about 2**16 samples at a time) whatever the size of the set.
    batch = max(1, GENERATOR_BATCH_SAMPLES // times.shape[0])
    per_trajectory = jax.vmap(one, in_axes=(None, 0))
    sample = jax.jit(lambda p, t: jax.lax.map(lambda q: per_trajectory(q, t), p, batch_size=batch))
    pose, rate, accel = sample(params, times)
    return Trajectories(pose, rate, accel, jnp.asarray(dt, dtype))


def from_poses(poses, dt: float) -> Trajectories:
    """Trajectories from sampled poses (n, T, 3) alone, with finite-difference derivatives.

    The heading is unwrapped first. Rates use central differences (f_{k+1} − f_{k−1})/(2 dt) and
    accelerations (f_{k+1} − 2 f_k + f_{k−1})/dt², both O(dt²); at the two ends the one-sided
    second-order formulas (−3f₀ + 4f₁ − f₂)/(2dt) and (2f₀ − 5f₁ + 4f₂ − f₃)/dt² (also O(dt²)).
    Noisy poses make these derivatives noisy (the error of the acceleration grows as noise/dt²):
    smooth or fit the poses first.

    Args:
        poses: (n, T, 3) or (T, 3) [m, m, rad], T ≥ 4.
        dt: () s, the sample step.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim == 2:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 4:
        raise InputError(f"poses: expected shape (n, T, 3) with T >= 4, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise InputError("poses: expected finite values, got NaN or Inf")
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt: expected a step > 0 s, got {dt!r}")
    poses = poses.copy()
    poses[..., 2] = np.unwrap(poses[..., 2], axis=1)
    rate = np.gradient(poses, dt, axis=1, edge_order=2)
    accel = np.empty_like(poses)
    accel[:, 1:-1] = (poses[:, 2:] - 2.0 * poses[:, 1:-1] + poses[:, :-2]) / dt**2
    accel[:, 0] = (2.0 * poses[:, 0] - 5.0 * poses[:, 1] + 4.0 * poses[:, 2] - poses[:, 3]) / dt**2
    accel[:, -1] = (2.0 * poses[:, -1] - 5.0 * poses[:, -2] + 4.0 * poses[:, -3] - poses[:, -4]) / dt**2
    dtype = jnp.asarray(0.0).dtype
    return Trajectories(*(jnp.asarray(a, dtype) for a in (poses, rate, accel)), jnp.asarray(dt, dtype))


def _sines_pose(p, t):
    # p: amplitude (K, 3), frequency (K, 3) Hz, phase (K, 3) rad; the sum starts at the origin.
    angle = 2.0 * jnp.pi * p["frequency"] * t + p["phase"]
    return jnp.sum(p["amplitude"] * (jnp.sin(angle) - jnp.sin(p["phase"])), axis=0)


def _heading(p, t, rate_xy):
    # fixed: φ0; spin: φ0 + s t; tangent: the direction of travel (+ φ0 as an offset).
    # Only the tangent mode looks at the direction of travel; elsewhere feed atan2 a fixed unit
    # vector, so that a standing start (zero rate) cannot put 0 · NaN into its derivatives.
    use = p["tangent"] > 0
    tangent = jnp.arctan2(jnp.where(use, rate_xy[1], 0.0), jnp.where(use, rate_xy[0], 1.0))
    return p["heading0"] + p["spin_rate"] * t + p["tangent"] * tangent


def _circle_xy(p, t):
    angle = p["angular_speed"] * t + p["phase"]
    return p["radius"] * jnp.stack([jnp.cos(angle) - jnp.cos(p["phase"]), jnp.sin(angle) - jnp.sin(p["phase"])])


def _eight_xy(p, t):
    # Lemniscate of Gerono: its speed never vanishes, so a tangent heading is smooth.
    angle = 2.0 * jnp.pi * t / p["period"] + p["phase"]
    return p["size"] * jnp.stack([jnp.sin(angle), 0.5 * jnp.sin(2.0 * angle)])


def _planar_pose(xy):
    def pose(p, t):
        position = xy(p, t)
        rate_xy = jax.jvp(lambda s: xy(p, s), (t,), (jnp.ones_like(t),))[1]
        return jnp.concatenate([position, _heading(p, t, rate_xy)[None]])

    return pose


def _uniform(rng: np.random.Generator, name: str, value, shape) -> np.ndarray:
    """Draw ``shape`` values: a number is fixed, a (lo, hi) pair is uniform in [lo, hi]."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 0:
        return np.full(shape, float(array))
    if array.shape[-1] != 2:
        raise InputError(f"{name}: expected a number or a (min, max) pair, got {value!r}")
    low, high = array[..., 0], array[..., 1]
    if np.any(high < low) or not np.all(np.isfinite(array)):
        raise InputError(f"{name}: expected finite min <= max, got {value!r}")
    return low + (high - low) * rng.random(shape)


def _heading_params(rng, count, heading, heading0, spin_rate, shape_name):
    if heading not in HEADINGS:
        raise InputError(f"{shape_name}.heading: expected one of {HEADINGS}, got {heading!r}")
    return {
        "heading0": _uniform(rng, f"{shape_name}.heading0", heading0, (count,)),
        "spin_rate": (_uniform(rng, f"{shape_name}.spin_rate", spin_rate, (count,))
                      if heading == "spin" else np.zeros(count)),
        "tangent": np.full(count, 1.0 if heading == "tangent" else 0.0),
    }


def _check_count(count):
    if int(count) != count or count < 1:
        raise InputError(f"count: expected an integer >= 1, got {count!r}")
    return int(count)


def sines(count: int, duration: float, dt: float, *, amplitude=(0.5, 0.5, 0.5), frequency=(0.05, 0.5),
          n_terms: int = 3, seed: int = 0, dtype=None) -> Trajectories:
    """Random sums of sines on x, y, φ: q_j(t) = Σ_k A_jk (sin(2π f_jk t + θ_jk) − sin θ_jk).

    Each term's amplitude is uniform in [0, amplitude_j / n_terms] (so |q_j| ≤ 2 amplitude_j),
    its frequency uniform in the ``frequency`` range, its phase θ uniform in [0, 2π).

    Args:
        count: n trajectories; duration: s; dt: s.
        amplitude: (3,) [m, m, rad] per axis.
        frequency: () or (min, max) Hz.
        n_terms: K sines per axis.
        seed: numpy random seed.
        dtype: float dtype.
    """
    count = _check_count(count)
    if int(n_terms) != n_terms or n_terms < 1:
        raise InputError(f"sines.n_terms: expected an integer >= 1, got {n_terms!r}")
    amp = np.broadcast_to(np.asarray(amplitude, dtype=float), (3,))
    if not np.all(np.isfinite(amp)) or np.any(amp < 0):
        raise InputError(f"sines.amplitude: expected 3 finite values >= 0, got {amplitude!r}")
    rng = np.random.default_rng(seed)
    shape = (count, int(n_terms), 3)
    params = {
        "amplitude": rng.random(shape) * amp / n_terms,
        "frequency": _uniform(rng, "sines.frequency", frequency, shape),
        "phase": rng.random(shape) * 2.0 * np.pi,
    }
    return from_generator(_sines_pose, params, duration, dt, dtype)


def circles(count: int, duration: float, dt: float, *, radius=(0.5, 2.0), speed=(0.2, 1.0),
            heading: str = "tangent", heading0=0.0, spin_rate=(-1.0, 1.0), seed: int = 0,
            dtype=None) -> Trajectories:
    """Circles of radius ``radius`` [m] driven at ``speed`` [m/s] (either sense at random).

    The heading is ``"fixed"`` (φ0), ``"tangent"`` (facing the direction of travel, + φ0) or
    ``"spin"`` (φ0 + spin_rate·t, spin_rate in rad/s). Numbers are fixed; (min, max) pairs are
    drawn uniformly per trajectory.
    """
    count = _check_count(count)
    rng = np.random.default_rng(seed)
    r = _uniform(rng, "circles.radius", radius, (count,))
    v = _uniform(rng, "circles.speed", speed, (count,))
    if np.any(r <= 0):
        raise InputError(f"circles.radius: expected values > 0 m, got {radius!r}")
    sense = np.where(rng.random(count) < 0.5, -1.0, 1.0)
    params = {
        "radius": r,
        "angular_speed": sense * v / r,
        "phase": rng.random(count) * 2.0 * np.pi,
        **_heading_params(rng, count, heading, heading0, spin_rate, "circles"),
    }
    return from_generator(_planar_pose(_circle_xy), params, duration, dt, dtype)


def figure_eights(count: int, duration: float, dt: float, *, size=(0.5, 2.0), period=(5.0, 20.0),
                  heading: str = "tangent", heading0=0.0, spin_rate=(-1.0, 1.0), seed: int = 0,
                  dtype=None) -> Trajectories:
    """Figure-eights (lemniscates of Gerono) x = s sin θ, y = (s/2) sin 2θ, θ = 2π t/period + θ0.

    ``size`` s in m, ``period`` in s; heading modes as in :func:`circles`.
    """
    count = _check_count(count)
    rng = np.random.default_rng(seed)
    s = _uniform(rng, "figure_eights.size", size, (count,))
    period_s = _uniform(rng, "figure_eights.period", period, (count,))
    if np.any(s <= 0) or np.any(period_s <= 0):
        raise InputError(f"figure_eights: expected size > 0 m and period > 0 s, got {size!r}, {period!r}")
    params = {
        "size": s,
        "period": period_s,
        "phase": rng.random(count) * 2.0 * np.pi,
        **_heading_params(rng, count, heading, heading0, spin_rate, "figure_eights"),
    }
    return from_generator(_planar_pose(_eight_xy), params, duration, dt, dtype)


def concatenate(sets) -> Trajectories:
    """One :class:`Trajectories` of several sets with the same dt and sample count."""
    sets = list(sets)
    if not sets:
        raise InputError("trajectories: expected at least one set, got none")
    samples = {s.samples for s in sets}
    steps = {float(s.dt) for s in sets}
    if len(samples) != 1 or len(steps) != 1:
        raise InputError(
            f"trajectories: sets must share dt and their sample count, got dt {sorted(steps)} s "
            f"and T {sorted(samples)}"
        )
    join = lambda name: jnp.concatenate([getattr(s, name) for s in sets], axis=0)
    return Trajectories(join("pose"), join("rate"), join("accel"), sets[0].dt)
