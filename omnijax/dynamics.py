"""Dynamics: inverse (wheel torques) and forward (accelerations), with wheel inertia and friction.

Newton–Euler of the body (eq 2.1–2.7) in the body frame, where the wrench matrix A_b is constant:

    B (ν̇ + ω × ν) = A_b f,    B = diag(M, M, J),    ω × ν = (−ω v_y, ω v_x, 0),

(ν̇ + ω × ν is the inertial acceleration in body axes, R(φ)ᵀ q̈; B commutes with R(φ), so this is
eq 2.1 B q̈ = A(φ) f rotated). Each wheel's spin balance gives its motor torque (eq 2.10 corrected to
the element-wise T_i = ρ_i f_i, plus eq 2.11 and eq 2.12–2.15 with the friction opposing rotation):

    T_i = ρ_i f_i + (M g η_i / N) tanh(ω_i / ε) + b_i ω_i + J_w,i ω̇_i,     ω = K ν,  ω̇ = K ν̇.

Inverse dynamics takes the minimum-norm forces f = A_b⁺ B (ν̇ + ω × ν) (erratum of eq 2.8: A is
3×N, A⁺ = Aᵀ(AAᵀ)⁻¹). Forward dynamics eliminates f with the effective mass matrix

    (B + A_b diag(J_w/ρ²) A_bᵀ) ν̇ = A_b diag(1/ρ) (T − friction(ω)) − B (ω × ν),

so that forward(inverse(ν̇)) = ν̇ exactly, for any N. World-frame functions rotate into the
body frame and back (q̇ = R(φ) ν, q̈ = R(φ)(ν̇ + ω × ν)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from omnijax._ops import columns_times, components, inverse_3x3, per_robot, rows_times
from omnijax._ops import tanh as _ops_tanh
from omnijax.frames import rotate, rotate_components, world_to_body
from omnijax.kinematics import wheel_jacobian
from omnijax.robot import Robot, effective_geometry, wrench_matrix

__all__ = [
    "smooth_sign",
    "fast_tanh",
    "mass_matrix",
    "effective_mass_matrix",
    "force_distribution",
    "wheel_friction",
    "wheel_wrench",
    "wheel_torques_body",
    "wheel_torques",
    "twist_rate",
    "body_acceleration",
    "coriolis",
    "coriolis_of_second_moment",
    "rolling_resistance",
    "friction_torque",
    "torque_wrench",
]


def smooth_sign(value, width) -> jax.Array:
    """tanh(value / width): sgn with a smooth, finite-gradient transition of half-width ``width``."""
    return jnp.tanh(value / width)


def fast_tanh(x) -> jax.Array:
    """tanh x, written for XLA:CPU's fused loops: the rational function XLA itself uses (within
    4.4 ulp in float32, 6 in float64) as plain multiply–adds on XLA:CPU, ``jnp.tanh`` on other
    backends (the one the computation is lowered for) and in other dtypes. Derivatives are
    exact: d tanh x = 1 − tanh² x.

    A kernel to reach for where it was measured faster, not a default: in the sweep kernel
    (:mod:`omnijax.sweep.core`) it is 1.3–1.4× ``jnp.tanh``, while in :func:`wheel_torques` it
    broke XLA's fusion, so :func:`smooth_sign` keeps ``jnp.tanh``. It is a function of its own
    rather than an option of :func:`smooth_sign` because callers such as the sweep take the
    smooth sign as ``tanh(ω · (1/ε))`` with the reciprocal computed once per robot: a multiply
    per sample where ``smooth_sign`` divides.

    >>> import jax.numpy as jnp
    >>> print(f"{float(fast_tanh(jnp.float32(0.5))):.6f}")
    0.462117
    """
    return _ops_tanh(x)


def mass_matrix(robot: Robot) -> jax.Array:
    """B = diag(M, M, J) (3, 3) in kg, kg, kg·m² (eq 2.1)."""
    return jnp.diag(jnp.stack([robot.mass, robot.mass, robot.inertia]))


def effective_mass_matrix(robot: Robot) -> jax.Array:
    """B + A_b diag(J_w/ρ²) A_bᵀ (3, 3): the body's inertia with the wheels' spin inertia reflected."""
    _, effective_radius, _ = effective_geometry(robot)
    matrix = wrench_matrix(robot)
    reflected = (matrix * (robot.wheel_inertia / effective_radius**2)) @ matrix.T
    return mass_matrix(robot) + reflected


def force_distribution(robot: Robot) -> jax.Array:
    """A_b⁺ (N, 3): the minimum-norm wheel forces [N] per unit body wrench [N, N, N·m]."""
    matrix = wrench_matrix(robot)
    return (inverse_3x3(matrix @ matrix.T) @ matrix).T  # by cofactors, as kinematics.twist_estimator


def coriolis(twist) -> jax.Array:
    """ω × ν (..., 3) of a body twist (..., 3): the rotating frame's part of the inertial acceleration."""
    return jnp.stack(
        [-twist[..., 2] * twist[..., 1], twist[..., 2] * twist[..., 0], jnp.zeros_like(twist[..., 2])],
        axis=-1,
    )


def coriolis_of_second_moment(second) -> jax.Array:
    """ω × ν (..., 3) averaged: the same term from a second moment S = E[ν νᵀ] (..., 3, 3) of the twist.

    ω × ν = (−ω v_y, ω v_x, 0) is bilinear in ν, so any weighted average of it over time is
    (−S₂₁, S₂₀, 0) of the same average of ν νᵀ (how the impulse form of identification
    integrates it against a test function).
    """
    return jnp.stack([-second[..., 2, 1], second[..., 2, 0], jnp.zeros_like(second[..., 0, 0])], axis=-1)


def rolling_resistance(robot: Robot, n_wheels: int) -> jax.Array:
    """The rolling-resistance torque magnitude M g η_i / N (() or (N,)) N·m of each wheel (eq 2.12).

    The normal force M g / N of a wheel (weight shared equally by the N wheels) times the lever η_i.
    """
    return robot.mass * robot.gravity * robot.rolling_friction / n_wheels


def friction_torque(robot: Robot, sign, wheel_speeds) -> jax.Array:
    """Resisting torque (..., N) N·m from a smooth sign (..., N) of each wheel's speed and the speeds (..., N).

    (M g η_i / N) sign_i + b_i ω_i. Linear in ``sign`` and ``wheel_speeds``, so a time average of
    the friction torque is this of the averages of tanh(ω/ε) and ω.
    """
    return rolling_resistance(robot, wheel_speeds.shape[-1]) * sign + robot.viscous_friction * wheel_speeds


def wheel_friction(robot: Robot, wheel_speeds) -> jax.Array:
    """Resisting torque (..., N) N·m of each wheel at speeds (..., N) rad/s (eq 2.12, sign resolved).

    (M g η_i / N) tanh(ω_i / ε) + b_i ω_i: rolling resistance (the normal force M g / N times the
    lever η_i) opposing the rotation through a smooth sign of width ε = ``robot.friction_width``,
    and viscous friction.
    """
    return friction_torque(robot, smooth_sign(wheel_speeds, robot.friction_width), wheel_speeds)


def torque_wrench(robot: Robot, ground_torques) -> jax.Array:
    """Body wrench (..., 3) [N, N, N·m] of torques (..., N) N·m that reach the ground: A_b diag(1/ρ) T.

    Each wheel pushes along its roller-free direction with force T_i / ρ_i (eq 2.6 and 2.10
    corrected); the null space of A_b (internal forces of N > 3 robots) gives no wrench.
    """
    _, effective_radius, _ = effective_geometry(robot)
    effective_radius, matrix = per_robot(effective_radius, wrench_matrix(robot))
    return columns_times(matrix, ground_torques / effective_radius)


def wheel_wrench(robot: Robot, torques, wheel_speeds, wheel_accelerations) -> jax.Array:
    """Body wrench (..., 3) [N, N, N·m] the wheels apply: A_b diag(1/ρ) (T − friction − J_w ω̇).

    Null-space wheel torques (internal forces of N > 3 robots) vanish here, which makes it the
    right quantity to compare measured torques with the body's motion.

    Args:
        torques: (..., N) N·m motor torques.
        wheel_speeds: (..., N) rad/s.
        wheel_accelerations: (..., N) rad/s².
    """
    return torque_wrench(
        robot, torques - wheel_friction(robot, wheel_speeds) - robot.wheel_inertia * wheel_accelerations)


def wheel_torques_body(robot: Robot, twist, twist_rate) -> jax.Array:
    """Inverse dynamics in the body frame: motor torques (..., N) N·m.

    Args:
        twist: (..., 3) body twist ν [m/s, m/s, rad/s].
        twist_rate: (..., 3) its time derivative ν̇ [m/s², m/s², rad/s²] (in body axes).
    """
    vx, vy, w = components(twist)
    ax, ay, alpha = components(twist_rate)
    inertial = (ax - w * vy, ay + w * vx, alpha)  # ν̇ + ω × ν
    return _torques(robot, (vx, vy, w), (ax, ay, alpha), inertial)


def _torques(robot: Robot, twist, twist_rate, inertial) -> jax.Array:
    """Inverse dynamics on component tuples: twist ν, its rate ν̇ and ν̇ + ω × ν."""
    _, effective_radius, _ = effective_geometry(robot)
    # B commutes into the (N, 3) distribution matrix: A_b⁺ B (ν̇ + ω × ν)
    effective_radius, jacobian, distribution = per_robot(
        effective_radius,
        wheel_jacobian(robot),
        force_distribution(robot) * jnp.stack([robot.mass, robot.mass, robot.inertia]),
    )
    forces = rows_times(distribution, inertial)
    speeds = rows_times(jacobian, twist)
    accelerations = rows_times(jacobian, twist_rate)
    return (
        effective_radius * forces
        + wheel_friction(robot, speeds)
        + robot.wheel_inertia * accelerations
    )


def wheel_torques(robot: Robot, pose, pose_rate, pose_accel) -> jax.Array:
    """Inverse dynamics in the world frame (eq 2.15 corrected): motor torques (..., N) N·m.

    Minimum-norm wheel forces for N > 3 (the torques to command; measured torques may also hold
    internal forces that move nothing), element-wise T_i = ρ_i f_i, rolling friction opposing each
    wheel's rotation through a smooth sign, viscous friction, and wheel inertia J_w,i ω̇_i.

    Args:
        pose: (..., 3) [x m, y m, φ rad].
        pose_rate: (..., 3) [ẋ, ẏ m/s, φ̇ rad/s].
        pose_accel: (..., 3) [ẍ, ÿ m/s², φ̈ rad/s²].

    >>> import jax.numpy as jnp
    >>> from omnijax import omni
    >>> robot = omni(3, 0.05, 0.2, 10.0)  # J = 0.2: spin-up needs 3 forces of J φ̈ / (3 R)
    >>> print(wheel_torques(robot, jnp.zeros(3), jnp.zeros(3), jnp.array([0.0, 0.0, 3.0])).round(6))
    [0.05 0.05 0.05]
    """
    heading = -pose[..., 2]
    vx, vy = rotate_components(heading, pose_rate[..., 0], pose_rate[..., 1])
    w = pose_rate[..., 2]
    ix, iy = rotate_components(heading, pose_accel[..., 0], pose_accel[..., 1])  # ν̇ + ω × ν
    alpha = pose_accel[..., 2]
    return _torques(robot, (vx, vy, w), (ix + w * vy, iy - w * vx, alpha), (ix, iy, alpha))


def twist_rate(robot: Robot, twist, torques) -> jax.Array:
    """Forward dynamics in the body frame: ν̇ (..., 3) from the twist (..., 3) and torques (..., N) N·m."""
    _, effective_radius, _ = effective_geometry(robot)
    effective_radius, jacobian, matrix, inverse_mass = per_robot(
        effective_radius, wheel_jacobian(robot), wrench_matrix(robot),
        inverse_3x3(effective_mass_matrix(robot)))
    speeds = rows_times(jacobian, twist)
    ground = (torques - wheel_friction(robot, speeds)) / effective_radius
    wrench = columns_times(matrix, ground)
    wrench = wrench - coriolis(twist) * jnp.stack([robot.mass, robot.mass, robot.inertia])
    return rows_times(inverse_mass, wrench)


def body_acceleration(robot: Robot, pose, pose_rate, torques) -> jax.Array:
    """Forward dynamics in the world frame: the pose acceleration q̈ (..., 3) [m/s², m/s², rad/s²].

    The consistent inverse of :func:`wheel_torques`: ``body_acceleration(robot, q, q̇,
    wheel_torques(robot, q, q̇, q̈)) == q̈``.

    Args:
        pose: (..., 3); pose_rate: (..., 3) world frame; torques: (..., N) N·m.
    """
    twist = world_to_body(pose, pose_rate)
    rate = twist_rate(robot, twist, torques)
    return rotate(pose[..., 2], rate + coriolis(twist))
