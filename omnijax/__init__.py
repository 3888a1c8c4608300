"""omnijax: differentiable models and identification of N-roller-wheel robots.

The model functions are pure functions of ``(robot, arrays)`` that broadcast over leading axes;
``jax.vmap`` over a stacked :class:`Robot` sweeps geometries. See ``DESIGN.md`` for the
conventions (SI units, body frame at the centre of mass, φ counter-clockwise).
"""

from importlib.metadata import PackageNotFoundError, version as _version

from omnijax.dynamics import (
    body_acceleration,
    effective_mass_matrix,
    force_distribution,
    mass_matrix,
    smooth_sign,
    twist_rate,
    wheel_friction,
    wheel_torques,
    wheel_torques_body,
    wheel_wrench,
)
from omnijax.frames import body_to_world, quaternion_to_yaw, unwrap_angle, world_to_body, wrap_angle
from omnijax.kinematics import (
    body_twist,
    odometry,
    wheel_jacobian,
    wheel_speeds,
    wheel_speeds_world,
)
from omnijax.robot import Robot, from_seed, mecanum, omni, wrench_matrix
from omnijax.simulate import simulate, simulate_kinematic, step

try:
    __version__ = _version("omnijax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "Robot",
    "omni",
    "mecanum",
    "from_seed",
    "wrench_matrix",
    "wheel_jacobian",
    "wheel_speeds",
    "wheel_speeds_world",
    "body_twist",
    "odometry",
    "body_to_world",
    "world_to_body",
    "wrap_angle",
    "unwrap_angle",
    "quaternion_to_yaw",
    "mass_matrix",
    "effective_mass_matrix",
    "force_distribution",
    "smooth_sign",
    "wheel_friction",
    "wheel_wrench",
    "wheel_torques",
    "wheel_torques_body",
    "twist_rate",
    "body_acceleration",
    "step",
    "simulate",
    "simulate_kinematic",
    "__version__",
]
