"""Design specs (TOML): the robot and its log, the trajectory's form, the limits, the objective.

A spec names two others, each relative to the spec's folder, and adds six tables (every key
optional but ``simulation`` and ``fit``; see ``docs/design.md``)::

    simulation = "omni3.toml"          # a simulation spec: the nominal robot, the log's noise and
                                       # rates, the controller (what the validation simulates)
    fit = "../fitting/omni3.toml"      # a fit spec: which parameters the fit frees, its method

    [trajectory]
    duration_s = 60.0                  # s
    min_frequency_hz = 0.1             # the sines: every k / duration_s Hz in [min, max]
    max_frequency_hz = 1.2
    ramp_s = 2.0                       # s, the fade-in from rest
    start_pose = [1.0, -0.5, 0.3]      # [x m, y m, φ rad]; default the simulation's drive.start_pose

    [limits]                           # each optional: no key, no limit
    max_wheel_speed_rad_s = 25.0
    max_wheel_torque_nm = 1.1
    max_current_a = 10.0               # through [actuator] (or the simulation's [effort])
    max_voltage_v = 12.0               # voltage or duty actuators
    max_duty = 1.0                     # duty actuators
    max_speed_m_s = 0.8
    max_accel_m_s2 = 2.5
    max_rate_rad_s = 3.0
    max_angular_accel_rad_s2 = 8.0
    arena_x_m = [0.4, 1.6]             # the box the body's reference point stays in
    arena_y_m = [-1.1, 0.1]
    torque_reserve_nm = 0.0            # headroom on every wheel's torque (and motor) limit for
                                       # torques the reference does not command (internal ones)

    [actuator]                         # a fit spec's [torque] keys: source = "current" | "voltage" | "duty",
    source = "current"                 # torque_constant, gear_ratio, efficiency, resistance, back_emf,
    torque_constant = 0.025            # supply_voltage, offset, direction

    [objective]
    criterion = "d"                    # "d": D-optimal (log det); "a": A-optimal on `parameters`
    parameters = ["wheel_inertia"]     # A: the parameters whose relative variances are summed (default: all free)

    [optimizer]
    iterations = 300
    learning_rate = 0.03
    rate_hz = 25.0                     # the design's time grid
    margin = 0.02                      # the fraction of each limit the optimisation keeps free
    seed = 0

    [validation]
    seeds = 1                          # simulated logs fitted by `omnijax design` (0: none)

Unknown keys and bad values raise :class:`omnijax.errors.SpecError` naming the file, the table
and the key, with what was expected and what was found.
"""

from __future__ import annotations

import dataclasses
import math
import types
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from omnijax.errors import InputError, SpecError, read_toml

__all__ = ["DesignSpec", "load_spec", "parse_spec", "TABLES"]

_LIMIT_KEYS = ("max_wheel_speed_rad_s", "max_wheel_torque_nm", "max_current_a", "max_voltage_v", "max_duty",
               "max_speed_m_s", "max_accel_m_s2", "max_rate_rad_s", "max_angular_accel_rad_s2", "arena_x_m", "arena_y_m",
               "torque_reserve_nm")
_ACTUATOR_KEYS = ("source", "torque_constant", "gear_ratio", "efficiency", "resistance", "back_emf", "supply_voltage",
                  "offset", "direction")
TABLES = {
    "trajectory": ("duration_s", "min_frequency_hz", "max_frequency_hz", "ramp_s", "start_pose"),
    "limits": _LIMIT_KEYS,
    "actuator": _ACTUATOR_KEYS,
    "objective": ("criterion", "parameters"),
    "optimizer": ("iterations", "learning_rate", "rate_hz", "margin", "seed"),
    "validation": ("seeds",),
}
_TOP = ("name", "description", "simulation", "fit") + tuple(TABLES)
MAX_FREQUENCIES = 400  # per axis: beyond this the design's step grows without adding a usable degree of freedom


@dataclasses.dataclass(frozen=True)
class DesignSpec:
    """A checked design spec.

    Attributes:
        name: the design's name (default the spec file's stem).
        source: the spec's path ("<dict>" for a dict).
        simulation: the parsed simulation spec (``omnijax.synthetic.parse_spec``).
        simulation_path, fit_path: where they came from.
        fit: the ``omnijax.identify.FitSpec``.
        problem: the :class:`omnijax.design.information.Problem` (nominal robot, free
            parameters, noise, rates, odometry window).
        basis: the :class:`omnijax.design.trajectory.Basis`.
        limits: the :class:`omnijax.design.limits.Limits`.
        criterion: "d" or "a"; parameters: the A criterion's names.
        iterations, learning_rate, rate_hz, margin, seed: the optimiser's settings.
        validation_seeds: the noise seeds ``omnijax design`` simulates and fits.
        settings: the spec's tables as given (for the report).
    """

    name: str
    source: str
    simulation: dict
    simulation_path: str
    fit_path: str
    fit: Any
    problem: Any
    basis: Any
    limits: Any
    criterion: str
    parameters: tuple
    iterations: int
    learning_rate: float
    rate_hz: float
    margin: float
    seed: int
    validation_seeds: tuple
    settings: dict


class _Where:
    def __init__(self, source: str):
        self.source = source

    def error(self, table: str, key: str, expected: str, got) -> SpecError:
        where = f"[{table}] {key}" if table else key
        return SpecError(f"design spec {self.source}: {where}: expected {expected}, got {got!r}")


def _number(where, table, key, value, *, positive=False, low=None, high=None, integer=False):
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not ok or (not integer and not math.isfinite(value)):
        raise where.error(table, key, kind + (" > 0" if positive else ""), value)
    if positive and not value > 0:
        raise where.error(table, key, f"{kind} > 0", value)
    if low is not None and value < low:
        raise where.error(table, key, f"{kind} >= {low}", value)
    if high is not None and value > high:
        raise where.error(table, key, f"{kind} <= {high}", value)
    return float(value) if not integer else int(value)


def _pair(where, table, key, value):
    if not isinstance(value, list) or len(value) != 2:
        raise where.error(table, key, "a pair [low, high] in m", value)
    low, high = (_number(where, table, f"{key}[{i}]", v) for i, v in enumerate(value))
    if not low < high:
        raise where.error(table, key, "low < high", value)
    return (low, high)


def _table(where, raw: Mapping, name: str) -> dict:
    value = raw.get(name, {})
    if not isinstance(value, dict):
        raise where.error("", name, f"a table [{name}]", value)
    for key in value:
        if key not in TABLES[name]:
            raise SpecError(f"design spec {where.source}: [{name}] {key}: unknown key "
                            f"(expected one of {', '.join(TABLES[name])})")
    return value


def _path(where, raw: Mapping, key: str, base: Path) -> Path:
    if key not in raw:
        raise where.error("", key, f"the path of a {key} spec (it is required)", None)
    value = raw[key]
    if not isinstance(value, str) or not value:
        raise where.error("", key, f"the path of a {key} spec", value)
    path = base / value
    if not path.is_file():
        raise where.error("", key, f"an existing file (looked for {path})", value)
    return path


def _actuator(where, table: dict, sim: dict, n: int):
    """The actuator an effort limit is read through: [actuator], else the simulation's [effort]."""
    from omnijax import synthetic
    from omnijax.actuators import make_actuator

    if not table:
        return synthetic.effort_actuator(sim)
    values = dict(table)
    source = values.pop("source", "current")
    if source not in ("current", "voltage", "duty"):
        raise where.error("actuator", "source", "one of 'current', 'voltage', 'duty'", source)
    try:
        return make_actuator(source, n, **values)
    except (InputError, TypeError) as error:
        key, _, rest = str(error).partition(": ")
        raise SpecError(f"design spec {where.source}: [actuator] {key}: {rest}") from None


_EFFORT_LIMITS = {"max_current_a": ("max_current", ("current", "voltage", "duty")),
                  "max_voltage_v": ("max_voltage", ("voltage", "duty")),
                  "max_duty": ("max_duty", ("duty",))}


def _limits(where, table: dict, actuator_table: dict, sim: dict, n: int):
    from omnijax.design.limits import Limits

    values: dict[str, Any] = {}
    for key, field in (("max_wheel_speed_rad_s", "max_wheel_speed"), ("max_wheel_torque_nm", "max_wheel_torque"),
                       ("max_speed_m_s", "max_speed"), ("max_accel_m_s2", "max_accel"), ("max_rate_rad_s", "max_rate"),
                       ("max_angular_accel_rad_s2", "max_angular_accel")):
        if key in table:
            values[field] = _number(where, "limits", key, table[key], positive=True)
    for key, field in (("arena_x_m", "arena_x"), ("arena_y_m", "arena_y")):
        if key in table:
            values[field] = _pair(where, "limits", key, table[key])
    if "torque_reserve_nm" in table:
        reserve = _number(where, "limits", "torque_reserve_nm", table["torque_reserve_nm"], low=0.0)
        if not any(key in table for key in ("max_wheel_torque_nm", *_EFFORT_LIMITS)):
            raise where.error("limits", "torque_reserve_nm", "a torque or motor limit beside it (max_wheel_torque_nm, "
                              + ", ".join(_EFFORT_LIMITS) + ")", reserve)
        if "max_wheel_torque" in values and reserve >= values["max_wheel_torque"]:
            raise where.error("limits", "torque_reserve_nm", f"a reserve < max_wheel_torque_nm = {values['max_wheel_torque']:g}",
                              reserve)
        values["torque_reserve"] = reserve
    effort = [key for key in _EFFORT_LIMITS if key in table]
    if effort or actuator_table:
        actuator = _actuator(where, actuator_table, sim, n)
        for key in effort:
            field, kinds = _EFFORT_LIMITS[key]
            if actuator.kind not in kinds:
                raise where.error("limits", key, f"an actuator of source {' or '.join(map(repr, kinds))} "
                                  "([actuator], or the simulation's [effort])", f"source {actuator.kind!r}")
            values[field] = _number(where, "limits", key, table[key], positive=True)
        values["actuator"] = actuator
    return Limits(**values)


def parse_spec(raw: Mapping, *, source: str = "<dict>", base: Path | str = ".") -> DesignSpec:
    """Check a design spec given as a dict (as ``tomllib`` reads it) and build its parts.

    Arguments:
        raw: the spec's tables.
        source: what to call it in errors.
        base: the folder ``simulation`` and ``fit`` are relative to.

    Raises:
        SpecError: an unknown key or a bad value (named), or a simulation or fit spec that
            does not load or whose robots do not match.
    """
    from omnijax import synthetic
    from omnijax.design.information import Noise, Rates, make_problem
    from omnijax.design.trajectory import Basis, harmonics
    from omnijax.identify import load_spec as load_fit_spec
    from omnijax.identify.kinematic import kinematic_window
    from omnijax.identify.parameters import TABLE
    from omnijax.identify.problem import layout_of

    where = _Where(source)
    if not isinstance(raw, Mapping):
        raise SpecError(f"design spec {source}: expected a table of sections, got {type(raw).__name__}")
    for key in raw:
        if key not in _TOP:
            raise SpecError(f"design spec {source}: {key}: unknown key (expected one of {', '.join(_TOP)})")
    base = Path(base)
    sim_path, fit_path = _path(where, raw, "simulation", base), _path(where, raw, "fit", base)
    sim = synthetic.load_spec(sim_path)
    fit = load_fit_spec(fit_path)
    robot = synthetic.build_robot(sim)
    if fit.robot.n_wheels != robot.n_wheels:
        raise where.error("", "fit", f"a fit spec of the simulation's {robot.n_wheels}-wheel robot",
                          f"{fit_path} ({fit.robot.n_wheels} wheels)")
    name = raw.get("name", Path(source).stem if source != "<dict>" else "design")
    if not isinstance(name, str) or not name:
        raise where.error("", "name", "a string", name)

    tr = _table(where, raw, "trajectory")
    duration = _number(where, "trajectory", "duration_s", tr.get("duration_s", 60.0), positive=True)
    low = _number(where, "trajectory", "min_frequency_hz", tr.get("min_frequency_hz", 0.1), positive=True)
    high = _number(where, "trajectory", "max_frequency_hz", tr.get("max_frequency_hz", 1.2), positive=True)
    if high < low:
        raise where.error("trajectory", "max_frequency_hz", f"a number >= min_frequency_hz = {low}", high)
    ramp = _number(where, "trajectory", "ramp_s", tr.get("ramp_s", 2.0), positive=True)
    if ramp >= duration:
        raise where.error("trajectory", "ramp_s", f"a number < duration_s = {duration}", ramp)
    start = tr.get("start_pose", sim["drive"]["start_pose"])
    if not isinstance(start, list) or len(start) != 3:
        raise where.error("trajectory", "start_pose", "[x m, y m, φ rad]", start)
    start = tuple(_number(where, "trajectory", f"start_pose[{i}]", v) for i, v in enumerate(start))
    frequencies = harmonics(duration, low, high)
    if not frequencies:
        raise where.error("trajectory", "max_frequency_hz", f"a band that holds some k / duration_s = k / {duration:g} Hz",
                          high)
    if len(frequencies) > MAX_FREQUENCIES:
        raise where.error("trajectory", "max_frequency_hz", f"at most {MAX_FREQUENCIES} sines per axis "
                          f"(k / duration_s in [min, max])", f"{high} ({len(frequencies)} sines)")
    basis = Basis(frequencies, start, ramp, duration)

    limits = _limits(where, _table(where, raw, "limits"), _table(where, raw, "actuator"), sim, robot.n_wheels)
    for box, axis in ((limits.arena_x, 0), (limits.arena_y, 1)):
        if box is not None and not box[0] < start[axis] < box[1]:
            raise where.error("trajectory", "start_pose", f"a start inside the arena {'xy'[axis]} in {list(box)}",
                              list(start))

    free_names = tuple(n for n in TABLE if fit.parameters[n].free)
    objective = _table(where, raw, "objective")
    criterion = objective.get("criterion", "d")
    if criterion not in ("d", "a"):
        raise where.error("objective", "criterion", "'d' (D-optimal) or 'a' (A-optimal)", criterion)
    parameters = objective.get("parameters", [])
    if not isinstance(parameters, list) or not all(isinstance(p, str) for p in parameters):
        raise where.error("objective", "parameters", "a list of parameter names", parameters)
    for p in parameters:
        if p not in free_names:
            raise where.error("objective", "parameters", f"parameters the fit frees ({', '.join(free_names)})", p)

    opt = _table(where, raw, "optimizer")
    iterations = _number(where, "optimizer", "iterations", opt.get("iterations", 300), integer=True, low=1)
    learning_rate = _number(where, "optimizer", "learning_rate", opt.get("learning_rate", 0.03), positive=True, high=1.0)
    rate_hz = _number(where, "optimizer", "rate_hz", opt.get("rate_hz", 25.0), positive=True)
    if rate_hz < 4.0 * high:
        raise where.error("optimizer", "rate_hz", f"a grid of at least 4 × max_frequency_hz = {4 * high:g} Hz", rate_hz)
    margin = _number(where, "optimizer", "margin", opt.get("margin", 0.02), low=0.0, high=0.5)
    seed = _number(where, "optimizer", "seed", opt.get("seed", 0), integer=True, low=0)
    count = _number(where, "validation", "seeds", _table(where, raw, "validation").get("seeds", 1), integer=True, low=0)

    noise = sim["noise"]
    window = kinematic_window(fit, types.SimpleNamespace(pose=types.SimpleNamespace(time=np.array([0.0, duration])),
                                                         joints=None))
    problem = make_problem(robot, layout_of(fit), free_names,
                           Noise(noise["pose_position_m"], noise["pose_angle_rad"], noise["effort_nm"]),
                           Rates(sim["rates"]["pose_hz"], sim["rates"]["joint_hz"]),
                           time_offset=sim["clock"]["offset_s"], window=window,
                           covariance_block=fit.method.covariance_block)
    if min(problem.noise.pose_position, problem.noise.pose_heading, problem.noise.torque) <= 0:
        raise SpecError(f"design spec {source}: simulation {sim_path}: [noise] pose_position_m, pose_angle_rad and "
                        "effort_nm must be > 0: a noise-free sensor gives unbounded information")
    settings = {key: raw[key] for key in raw}
    return DesignSpec(name=name, source=source, simulation=sim, simulation_path=str(sim_path), fit_path=str(fit_path),
                      fit=fit, problem=problem, basis=basis, limits=limits, criterion=criterion,
                      parameters=tuple(parameters), iterations=iterations, learning_rate=learning_rate, rate_hz=rate_hz,
                      margin=margin, seed=seed, validation_seeds=tuple(range(1, count + 1)), settings=settings)


def load_spec(path) -> DesignSpec:
    """Read and check a design spec TOML file (:func:`parse_spec`; paths in it are relative to its folder).

    Raises:
        SpecError: an unreadable file, invalid TOML, an unknown key or a bad value (named).
    """
    path = Path(path)
    raw = read_toml(path, "design spec")
    return parse_spec(raw, source=str(path), base=path.parent)
