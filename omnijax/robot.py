"""The robot: a frozen dataclass pytree of wheel geometry and inertial parameters, and its builders.

Conventions (``docs/model.md``): wheel i sits at ``p_i`` in the body frame, rolls along
``τ_i = (−sin α_i, cos α_i)`` (α_i measured from the body Y axis), has radius ``r_i``, and its
rollers' axes make the angle ``δ_i`` with ``τ_i`` (0: omni wheel, ±π/4: mecanum wheel). The
contact cannot slip along the roller axis ``l_i = (−sin(α_i+δ_i), cos(α_i+δ_i))``, so every
roller wheel is the seed's eq 1.7 wheel with the *effective* quantities

    β_i = α_i + δ_i,    ρ_i = r_i cos δ_i,    L_i = (p_i × l_i)_z,

and the body-frame wrench matrix (eq 2.6 at φ = 0) has the columns ``a_i = (−sin β_i, cos β_i, L_i)``.

Every leaf is an array, so a stack of robots (``jax.tree.map(jnp.stack, ...)``) is a batch of
geometries for ``jax.vmap``. Constructing a Robot checks it (shapes, signs, the rank of its
wrench matrix) when its fields are concrete; robots rebuilt by pytree operations are not checked
(they may hold gradients or axis specs); :func:`validate` checks one on demand, batched or not.
The wheel count comes from the shapes. Model functions take one robot (unbatched leaves);
batch robots with ``vmap``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Robot", "omni", "mecanum", "from_seed", "effective_geometry", "wrench_matrix", "geometry_numpy"]

STANDARD_GRAVITY = 9.80665  # m/s², the normal force of each wheel is M g / N
DEFAULT_FRICTION_WIDTH = 0.05  # rad/s: tanh(ω/ε) is within 1e-8 of sgn(ω) above |ω| ≈ 0.5 rad/s
RANK_TOLERANCE = 1e-9  # relative singular value below which the wrench matrix counts as rank-deficient


@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot on N roller wheels; all fields are arrays (pytree leaves).

    Attributes:
        wheel_position: (N, 2) m, wheel contact centres p_i in the body frame (origin at the
            centre of mass).
        wheel_angle: (N,) rad, α_i, the rolling direction τ_i measured from the body Y axis.
        wheel_radius: (N,) m, r_i.
        roller_angle: (N,) rad, δ_i between the roller axes and τ_i (0 omni, ±π/4 mecanum).
        mass: () kg, M.
        inertia: () kg·m², J, yaw inertia about the centre of mass.
        rolling_friction: () or (N,) m, η (η_i): the lever of rolling resistance; wheel i's
            resisting torque is (M g η_i / N) · sgn(ω_i).
        wheel_inertia: (N,) kg·m², J_w,i, each wheel's spin inertia about its axle.
        viscous_friction: () or (N,) N·m·s/rad, b_i: a resisting torque b_i ω_i.
        friction_width: () rad/s, ε of the smooth sign tanh(ω/ε) used for rolling friction.
        gravity: () m/s², g: each wheel's normal force is M g / N (default the standard 9.80665;
            another value for a robot on another body, or on a slope's normal component).
    """

    wheel_position: Any
    wheel_angle: Any
    wheel_radius: Any
    roller_angle: Any
    mass: Any
    inertia: Any
    rolling_friction: Any
    wheel_inertia: Any
    viscous_friction: Any = 0.0
    friction_width: Any = DEFAULT_FRICTION_WIDTH
    gravity: Any = STANDARD_GRAVITY

    def __post_init__(self):
        # Only a direct construction (or dataclasses.replace) gets here: pytree unflattening
        # (tree_map, grad's cotangents, optimiser states, vmap's in_axes) bypasses __init__,
        # since those robots hold gradients, zeros or axis numbers rather than a physical robot.
        # Nested lists would become many pytree leaves; make them arrays.
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, (list, tuple)):
                object.__setattr__(self, field.name, np.asarray(value, dtype=float))
        if all(_is_concrete_array(getattr(self, f.name)) for f in dataclasses.fields(self)):
            validate(self)

    @property
    def n_wheels(self) -> int:
        """N, the number of wheels (from the shape of ``wheel_radius``)."""
        return int(np.shape(self.wheel_radius)[-1])

    def replace(self, **changes) -> "Robot":
        """A copy with some fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


_FIELD_NAMES = tuple(field.name for field in dataclasses.fields(Robot))


def _flatten_with_keys(robot: Robot):
    return tuple((jax.tree_util.GetAttrKey(name), getattr(robot, name)) for name in _FIELD_NAMES), None


def _unflatten(_, leaves) -> Robot:
    robot = object.__new__(Robot)
    for name, leaf in zip(_FIELD_NAMES, leaves):
        object.__setattr__(robot, name, leaf)
    return robot


# Keyed registration, so tree_flatten_with_path names fitted parameters (".mass", ...).
jax.tree_util.register_pytree_with_keys(
    Robot,
    _flatten_with_keys,
    _unflatten,
    flatten_func=lambda robot: (tuple(getattr(robot, name) for name in _FIELD_NAMES), None),
)


def _is_concrete_array(value) -> bool:
    if isinstance(value, jax.core.Tracer):
        return False
    if isinstance(value, jax.Array) and not value.is_fully_addressable:
        # A global array of several processes (jax.distributed): this process holds only its
        # shards, so it cannot read the values; they were checked as host data before sharding.
        return False
    if isinstance(value, (np.ndarray, jax.Array)):
        return value.dtype.kind in "fiu"
    return isinstance(value, (float, int)) and not isinstance(value, bool)


def _check_shape(name: str, value, allowed: list[tuple[int, ...]], described: str):
    shape = tuple(np.shape(value))
    if shape not in allowed:
        raise ValueError(f"Robot.{name}: expected shape {described}, got {shape}")


def validate(robot: Robot) -> None:
    """Check shapes, signs and the wrench matrix's rank of a robot with concrete leaves.

    Accepts a stacked robot (every leaf with the same leading batch shape, that of ``mass``).

    Raises:
        ValueError: naming the field, what was expected and what was found.
    """
    batch = tuple(np.shape(robot.mass))
    position_shape = tuple(np.shape(robot.wheel_position))
    if len(position_shape) != len(batch) + 2 or position_shape[-1] != 2:
        raise ValueError(
            f"Robot.wheel_position: expected shape (N, 2) (after batch axes {batch}), got {position_shape}"
        )
    if position_shape[: len(batch)] != batch:
        raise ValueError(
            f"Robot.wheel_position: batch axes {position_shape[:len(batch)]} differ from Robot.mass's {batch}"
        )
    n = position_shape[-2]
    if n < 3:
        raise ValueError(f"Robot: needs at least 3 wheels for planar motion, got N = {n}")
    per_wheel = [batch + (n,)]
    scalar = [batch]
    _check_shape("wheel_angle", robot.wheel_angle, per_wheel, f"{batch + (n,)}")
    _check_shape("wheel_radius", robot.wheel_radius, per_wheel, f"{batch + (n,)}")
    _check_shape("roller_angle", robot.roller_angle, per_wheel, f"{batch + (n,)}")
    _check_shape("wheel_inertia", robot.wheel_inertia, per_wheel, f"{batch + (n,)}")
    _check_shape("inertia", robot.inertia, scalar, f"{batch}")
    _check_shape("friction_width", robot.friction_width, scalar + [()], f"{batch}")
    _check_shape("gravity", robot.gravity, scalar + [()], f"{batch}")
    either = scalar + per_wheel + [()]
    _check_shape("rolling_friction", robot.rolling_friction, either, f"{batch} or {batch + (n,)}")
    _check_shape("viscous_friction", robot.viscous_friction, either, f"{batch} or {batch + (n,)}")

    for name in ("mass", "inertia", "wheel_radius"):
        values = np.asarray(getattr(robot, name), dtype=float)
        if not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise ValueError(f"Robot.{name}: expected finite values > 0, got {values.ravel()[:8]}")
    for name in ("wheel_inertia", "rolling_friction", "viscous_friction"):
        values = np.asarray(getattr(robot, name), dtype=float)
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ValueError(f"Robot.{name}: expected finite values >= 0, got {values.ravel()[:8]}")
    gravity = np.asarray(robot.gravity, dtype=float)
    if not np.all(np.isfinite(gravity)) or np.any(gravity <= 0):
        raise ValueError(f"Robot.gravity: expected an acceleration > 0 m/s², got {gravity.ravel()[:8]}")
    width = np.asarray(robot.friction_width, dtype=float)
    if not np.all(np.isfinite(width)) or np.any(width <= 0):
        raise ValueError(f"Robot.friction_width: expected a speed > 0 rad/s, got {width.ravel()[:8]}")
    roller = np.asarray(robot.roller_angle, dtype=float)
    if np.any(np.abs(roller) >= math.pi / 2 - 1e-6):
        raise ValueError(
            f"Robot.roller_angle: expected |δ| < π/2 (rollers across the rolling direction "
            f"transmit no force), got {roller.ravel()[:8]}"
        )
    for name in ("wheel_position", "wheel_angle"):
        if not np.all(np.isfinite(np.asarray(getattr(robot, name), dtype=float))):
            raise ValueError(f"Robot.{name}: expected finite values")

    matrix, _ = geometry_numpy(robot)  # (..., 3, N)
    singular = np.linalg.svd(matrix.reshape((-1, 3, n)), compute_uv=False)
    deficient = singular[:, -1] <= RANK_TOLERANCE * singular[:, 0]
    if np.any(deficient):
        index = int(np.argmax(deficient))
        position_in_batch = tuple(int(i) for i in np.unravel_index(index, batch))
        where = "" if not batch else f" (robot {position_in_batch} of the batch)"
        rank = int(np.sum(singular[index] > RANK_TOLERANCE * singular[index, 0]))
        raise ValueError(
            f"Robot: the wheel layout's wrench matrix has rank {rank} < 3{where}: the wheels "
            f"cannot produce every planar force and torque (singular values {singular[index]})"
        )


def geometry_numpy(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(A_b (..., 3, N), ρ (..., N) m) in numpy float64: the wrench matrix and effective radii.

    The host-side twin of :func:`wrench_matrix` and :func:`effective_geometry`, for validation and
    for preparing data, where no tracing is wanted.
    """
    roller = np.asarray(robot.roller_angle, float)
    beta = np.asarray(robot.wheel_angle, float) + roller
    position = np.asarray(robot.wheel_position, float)
    lx, ly = -np.sin(beta), np.cos(beta)
    lever = position[..., 0] * ly - position[..., 1] * lx
    return np.stack([lx, ly, lever], axis=-2), np.asarray(robot.wheel_radius, float) * np.cos(roller)


def effective_geometry(robot: Robot):
    """The effective wheel quantities of a roller wheel (see the module docstring).

    Returns:
        (direction_angle, effective_radius, lever): β_i = α_i + δ_i (N,) rad,
        ρ_i = r_i cos δ_i (N,) m, L_i = (p_i × l_i)_z (N,) m.
    """
    beta = robot.wheel_angle + robot.roller_angle
    effective_radius = robot.wheel_radius * jnp.cos(robot.roller_angle)
    position = jnp.asarray(robot.wheel_position)
    lever = position[..., 0] * jnp.cos(beta) + position[..., 1] * jnp.sin(beta)
    return beta, effective_radius, lever


def wrench_matrix(robot: Robot) -> jax.Array:
    """The body-frame wrench matrix A_b (eq 2.6 at φ = 0), shape (3, N).

    Column i is the body force and torque (F_x, F_y, M_z) of a unit force along l_i at wheel i.
    """
    beta, _, lever = effective_geometry(robot)
    return jnp.stack([-jnp.sin(beta), jnp.cos(beta), lever], axis=-2)


def _array(value, dtype, shape=None):
    array = jnp.asarray(value, dtype=dtype)
    if shape is not None:
        array = jnp.broadcast_to(array, shape)
    return array


def _float_dtype(dtype):
    return jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)


def _check_positive(name: str, value) -> None:
    values = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")


def _finish(
    wheel_position,
    wheel_angle,
    wheel_radius,
    roller_angle,
    mass,
    inertia,
    default_inertia_radius,
    rolling_friction,
    wheel_inertia,
    viscous_friction,
    friction_width,
    dtype,
) -> Robot:
    dtype = _float_dtype(dtype)
    n = len(wheel_angle)
    _check_positive("mass", mass)
    if inertia is None:
        inertia = 0.5 * float(mass) * float(default_inertia_radius) ** 2  # eq 2.2
    rolling = np.asarray(rolling_friction, dtype=float)
    viscous = np.asarray(viscous_friction, dtype=float)
    return Robot(
        wheel_position=_array(wheel_position, dtype, (n, 2)),
        wheel_angle=_array(wheel_angle, dtype, (n,)),
        wheel_radius=_array(wheel_radius, dtype, (n,)),
        roller_angle=_array(roller_angle, dtype, (n,)),
        mass=_array(mass, dtype, ()),
        inertia=_array(inertia, dtype, ()),
        rolling_friction=_array(rolling, dtype, rolling.shape if rolling.ndim == 0 else (n,)),
        wheel_inertia=_array(wheel_inertia, dtype, (n,)),
        viscous_friction=_array(viscous, dtype, viscous.shape if viscous.ndim == 0 else (n,)),
        friction_width=_array(friction_width, dtype, ()),
        gravity=_array(STANDARD_GRAVITY, dtype, ()),
    )


def omni(
    n_wheels: int,
    wheel_radius,
    wheel_distance,
    mass,
    *,
    inertia=None,
    rolling_friction=0.0,
    wheel_inertia=0.0,
    viscous_friction=0.0,
    angle_offset: float = 0.0,
    friction_width: float = DEFAULT_FRICTION_WIDTH,
    dtype=None,
) -> Robot:
    """The seed's tangential omni layout: wheel i at angle θ_i = offset + 2πi/N, rolling tangentially.

    Wheel i sits at p_i = R (cos θ_i, sin θ_i) and rolls along τ_i ⟂ p_i (α_i = θ_i), so its
    lever is R (Fig. 1.1).

    Args:
        n_wheels: N ≥ 3.
        wheel_radius: () or (N,) m.
        wheel_distance: () m, R, from the centre of mass to each wheel.
        mass: () kg.
        inertia: () kg·m², or None for J = ½ M R² (eq 2.2).
        rolling_friction: () or (N,) m; wheel_inertia: () or (N,) kg·m²;
        viscous_friction: () or (N,) N·m·s/rad.
        angle_offset: rad, θ_0.
        friction_width: rad/s, ε of the smooth sign.
        dtype: float dtype of the leaves (default: JAX's default float).

    >>> robot = omni(3, 0.05, 0.2, 10.0)
    >>> robot.n_wheels, float(robot.inertia)
    (3, 0.2)
    """
    if int(n_wheels) != n_wheels or n_wheels < 3:
        raise ValueError(f"n_wheels: expected an integer >= 3, got {n_wheels!r}")
    _check_positive("wheel_distance", wheel_distance)
    theta = float(angle_offset) + 2.0 * np.pi * np.arange(n_wheels) / n_wheels
    position = float(wheel_distance) * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return _finish(
        position, theta, wheel_radius, np.zeros(n_wheels), mass, inertia, wheel_distance,
        rolling_friction, wheel_inertia, viscous_friction, friction_width, dtype,
    )


def mecanum(
    half_length,
    half_width,
    wheel_radius,
    mass,
    *,
    inertia=None,
    rolling_friction=0.0,
    wheel_inertia=0.0,
    viscous_friction=0.0,
    friction_width: float = DEFAULT_FRICTION_WIDTH,
    dtype=None,
) -> Robot:
    """The standard four-wheel mecanum X arrangement, wheels ordered front-left, front-right,
    rear-left, rear-right.

    Wheels sit at (±half_length, ±half_width), all roll along +X_l (α = −π/2), and their rollers
    make δ = (−π/4, +π/4, +π/4, −π/4), so that (with a = half_length, b = half_width)
    ω = (1/r)·[v_x − v_y − (a+b)ω_z, v_x + v_y + (a+b)ω_z, v_x + v_y − (a+b)ω_z, v_x − v_y + (a+b)ω_z].

    Args:
        half_length: () m, a, centre of mass to the axles along X_l.
        half_width: () m, b, centre of mass to the wheels along Y_l.
        wheel_radius: () or (4,) m.
        mass: () kg.
        inertia: () kg·m², or None for ½ M (a² + b²) (eq 2.2 with R = max |p_i|).
        Others as in :func:`omni`.

    >>> robot = mecanum(0.2, 0.15, 0.05, 8.0)
    >>> robot.n_wheels
    4
    """
    _check_positive("half_length", half_length)
    _check_positive("half_width", half_width)
    a, b = float(half_length), float(half_width)
    position = np.array([[a, b], [a, -b], [-a, b], [-a, -b]])
    quarter = np.pi / 4
    return _finish(
        position, np.full(4, -np.pi / 2), wheel_radius, np.array([-quarter, quarter, quarter, -quarter]),
        mass, inertia, math.hypot(a, b), rolling_friction, wheel_inertia, viscous_friction,
        friction_width, dtype,
    )


def from_seed(
    alpha,
    R,
    r,
    mass,
    *,
    inertia=None,
    rolling_friction=0.0,
    wheel_inertia=0.0,
    viscous_friction=0.0,
    friction_width: float = DEFAULT_FRICTION_WIDTH,
    dtype=None,
) -> Robot:
    """A robot in the seed's own parameters: angles α_i, distances R_i and radii r_i (eq 1.7).

    Wheel i sits at R_i (cos α_i, sin α_i) and rolls perpendicular to its radius, which gives
    the seed's lever R_i.

    Args:
        alpha: (N,) rad, α_i.
        R: () or (N,) m, R_i.
        r: () or (N,) m, r_i.
        mass: () kg.
        inertia: () kg·m², or None for ½ M max(R_i)² (eq 2.2).
        Others as in :func:`omni`.
    """
    alpha = np.atleast_1d(np.asarray(alpha, dtype=float))
    if alpha.ndim != 1 or alpha.shape[0] < 3:
        raise ValueError(f"alpha: expected shape (N,) with N >= 3, got {alpha.shape}")
    n = alpha.shape[0]
    distance = np.broadcast_to(np.asarray(R, dtype=float), (n,))
    _check_positive("R", distance)
    position = distance[:, None] * np.stack([np.cos(alpha), np.sin(alpha)], axis=-1)
    return _finish(
        position, alpha, r, np.zeros(n), mass, inertia, float(np.max(distance)),
        rolling_friction, wheel_inertia, viscous_friction, friction_width, dtype,
    )
