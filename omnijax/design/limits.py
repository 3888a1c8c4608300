"""The robot's limits on a reference: wheel speed and torque (or motor effort), body motion, arena.

Each limit is a ratio r(t) = value / limit along the reference (≤ 1 where it holds): the wheel
speeds ω = K ν and the inverse-dynamics torques T (minimum-norm forces, friction, wheel
inertia; :func:`omnijax.wheel_torques`) of the nominal robot, and what the motors of an
:class:`omnijax.actuators.Actuator` need for T at ω (``omnijax.actuators.effort_for_torque``):
the current i = T / (s η G k_t), the voltage R i + k_e s G ω and the duty (the voltage over the
supply's); the body's speed |(ẋ, ẏ)| and acceleration |(ẍ, ÿ)|, its turn rate |φ̇| and angular
acceleration |φ̈|; and the arena, |x − x_mid| / half-width (and y), for the reference point of
the body.

The torques are the ones the reference commands. A robot of N > 3 wheels whose wheel
controllers also push against each other (internal torques, in the null space of the wheels'
wrench map: they move nothing, so no reference can predict or avoid them) needs headroom for
them: ``torque_reserve`` adds its worst case to every wheel's |T| (and its current R / |s η G k_t|
to the voltage), so the limits hold for any internal torque up to that size.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from omnijax.actuators import effort_for_torque, motor_current
from omnijax.design.trajectory import Trajectory, states
from omnijax.dynamics import wheel_torques
from omnijax.kinematics import wheel_speeds_world

__all__ = ["Limits", "ratios", "motor_ratios", "worst", "NAMES"]

# name -> (Limits field, unit): the order the limits are reported in
NAMES = {
    "wheel_speed": ("max_wheel_speed", "rad/s"),
    "wheel_torque": ("max_wheel_torque", "N·m"),
    "current": ("max_current", "A"),
    "voltage": ("max_voltage", "V"),
    "duty": ("max_duty", "1"),
    "speed": ("max_speed", "m/s"),
    "accel": ("max_accel", "m/s²"),
    "rate": ("max_rate", "rad/s"),
    "angular_accel": ("max_angular_accel", "rad/s²"),
    "arena_x": ("arena_x", "m"),
    "arena_y": ("arena_y", "m"),
}


@dataclasses.dataclass(frozen=True)
class Limits:
    """Bounds on a reference; None: no bound (every field but ``actuator`` is static).

    Attributes:
        max_wheel_speed: rad/s, on each |ω_i|.
        max_wheel_torque: N·m, on each |T_i| at the wheel.
        max_current: A, on each motor's |i| (an actuator with a torque constant).
        max_voltage: V, on each motor's |V| (a "voltage" or "duty" actuator).
        max_duty: on each motor's |duty| (a "duty" actuator).
        actuator: the :class:`omnijax.actuators.Actuator` the motor limits are read through.
        max_speed: m/s, on |(ẋ, ẏ)|; max_accel: m/s², on |(ẍ, ÿ)|.
        max_rate: rad/s, on |φ̇|; max_angular_accel: rad/s², on |φ̈|.
        arena_x, arena_y: (low, high) m, the box the body's reference point stays in.
        torque_reserve: N·m ≥ 0, headroom kept on every wheel's torque, current, voltage and
            duty limit for torques the reference does not command (module docstring).
    """

    max_wheel_speed: float | None = None
    max_wheel_torque: float | None = None
    max_current: float | None = None
    max_voltage: float | None = None
    max_duty: float | None = None
    actuator: Any = None
    max_speed: float | None = None
    max_accel: float | None = None
    max_rate: float | None = None
    max_angular_accel: float | None = None
    arena_x: tuple[float, float] | None = None
    arena_y: tuple[float, float] | None = None
    torque_reserve: float = 0.0


jax.tree_util.register_dataclass(
    Limits, data_fields=["actuator"],
    meta_fields=["max_wheel_speed", "max_wheel_torque", "max_current", "max_voltage", "max_duty", "max_speed", "max_accel", "max_rate",
                 "max_angular_accel", "arena_x", "arena_y", "torque_reserve"])


def ratios(limits: Limits, robot, trajectory: Trajectory, t) -> dict:
    """{limit name: (T, ...) value / limit} for every limit that is set, at times t (T,) s.

    Arguments:
        limits: the :class:`Limits`.
        robot: the nominal robot.
        trajectory: the reference.
        t: (T,) s.
    """
    pose, rate, accel = states(trajectory, jnp.asarray(t))
    out = {}
    speeds = wheel_speeds_world(robot, pose, rate)
    if limits.max_wheel_speed is not None:
        out["wheel_speed"] = jnp.abs(speeds) / limits.max_wheel_speed
    motors = (limits.max_current, limits.max_voltage, limits.max_duty)
    if limits.max_wheel_torque is not None or any(m is not None for m in motors):
        torques = wheel_torques(robot, pose, rate, accel)
        if limits.max_wheel_torque is not None:
            out["wheel_torque"] = (jnp.abs(torques) + limits.torque_reserve) / limits.max_wheel_torque
        out.update(motor_ratios(limits, torques, speeds))
    if limits.max_speed is not None:
        out["speed"] = jnp.hypot(rate[:, 0], rate[:, 1]) / limits.max_speed
    if limits.max_accel is not None:
        out["accel"] = jnp.hypot(accel[:, 0], accel[:, 1]) / limits.max_accel
    if limits.max_rate is not None:
        out["rate"] = jnp.abs(rate[:, 2]) / limits.max_rate
    if limits.max_angular_accel is not None:
        out["angular_accel"] = jnp.abs(accel[:, 2]) / limits.max_angular_accel
    for name, axis in (("arena_x", 0), ("arena_y", 1)):
        box = getattr(limits, name)
        if box is not None:
            low, high = box
            out[name] = jnp.abs(pose[:, axis] - 0.5 * (low + high)) / (0.5 * (high - low))
    return out


def motor_ratios(limits: Limits, torques, speeds) -> dict:
    """{"current" | "voltage" | "duty": (..., N) value / limit} of the motors for wheel torques
    (..., N) N·m at wheel speeds (..., N) rad/s, for the motor limits that are set, each with
    the worst case of ``limits.torque_reserve`` added (module docstring)."""
    out = {}
    a = limits.actuator
    if limits.max_current is None and limits.max_voltage is None and limits.max_duty is None:
        return out
    effort = effort_for_torque(a, torques, speeds)
    current = motor_current(a, effort, speeds)
    # what the reserve's torque draws: |i| grows by it over |s η G k_t| whatever its sign
    extra = limits.torque_reserve / jnp.abs(a.direction * a.efficiency * a.gear_ratio * a.torque_constant)
    if limits.max_current is not None:
        out["current"] = (jnp.abs(current) + extra) / limits.max_current
    if limits.max_voltage is not None or limits.max_duty is not None:
        voltage = jnp.abs(current * a.resistance + a.back_emf * a.direction * a.gear_ratio * speeds) + extra * a.resistance
        if limits.max_voltage is not None:
            out["voltage"] = voltage / limits.max_voltage
        if limits.max_duty is not None:
            out["duty"] = voltage / a.supply_voltage / limits.max_duty
    return out


def worst(limits: Limits, robot, trajectory: Trajectory, t) -> dict:
    """{limit name: the largest ratio over t} (host floats)."""
    return {name: float(jnp.max(value)) for name, value in ratios(limits, robot, trajectory, t).items()}
