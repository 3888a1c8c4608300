"""Fit specs: a TOML file (read with ``tomllib``) or a dict, checked key by key into a :class:`FitSpec`.

Every key is explained in ``fitting/README.md``. Unknown keys and bad values raise
:class:`omnijax.errors.SpecError` naming the file, the table and the key, what was expected
and what was found.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import SpecError
from omnijax.robot import DEFAULT_FRICTION_WIDTH, Robot, mecanum, omni

__all__ = ["FitSpec", "ParameterSpec", "NoiseSpec", "MethodSpec", "TorqueSpec", "load_spec", "PARAMETERS"]

# name -> (unit, per-wheel by default, free by default)
PARAMETERS: dict[str, tuple[str, bool, bool]] = {
    "mass": ("kg", False, True),
    "inertia": ("kg·m²", False, True),
    "wheel_radius": ("m", True, True),
    "rolling_friction": ("m", False, True),
    "wheel_inertia": ("kg·m²", False, True),
    "viscous_friction": ("N·m·s/rad", False, False),
    "time_offset": ("s", False, True),
}
_CAN_BE_PER_WHEEL = ("wheel_radius", "rolling_friction", "wheel_inertia", "viscous_friction")
DYNAMIC_METHODS = ("impulse", "savgol")
COVARIANCE_METHODS = ("sandwich", "bootstrap", "gauss_newton")
LOSSES = ("squared", "huber")


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """How one physical parameter (a scalar or a per-wheel vector) enters the fit.

    Attributes:
        name: one of :data:`PARAMETERS`.
        free: estimated (True) or held at its initial value (False).
        per_wheel: one value per wheel (True) or one shared value (False).
        lower, upper: bounds in the parameter's unit (None: none beyond positivity).
        prior_mean, prior_sd: a Gaussian prior in the parameter's unit (None: none).
        initial: the initial value of ``time_offset`` in s (the others come from [robot]).
    """

    name: str
    free: bool
    per_wheel: bool
    lower: float | None = None
    upper: float | None = None
    prior_mean: float | None = None
    prior_sd: float | None = None
    initial: float = 0.0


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
    """Where wheel torques come from: the effort field as N·m, or as current × torque constant.

    Attributes:
        source: "effort" or "current".
        torque_constant: (N,) N·m/A (ones for "effort").
    """

    source: str = "effort"
    torque_constant: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """Options of the estimator (see ``fitting/README.md`` for each one's effect)."""

    dynamic: str = "impulse"
    kinematic_window: float = 0.0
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
    offset_search: float = 0.25
    identifiable_threshold: float = 0.5
    seed: int = 0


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


_ROBOT_KEYS = {
    "layout", "wheels", "wheel_distance", "angle_offset", "half_length", "half_width",
    "wheel_position", "wheel_angle", "roller_angle", "wheel_radius", "mass", "inertia",
    "rolling_friction", "wheel_inertia", "viscous_friction", "friction_width",
}


def _robot(where, table: dict) -> Robot:
    _check_keys(where, "robot", table, _ROBOT_KEYS)
    layout = _choice(where, "robot", "layout", table.get("layout", "omni"), ("omni", "mecanum", "custom"))
    for key in ("wheel_radius", "mass"):
        if key not in table:
            raise where.error("robot", key, "a value (it is required)", None)
    common = {}
    if layout == "omni":
        if "wheels" not in table or "wheel_distance" not in table:
            raise where.error("robot", "wheels" if "wheels" not in table else "wheel_distance",
                              "a value (required for layout 'omni')", None)
        n = _number(where, "robot", "wheels", table["wheels"], integer=True, low=3)
    elif layout == "mecanum":
        n = 4
    else:
        angles = table.get("wheel_angle")
        if not isinstance(angles, list) or len(angles) < 3:
            raise where.error("robot", "wheel_angle", "a list of >= 3 angles in rad (layout 'custom')", angles)
        n = len(angles)
    kw = dict(
        wheel_radius=_numbers(where, "robot", "wheel_radius", table["wheel_radius"], n, positive=True),
        mass=_number(where, "robot", "mass", table["mass"], positive=True),
        rolling_friction=_numbers(where, "robot", "rolling_friction", table.get("rolling_friction", 0.0), n, nonnegative=True),
        wheel_inertia=_numbers(where, "robot", "wheel_inertia", table.get("wheel_inertia", 0.0), n, nonnegative=True),
        viscous_friction=_numbers(where, "robot", "viscous_friction", table.get("viscous_friction", 0.0), n, nonnegative=True),
        friction_width=_number(where, "robot", "friction_width", table.get("friction_width", DEFAULT_FRICTION_WIDTH), positive=True),
        dtype=np.float64,
    )
    if "inertia" in table:
        kw["inertia"] = _number(where, "robot", "inertia", table["inertia"], positive=True)
    try:
        with jax.enable_x64(True):  # the initial robot in float64, as the fit uses it
            return _build(where, table, layout, n, kw)
    except ValueError as error:
        if isinstance(error, SpecError):
            raise
        raise SpecError(f"fit spec {where.source}: [robot]: {error}") from None


def _build(where, table, layout, n, kw) -> Robot:
    """The initial robot of a [robot] table (float64 leaves; host-checked by omnijax.robot)."""
    if layout == "omni":
        return omni(
            n, wheel_distance=_number(where, "robot", "wheel_distance", table["wheel_distance"], positive=True),
            angle_offset=_number(where, "robot", "angle_offset", table.get("angle_offset", 0.0)), **kw,
        )
    if layout == "mecanum":
        for key in ("half_length", "half_width"):
            if key not in table:
                raise where.error("robot", key, "a value (required for layout 'mecanum')", None)
        return mecanum(
            _number(where, "robot", "half_length", table["half_length"], positive=True),
            _number(where, "robot", "half_width", table["half_width"], positive=True), **kw,
        )
    position = table.get("wheel_position")
    if (not isinstance(position, list) or len(position) != n
            or not all(isinstance(p, list) and len(p) == 2 for p in position)):
        raise where.error("robot", "wheel_position", f"a list of {n} [x, y] pairs in m", position)
    for i, p in enumerate(position):
        _numbers(where, "robot", f"wheel_position[{i}]", p, 2)
    angles = [_number(where, "robot", f"wheel_angle[{i}]", a) for i, a in enumerate(table["wheel_angle"])]
    roller = _numbers(where, "robot", "roller_angle", table.get("roller_angle", 0.0), n)
    inertia = kw.get("inertia")
    if inertia is None:  # eq 2.2 with R = the farthest wheel
        inertia = 0.5 * kw["mass"] * float(np.max(np.hypot(*np.asarray(position, float).T))) ** 2

    def wheel(value):
        return jnp.broadcast_to(jnp.asarray(value, jnp.float64), (n,))

    return Robot(
        wheel_position=jnp.asarray(position, jnp.float64),
        wheel_angle=jnp.asarray(angles, jnp.float64),
        wheel_radius=wheel(kw["wheel_radius"]),
        roller_angle=wheel(roller),
        mass=jnp.asarray(kw["mass"], jnp.float64),
        inertia=jnp.asarray(inertia, jnp.float64),
        rolling_friction=wheel(kw["rolling_friction"]) if isinstance(kw["rolling_friction"], list)
        else jnp.asarray(kw["rolling_friction"], jnp.float64),
        wheel_inertia=wheel(kw["wheel_inertia"]),
        viscous_friction=wheel(kw["viscous_friction"]) if isinstance(kw["viscous_friction"], list)
        else jnp.asarray(kw["viscous_friction"], jnp.float64),
        friction_width=jnp.asarray(kw["friction_width"], jnp.float64),
    )


_PARAMETER_KEYS = {"free", "per_wheel", "lower", "upper", "prior_mean", "prior_sd", "initial"}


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
        signed = name == "time_offset"
        vals = {}
        for key in ("lower", "upper", "prior_mean"):
            if key in sub:
                vals[key] = _number(where, t, key, sub[key], positive=not signed and key != "lower",
                                    nonnegative=not signed and key == "lower")
        if "prior_sd" in sub:
            vals["prior_sd"] = _number(where, t, "prior_sd", sub["prior_sd"], positive=True)
        if ("prior_mean" in vals) != ("prior_sd" in vals):
            missing = "prior_sd" if "prior_mean" in vals else "prior_mean"
            raise where.error(t, missing, "a value (prior_mean and prior_sd go together)", None)
        if "lower" in vals and "upper" in vals and not vals["lower"] < vals["upper"]:
            raise where.error(t, "upper", f"a number > lower = {vals['lower']}", vals["upper"])
        initial = 0.0
        if "initial" in sub:
            if not signed:
                raise where.error(t, "initial", "no 'initial' here (initial values go in [robot])", sub["initial"])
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
    _check_keys(where, "torque", table, ("source", "torque_constant"))
    source = _choice(where, "torque", "source", table.get("source", "effort"), ("effort", "current"))
    if source == "current":
        if "torque_constant" not in table:
            raise where.error("torque", "torque_constant", "a value in N·m/A (required for source 'current')", None)
        k = _numbers(where, "torque", "torque_constant", table["torque_constant"], n, positive=True)
        return TorqueSpec(source, tuple(np.broadcast_to(np.asarray(k, float), (n,)).tolist()))
    if "torque_constant" in table:
        raise where.error("torque", "torque_constant", "no torque_constant for source 'effort'", table["torque_constant"])
    return TorqueSpec(source, None)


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
    if "kinematic_window" in table:
        value = float(_number(where, t, "kinematic_window", table["kinematic_window"], nonnegative=True))
        if 0 < value < 0.02:
            raise where.error(t, "kinematic_window", "0 (the whole log) or a number >= 0.02", table["kinematic_window"])
        kw["kinematic_window"] = value
    for key, low, high in (("covariance_block", 0.05, 600.0), ("dynamic_window", 0.02, 60.0),
                           ("huber_threshold", 0.5, 100.0), ("offset_search", 0.0, 5.0),
                           ("identifiable_threshold", 1e-6, 10.0)):
        if key in table:
            kw[key] = float(_number(where, t, key, table[key], low=low, high=high))
    if "tolerance" in table:
        kw["tolerance"] = float(_number(where, t, "tolerance", table["tolerance"], positive=True, high=1e-2))
    if "validation_fraction" in table:
        kw["validation_fraction"] = float(_number(where, t, "validation_fraction", table["validation_fraction"], low=0.0, high=0.7))
    for key, low in (("max_iterations", 1), ("bootstrap_samples", 10), ("seed", 0)):
        if key in table:
            kw[key] = _number(where, t, key, table[key], integer=True, low=low)
    if "hac_lag" in table:
        value = table["hac_lag"]
        kw["hac_lag"] = None if value == "auto" else _number(where, t, "hac_lag", value, integer=True, low=0) \
            if not isinstance(value, str) else _choice(where, t, "hac_lag", value, ("auto",))
    return MethodSpec(**kw)


_TOP_KEYS = {"description", "truth", "robot", "parameters", "log", "torque", "noise", "method"}


def load_spec(path_or_dict) -> FitSpec:
    """Read and check a fit spec.

    Arguments:
        path_or_dict: a path to a TOML file, or a dict with the same tables (paths in it,
            like ``truth``, are taken relative to the current folder).

    Returns:
        a :class:`FitSpec`.

    Raises:
        SpecError: an unreadable file, an unknown key or a bad value (the message names it).
    """
    if isinstance(path_or_dict, Mapping):
        raw, source, base = dict(path_or_dict), "<dict>", Path(".")
    else:
        source = str(path_or_dict)
        try:
            with open(path_or_dict, "rb") as handle:
                raw = tomllib.load(handle)
        except FileNotFoundError:
            raise SpecError(f"fit spec {source}: no such file") from None
        except OSError as error:
            raise SpecError(f"fit spec {source}: cannot read it ({error.strerror})") from None
        except tomllib.TOMLDecodeError as error:
            raise SpecError(f"fit spec {source}: not valid TOML ({error})") from None
        base = Path(path_or_dict).parent
    where = _Where(source)
    for key in raw:
        if key not in _TOP_KEYS:
            raise SpecError(f"fit spec {source}: {key}: unknown key (expected one of {', '.join(sorted(_TOP_KEYS))})")
    if "robot" not in raw:
        raise where.error("", "[robot]", "a table (it is required)", None)
    robot = _robot(where, _table(where, "", "robot", raw["robot"]))
    parameters = _parameters(where, _table(where, "", "parameters", raw.get("parameters", {})))
    mapping = dict(_table(where, "", "log", raw.get("log", {})))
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
    for name, p in parameters.items():
        if name == "time_offset" or p.lower is None and p.upper is None:
            continue
        value = np.asarray(getattr(robot, name), float)
        if (p.lower is not None and np.any(value < p.lower)) or (p.upper is not None and np.any(value > p.upper)):
            raise where.error(f"parameters.{name}", "lower" if p.lower is not None and np.any(value < p.lower) else "upper",
                              f"bounds that hold the initial value {value.ravel().tolist()} from [robot]",
                              p.lower if p.lower is not None and np.any(value < p.lower) else p.upper)
    return FitSpec(robot=robot, parameters=parameters, mapping=mapping, truth=truth, source=source,
                   torque=torque, noise=noise, method=method, description=description)
