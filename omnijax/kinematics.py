"""Kinematics: wheel speeds <-> body twist, and dead-reckoning odometry.

Wheel speed (the seed's eq 1.6–1.7 with the roller substitution of ``robot.py``):

    ω_i = (1/ρ_i) (−sin(φ + β_i) ẋ + cos(φ + β_i) ẏ + L_i φ̇)              (eq 1.7)

and, since the body-to-world map is a rotation (erratum of eq 1.8–1.9), φ cancels in the body
frame:

    ω_i = (1/ρ_i) (−sin β_i v_x + cos β_i v_y + L_i ω),   i.e.  ω = K ν,  K = diag(1/ρ) A_bᵀ.

For an omni wheel (δ = 0) β = α, ρ = r, and the tangential layout's lever L_i is the seed's R_i.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from omnijax._ops import columns_times, per_robot, rows_times
from omnijax._ops import inverse_3x3 as _inverse_3x3
from omnijax.frames import rotate, rotate_components, se2_exp
from omnijax.robot import Robot, effective_geometry, wrench_matrix

__all__ = [
    "wheel_jacobian",
    "wheel_speeds",
    "wheel_speeds_world",
    "body_twist",
    "twist_estimator",
    "odometry_increments",
    "odometry",
    "integrate_twist",
    "second_order_increments",
    "prefix_sum",
    "inverse_3x3",
]


def wheel_jacobian(robot: Robot) -> jax.Array:
    """K (N, 3): wheel speeds [rad/s] per unit body twist [m/s, m/s, rad/s] (eq 1.9 corrected)."""
    _, effective_radius, _ = effective_geometry(robot)
    return jnp.swapaxes(wrench_matrix(robot), -1, -2) / effective_radius[..., :, None]


def wheel_speeds(robot: Robot, twist) -> jax.Array:
    """Wheel speeds ω (..., N) rad/s of a body twist ``twist`` (..., 3) [v_x m/s, v_y m/s, ω rad/s].

    >>> import jax.numpy as jnp
    >>> from omnijax import omni
    >>> print(wheel_speeds(omni(3, 0.05, 0.2, 10.0), jnp.array([0.0, 0.0, 1.0])))  # pure spin: R ω / r
    [4. 4. 4.]
    """
    (jacobian,) = per_robot(wheel_jacobian(robot))
    return rows_times(jacobian, twist)


def wheel_speeds_world(robot: Robot, pose, pose_rate) -> jax.Array:
    """Wheel speeds ω (..., N) rad/s from the world-frame pose (..., 3) and its rate (..., 3) (eq 1.7)."""
    vx, vy = rotate_components(-pose[..., 2], pose_rate[..., 0], pose_rate[..., 1])
    (jacobian,) = per_robot(wheel_jacobian(robot))
    return rows_times(jacobian, (vx, vy, pose_rate[..., 2]))


def twist_estimator(robot: Robot) -> jax.Array:
    """K⁺ (3, N): the least-squares map from wheel speeds to the body twist (N > 3: over-determined)."""
    jacobian = wheel_jacobian(robot)
    gram = jnp.swapaxes(jacobian, -1, -2) @ jacobian
    # The 3×3 Gram matrix by cofactors: no LAPACK call, which would split a vmapped batch over
    # XLA:CPU's shared thread pool (a deadlock with several host devices, identify/linalg.py).
    return _inverse_3x3(gram) @ jnp.swapaxes(jacobian, -1, -2)


def inverse_3x3(matrix) -> jax.Array:
    """Inverse (3, 3) of one 3×3 matrix by cofactors: a few dozen fused flops, no LU call per robot.

    Meant for the Gram matrices of wheel layouts, A Aᵀ (the minimum-norm forces A⁺ = Aᵀ(AAᵀ)⁻¹)
    and KᵀK (the twist estimator K⁺ = (KᵀK)⁻¹Kᵀ): symmetric positive definite and well
    conditioned for any valid robot (layouts of rank < 3 are rejected), where cofactors are as
    accurate as a pivoted solve. Not a general inverse: no pivoting, no check of the determinant.
    ``matrix`` is one (3, 3) matrix; ``jax.vmap`` it for batches.

    >>> import jax.numpy as jnp
    >>> print(inverse_3x3(jnp.diag(jnp.array([2.0, 4.0, 0.5]))).diagonal())
    [0.5  0.25 2.  ]
    """
    return _inverse_3x3(matrix)


def body_twist(robot: Robot, wheel_speeds) -> jax.Array:
    """Body twist ν (..., 3) that best explains wheel speeds (..., N) rad/s in least squares.

    Exact where the wheel speeds are consistent (no slip); for N > 3 the residual is the part of
    the wheel speeds no rigid motion produces.
    """
    (estimator,) = per_robot(twist_estimator(robot))
    return columns_times(estimator, wheel_speeds)


def _sequential_prefix_sum(values, axis: int):
    moved = jnp.moveaxis(values, axis, 0)

    def step(total, value):
        total = total + value
        return total, total

    return jnp.moveaxis(jax.lax.scan(step, jnp.zeros(moved.shape[1:], moved.dtype), moved)[1], 0, axis)


def prefix_sum(values, axis: int = -1) -> jax.Array:
    """``jnp.cumsum(values, axis)``, as a sequential ``lax.scan`` on XLA:CPU.

    XLA:CPU lowers a cumulative sum to a reduce-window that costs 0.4–0.9 s to compile and runs
    5× slower on 6.5e4 samples than a scan, which compiles in 0.1 s (measured on this project's
    2-core machine); on other backends (parallel hardware) the built-in cumulative sum.
    """
    values = jnp.asarray(values)
    return jax.lax.platform_dependent(values, cpu=lambda v: _sequential_prefix_sum(v, axis),
                                      default=lambda v: jnp.cumsum(v, axis=axis))


def integrate_twist(pose0, increments, headings=None) -> jax.Array:
    """Poses (..., T + 1, 3) from a start pose (..., 3) and body-frame increments (..., T, 3).

    Each increment ν_k Δt_k is taken as a constant twist over its step (exact arc, ``se2_exp``);
    heading is a cumulative sum, so the whole path is computed without a sequential loop.

    Arguments:
        pose0: (..., 3) the start pose.
        increments: (..., T, 3) body-frame increments (Δx_b, Δy_b, Δφ).
        headings: optional (..., T + 1) the headings φ₀ + Σ Δφ when the caller has them
            without a sum (wheel odometry: the yaw increments telescope, so φ_j − φ₀ is the
            yaw row of K⁺ applied to θ_j − θ₀), which saves one prefix sum.
    """
    pose0 = jnp.asarray(pose0)
    if headings is None:
        dphi = increments[..., 2]
        heading = pose0[..., None, 2] + jnp.concatenate(
            [jnp.zeros_like(dphi[..., :1]), prefix_sum(dphi, axis=-1)], axis=-1
        )
    else:
        heading = jnp.asarray(headings)
    step_world = rotate(heading[..., :-1], se2_exp(increments))
    position = pose0[..., None, :2] + jnp.concatenate(
        [jnp.zeros_like(step_world[..., :1, :2]), prefix_sum(step_world[..., :2], axis=-2)], axis=-2
    )
    return jnp.concatenate([position, heading[..., None]], axis=-1)


def second_order_increments(increments, interior=None) -> jax.Array:
    """Body-frame increments (..., T, 3) corrected for a twist that changes along each step.

    ``integrate_twist`` takes each increment Δ_k as a constant twist over its step; a robot that
    turns while its speed changes leaves an error of order h² in the path's translation (on
    100 Hz logs a bias of ~1e-5 of the travelled distance: a common scale of the wheel radii and
    the layout's lengths when both are fitted). With the twist linear over a step, the step's
    motion is exp(Δ_k + C_k) with the second Magnus term

        C_k = (1/24) [Δ_k, Δ_{k+1} − Δ_{k−1}],   [a, b] = (a_φ J b_v − b_φ J a_v, 0),  J (x, y) = (−y, x),

    the twist's rate taken from the neighbouring increments (uniform steps); the heading is
    unchanged. Steps without both neighbours (the ends, and where ``interior`` is 0) keep Δ_k.

    Arguments:
        increments: (..., T, 3) body-frame increments (Δx_b, Δy_b, Δφ) of consecutive steps.
        interior: optional (..., T) 1 where step k has neighbours k − 1 and k + 1 on the same
            stretch of data, 0 where not (default: every step but the first and last).
    """
    increments = jnp.asarray(increments)
    before = jnp.concatenate([increments[..., :1, :], increments[..., :-1, :]], axis=-2)
    after = jnp.concatenate([increments[..., 1:, :], increments[..., -1:, :]], axis=-2)
    rate = after - before
    # [Δ, rate]: only the translation moves; J v = (−v_y, v_x)
    cx = -(increments[..., 2] * rate[..., 1]) + rate[..., 2] * increments[..., 1]
    cy = increments[..., 2] * rate[..., 0] - rate[..., 2] * increments[..., 0]
    if interior is None:
        steps = increments.shape[-2]
        interior = jnp.zeros(steps).at[1:-1].set(1.0) if steps > 2 else jnp.zeros(steps)
    scale = jnp.asarray(interior, increments.dtype) / 24.0
    return increments + jnp.stack([scale * cx, scale * cy, jnp.zeros_like(cx)], axis=-1)


def odometry_increments(robot: Robot, wheel_angles) -> jax.Array:
    """Body-frame increments (..., T − 1, 3) between consecutive wheel angles (..., T, N) rad."""
    return body_twist(robot, jnp.diff(wheel_angles, axis=-2))


def odometry(robot: Robot, wheel_angles, pose0=None) -> jax.Array:
    """Dead-reckoned poses (..., T, 3) from wheel angles (..., T, N) rad, starting at ``pose0`` (..., 3).

    Between two samples the robot is taken to move with a constant body twist (the least-squares
    twist of the angle increments), which integrates exactly along an arc.

    >>> import jax.numpy as jnp
    >>> from omnijax import omni
    >>> robot = omni(3, 0.05, 0.2, 10.0)
    >>> angles = jnp.outer(jnp.linspace(0.0, 1.0, 5), wheel_speeds(robot, jnp.array([0.0, 0.0, jnp.pi])))
    >>> print(odometry(robot, angles)[-1].round(5) + 0.0)  # half a turn on the spot
    [0.      0.      3.14159]
    """
    wheel_angles = jnp.asarray(wheel_angles)
    if pose0 is None:
        pose0 = jnp.zeros(wheel_angles.shape[:-2] + (3,), wheel_angles.dtype)
    return integrate_twist(pose0, odometry_increments(robot, wheel_angles))
