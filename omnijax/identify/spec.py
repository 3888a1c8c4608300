"""Fit specs: a TOML file (read with ``tomllib``) or a dict, checked key by key into a :class:`FitSpec`.

Every key is explained in ``fitting/README.md``; the ``[robot]`` table is the one robot table of
every spec, checked and built by :func:`omnijax.robot_table.robot_from_table` (a fit spec gets
no defaults: it states ``wheel_radius``, ``mass`` and its layout's geometry). Unknown keys and bad values raise
:class:`omnijax.errors.SpecError` naming the file, the table and the key, what was expected
and what was found.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import InputError, SpecError, read_toml
from omnijax.identify.derived import POSE_SOURCES
from omnijax.identify.parameters import ACTUATOR, GEOMETRY, TABLE, geometry_values, initial_value
from omnijax.robot import Robot, geometry_numpy
from omnijax.robot_table import robot_from_table

__all__ = ["FitSpec", "ParameterSpec", "NoiseSpec", "MethodSpec", "TorqueSpec", "load_spec", "PARAMETERS"]

# name -> (unit, per-wheel by default, free by default): the parameter table's (omnijax.identify.parameters)
PARAMETERS: dict[str, tuple[str, bool, bool]] = {
    name: (p.unit, p.per_wheel_default, p.free_default) for name, p in TABLE.items()}
_CAN_BE_PER_WHEEL = tuple(name for name, p in TABLE.items() if p.can_be_per_wheel)
DYNAMIC_METHODS = ("impulse", "savgol")
COVARIANCE_METHODS = ("sandwich", "bootstrap", "gauss_newton")
LOSSES = ("squared", "huber")
FRICTION_SPEEDS = ("angles", "measured")


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """How one physical parameter (a scalar or a per-wheel vector) enters the fit.

    Attributes:
        name: one of :data:`PARAMETERS`.
        free: estimated (True) or held at its initial value (False).
        per_wheel: one value per wheel (True) or one shared value (False).
        lower, upper: bounds in the parameter's unit (None: none beyond positivity).
        prior_mean, prior_sd: a Gaussian prior in the parameter's unit (None: none).
        initial: the initial value of ``time_offset`` in s, or of the IMU's lever arm in m (the
            others come from [robot] and [torque]).
        uncertainty: for a fixed parameter, the standard deviation of its stated value (in its
            unit): the estimates that depend on it get their standard errors widened by it,
            and the report names them (None: taken as exact).
    """

    name: str
    free: bool
    per_wheel: bool
    lower: float | None = None
    upper: float | None = None
    prior_mean: float | None = None
    prior_sd: float | None = None
    initial: float = 0.0
    uncertainty: float | None = None


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """Noise standard deviations of the streams, or None to estimate them from the residuals.

    Attributes:
        pose_position: m, per axis of the tracked position.
        pose_heading: rad, of the tracked yaw.
        torque: N·m, per wheel torque sample.
    """

    pose_position: float | None = None
    pose_heading: float | None = None
    torque: float | None = None


@dataclasses.dataclass(frozen=True)
class TorqueSpec:
    """What the joint states' effort is, and how it becomes the wheel torque (``omnijax.actuators``).

    Attributes:
        source: "effort" (N·m at the wheel, the default), "current" (A), "voltage" (V) or
            "duty" (PWM duty); "torque" is the same as "effort".
        torque_constant: (N,) N·m/A (None for "effort").
        gear_ratio, efficiency, resistance, back_emf, offset, direction: (N,) or None, the
            motor and gearbox (``omnijax.actuators.make_actuator``'s arguments).
        supply_voltage: V, for "duty".
    """

    source: str = "effort"
    torque_constant: tuple[float, ...] | None = None
    gear_ratio: tuple[float, ...] | None = None
    efficiency: tuple[float, ...] | None = None
    resistance: tuple[float, ...] | None = None
    back_emf: tuple[float, ...] | None = None
    supply_voltage: float | None = None
    offset: tuple[float, ...] | None = None
    direction: tuple[float, ...] | None = None

    def actuator(self, n_wheels: int):
        """The :class:`omnijax.actuators.Actuator` this table describes, for ``n_wheels`` wheels."""
        from omnijax.actuators import make_actuator

        kind = "torque" if self.source == "effort" else self.source
        given = {name: getattr(self, name) for name in _ACTUATOR_KEYS if getattr(self, name) is not None}
        return make_actuator(kind, n_wheels, **given)


_ACTUATOR_KEYS = ("torque_constant", "gear_ratio", "efficiency", "resistance", "back_emf", "supply_voltage",
                  "offset", "direction")


MAX_BLOCKS = 12  # consistency blocks: each is one more joint solve


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """Options of the estimator (see ``fitting/README.md`` for each one's effect)."""

    dynamic: str = "impulse"
    kinematic_window: float | None = None  # None: "auto", by the log's length (kinematic.kinematic_window)
    covariance_block: float = 2.0
    dynamic_window: float = 0.3
    loss: str = "squared"
    huber_threshold: float = 3.0
    max_iterations: int = 60
    tolerance: float = 1e-10
    covariance: str = "sandwich"
    hac_lag: int | None = None
    bootstrap_samples: int = 200
    validation_fraction: float = 0.3
    consistency: bool = True
    consistency_blocks: int = 2
    free_run: bool = True
    offset_search: float = 0.25
    identifiable_threshold: float = 0.5
    seed: int = 0
    friction_speed: str = "angles"
    friction_baseline: float = 0.04
    # The IMU acceleration stream is opt-in: calibrated (100 simulated IMU-only logs: radius
    # coverage 0.94, sd/s.e. 1.04, as the gyro alone on the same logs), but it adds ~1 % of the
    # radius's information beside a gyro and a misaligned accelerometer biases it (fitting/README.md).
    imu_acceleration: bool = False


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """A checked fit spec.

    Attributes:
        robot: the initial-guess robot (layout fixed, parameters as starting values).
        parameters: name -> :class:`ParameterSpec` for every name in :data:`PARAMETERS`.
        mapping: the [log] table, passed to ``omnijax.logs.read_log`` as its mapping.
        truth: path of a truth.json (resolved against the spec's folder), or None.
        source: the spec's path ("" for a dict).
        torque, noise, method: see their classes.
        description: free text.
        pose_source: what the pose is ([log] pose_source): "auto" (judged from the data,
            ``omnijax.identify.derived``), "tracker" (an independent absolute pose) or "wheels" (wheel
            odometry, or a filter fed by it: no reference for the radii).
    """

    robot: Robot
    parameters: dict
    mapping: dict
    truth: str | None
    source: str
    torque: TorqueSpec
    noise: NoiseSpec
    method: MethodSpec
    description: str = ""
    pose_source: str = "auto"


class _Where:
    def __init__(self, source: str):
        self.source = source

    def error(self, table: str, key: str, expected: str, got) -> SpecError:
        where = f"[{table}] {key}" if table else key
        return SpecError(f"fit spec {self.source}: {where}: expected {expected}, got {got!r}")


def _number(where, table, key, value, *, positive=False, nonnegative=False, integer=False, low=None, high=None):
    kind = "an integer" if integer else "a number"
    if low is not None and high is None and not (positive or nonnegative):
        kind += f" >= {low}"
        low_text = True
    else:
        low_text = False
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or (not integer and not math.isfinite(value)):
        cond = " > 0" if positive else (" >= 0" if nonnegative else "")
        if low_text:
            cond = ""
        raise where.error(table, key, kind + cond, value)
    if positive and not value > 0:
        raise where.error(table, key, f"{kind} > 0", value)
    if nonnegative and value < 0:
        raise where.error(table, key, f"{kind} >= 0", value)
    if low is not None and value < low:
        raise where.error(table, key, kind if low_text else f"{kind} >= {low}", value)
    if high is not None and value > high:
        raise where.error(table, key, f"{kind} <= {high}", value)
    return value


def _numbers(where, table, key, value, n=None, **kw):
    """A number, or a list of numbers (of length n if given)."""
    if isinstance(value, list):
        if n is not None and len(value) != n:
            raise where.error(table, key, f"a number or a list of {n} numbers", value)
        return [_number(where, table, f"{key}[{i}]", v, **kw) for i, v in enumerate(value)]
    return _number(where, table, key, value, **kw)


def _choice(where, table, key, value, options):
    if value not in options:
        raise where.error(table, key, "one of " + ", ".join(repr(o) for o in options), value)
    return value


def _table(where, table, key, value):
    if not isinstance(value, dict):
        raise where.error(table, key, "a table", value)
    return value


def _check_keys(where, table, got: Mapping, allowed):
    for key in got:
        if key not in allowed:
            raise SpecError(
                f"fit spec {where.source}: [{table}] {key}: unknown key (expected one of "
                f"{', '.join(sorted(allowed))})"
            )


def _robot(where, table: dict, notes: list | None) -> Robot:
    """The initial robot of a [robot] table, float64 (the keys are those of omnijax.robot_table)."""
    with jax.enable_x64(True):  # the initial robot in float64, as the fit uses it
        return robot_from_table(table, prefix=f"fit spec {where.source}: [robot] ", dtype=jnp.float64, notes=notes)


_PARAMETER_KEYS = {"free", "per_wheel", "lower", "upper", "prior_mean", "prior_sd", "initial", "uncertainty"}


def _parameters(where, table: dict) -> dict:
    _check_keys(where, "parameters", table, PARAMETERS)
    out = {}
    for name, (_, per_wheel_default, free_default) in PARAMETERS.items():
        sub = _table(where, "parameters", name, table.get(name, {}))
        t = f"parameters.{name}"
        _check_keys(where, t, sub, _PARAMETER_KEYS)
        free = sub.get("free", free_default)
        if not isinstance(free, bool):
            raise where.error(t, "free", "true or false", free)
        per_wheel = sub.get("per_wheel", per_wheel_default)
        if not isinstance(per_wheel, bool):
            raise where.error(t, "per_wheel", "true or false", per_wheel)
        if per_wheel and name not in _CAN_BE_PER_WHEEL:
            raise where.error(t, "per_wheel", "false (a single value)", per_wheel)
        signed = name in ("time_offset", "effort_offset") or TABLE[name].sensor
        vals = {}
        for key in ("lower", "upper", "prior_mean"):
            if key in sub:
                vals[key] = _number(where, t, key, sub[key], positive=not signed and key != "lower",
                                    nonnegative=not signed and key == "lower")
        for key in ("prior_sd", "uncertainty"):
            if key in sub:
                vals[key] = _number(where, t, key, sub[key], positive=True)
        if "uncertainty" in vals and free:
            raise where.error(t, "uncertainty", "no 'uncertainty' for a free parameter (give a prior: "
                              "prior_mean and prior_sd)", vals["uncertainty"])
        if ("prior_mean" in vals) != ("prior_sd" in vals):
            missing = "prior_sd" if "prior_mean" in vals else "prior_mean"
            raise where.error(t, missing, "a value (prior_mean and prior_sd go together)", None)
        if "lower" in vals and "upper" in vals and not vals["lower"] < vals["upper"]:
            raise where.error(t, "upper", f"a number > lower = {vals['lower']}", vals["upper"])
        initial = 0.0
        if "initial" in sub:
            if name != "time_offset" and not TABLE[name].sensor:
                raise where.error(t, "initial", "no 'initial' here (initial values go in [robot], or [torque])",
                                  sub["initial"])
            initial = _number(where, t, "initial", sub["initial"], low=-10.0, high=10.0)
        out[name] = ParameterSpec(name, free, per_wheel, initial=initial, **vals)
    return out


def _noise(where, table: dict) -> NoiseSpec:
    keys = ("pose_position", "pose_heading", "torque")
    _check_keys(where, "noise", table, keys)
    vals = {}
    for key in keys:
        value = table.get(key, "estimate")
        vals[key] = None if value == "estimate" else _number(where, "noise", key, value, positive=True) \
            if not isinstance(value, str) else _choice(where, "noise", key, value, ("estimate",))
    return NoiseSpec(**vals)


def _torque(where, table: dict, n: int) -> TorqueSpec:
    _check_keys(where, "torque", table, ("source",) + _ACTUATOR_KEYS)
    source = _choice(where, "torque", "source", table.get("source", "effort"),
                     ("effort", "torque", "current", "voltage", "duty"))
    source = "effort" if source == "torque" else source
    values = {}
    for key in _ACTUATOR_KEYS:
        if key not in table:
            continue
        if key == "supply_voltage":
            values[key] = _number(where, "torque", key, table[key], positive=True)
            continue
        numbers = _numbers(where, "torque", key, table[key], n)
        values[key] = tuple(float(v) for v in np.broadcast_to(np.asarray(numbers, float), (n,)))
    spec = TorqueSpec(source, **values)
    try:  # the motor constants each kind needs, and their ranges: one checker, omnijax.actuators'
        spec.actuator(n)
    except InputError as error:
        key, _, rest = str(error).partition(": ")
        raise SpecError(f"fit spec {where.source}: [torque] {key}: {rest} (source {source!r})") from None
    return spec


def _method(where, table: dict) -> MethodSpec:
    fields = {f.name for f in dataclasses.fields(MethodSpec)}
    _check_keys(where, "method", table, fields)
    t = "method"
    kw: dict[str, Any] = {}
    if "dynamic" in table:
        kw["dynamic"] = _choice(where, t, "dynamic", table["dynamic"], DYNAMIC_METHODS)
    if "loss" in table:
        kw["loss"] = _choice(where, t, "loss", table["loss"], LOSSES)
    if "covariance" in table:
        kw["covariance"] = _choice(where, t, "covariance", table["covariance"], COVARIANCE_METHODS)
    if "friction_speed" in table:
        kw["friction_speed"] = _choice(where, t, "friction_speed", table["friction_speed"], FRICTION_SPEEDS)
    if "kinematic_window" in table and table["kinematic_window"] != "auto":
        raw = table["kinematic_window"]
        value = None if isinstance(raw, (str, bool)) else float(_number(where, t, "kinematic_window", raw, nonnegative=True))
        if value is None or 0 < value < 0.02:
            raise where.error(t, "kinematic_window", "\"auto\", 0 (the whole log) or a number >= 0.02",
                              table["kinematic_window"])
        kw["kinematic_window"] = value
    for key, low, high in (("covariance_block", 0.05, 600.0), ("dynamic_window", 0.02, 60.0),
                           ("huber_threshold", 0.5, 100.0), ("offset_search", 0.0, 5.0),
                           ("identifiable_threshold", 1e-6, 10.0), ("friction_baseline", 0.0, 1.0)):
        if key in table:
            kw[key] = float(_number(where, t, key, table[key], low=low, high=high))
    if "tolerance" in table:
        kw["tolerance"] = float(_number(where, t, "tolerance", table["tolerance"], positive=True, high=1e-2))
    if "validation_fraction" in table:
        kw["validation_fraction"] = float(_number(where, t, "validation_fraction", table["validation_fraction"], low=0.0, high=0.7))
    if "consistency_blocks" in table:
        value = table["consistency_blocks"]
        if isinstance(value, bool) or not isinstance(value, int) or not 2 <= value <= MAX_BLOCKS:
            raise where.error(t, "consistency_blocks", f"an integer from 2 to {MAX_BLOCKS}", value)
        kw["consistency_blocks"] = value
    for key in ("consistency", "free_run", "imu_acceleration"):
        if key in table:
            if not isinstance(table[key], bool):
                raise where.error(t, key, "true or false", table[key])
            kw[key] = table[key]
    for key, low in (("max_iterations", 1), ("bootstrap_samples", 10), ("seed", 0)):
        if key in table:
            kw[key] = _number(where, t, key, table[key], integer=True, low=low)
    if "hac_lag" in table:
        value = table["hac_lag"]
        kw["hac_lag"] = None if value == "auto" else _number(where, t, "hac_lag", value, integer=True, low=0) \
            if not isinstance(value, str) else _choice(where, t, "hac_lag", value, ("auto",))
    return MethodSpec(**kw)


_TOP_KEYS = {"description", "truth", "robot", "parameters", "log", "torque", "noise", "method"}


# which motor constants each effort's torque depends on (omnijax.actuators)
_ACTUATOR_USES = {"effort": ("effort_offset",), "current": ("torque_constant", "effort_offset"),
                  "voltage": ("torque_constant", "resistance", "back_emf", "effort_offset"),
                  "duty": ("torque_constant", "resistance", "back_emf", "effort_offset")}


def _check_actuator(where, torque: TorqueSpec, parameters: dict) -> None:
    """Refuse a freed motor constant the effort does not use, and k_t with R (only k_t/R acts)."""
    freed = [name for name in ACTUATOR if parameters[name].free]
    for name in freed:
        if name not in _ACTUATOR_USES[torque.source]:
            raise where.error(f"parameters.{name}", "free",
                              f"false: an effort of source {torque.source!r} has no {name} "
                              f"(it uses {', '.join(_ACTUATOR_USES[torque.source])})", True)
    if "torque_constant" in freed and "resistance" in freed:
        raise where.error("parameters.resistance", "free",
                          "false while torque_constant is free: a voltage's torque depends on the two only through "
                          "k_t/R, so free one and give the other (the fitted one is then its value at the given one)",
                          True)


def _check_geometry(where, robot: Robot, parameters: dict) -> None:
    """A free layout length needs wheels it can scale, and one way of scaling them."""
    free = [name for name in GEOMETRY if parameters[name].free]
    if "wheel_distance" in free and len(free) > 1:
        raise where.error("parameters.wheel_distance", "free",
                          "false while half_length or half_width is free (both scale the wheel positions)", True)
    lengths = geometry_values(robot)
    for name in free:
        value = np.atleast_1d(lengths[name])
        if not np.all(value > 0):
            raise where.error(f"parameters.{name}", "free", f"false: [robot] puts a wheel at {name} 0, which no "
                              "scale moves", True)
    if "half_length" in free and "half_width" in free:
        # Kinematics and dynamics see the geometry only through the levers L_i = x_i l_y,i − y_i l_x,i:
        # where dL/d(half_length) and dL/d(half_width) are parallel (a mecanum X: |l_x| = |l_y|),
        # only one combination of the two is in the data.
        wrench, _ = geometry_numpy(robot)
        position = np.asarray(robot.wheel_position, float)
        by_length = position[:, 0] / lengths["half_length"] * wrench[1]
        by_width = -position[:, 1] / lengths["half_width"] * wrench[0]
        cosine = abs(by_length @ by_width) / max(np.linalg.norm(by_length) * np.linalg.norm(by_width), 1e-300)
        if cosine > 1 - 1e-9:
            raise where.error("parameters.half_width", "free",
                              "false while half_length is free: this layout's wheel levers (all that the "
                              "kinematics and the dynamics see of its geometry) change with the two only through "
                              "one combination (for a mecanum X, half_length + half_width), so they cannot both be "
                              "found; free one of them, or wheel_distance", True)


def load_spec(path_or_dict, *, notes: list | None = None) -> FitSpec:
    """Read and check a fit spec.

    Arguments:
        path_or_dict: a path to a TOML file, or a dict with the same tables (paths in it,
            like ``truth``, are taken relative to the current folder).
        notes: a list that gets a sentence for each deprecated key of [robot] (``wheels``:
            write ``n_wheels``); None: a FutureWarning instead.

    Returns:
        a :class:`FitSpec`.

    Raises:
        SpecError: an unreadable file, an unknown key or a bad value (the message names it).
    """
    if isinstance(path_or_dict, Mapping):
        raw, source, base = dict(path_or_dict), "<dict>", Path(".")
    else:
        source = str(path_or_dict)
        raw = read_toml(path_or_dict, "fit spec")
        base = Path(path_or_dict).parent
    where = _Where(source)
    for key in raw:
        if key not in _TOP_KEYS:
            raise SpecError(f"fit spec {source}: {key}: unknown key (expected one of {', '.join(sorted(_TOP_KEYS))})")
    if "robot" not in raw:
        raise where.error("", "[robot]", "a table (it is required)", None)
    robot = _robot(where, _table(where, "", "robot", raw["robot"]), notes)
    parameters = _parameters(where, _table(where, "", "parameters", raw.get("parameters", {})))
    mapping = dict(_table(where, "", "log", raw.get("log", {})))
    pose_source = mapping.pop("pose_source", "auto")  # the fit's, not the reader's
    if pose_source not in POSE_SOURCES:
        raise where.error("log", "pose_source", f"one of {', '.join(map(repr, POSE_SOURCES))}", pose_source)
    torque = _torque(where, _table(where, "", "torque", raw.get("torque", {})), robot.n_wheels)
    noise = _noise(where, _table(where, "", "noise", raw.get("noise", {})))
    method = _method(where, _table(where, "", "method", raw.get("method", {})))
    truth = raw.get("truth")
    if truth is not None:
        if not isinstance(truth, str) or not truth:
            raise where.error("", "truth", "a path to a truth.json", truth)
        truth = str(base / truth)
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise where.error("", "description", "a string", description)
    _check_actuator(where, torque, parameters)
    for name, p in parameters.items():
        if name == "time_offset" or TABLE[name].sensor or p.lower is None and p.upper is None:
            continue
        value = (np.asarray(getattr(torque.actuator(robot.n_wheels), TABLE[name].actuator), float)
                 if TABLE[name].actuator else initial_value(robot, name))
        if (p.lower is not None and np.any(value < p.lower)) or (p.upper is not None and np.any(value > p.upper)):
            raise where.error(f"parameters.{name}", "lower" if p.lower is not None and np.any(value < p.lower) else "upper",
                              f"bounds that hold the initial value {value.ravel().tolist()} from [robot]",
                              p.lower if p.lower is not None and np.any(value < p.lower) else p.upper)
    _check_geometry(where, robot, parameters)
    return FitSpec(robot=robot, parameters=parameters, mapping=mapping, truth=truth, source=source,
                   torque=torque, noise=noise, method=method, description=description, pose_source=pose_source)
