"""TOML sweep specs: a grid of wheel layouts, a trajectory set, limits and the ranking metric.

A spec (see ``benchmarks/sweeps/*.toml``)::

    [robots]                      # every value: a number, a list, or {min, max, num[, log]}
    layout = ["omni", "mecanum"]  # omni: n_wheels, wheel_distance, angle_offset
    n_wheels = [3, 4, 5, 6]       # mecanum: half_length, half_width
    wheel_radius = {min = 0.03, max = 0.08, num = 6}
    wheel_distance = 0.2
    half_length = 0.2
    half_width = 0.15
    mass = 10.0                   # also: inertia, roller_angle, rolling_friction,
                                  # wheel_inertia, viscous_friction, friction_width

    [trajectories]
    duration = 10.0               # s
    rate = 100.0                  # Hz (dt = 1/rate)
    seed = 0
    [[trajectories.sines]]        # count, n_terms, amplitude = [m, m, rad], frequency = [min, max] Hz
    count = 50
    [[trajectories.circles]]      # count, radius, speed, heading, heading0, spin_rate
    count = 10
    [[trajectories.figure_eights]]  # count, size, period, heading, heading0, spin_rate
    count = 10

    [limits]
    max_wheel_speed = 60.0        # rad/s
    max_torque = 1.5              # N·m

    [sweep]
    metric = "peak_torque"        # one of omnijax.sweep.METRICS (or a capability metric)
    top = 10
    dtype = "float32"
    chunk_robots = 4096           # optional; default from memory_budget_mb
    memory_budget_mb = 256

Capability sweeps (:mod:`omnijax.sweep.capability`) add three optional pieces::

    [capability]                  # the largest feasible scales and the envelopes
    metrics = ["speed_scale", "accel_scale", "envelope"]   # (default: all three)
    directions = 72               # envelope: directions of travel
    speeds = 9                    # envelope: points of the speed grid
    design_metrics = true         # false: skip the design metrics (peak_torque, ...)

    [actuator]                    # the wheels' motor, for current and voltage limits
    torque_constant = 0.025       # N·m/A; gear_ratio (1), efficiency (1)
    resistance = 1.2              # Ω  } with back_emf, needed for max_voltage
    back_emf = 0.025              # V·s/rad
    max_current = 8.0             # A
    max_voltage = 12.0            # V

    [robots]
    mass_per_wheel = 0.4          # kg a wheel: mass = robots.mass + mass_per_wheel × N

    [[trajectories.logs]]         # windows of duration s cut from a recorded pose track
    path = "run.mcap"             # relative to the spec's folder
    smoothing = 0.25              # s, the Savitzky–Golay window of the derivatives
    count = 4                     # at most this many windows (default: all that fit)
    start = 0.0                   # s after the pose track's first sample
    pose_topic = "/tf"            # optional, as a fit spec's [log]; also child_frame

The robot grid is the Cartesian product of every listed value, per layout, over the keys that
layout takes; in the trajectory tables a (min, max) pair is drawn uniformly per trajectory.
Each point of the grid is a robot table of :mod:`omnijax.robot_table` (the keys of fit and
simulation specs), checked and built by :func:`~omnijax.robot_table.robot_from_table` with
:data:`DEFAULTS`; a sweep grids the layouts "omni" and "mecanum". ``builder`` is the deprecated
name of ``layout``. Unknown keys, keys no chosen layout takes, and bad values raise
:class:`SpecError` naming the key.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np

from omnijax.errors import InputError, SpecError, read_toml
from omnijax.robot import Robot
from omnijax.robot_table import (LAYOUT_KEYS, LAYOUTS, check_keys, parse_table, resolve_deprecated, robot_from_table,
                                 wheel_count)
from omnijax.sweep import trajectories as traj
from omnijax.sweep.capability import CAPABILITY_METRICS, ENVELOPE_METRICS, DriveLimits, drive_limits
from omnijax.sweep.core import METRICS, Limits

__all__ = ["SweepSpec", "CapabilitySpec", "load_spec", "grid", "build_robots", "build_trajectories", "SWEEP_LAYOUTS",
           "DEFAULTS", "CAPABILITY_KEYS", "ACTUATOR_KEYS", "LOG_KEYS"]

# The layouts whose keys take one number per robot: a list in [robots] is a grid axis, so
# "seed" and "custom" (lists of wheel angles) cannot be gridded.
SWEEP_LAYOUTS = ("omni", "mecanum")
# What a layout of the grid gets for a required key [robots] leaves out (the other keys have
# the builders' defaults: inertia ½ M R², no friction, the layout's roller angles, ...).
DEFAULTS = {"n_wheels": 3, "wheel_distance": 0.2, "half_length": 0.2, "half_width": 0.15,
            "wheel_radius": 0.05, "mass": 10.0}
TRAJECTORY_KEYS = {
    "sines": ("count", "n_terms", "amplitude", "frequency"),
    "circles": ("count", "radius", "speed", "heading", "heading0", "spin_rate"),
    "figure_eights": ("count", "size", "period", "heading", "heading0", "spin_rate"),
}
SWEEP_KEYS = ("metric", "top", "dtype", "chunk_robots", "memory_budget_mb", "feasible_only")
CAPABILITY_KEYS = ("metrics", "directions", "speeds", "design_metrics")
CAPABILITY_CHOICES = ("speed_scale", "accel_scale", "envelope")
ACTUATOR_KEYS = ("torque_constant", "gear_ratio", "efficiency", "resistance", "back_emf", "max_current", "max_voltage")
LOG_KEYS = ("path", "count", "smoothing", "start", "pose_topic", "child_frame")
PER_WHEEL_MASS = "mass_per_wheel"  # [robots]: kg a wheel, added N times to robots.mass
SAVGOL_ORDER = 3  # log trajectories: cubic local fits, so the acceleration is not biased by a quadratic's
MAX_ROBOTS = 10_000_000  # a grid larger than this is almost surely a typo in a range


@dataclasses.dataclass(frozen=True)
class CapabilitySpec:
    """The [capability] and [actuator] tables, parsed.

    Attributes:
        metrics: a subset of ("speed_scale", "accel_scale", "envelope") (the first two come
            from one call of :func:`~omnijax.sweep.capability.capability`).
        directions, speeds: the envelope's grid.
        design_metrics: also evaluate the design metrics of :data:`~omnijax.sweep.METRICS`.
        limits: the :class:`~omnijax.sweep.capability.DriveLimits` of [limits] and [actuator].
        actuator: the [actuator] table as given (None: none).
    """

    metrics: tuple[str, ...] = CAPABILITY_CHOICES
    directions: int = 72
    speeds: int = 9
    design_metrics: bool = True
    limits: DriveLimits = DriveLimits()
    actuator: dict | None = None


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec.

    Attributes:
        robots: dict key -> list of values (``layout`` included), the grid's axes.
        trajectories: the [trajectories] table as given (validated).
        limits: :class:`Limits`.
        metric: ranking metric name; top: rows in the table; feasible_only: rank layouts that
            meet the limits first.
        dtype: "float32" or "float64"; chunk_robots: int or None; memory_budget: bytes.
        source: where the spec came from.
        capability: the [capability] and [actuator] tables (None: no capability sweep).
    """

    robots: dict[str, list]
    trajectories: dict[str, Any]
    limits: Limits
    metric: str = "peak_torque"
    top: int = 10
    feasible_only: bool = True
    dtype: str = "float32"
    chunk_robots: int | None = None
    memory_budget: int = 256 * 2**20
    source: str = "<dict>"
    capability: CapabilitySpec | None = None


def _error(source: str, key: str, message: str) -> SpecError:
    return SpecError(f"sweep spec {source}: {key}: {message}")


def _number(source, key, value, *, integer=False, positive=False, nonnegative=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _error(source, key, f"expected a number, got {value!r}")
    if integer and int(value) != value:
        raise _error(source, key, f"expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise _error(source, key, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise _error(source, key, f"expected a number > 0, got {value!r}")
    if nonnegative and value < 0:
        raise _error(source, key, f"expected a number >= 0, got {value!r}")
    return int(value) if integer else float(value)


def _axis(source, key, value, *, integer=False) -> list:
    """A grid axis: a number, a list of values, or {min, max, num[, log]} (values checked later)."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"min", "max", "num", "log"})
        if unknown:
            raise _error(source, f"{key}.{unknown[0]}", "unknown key (a range takes min, max, num, log)")
        for needed in ("min", "max", "num"):
            if needed not in value:
                raise _error(source, key, f"a range needs min, max and num; {needed} is missing")
        low = _number(source, f"{key}.min", value["min"])
        high = _number(source, f"{key}.max", value["max"])
        num = _number(source, f"{key}.num", value["num"], integer=True, positive=True)
        if high < low:
            raise _error(source, key, f"expected min <= max, got {low} > {high}")
        if value.get("log", False):
            if low <= 0:
                raise _error(source, key, "a log range needs min > 0")
            values = np.geomspace(low, high, num)
        else:
            values = np.linspace(low, high, num)
        return [int(round(v)) for v in values] if integer else [float(v) for v in values]
    items = value if isinstance(value, list) else [value]
    if not items:
        raise _error(source, key, "expected at least one value, got an empty list")
    return list(items)


def _parse_robots(source, table, notes) -> dict[str, list]:
    """The grid's axes: key -> values, ``layout`` first; every value checked as a robot table's."""
    if not isinstance(table, dict):
        raise _error(source, "[robots]", "expected a table")
    prefix = f"sweep spec {source}: robots."
    table = resolve_deprecated(table, prefix=prefix, notes=notes)
    layouts = _axis(source, "robots.layout", table.get("layout", "omni"))
    for name in layouts:
        if name in LAYOUTS and name not in SWEEP_LAYOUTS:
            raise SpecError(f"{prefix}layout: expected one of {', '.join(map(repr, SWEEP_LAYOUTS))} (a sweep grids "
                            f"layouts of one number per key), got {name!r}")
        # Any other name that is no layout gets the robot table's message, as in every spec.
        parse_table({"layout": name}, prefix=prefix, defaults=DEFAULTS)
    robots = {"layout": list(dict.fromkeys(layouts))}
    check_keys(table, robots["layout"], prefix=prefix, extra_keys=(PER_WHEEL_MASS,))
    for key, value in table.items():
        if key == "layout":
            continue
        values = _axis(source, f"robots.{key}", value, integer=key == "n_wheels")
        if key == PER_WHEEL_MASS:
            robots[key] = [_number(source, f"robots.{key}", v, nonnegative=True) for v in values]
            continue
        # Each value alone in a robot table of every layout that takes it: the same checks
        # and messages as fit and simulation specs, without building the whole grid here.
        for layout in robots["layout"]:
            if key in LAYOUT_KEYS[layout]:
                for item in values:
                    parse_table({"layout": layout, key: item}, prefix=prefix, defaults=DEFAULTS)
        robots[key] = values
    return robots


def _parse_trajectories(source, table) -> dict:
    if not isinstance(table, dict):
        raise _error(source, "[trajectories]", "expected a table")
    known = {"duration", "rate", "seed", "logs"} | set(TRAJECTORY_KEYS)
    for key in table:
        if key not in known:
            raise _error(source, f"trajectories.{key}", f"unknown key (known: {', '.join(sorted(known))})")
    out = {
        "duration": _number(source, "trajectories.duration", table.get("duration", 10.0), positive=True),
        "rate": _number(source, "trajectories.rate", table.get("rate", 100.0), positive=True),
        "seed": _number(source, "trajectories.seed", table.get("seed", 0), integer=True, nonnegative=True),
    }
    if out["duration"] * out["rate"] < 2:
        raise _error(source, "trajectories.duration", "expected at least 2 samples (duration × rate >= 2)")
    total = 0
    for kind, keys in TRAJECTORY_KEYS.items():
        entries = table.get(kind, [])
        entries = [entries] if isinstance(entries, dict) else entries
        if not isinstance(entries, list):
            raise _error(source, f"trajectories.{kind}", "expected a table or an array of tables")
        parsed = []
        for index, entry in enumerate(entries):
            where = f"trajectories.{kind}[{index}]"
            if not isinstance(entry, dict):
                raise _error(source, where, "expected a table")
            for key in entry:
                if key not in keys:
                    raise _error(source, f"{where}.{key}", f"unknown key (known: {', '.join(keys)})")
            if "count" not in entry:
                raise _error(source, f"{where}.count", "missing (how many trajectories)")
            entry = dict(entry)
            entry["count"] = _number(source, f"{where}.count", entry["count"], integer=True, positive=True)
            if "heading" in entry and entry["heading"] not in traj.HEADINGS:
                raise _error(source, f"{where}.heading", f"expected one of {traj.HEADINGS}, got {entry['heading']!r}")
            for key, value in entry.items():
                if key in ("count", "heading"):
                    continue
                if key == "n_terms":
                    _number(source, f"{where}.n_terms", value, integer=True, positive=True)
                    continue
                items = value if isinstance(value, list) else [value]
                for item in items:
                    _number(source, f"{where}.{key}", item)
            total += entry["count"]
            parsed.append(entry)
        out[kind] = parsed
    out["logs"] = _parse_logs(source, table.get("logs", []))
    if total == 0 and not out["logs"]:
        raise _error(source, "[trajectories]", "expected at least one of [[trajectories.sines]], "
                     "[[trajectories.circles]], [[trajectories.figure_eights]] with count >= 1, or "
                     "[[trajectories.logs]]")
    return out


def _parse_logs(source, entries) -> list[dict]:
    """[[trajectories.logs]]: checked entries (the path resolved against the spec's folder)."""
    entries = [entries] if isinstance(entries, dict) else entries
    if not isinstance(entries, list):
        raise _error(source, "trajectories.logs", "expected a table or an array of tables")
    folder = Path(source).parent if source != "<dict>" else Path(".")
    parsed = []
    for index, entry in enumerate(entries):
        where = f"trajectories.logs[{index}]"
        if not isinstance(entry, dict):
            raise _error(source, where, "expected a table")
        for key in entry:
            if key not in LOG_KEYS:
                raise _error(source, f"{where}.{key}", f"unknown key (known: {', '.join(LOG_KEYS)})")
        if not isinstance(entry.get("path"), str):
            raise _error(source, f"{where}.path", f"expected the log's path (a string), got {entry.get('path')!r}")
        path = Path(entry["path"])
        path = path if path.is_absolute() else folder / path
        if not path.exists():
            raise _error(source, f"{where}.path", f"no such file or bag directory: {path}")
        item = {"path": str(path),
                "smoothing": _number(source, f"{where}.smoothing", entry.get("smoothing", 0.25), positive=True),
                "start": _number(source, f"{where}.start", entry.get("start", 0.0), nonnegative=True),
                "count": None if "count" not in entry else
                _number(source, f"{where}.count", entry["count"], integer=True, positive=True)}
        for key in ("pose_topic", "child_frame"):
            if key in entry:
                if not isinstance(entry[key], str):
                    raise _error(source, f"{where}.{key}", f"expected a string, got {entry[key]!r}")
                item[key] = entry[key]
        parsed.append(item)
    return parsed


def _parse_capability(source, table, actuator_table, limits: Limits) -> CapabilitySpec | None:
    """[capability] and [actuator]: the capability settings and the drive's limit lines."""
    if table is None:
        if actuator_table is not None:
            raise _error(source, "[actuator]", "only used by a capability sweep: add a [capability] table")
        return None
    if not isinstance(table, dict):
        raise _error(source, "[capability]", "expected a table")
    for key in table:
        if key not in CAPABILITY_KEYS:
            raise _error(source, f"capability.{key}", f"unknown key (known: {', '.join(CAPABILITY_KEYS)})")
    metrics = table.get("metrics", list(CAPABILITY_CHOICES))
    metrics = [metrics] if isinstance(metrics, str) else metrics
    if not isinstance(metrics, list) or not metrics or any(m not in CAPABILITY_CHOICES for m in metrics):
        raise _error(source, "capability.metrics", f"expected a list of {', '.join(map(repr, CAPABILITY_CHOICES))}, "
                     f"got {table.get('metrics')!r}")
    design = table.get("design_metrics", True)
    if not isinstance(design, bool):
        raise _error(source, "capability.design_metrics", f"expected true or false, got {design!r}")
    directions = _number(source, "capability.directions", table.get("directions", 72), integer=True, positive=True)
    speeds = _number(source, "capability.speeds", table.get("speeds", 9), integer=True, positive=True)
    if speeds < 2:
        raise _error(source, "capability.speeds", f"expected an integer >= 2, got {speeds}")
    actuator, lines = None, {}
    if actuator_table is not None:
        if not isinstance(actuator_table, dict):
            raise _error(source, "[actuator]", "expected a table")
        for key, value in actuator_table.items():
            if key not in ACTUATOR_KEYS:
                raise _error(source, f"actuator.{key}", f"unknown key (known: {', '.join(ACTUATOR_KEYS)})")
            _number(source, f"actuator.{key}", value, positive=True)
        actuator = dict(actuator_table)
        lines = {k: actuator.pop(k) for k in ("max_current", "max_voltage") if k in actuator}
        if not lines:
            raise _error(source, "[actuator]", "expected max_current or max_voltage (the limits it sets)")
    try:
        motor = None
        if actuator is not None:
            from omnijax.actuators import make_actuator

            kind = "voltage" if "max_voltage" in lines else "current"
            motor = make_actuator(kind, 1, **actuator)
        drive = drive_limits(limits, motor, **lines)
    except InputError as error:
        raise SpecError(f"sweep spec {source}: actuator: {error}") from None
    return CapabilitySpec(tuple(dict.fromkeys(metrics)), directions, speeds, design, drive,
                          None if actuator_table is None else dict(actuator_table))


def load_spec(spec: str | Path | dict, *, notes: list | None = None) -> SweepSpec:
    """Parse and check a sweep spec from a TOML file or a dict (the same layout).

    Arguments:
        spec: the TOML file, or a dict of its tables.
        notes: a list that gets a sentence for each deprecated key of [robots] (``builder``:
            write ``layout``); None: a FutureWarning instead.

    Raises:
        SpecError: naming the key, the expected and the given value.
    """
    if isinstance(spec, dict):
        source, data = "<dict>", spec
    else:
        source = str(spec)
        data = read_toml(spec, "sweep spec")
    tables = ("robots", "trajectories", "limits", "sweep", "capability", "actuator")
    for key in data:
        if key not in tables:
            raise _error(source, f"[{key}]", f"unknown table (known: {', '.join(tables)})")
    robots = _parse_robots(source, data.get("robots", {}), notes)
    trajectories = _parse_trajectories(source, data.get("trajectories", {"sines": [{"count": 16}]}))
    limits_table = data.get("limits", {})
    for key in limits_table:
        if key not in ("max_wheel_speed", "max_torque"):
            raise _error(source, f"limits.{key}", "unknown key (known: max_torque, max_wheel_speed)")
    limits = Limits(**{k: _number(source, f"limits.{k}", v, positive=True) for k, v in limits_table.items()})
    sweep = data.get("sweep", {})
    for key in sweep:
        if key not in SWEEP_KEYS:
            raise _error(source, f"sweep.{key}", f"unknown key (known: {', '.join(SWEEP_KEYS)})")
    capability = _parse_capability(source, data.get("capability"), data.get("actuator"), limits)
    known = ranking_metrics(capability)
    # Default: peak_torque where the design metrics run, else speed_scale, else the envelope's.
    metric = sweep.get("metric", "peak_torque" if "peak_torque" in known else known[0])
    if metric not in known:
        raise _error(source, "sweep.metric", f"expected one of {', '.join(known)}, got {metric!r}")
    dtype = sweep.get("dtype", "float32")
    if dtype not in ("float32", "float64"):
        raise _error(source, "sweep.dtype", f"expected 'float32' or 'float64', got {dtype!r}")
    feasible_only = sweep.get("feasible_only", True)
    if not isinstance(feasible_only, bool):
        raise _error(source, "sweep.feasible_only", f"expected true or false, got {feasible_only!r}")
    chunk = sweep.get("chunk_robots")
    out = SweepSpec(
        robots=robots,
        trajectories=trajectories,
        limits=limits,
        metric=metric,
        top=_number(source, "sweep.top", sweep.get("top", 10), integer=True, positive=True),
        feasible_only=feasible_only,
        dtype=dtype,
        chunk_robots=None if chunk is None else _number(source, "sweep.chunk_robots", chunk, integer=True, positive=True),
        memory_budget=int(_number(source, "sweep.memory_budget_mb", sweep.get("memory_budget_mb", 256), positive=True) * 2**20),
        source=source,
        capability=capability,
    )
    size = sum(math.prod(len(robots[key]) for key in (*LAYOUT_KEYS[layout], PER_WHEEL_MASS) if key in robots)
               for layout in robots["layout"])
    if size > MAX_ROBOTS:
        raise _error(source, "[robots]", f"the grid has {size} layouts, more than {MAX_ROBOTS}")
    return out


def ranking_metrics(capability: CapabilitySpec | None) -> list[str]:
    """The metrics a spec with these capability settings can rank by."""
    names = list(METRICS) if capability is None or capability.design_metrics else []
    if capability is not None:
        if {"speed_scale", "accel_scale"} & set(capability.metrics):
            names += list(CAPABILITY_METRICS)
        if "envelope" in capability.metrics:
            names += list(ENVELOPE_METRICS)
    return names


def grid(spec: SweepSpec) -> list[dict]:
    """Every layout of the spec's grid: robot tables of the keys each layout takes (``layout`` first).

    With ``mass_per_wheel`` a layout also holds it, and its ``mass`` is robots.mass (default
    :data:`DEFAULTS`) + mass_per_wheel × its wheel count.
    """
    layouts = []
    for layout in spec.robots["layout"]:
        keys = [k for k in (*LAYOUT_KEYS[layout], PER_WHEEL_MASS) if k in spec.robots]
        for values in itertools.product(*(spec.robots[k] for k in keys)):
            table = {"layout": layout, **dict(zip(keys, values))}
            if PER_WHEEL_MASS in table:
                n = wheel_count({**DEFAULTS, **table})
                table["mass"] = float(table.get("mass", DEFAULTS["mass"])) + table[PER_WHEEL_MASS] * n
            layouts.append(table)
    return layouts


def build_robots(spec: SweepSpec) -> tuple[list[dict], list[Robot]]:
    """The layouts of the grid and their robots, each built by ``robot_table.robot_from_table``.

    Raises:
        SpecError: a layout the builders reject (the message gives its values).
    """
    layouts = grid(spec)
    prefix = f"sweep spec {spec.source}: robots."
    robots = [robot_from_table({k: v for k, v in layout.items() if k != PER_WHEEL_MASS}, prefix=prefix,
                               defaults=DEFAULTS) for layout in layouts]
    return layouts, robots


def build_trajectories(spec: SweepSpec, dtype=None) -> tuple[list[str], traj.Trajectories]:
    """The spec's trajectory set and a kind label per trajectory ("sines", "circles", …)."""
    table = spec.trajectories
    duration, dt, seed = table["duration"], 1.0 / table["rate"], table["seed"]
    makers = {"sines": traj.sines, "circles": traj.circles, "figure_eights": traj.figure_eights}
    sets, labels = [], []
    for kind, maker in makers.items():
        for index, entry in enumerate(table[kind]):
            kwargs = {k: v for k, v in entry.items() if k != "count"}
            try:
                sets.append(maker(entry["count"], duration, dt, seed=seed + 1000 * index, dtype=dtype, **kwargs))
            except (ValueError, TypeError) as error:
                raise SpecError(f"sweep spec {spec.source}: trajectories.{kind}[{index}]: {error}") from None
            labels += [kind] * entry["count"]
    for index, entry in enumerate(table.get("logs", [])):
        windows = _log_windows(spec, index, entry, duration, dt, dtype)
        sets.append(windows)
        labels += [f"log:{Path(entry['path']).name}"] * windows.count
    return labels, traj.concatenate(sets)


def _log_windows(spec: SweepSpec, index: int, entry: dict, duration: float, dt: float, dtype) -> traj.Trajectories:
    """Windows of ``duration`` from a log's pose track: resampled on the sweep's clock (cubic
    Hermite), smoothed and differentiated by a Savitzky–Golay filter of ``smoothing`` seconds."""
    import jax.numpy as jnp

    from omnijax import signals
    from omnijax.logs import read_log

    where = f"sweep spec {spec.source}: trajectories.logs[{index}]"
    mapping = {k: entry[k] for k in ("pose_topic", "child_frame") if k in entry}
    log = read_log(entry["path"], mapping or None)
    time, pose = np.asarray(log.pose.time, float), np.asarray(log.pose.pose, float)
    samples = int(round(duration / dt)) + 1
    window = 2 * max(int(round(entry["smoothing"] / dt / 2)), 2) + 1  # odd, at least 5 samples
    span = time[-1] - time[0] - entry["start"]
    fit = int((span + 1e-9 * dt) // (duration + dt))  # windows side by side, one step apart
    if entry["count"] is not None:
        fit = min(fit, entry["count"])
    if fit < 1 or samples < window:
        raise SpecError(f"{where}: the pose track ({span:.3g} s after start) is shorter than one window of "
                        f"duration {duration} s (or the window is shorter than smoothing = {entry['smoothing']} s)")
    clock = time[0] + entry["start"] + np.arange(fit * samples) * dt
    uniform = np.asarray(signals.resample(time - time[0], pose, clock - time[0], method="cubic"))
    parts = [np.asarray(signals.savgol(uniform, window, SAVGOL_ORDER, deriv=d, delta=dt)) for d in (0, 1, 2)]
    # Each window is smoothed with the whole track around it (no edge effects inside the log).
    cut = [part.reshape(fit, samples, 3) for part in parts]
    dtype = jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)
    return traj.Trajectories(*(jnp.asarray(c, dtype) for c in cut), jnp.asarray(dt, dtype))
