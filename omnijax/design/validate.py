"""Validation of a design: simulate the reference in closed loop, fit the logs, compare the errors.

:func:`simulate` runs :mod:`omnijax.synthetic`'s closed-loop simulator (computed-torque control
at 1 kHz, the sensors and their noise of a simulation spec) on the designed reference instead of
the spec's random sines; :func:`validate` fits each simulated log with ``omnijax.identify.fit``
and sets the fitted standard errors beside the predicted ones, and checks the limits on the
noise-free run (the wheel speeds and the torques the controller commands — for N > 3 wheels the
simulator's internal torques, which move nothing, are reported apart —, the body's speed,
acceleration, turn rate and angular acceleration by differences of the pose, the arena).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import Callable

import numpy as np

from omnijax import synthetic
from omnijax.design.limits import Limits
from omnijax.design.trajectory import Trajectory, sine_form

__all__ = ["simulation_spec", "simulate", "commanded_torques", "run_limits", "true_value", "Validation", "validate"]


def simulation_spec(sim_spec: dict, trajectory: Trajectory) -> dict:
    """The simulation spec that drives ``trajectory``: ``sim_spec`` (parsed) with its duration,
    start pose, fade-in and turn, one drive for every seed (``drive.seed`` 0) and a rate bound
    that admits the turn (the random drive's bounds are not applied to a given reference)."""
    spec = copy.deepcopy(synthetic.parse_spec(sim_spec))
    form = sine_form(trajectory)
    drive = spec["drive"]
    drive.update(start_pose=[float(v) for v in form["centre"]], ramp_s=float(form["ramp"]),
                 spin_rate_rad_s=float(form["spin"]), seed=0)
    drive["max_rate_rad_s"] = max(drive["max_rate_rad_s"], abs(float(form["spin"])) + 1.0)
    spec["duration_s"] = float(trajectory.basis.duration)
    spec.pop("log", None)
    return synthetic.parse_spec(spec)


def simulate(sim_spec: dict, trajectory: Trajectory, seeds) -> list:
    """Simulated logs of the robot of ``sim_spec`` tracking ``trajectory``: [(log, truth)] per noise seed.

    Arguments:
        sim_spec: a simulation spec (dict; :func:`omnijax.synthetic.parse_spec`'s keys): the
            robot, controller, rates, noise, clock and effort.
        trajectory: the designed reference.
        seeds: ints ≥ 0, one log each (same motion, their own noise and internal torques).
    """
    spec = simulation_spec(sim_spec, trajectory)
    form = sine_form(trajectory)
    drive = {"amp": form["amp"], "freq": form["freq"], "phase": form["phase"]}
    return synthetic.make_logs(spec, seeds, drive=drive)


def commanded_torques(robot, torques: np.ndarray) -> np.ndarray:
    """(T, N) the part of wheel torques (T, N) that moves the body: their projection onto the row
    space of the wrench map A diag(1/ρ) (all of them for N = 3; for N > 3 the internal torques,
    which push the wheels against each other, are what is left)."""
    from omnijax.robot import effective_geometry, wrench_matrix

    matrix = np.asarray(wrench_matrix(robot), float) / np.asarray(effective_geometry(robot)[1], float)[None, :]
    return torques @ (np.linalg.pinv(matrix) @ matrix).T


def run_limits(sim_spec: dict, trajectory: Trajectory, limits: Limits) -> tuple[dict, dict]:
    """The limits on the simulated run (noise-free: the motion, not the sensors).

    Wheel speeds and the torques the controller commands (feed-forward and feedback: the part of
    the applied torques that moves the body, with ``limits.torque_reserve`` added as the design
    adds it), through the spec's effort table where the log holds a current or voltage, at the
    joint samples; the body's speed, acceleration, rate and angular acceleration by central
    differences of the pose samples; the arena.

    Returns:
        ({limit: the largest value / limit}, {"internal_torque_nm": the largest internal torque
        on a wheel, "wheel_torque_applied": the largest applied |T| (internal torques included)
        / max_wheel_torque, None without that limit}).
    """
    from omnijax.actuators import wheel_torque
    from omnijax.design.limits import motor_ratios

    clean = simulation_spec(sim_spec, trajectory)
    clean["noise"] = {key: (0 if key == "encoder_counts_per_rev" else 0.0) for key in clean["noise"]}
    (log, _), = simulate(clean, trajectory, [0])
    speed = np.asarray(log.joints.velocity, float)
    effort = np.asarray(log.joints.effort, float)
    applied = np.asarray(wheel_torque(synthetic.effort_actuator(clean), effort, speed), float)
    torque = commanded_torques(synthetic.build_robot(clean), applied)
    pose = np.asarray(log.pose.pose, float)
    dt = float(np.median(np.diff(log.pose.time)))
    rate = np.gradient(pose, dt, axis=0)
    accel = np.gradient(rate, dt, axis=0)
    out = {}
    if limits.max_wheel_speed is not None:
        out["wheel_speed"] = float(np.abs(speed).max() / limits.max_wheel_speed)
    if limits.max_wheel_torque is not None:
        out["wheel_torque"] = float((np.abs(torque).max() + limits.torque_reserve) / limits.max_wheel_torque)
    out.update({name: float(np.max(value)) for name, value in motor_ratios(limits, torque, speed).items()})
    if limits.max_speed is not None:
        out["speed"] = float(np.hypot(rate[:, 0], rate[:, 1]).max() / limits.max_speed)
    if limits.max_accel is not None:
        out["accel"] = float(np.hypot(accel[:, 0], accel[:, 1]).max() / limits.max_accel)
    if limits.max_rate is not None:
        out["rate"] = float(np.abs(rate[:, 2]).max() / limits.max_rate)
    if limits.max_angular_accel is not None:
        out["angular_accel"] = float(np.abs(accel[:, 2]).max() / limits.max_angular_accel)
    for name, axis in (("arena_x", 0), ("arena_y", 1)):
        box = getattr(limits, name)
        if box is not None:
            low, high = box
            out[name] = float(np.abs(pose[:, axis] - 0.5 * (low + high)).max() / (0.5 * (high - low)))
    internal = {"internal_torque_nm": float(np.abs(applied - torque).max()),
                "wheel_torque_applied": None if limits.max_wheel_torque is None
                else float(np.abs(applied).max() / limits.max_wheel_torque)}
    return out, internal


@dataclasses.dataclass(frozen=True)
class Validation:
    """Fits of simulated logs of a design.

    Attributes:
        seeds: the noise seeds.
        predicted: {parameter: predicted standard error}.
        fitted: {parameter: (seeds,) the fits' standard errors (NaN where not identified)}.
        errors: {parameter: (seeds,) estimate − truth}.
        converged: (seeds,) bool.
        limits: {limit: the largest ratio on the simulated run} (:func:`run_limits`).
        internal: the simulated run's internal torques (:func:`run_limits`: their peak in N·m,
            and the applied torques' largest ratio to the wheel torque limit with them).
        seconds: wall time (simulation and fits).
    """

    seeds: tuple
    predicted: dict
    fitted: dict
    errors: dict
    converged: np.ndarray
    limits: dict
    internal: dict
    seconds: float

    def ratio(self) -> dict:
        """{parameter: median fitted standard error / predicted}."""
        return {name: float(np.nanmedian(self.fitted[name]) / value) for name, value in self.predicted.items()
                if name in self.fitted and value > 0}


def true_value(truth: dict, name: str) -> float:
    """The true value of the scalar parameter ``name`` ("mass", "wheel_radius[2]", "time_offset")
    in a simulated log's ``truth`` (a shared parameter of per-wheel values: their mean)."""
    base = name.split("[")[0]
    if base == "time_offset":
        return float(truth["clock_offset_s"])
    value = np.asarray(truth["robot"][base], float)
    if value.ndim == 0:
        return float(value)
    return float(value[int(name.split("[")[1].rstrip("]"))]) if "[" in name else float(np.mean(value))


def validate(sim_spec: dict, fit_spec, trajectory: Trajectory, predicted: dict, limits: Limits, seeds=(1,),
             progress: Callable | None = None) -> Validation:
    """Simulate ``trajectory`` for each noise seed, fit each log, and compare with ``predicted``.

    Arguments:
        sim_spec: the simulation spec (the robot's truth, sensors, controller).
        fit_spec: the ``omnijax.identify.FitSpec`` the logs are fitted with.
        trajectory: the designed reference.
        predicted: {parameter: predicted standard error} (``Design.standard_errors``).
        limits: checked on the noise-free run.
        seeds: noise seeds (ints ≥ 0).
        progress: optional callable progress(done, total) after each fit.
    """
    from omnijax.identify import fit

    started = time.perf_counter()
    seeds = tuple(int(s) for s in seeds)
    logs = simulate(sim_spec, trajectory, seeds)
    fitted = {name: np.full(len(seeds), np.nan) for name in predicted}
    errors = {name: np.full(len(seeds), np.nan) for name in predicted}
    converged = np.zeros(len(seeds), bool)
    for k, (log, truth) in enumerate(logs):
        result = fit(log, fit_spec)
        converged[k] = result.converged
        for p in result.parameters:
            if p.name in fitted and p.standard_error is not None:
                fitted[p.name][k] = p.standard_error
                errors[p.name][k] = p.value - true_value(truth, p.name)
        if progress is not None:
            progress(k + 1, len(seeds))
    on_run, internal = run_limits(sim_spec, trajectory, limits)
    return Validation(seeds=seeds, predicted=dict(predicted), fitted=fitted, errors=errors, converged=converged,
                      limits=on_run, internal=internal, seconds=time.perf_counter() - started)
