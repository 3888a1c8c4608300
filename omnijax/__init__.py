"""omnijax: differentiable models and identification of N-roller-wheel robots.

The model functions are pure functions of ``(robot, arrays)`` that broadcast over leading axes;
``jax.vmap`` over a stacked :class:`Robot` sweeps geometries. See ``docs/model.md`` for the
conventions (SI units, body frame at the centre of mass, φ counter-clockwise).

The names below are imported on first use, so ``import omnijax.logs`` (and ``omnijax
inspect``) does not pay for importing JAX.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version as _version
from typing import TYPE_CHECKING

try:
    __version__ = _version("omnijax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

_EXPORTS = {
    "omnijax.robot": ["Robot", "omni", "mecanum", "from_seed", "wrench_matrix"],
    "omnijax.kinematics": ["wheel_jacobian", "wheel_speeds", "wheel_speeds_world", "body_twist", "odometry"],
    "omnijax.frames": ["body_to_world", "world_to_body", "wrap_angle", "unwrap_angle", "quaternion_to_yaw"],
    "omnijax.dynamics": [
        "mass_matrix", "effective_mass_matrix", "force_distribution", "smooth_sign", "wheel_friction",
        "wheel_wrench", "wheel_torques", "wheel_torques_body", "twist_rate", "body_acceleration",
    ],
    "omnijax.rollout": ["step", "simulate", "simulate_kinematic"],
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

_SUBMODULES = {"robot", "frames", "kinematics", "dynamics", "rollout", "signals", "synthetic",
               "logs", "identify", "sweep", "errors", "cli"}

__all__ = [name for names in _EXPORTS.values() for name in names] + ["__version__"]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"omnijax.{name}")
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'omnijax' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs
    from omnijax.dynamics import (body_acceleration, effective_mass_matrix, force_distribution,
                                  mass_matrix, smooth_sign, twist_rate, wheel_friction,
                                  wheel_torques, wheel_torques_body, wheel_wrench)
    from omnijax.frames import body_to_world, quaternion_to_yaw, unwrap_angle, world_to_body, wrap_angle
    from omnijax.kinematics import body_twist, odometry, wheel_jacobian, wheel_speeds, wheel_speeds_world
    from omnijax.robot import Robot, from_seed, mecanum, omni, wrench_matrix
    from omnijax.rollout import simulate, simulate_kinematic, step
