"""Design sweeps: many wheel layouts × many trajectories in one jitted, vmapped, sharded call.

>>> from omnijax import omni
>>> from omnijax.sweep import evaluate, sines, Limits
>>> robots = [omni(3, r, 0.2, 10.0) for r in (0.04, 0.06)]
>>> result = evaluate(robots, sines(8, 2.0, 0.01), limits=Limits(max_wheel_speed=100.0))
>>> sorted(result.metrics)[:3]
['energy', 'energy_absolute', 'energy_max']

Pieces: :mod:`omnijax.sweep.trajectories` (trajectory sets with exact derivatives),
:mod:`omnijax.sweep.core` (the kernel, masks for mixed wheel counts, chunking, sharding),
:mod:`omnijax.sweep.capability` (``capability``: the largest feasible speed and acceleration
scales; ``envelopes``: what a layout reaches per direction of travel; under torque, current and
voltage limits),
:mod:`omnijax.sweep.spec` (TOML sweep specs, used by ``omnijax sweep``).
"""

from omnijax.sweep.core import (
    METRICS,
    Limits,
    SweepResult,
    chunk_size,
    evaluate,
    masked_wheel_speeds,
    masked_wheel_torques,
    pad_robots,
    pair_metrics,
    stack_robots,
    trajectory_features,
    wheel_coefficients,
)
from omnijax.sweep.capability import (
    CAPABILITY_METRICS,
    ENVELOPE_METRICS,
    CapabilityResult,
    DriveLimits,
    Envelope,
    drive_limits,
    envelopes,
    first_crossing,
)
from omnijax.sweep.spec import CapabilitySpec, SweepSpec, build_robots, build_trajectories, load_spec
from omnijax.sweep.trajectories import (
    Trajectories,
    circles,
    concatenate,
    figure_eights,
    from_generator,
    from_poses,
    sines,
    time_grid,
)

__all__ = [
    "METRICS",
    "CAPABILITY_METRICS",
    "ENVELOPE_METRICS",
    "Limits",
    "DriveLimits",
    "SweepResult",
    "CapabilityResult",
    "Envelope",
    "SweepSpec",
    "CapabilitySpec",
    "drive_limits",
    "envelopes",
    "first_crossing",
    "build_robots",
    "build_trajectories",
    "load_spec",
    "Trajectories",
    "chunk_size",
    "circles",
    "concatenate",
    "evaluate",
    "figure_eights",
    "from_generator",
    "from_poses",
    "masked_wheel_speeds",
    "masked_wheel_torques",
    "pad_robots",
    "pair_metrics",
    "sines",
    "stack_robots",
    "time_grid",
    "trajectory_features",
    "wheel_coefficients",
]
