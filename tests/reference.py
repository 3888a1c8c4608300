"""A numpy reference of the model, written apart from the JAX code, straight from the equations.

It works sample by sample in the *world* frame with the seed's matrices (eq 1.7, 2.6, 2.15 with
the errata of docs/model.md) and ``numpy.linalg.pinv``, where the library works in the body
frame with closed-form 3×3 solves: agreement between the two checks both.
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.80665


def _params(robot):
    alpha = np.asarray(robot.wheel_angle, float)
    delta = np.asarray(robot.roller_angle, float)
    p = np.asarray(robot.wheel_position, float)
    r = np.asarray(robot.wheel_radius, float)
    beta = alpha + delta
    axis = np.stack([-np.sin(beta), np.cos(beta)], axis=-1)  # l_i
    lever = p[:, 0] * axis[:, 1] - p[:, 1] * axis[:, 0]  # (p_i × l_i)_z
    rho = r * np.cos(delta)
    return beta, lever, rho


def world_matrix(robot, phi):
    """A(φ) (3, N) of eq 2.6 with the effective roller quantities."""
    beta, lever, _ = _params(robot)
    return np.stack([-np.sin(phi + beta), np.cos(phi + beta), lever])


def wheel_speeds_world(robot, pose, rate):
    """Eq 1.7: ω = diag(1/ρ) A(φ)ᵀ q̇, one sample."""
    _, _, rho = _params(robot)
    return world_matrix(robot, pose[2]).T @ rate / rho


def wheel_speed_rates_world(robot, pose, rate, accel):
    """d/dt of eq 1.7: diag(1/ρ)(A(φ)ᵀ q̈ + φ̇ ∂A(φ)ᵀ/∂φ q̇)."""
    beta, _, rho = _params(robot)
    phi = pose[2]
    d_matrix = np.stack([-np.cos(phi + beta), -np.sin(phi + beta), np.zeros_like(beta)])
    return (world_matrix(robot, phi).T @ accel + rate[2] * d_matrix.T @ rate) / rho


def friction(robot, speeds):
    n = speeds.shape[-1]
    eta = np.broadcast_to(np.asarray(robot.rolling_friction, float), (n,))
    b = np.broadcast_to(np.asarray(robot.viscous_friction, float), (n,))
    eps = float(robot.friction_width)
    return float(robot.mass) * GRAVITY * eta / n * np.tanh(speeds / eps) + b * speeds


def wheel_torques(robot, pose, rate, accel):
    """Eq 2.15 corrected: T = ρ ⊙ A⁺ B q̈ + friction + J_w ω̇, one sample."""
    _, _, rho = _params(robot)
    b_matrix = np.diag([float(robot.mass), float(robot.mass), float(robot.inertia)])
    forces = np.linalg.pinv(world_matrix(robot, pose[2])) @ b_matrix @ accel
    speeds = wheel_speeds_world(robot, pose, rate)
    speed_rates = wheel_speed_rates_world(robot, pose, rate, accel)
    return rho * forces + friction(robot, speeds) + np.asarray(robot.wheel_inertia, float) * speed_rates


def pose_acceleration(robot, pose, rate, torques):
    """Forward dynamics, one sample: solve the stacked system for q̈ and the wheel forces.

    Unknowns (q̈, f): B q̈ − A f = 0 and ρ_i f_i + J_w,i ω̇_i(q̈) = T_i − friction_i, which is the
    model's definition with no elimination done by hand.
    """
    _, _, rho = _params(robot)
    n = rho.shape[0]
    a = world_matrix(robot, pose[2])
    b_matrix = np.diag([float(robot.mass), float(robot.mass), float(robot.inertia)])
    jw = np.asarray(robot.wheel_inertia, float)
    speeds = wheel_speeds_world(robot, pose, rate)
    # ω̇ = G q̈ + h with G = diag(1/ρ) Aᵀ and h the velocity part
    g = a.T / rho[:, None]
    h = wheel_speed_rates_world(robot, pose, rate, np.zeros(3))
    system = np.zeros((3 + n, 3 + n))
    rhs = np.zeros(3 + n)
    system[:3, :3] = b_matrix
    system[:3, 3:] = -a
    system[3:, :3] = jw[:, None] * g
    system[3:, 3:] = np.diag(rho)
    rhs[3:] = torques - friction(robot, speeds) - jw * h
    return np.linalg.solve(system, rhs)[:3]
