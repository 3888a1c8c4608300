"""Planar frames: body <-> world maps, angle wrapping and unwrapping, quaternion -> yaw.

The pose is q = (x, y, φ), φ counter-clockwise from the world X axis to the body X axis (ROS
yaw, REP 103). A body twist ν = (v_x, v_y, ω) and the world rate q̇ = (ẋ, ẏ, φ̇) are related by
the rotation (the seed's eq 1.8 with its erratum resolved, docs/model.md):

    q̇ = R(φ) ν,   R(φ) = [[cos φ, −sin φ, 0], [sin φ, cos φ, 0], [0, 0, 1]].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from omnijax._ops import sincos

__all__ = [
    "rotate",
    "rotate_components",
    "body_to_world",
    "world_to_body",
    "wrap_angle",
    "unwrap_angle",
    "quaternion_to_yaw",
    "se2_exp",
]


def rotate_components(angle, x, y):
    """Rotate planar vectors given by components x, y (...,) by ``angle`` (...,) rad."""
    sin, cos = sincos(angle)
    return cos * x - sin * y, sin * x + cos * y


def rotate(angle, vector) -> jax.Array:
    """Rotate the planar part of (..., 3) vectors by ``angle`` (..., ) rad; the third entry is kept."""
    x, y = rotate_components(angle, vector[..., 0], vector[..., 1])
    return jnp.stack([x, y, vector[..., 2]], axis=-1)


def body_to_world(pose, twist) -> jax.Array:
    """World rate q̇ (..., 3) [m/s, m/s, rad/s] of a body twist ν (..., 3) at pose (..., 3) (eq 1.8).

    Also maps any body-frame planar vector (force and torque, ...) into the world frame.

    >>> import jax.numpy as jnp
    >>> print(body_to_world(jnp.array([0.0, 0.0, jnp.pi / 2]), jnp.array([1.0, 0.0, 0.5])).round(6) + 0.0)
    [0.  1.  0.5]
    """
    return rotate(pose[..., 2], twist)


def world_to_body(pose, pose_rate) -> jax.Array:
    """Body twist ν (..., 3) of a world rate q̇ (..., 3) at pose (..., 3): ν = R(φ)ᵀ q̇."""
    return rotate(-pose[..., 2], pose_rate)


def wrap_angle(angle) -> jax.Array:
    """Wrap angles (...,) rad into [−π, π)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def unwrap_angle(angle, axis: int = -1) -> jax.Array:
    """Remove 2π jumps between consecutive angles along ``axis`` (jnp.unwrap)."""
    return jnp.unwrap(angle, axis=axis)


def quaternion_to_yaw(quaternion) -> np.ndarray:
    """Yaw φ (...,) rad of unit quaternions (..., 4) in ROS order (x, y, z, w), on the host.

    The rotation about the world Z axis of the body X axis' projection: exact for planar
    rotations, and the standard ZYX yaw otherwise.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def se2_exp(increment) -> jax.Array:
    """The body-frame displacement (..., 3) of moving with a constant twist for unit time.

    ``increment`` (..., 3) is ν·Δt = (Δx_b, Δy_b, Δφ); the result is (Δx, Δy, Δφ) expressed in
    the frame at the start of the motion: the chord of the circular arc, not the straight-line
    approximation (exact for a constant twist; smooth through Δφ = 0).
    """
    dx, dy, dphi = increment[..., 0], increment[..., 1], increment[..., 2]
    small = jnp.abs(dphi) < 1e-4
    safe = jnp.where(small, 1.0, dphi)
    # sin(θ)/θ and (1 − cos θ)/θ with their Taylor series near 0 (error < 1e-17 there).
    sinc = jnp.where(small, 1.0 - dphi**2 / 6.0, jnp.sin(safe) / safe)
    cosc = jnp.where(small, dphi / 2.0 - dphi**3 / 24.0, (1.0 - jnp.cos(safe)) / safe)
    return jnp.stack([sinc * dx - cosc * dy, cosc * dx + sinc * dy, dphi], axis=-1)
