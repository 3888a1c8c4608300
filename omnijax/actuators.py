"""Actuators: what a wheel's logged effort means as a torque at the wheel.

A robot's joint states rarely hold the wheel torque itself. They hold the motor current, or only
the voltage (or PWM duty) the controller applied. Each *kind* of effort u maps to the torque τ at
the wheel (N·m, the sign of the wheel's rolling direction) through the motor and its gearbox:

- ``torque``:  τ = s (u − u₀)                                   u in N·m at the wheel
- ``current``: τ = s η G k_t (u − u₀)                           u in A, the motor current
- ``voltage``: τ = s η G k_t i,  i = (u − u₀ − k_e s G ω) / R     u in V at the motor
- ``duty``:    as ``voltage`` with u · V_supply                 u the PWM duty in [−1, 1]

with s = ±1 the direction of the motor against the wheel (a wheel mounted reversed), G the gear
ratio (motor turns per wheel turn), η the gearbox efficiency (a constant factor: a gearbox that
back-drives with another efficiency is not modelled), k_t the torque constant (N·m/A), k_e the
back-EMF constant (V·s/rad; equal to k_t in SI units for an ideal motor, kept apart since
datasheets round them differently), R the winding resistance (Ω, brushed DC motor, inductance
neglected: its time constant L/R is ~1 ms, below the log's sample interval), ω the wheel speed
(rad/s) and u₀ an effort offset (e.g. a current sensor's zero error).

The rotor's own inertia J_rotor acts at the wheel as J_rotor G² (η G² when it is driven through
the gearbox): it is part of the wheel spin inertia J_w of the robot model, not a parameter here.

Every function is plain arithmetic on its arguments, so it works on numpy arrays (host code)
and on jax arrays alike, under ``jit``, ``vmap`` (over actuators too: the actuator is a pytree
whose leaves are arrays) and ``grad``; efforts broadcast over leading axes (..., N).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from omnijax.errors import InputError

__all__ = ["KINDS", "Actuator", "make_actuator", "wheel_torque", "effort_for_torque", "motor_current"]

KINDS = ("torque", "current", "voltage", "duty")
# What each kind needs beyond its defaults, for the builder's error messages.
_REQUIRED = {"torque": (), "current": ("torque_constant",), "voltage": ("torque_constant", "resistance", "back_emf"),
             "duty": ("torque_constant", "resistance", "back_emf", "supply_voltage")}
_UNITS = {"torque_constant": "N·m/A", "gear_ratio": "motor turns per wheel turn", "efficiency": "in (0, 1]",
          "resistance": "Ω", "back_emf": "V·s/rad", "supply_voltage": "V", "offset": "the effort's unit",
          "direction": "+1 or −1"}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Actuator:
    """The wheels' motors and gearboxes (module docstring); build it with :func:`make_actuator`.

    Attributes (N the wheel count; leaves are arrays, ``kind`` is static):
        kind: one of :data:`KINDS`, what the logged effort is.
        torque_constant: (N,) N·m/A, k_t.
        gear_ratio: (N,) G, motor turns per wheel turn.
        efficiency: (N,) η, the gearbox efficiency.
        resistance: (N,) Ω, R.
        back_emf: (N,) V·s/rad, k_e.
        supply_voltage: () V, what a duty of 1 applies.
        offset: (N,) u₀, in the effort's unit.
        direction: (N,) s = ±1.
    """

    torque_constant: object
    gear_ratio: object
    efficiency: object
    resistance: object
    back_emf: object
    supply_voltage: object
    offset: object
    direction: object
    kind: str = dataclasses.field(default="torque", metadata=dict(static=True))

    @property
    def n_wheels(self) -> int:
        return int(np.shape(self.gear_ratio)[-1])


def make_actuator(kind: str, n_wheels: int, *, torque_constant=None, gear_ratio=1.0, efficiency=1.0,
                  resistance=None, back_emf=None, supply_voltage=None, offset=0.0, direction=1.0,
                  dtype=np.float64) -> Actuator:
    """An :class:`Actuator` for ``n_wheels`` wheels, checked (host, numpy leaves).

    Arguments:
        kind: "torque", "current", "voltage" or "duty".
        n_wheels: N.
        torque_constant: N·m/A, one value or N (required for all but "torque").
        gear_ratio: G, one or N (default 1: a direct drive).
        efficiency: η in (0, 1], one or N (default 1).
        resistance: Ω, one or N (required for "voltage" and "duty").
        back_emf: V·s/rad, one or N (required for "voltage" and "duty").
        supply_voltage: V, one value (required for "duty").
        offset: u₀ in the effort's unit, one or N (default 0).
        direction: ±1, one or N (default +1; −1 for a motor mounted reversed).
        dtype: the leaves' floating dtype.

    Raises:
        InputError: naming the argument, what it must be and what it was.
    """
    if kind not in KINDS:
        raise InputError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    given = dict(torque_constant=torque_constant, resistance=resistance, back_emf=back_emf,
                 supply_voltage=supply_voltage)
    for name in _REQUIRED[kind]:
        if given[name] is None:
            raise InputError(f"{name}: expected a value in {_UNITS[name]} for an effort of kind {kind!r}, got none")
    unused = [name for name, value in given.items() if value is not None and name not in _REQUIRED[kind]]
    if unused:
        raise InputError(f"{unused[0]}: not used by an effort of kind {kind!r} (it needs "
                         f"{', '.join(_REQUIRED[kind]) or 'no motor constants'}), got {given[unused[0]]!r}")

    def per_wheel(name, value, *, positive=True, at_most=None):
        array = np.asarray(value, dtype)
        if array.ndim > 1 or (array.ndim == 1 and array.shape[0] not in (1, n_wheels)):
            raise InputError(f"{name}: expected one value or {n_wheels} (one per wheel), got shape {array.shape}")
        if not np.all(np.isfinite(array)) or (positive and not np.all(array > 0)):
            raise InputError(f"{name}: expected {'positive ' if positive else ''}finite values ({_UNITS[name]}), "
                             f"got {array.tolist()}")
        if at_most is not None and np.any(array > at_most):
            raise InputError(f"{name}: expected values ≤ {at_most} ({_UNITS[name]}), got {array.tolist()}")
        return np.broadcast_to(array, (n_wheels,)).copy()

    one = 1.0
    sign = per_wheel("direction", direction, positive=False)
    if not np.all(np.abs(sign) == 1.0):
        raise InputError(f"direction: expected +1 or −1 per wheel, got {sign.tolist()}")
    supply = np.asarray(one if supply_voltage is None else supply_voltage, dtype)
    if supply.ndim != 0 or not (np.isfinite(supply) and supply > 0):
        raise InputError(f"supply_voltage: expected one positive value in V, got {supply_voltage!r}")
    return Actuator(
        kind=kind,
        torque_constant=per_wheel("torque_constant", one if torque_constant is None else torque_constant),
        gear_ratio=per_wheel("gear_ratio", gear_ratio),
        efficiency=per_wheel("efficiency", efficiency, at_most=1.0),
        resistance=per_wheel("resistance", one if resistance is None else resistance),
        back_emf=per_wheel("back_emf", 0.0 if back_emf is None else back_emf, positive=back_emf is not None),
        supply_voltage=supply,
        offset=per_wheel("offset", offset, positive=False),
        direction=sign,
    )


def _motor_voltage(actuator: Actuator, effort):
    """V (..., N) at the motor from a voltage or duty effort (after the offset)."""
    u = effort - actuator.offset
    return u * actuator.supply_voltage if actuator.kind == "duty" else u


def motor_current(actuator: Actuator, effort, wheel_speed):
    """The motor current i (..., N) in A for an effort of kind current, voltage or duty.

    Arguments:
        actuator: the wheels' :class:`Actuator` (kind "current", "voltage" or "duty").
        effort: (..., N) the logged effort, in the kind's unit.
        wheel_speed: (..., N) rad/s, the wheel speeds (the back-EMF's; unused for "current").
    """
    if actuator.kind == "torque":
        raise InputError("actuator: an effort of kind 'torque' has no motor current")
    if actuator.kind == "current":
        return effort - actuator.offset
    motor_speed = actuator.direction * actuator.gear_ratio * wheel_speed
    return (_motor_voltage(actuator, effort) - actuator.back_emf * motor_speed) / actuator.resistance


def wheel_torque(actuator: Actuator, effort, wheel_speed=None):
    """The torque (..., N) in N·m at each wheel from the logged effort (module docstring).

    Arguments:
        actuator: the wheels' :class:`Actuator`.
        effort: (..., N) the logged effort in the kind's unit (N·m, A, V or duty).
        wheel_speed: (..., N) rad/s; needed for "voltage" and "duty" (back-EMF).
    """
    if actuator.kind == "torque":
        return actuator.direction * (effort - actuator.offset)
    if actuator.kind in ("voltage", "duty") and wheel_speed is None:
        raise InputError(f"wheel_speed: expected the wheel speeds (rad/s) for an effort of kind {actuator.kind!r}, "
                         "got none")
    gain = actuator.direction * actuator.efficiency * actuator.gear_ratio * actuator.torque_constant
    return gain * motor_current(actuator, effort, wheel_speed)


def effort_for_torque(actuator: Actuator, torque, wheel_speed=None):
    """The effort (..., N) that gives ``torque`` (N·m at the wheels) at ``wheel_speed``: the inverse
    of :func:`wheel_torque` (for simulating what a robot would log)."""
    if actuator.kind == "torque":
        return torque * actuator.direction + actuator.offset
    if actuator.kind in ("voltage", "duty") and wheel_speed is None:
        raise InputError(f"wheel_speed: expected the wheel speeds (rad/s) for an effort of kind {actuator.kind!r}, "
                         "got none")
    gain = actuator.direction * actuator.efficiency * actuator.gear_ratio * actuator.torque_constant
    current = torque / gain
    if actuator.kind == "current":
        return current + actuator.offset
    motor_speed = actuator.direction * actuator.gear_ratio * wheel_speed
    voltage = current * actuator.resistance + actuator.back_emf * motor_speed
    return (voltage / actuator.supply_voltage if actuator.kind == "duty" else voltage) + actuator.offset
