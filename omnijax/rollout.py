"""Differentiable rollouts: the forward dynamics integrated with RK4 under ``lax.scan``.

(The module is ``rollout`` rather than ``simulate`` so that ``omnijax.simulate`` is always the
function: a submodule of that name would replace it as the package's attribute on import.)

The state is the pose q (..., 3) and the body twist ν (..., 3), integrated as
q̇ = R(φ) ν, ν̇ = forward dynamics (``dynamics.twist_rate``) with the torques held constant over
each step (zero-order hold, as a motor controller applies them). Integrating ν rather than q̇
keeps the heading out of the mass matrix. Inputs and outputs use the world rate q̇.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from omnijax.dynamics import twist_rate
from omnijax.frames import body_to_world, world_to_body
from omnijax.kinematics import body_twist, integrate_twist
from omnijax.robot import Robot

__all__ = ["step", "simulate", "simulate_kinematic"]


def _derivative(robot: Robot, pose, twist, torques):
    return body_to_world(pose, twist), twist_rate(robot, twist, torques)


def _rk4_body(robot: Robot, pose, twist, torques, dt):
    k1p, k1v = _derivative(robot, pose, twist, torques)
    k2p, k2v = _derivative(robot, pose + 0.5 * dt * k1p, twist + 0.5 * dt * k1v, torques)
    k3p, k3v = _derivative(robot, pose + 0.5 * dt * k2p, twist + 0.5 * dt * k2v, torques)
    k4p, k4v = _derivative(robot, pose + dt * k3p, twist + dt * k3v, torques)
    pose = pose + dt / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p)
    twist = twist + dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return pose, twist


def step(robot: Robot, pose, pose_rate, torques, dt):
    """One RK4 step of the forward dynamics with torques held over it.

    Args:
        robot: the robot.
        pose: (..., 3) [x m, y m, φ rad]; pose_rate: (..., 3) world rate [m/s, m/s, rad/s].
        torques: (..., N) N·m, applied over the whole step.
        dt: () s.

    Returns:
        (pose, pose_rate) after ``dt``, each (..., 3).
    """
    twist = world_to_body(pose, pose_rate)
    pose, twist = _rk4_body(robot, pose, twist, torques, dt)
    return pose, body_to_world(pose, twist)


@jax.jit
def simulate(robot: Robot, pose0, pose_rate0, torques, dt):
    """Roll the forward dynamics out from (pose0, pose_rate0) under a torque sequence.

    Args:
        robot: the robot.
        pose0: (..., 3) initial pose; pose_rate0: (..., 3) initial world rate.
        torques: (..., T, N) N·m, torque k held over [k dt, (k+1) dt).
        dt: () s, the step.

    Returns:
        (poses, pose_rates), each (..., T, 3): the state at the start of each step, so that
        ``poses[..., k, :]`` is where the robot is when ``torques[..., k, :]`` is applied
        (``poses[..., 0, :] == pose0``), as a log records them.

    >>> import jax.numpy as jnp
    >>> from omnijax import omni
    >>> robot = omni(3, 0.05, 0.2, 10.0)
    >>> poses, rates = simulate(robot, jnp.zeros(3), jnp.zeros(3), jnp.full((101, 3), 0.05), 0.01)
    >>> float(rates[-1, 2])  # φ̈ = 3 rad/s² for 1 s
    3.0
    """
    torques = jnp.asarray(torques)
    pose0 = jnp.broadcast_to(pose0, torques.shape[:-2] + (3,)).astype(torques.dtype)
    twist0 = world_to_body(pose0, jnp.broadcast_to(pose_rate0, pose0.shape).astype(torques.dtype))

    def advance(state, torque):
        pose, twist = state
        return _rk4_body(robot, pose, twist, torque, dt), (pose, twist)

    _, (poses, twists) = jax.lax.scan(advance, (pose0, twist0), jnp.moveaxis(torques, -2, 0))
    poses = jnp.moveaxis(poses, 0, -2)
    twists = jnp.moveaxis(twists, 0, -2)
    return poses, body_to_world(poses, twists)


def simulate_kinematic(robot: Robot, pose0, wheel_speeds, dt):
    """Roll out the poses that wheel speeds (..., T, N) rad/s produce, from ``pose0`` (..., 3).

    Each wheel speed sample is held over its step ``dt`` (() or (..., T) s); the body moves with
    the least-squares twist of the wheels (``body_twist``) along exact arcs. Returns the poses
    (..., T, 3) at the start of each step (``poses[..., 0, :] == pose0``).
    """
    wheel_speeds = jnp.asarray(wheel_speeds)
    increments = body_twist(robot, wheel_speeds) * jnp.asarray(dt)[..., None]
    return integrate_twist(pose0, increments)[..., :-1, :]
