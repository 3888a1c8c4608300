"""One robot table for every spec: checked and built the same way in fit, simulation and sweep specs.

A robot table is a mapping of plain values (numbers, lists of numbers, strings) as ``tomllib``
reads the ``[robot]`` table of a fit or simulation spec, or one layout of a sweep grid after
its expansion. :func:`robot_from_table` checks it and builds the :class:`omnijax.robot.Robot`
with the builders of :mod:`omnijax.robot`; :func:`parse_table` only checks it and fills in the
caller's defaults.

Keys
----
``layout`` ("omni" | "mecanum" | "custom" | "seed", default "omni") picks the builder and the
geometry keys it takes:

- omni (:func:`omnijax.robot.omni`): ``n_wheels`` (integer ≥ 3), ``wheel_distance`` (m, R),
  ``angle_offset`` (rad, θ₀, default 0).
- mecanum (:func:`omnijax.robot.mecanum`): ``half_length`` (m, a), ``half_width`` (m, b).
- seed (:func:`omnijax.robot.from_seed`): ``alpha`` (N ≥ 3 angles α_i, rad),
  ``wheel_distance`` (m, R_i: one or N values).
- custom (a :class:`~omnijax.robot.Robot` directly): ``wheel_position`` (N [x, y] pairs, m,
  body frame at the centre of mass), ``wheel_angle`` (N ≥ 3 angles α_i, rad).

Every layout also takes ``wheel_radius`` (m), ``mass`` (kg), ``inertia`` (kg·m², default
½ M R² with R the farthest wheel, eq 2.2), ``roller_angle`` (rad, |δ| < π/2; default the
layout's: 0, mecanum ±π/4; one value for mecanum sets |δ| of its X pattern (−δ, +δ, +δ, −δ)),
``rolling_friction`` (m, default 0), ``wheel_inertia`` (kg·m², default 0),
``viscous_friction`` (N·m·s/rad, default 0), ``friction_width`` (rad/s, default 0.05),
``gravity`` (m/s², default 9.80665: the normal force per wheel is M g / N) and
``wheel_direction`` (+1 or −1 per wheel, default +1: −1 for a wheel whose joint is mounted the
other way round, so that its positive speed rolls it backwards; its rolling direction α_i is
turned by π). Per-wheel values (``wheel_radius``, ``roller_angle``, ``rolling_friction``,
``wheel_inertia``, ``viscous_friction``, ``wheel_direction``, and ``wheel_distance`` of seed)
are one number or a list of N.

Required keys and defaults
--------------------------
One rule for every spec: the keys above with a default are optional; the others
(:data:`REQUIRED`: the geometry, ``wheel_radius`` and ``mass``) are required for the layouts
that take them unless the caller's ``defaults`` gives them. A simulation spec passes its
defaults (a 3-wheel omni robot of 12 kg on 5 cm wheels), a sweep its own, a fit spec none: a
fit states the robot it starts from. A key the table's layout does not take is an error.

Deprecated keys
---------------
``builder`` (now ``layout``) and ``wheels`` (now ``n_wheels``) still work: each use appends a
sentence to the caller's ``notes`` (or, without a list, raises a ``FutureWarning``); giving a
key under both names is an error.

Errors
------
:class:`omnijax.errors.SpecError`, one line, prefixed with the caller's ``prefix`` (a fit spec:
``"fit spec PATH: [robot] "``, a simulation spec: ``"robot."``, a sweep spec:
``"sweep spec PATH: robots."``): ``{prefix}{key}: expected ..., got {value!r}`` or
``{prefix}{key}: unknown key (expected one of ...)``. A layout the builders reject (a
rank-deficient wrench matrix, ...) is reported against ``{prefix}layout``.

>>> robot = robot_from_table({"n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05,
...                           "mass": 10.0}, prefix="robot.")
>>> robot.n_wheels, float(robot.inertia)
(3, 0.2)
>>> robot_from_table({"layout": "mecanum", "half_length": 0.2, "half_width": 0.15,
...                   "wheel_radius": [0.05, 0.05], "mass": 8.0}, prefix="robot.")
Traceback (most recent call last):
...
omnijax.errors.SpecError: robot.wheel_radius: expected one value or 4 (one per wheel), got 2
"""

from __future__ import annotations

import json
import math
import numbers
import warnings
from typing import Any, Iterable, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from omnijax.errors import SpecError
from omnijax.robot import DEFAULT_FRICTION_WIDTH, STANDARD_GRAVITY, Robot, from_seed, mecanum, omni

__all__ = [
    "ROBOT_KEYS", "LAYOUTS", "LAYOUT_KEYS", "REQUIRED", "DEPRECATED",
    "robot_from_table", "parse_table", "resolve_deprecated", "check_keys", "wheel_count",
]

LAYOUTS = ("omni", "mecanum", "custom", "seed")
_COMMON_KEYS = ("wheel_radius", "mass", "inertia", "roller_angle", "rolling_friction", "wheel_inertia",
                "viscous_friction", "friction_width", "wheel_direction", "gravity")
# Each layout's keys in the order a checked table lists them (and a sweep grids them).
LAYOUT_KEYS: dict[str, tuple[str, ...]] = {
    "omni": ("n_wheels", "wheel_distance", "angle_offset") + _COMMON_KEYS,
    "mecanum": ("half_length", "half_width") + _COMMON_KEYS,
    "custom": ("wheel_position", "wheel_angle") + _COMMON_KEYS,
    "seed": ("wheel_distance", "alpha") + _COMMON_KEYS,
}
ROBOT_KEYS = frozenset({"layout"}).union(*LAYOUT_KEYS.values())
REQUIRED = frozenset({"n_wheels", "wheel_distance", "half_length", "half_width", "alpha", "wheel_position",
                      "wheel_angle", "wheel_radius", "mass"})
DEPRECATED = {"builder": "layout", "wheels": "n_wheels"}

# (what is expected, the test) of one number
_ANY = ("a number", lambda v: True)
_POSITIVE = ("a number > 0", lambda v: v > 0)
_NONNEGATIVE = ("a number >= 0", lambda v: v >= 0)
_ROLLER = ("an angle in rad with |δ| < π/2", lambda v: abs(v) < math.pi / 2)
_SCALARS = {"wheel_distance": _POSITIVE, "angle_offset": _ANY, "half_length": _POSITIVE, "half_width": _POSITIVE,
            "mass": _POSITIVE, "inertia": _POSITIVE, "friction_width": _POSITIVE, "gravity": _POSITIVE}
_DIRECTION = ("+1 or -1", lambda v: v in (1, -1))
_PER_WHEEL = {"wheel_radius": _POSITIVE, "roller_angle": _ROLLER, "rolling_friction": _NONNEGATIVE,
              "wheel_inertia": _NONNEGATIVE, "viscous_friction": _NONNEGATIVE, "wheel_direction": _DIRECTION}


def robot_from_table(
    table: Mapping,
    *,
    prefix: str,
    defaults: Mapping | None = None,
    dtype=None,
    extra_keys: Iterable[str] = (),
    notes: list | None = None,
) -> Robot:
    """The Robot a robot table describes, checked key by key (the keys are in the module docstring).

    Arguments:
        table: the robot table (plain values; a table from :func:`parse_table` passes unchanged).
        prefix: what every error message starts with, e.g. ``"robot."``.
        defaults: values of keys the table leaves out (only those its layout takes are used);
            a ``layout`` here is the default layout.
        dtype: float dtype of the robot's leaves (default: JAX's default float; float64 needs
            ``jax.enable_x64``).
        extra_keys: further keys the caller allows and checks itself (not used here).
        notes: a list that gets one sentence per deprecated key; None: a FutureWarning instead.

    Returns:
        The :class:`omnijax.robot.Robot`, validated.

    Raises:
        SpecError: an unknown key, a missing or bad value, or a layout the builders reject.
    """
    checked = parse_table(table, prefix=prefix, defaults=defaults, extra_keys=extra_keys, notes=notes)
    try:
        return _build(checked, dtype)
    except SpecError:
        raise
    except ValueError as error:
        given = {key: value for key, value in checked.items() if key in ROBOT_KEYS}
        raise SpecError(f"{prefix}layout: {error} (robot {given!r})") from None


def parse_table(
    table: Mapping,
    *,
    prefix: str,
    defaults: Mapping | None = None,
    extra_keys: Iterable[str] = (),
    notes: list | None = None,
) -> dict:
    """Check a robot table and fill in the caller's defaults, without building the robot.

    Arguments: as :func:`robot_from_table`.

    Returns:
        A new dict: ``layout``, then the layout's keys that the table or ``defaults`` gives, in
        the order of :data:`LAYOUT_KEYS` (numbers as float, ``n_wheels`` as int, lists as lists),
        then the extra keys as given. Parsing it again returns an equal dict.

    Raises:
        SpecError: an unknown key, a missing or a bad value, named with ``prefix``.

    >>> parse_table({"wheels": 4, "wheel_distance": 0.25}, prefix="robot.",
    ...             defaults={"wheel_radius": 0.05, "mass": 12}, notes=[])
    {'layout': 'omni', 'n_wheels': 4, 'wheel_distance': 0.25, 'wheel_radius': 0.05, 'mass': 12.0}
    """
    if not isinstance(table, Mapping):
        raise SpecError(f"{prefix.rstrip(' .')}: expected a table, got {table!r}")
    extra_keys = tuple(extra_keys)
    defaults = {key: value for key, value in (defaults or {}).items() if value is not None}
    given = resolve_deprecated(table, prefix=prefix, notes=notes)
    layout = given.get("layout", defaults.get("layout", "omni"))
    if not isinstance(layout, str) or layout not in LAYOUTS:
        raise SpecError(f"{prefix}layout: expected one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")
    check_keys(given, [layout], prefix=prefix, extra_keys=extra_keys)
    keys = LAYOUT_KEYS[layout]
    values = {key: given[key] if key in given else defaults[key] for key in keys if key in given or key in defaults}
    for key in keys:
        if key in REQUIRED and key not in values:
            raise SpecError(f"{prefix}{key}: expected a value (required for layout {layout!r}), got None")

    if layout == "omni":
        n = values["n_wheels"]
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 3:
            raise SpecError(f"{prefix}n_wheels: expected an integer >= 3, got {n!r}")
        n = int(n)
    elif layout == "mecanum":
        n = 4
    else:
        angles = "alpha" if layout == "seed" else "wheel_angle"
        values[angles] = _angles(prefix, angles, values[angles])
        n = len(values[angles])

    checked: dict[str, Any] = {"layout": layout}
    for key, value in values.items():
        if key == "n_wheels":
            checked[key] = n
        elif key in ("alpha", "wheel_angle"):
            checked[key] = value
        elif key == "wheel_position":
            checked[key] = _positions(prefix, key, value, n)
        elif key in _PER_WHEEL or (key == "wheel_distance" and layout == "seed"):
            checked[key] = _per_wheel(prefix, key, value, _PER_WHEEL.get(key, _POSITIVE), n)
        else:
            checked[key] = _number(prefix, key, value, _SCALARS[key])
    for key, value in given.items():
        if key in extra_keys:
            checked[key] = value
    return checked


def resolve_deprecated(table: Mapping, *, prefix: str, notes: list | None = None) -> dict:
    """A copy of ``table`` with the deprecated keys of :data:`DEPRECATED` renamed, in place.

    Arguments:
        table: a robot table (or a sweep's [robots] table: values are not looked at).
        prefix: what every message starts with.
        notes: a list that gets one sentence per deprecated key; None: a FutureWarning instead.

    Raises:
        SpecError: a key given under both its deprecated and its new name.

    >>> notes = []
    >>> resolve_deprecated({"builder": "omni", "mass": 3.0}, prefix="robot.", notes=notes)
    {'layout': 'omni', 'mass': 3.0}
    >>> notes
    ['robot.builder is deprecated: write layout = "omni"']
    """
    out = {}
    for key, value in table.items():
        new = DEPRECATED.get(key)
        if new is None:
            out[key] = value
            continue
        if new in table:
            raise SpecError(
                f"{prefix}{key}: expected {new} or its deprecated name {key}, not both, got "
                f"{key} = {_toml(value)} and {new} = {_toml(table[new])}"
            )
        sentence = f"{prefix}{key} is deprecated: write {new} = {_toml(value)}"
        if notes is None:
            warnings.warn(sentence, FutureWarning, stacklevel=2)
        else:
            notes.append(sentence)
        out[new] = value
    return out


def check_keys(table: Iterable[str], layouts: Sequence[str], *, prefix: str, extra_keys: Iterable[str] = ()) -> None:
    """Raise a SpecError for the first key that none of ``layouts`` takes.

    Arguments:
        table: the keys (a mapping's keys), deprecated names already resolved.
        layouts: names from :data:`LAYOUTS` (a sweep grids several).
        prefix: what the message starts with.
        extra_keys: further keys the caller allows.

    Raises:
        SpecError: ``{prefix}{key}: unknown key (expected one of ...)``, or ``unknown key for
            layout 'omni'`` for a key that only other layouts take.
    """
    allowed = {"layout", *extra_keys}.union(*(LAYOUT_KEYS[layout] for layout in layouts))
    for key in table:
        if key in allowed:
            continue
        which = "" if key not in ROBOT_KEYS else (
            f" for layout{'s' if len(layouts) > 1 else ''} {', '.join(map(repr, layouts))}")
        raise SpecError(f"{prefix}{key}: unknown key{which} (expected one of {', '.join(sorted(allowed))})")


def wheel_count(table: Mapping) -> int:
    """N, the number of wheels of a table checked by :func:`parse_table`."""
    layout = table["layout"]
    if layout == "omni":
        return int(table["n_wheels"])
    if layout == "mecanum":
        return 4
    return len(table["alpha" if layout == "seed" else "wheel_angle"])


def _toml(value) -> str:
    """A value as it is written in TOML (for messages that say what to write)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{key} = {_toml(item)}" for key, item in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(item) for item in value) + "]"
    return repr(value)


def _number(prefix: str, key: str, value, condition) -> float:
    expected, holds = condition
    if (isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value)
            or not holds(value)):
        raise SpecError(f"{prefix}{key}: expected {expected}, got {value!r}")
    return float(value)


def _per_wheel(prefix: str, key: str, value, condition, n: int):
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise SpecError(f"{prefix}{key}: expected one value or {n} (one per wheel), got {len(value)}")
        return [_number(prefix, f"{key}[{i}]", item, condition) for i, item in enumerate(value)]
    return _number(prefix, key, value, condition)


def _angles(prefix: str, key: str, value) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) < 3:
        raise SpecError(f"{prefix}{key}: expected a list of >= 3 angles in rad (one per wheel), got {value!r}")
    return [_number(prefix, f"{key}[{i}]", item, _ANY) for i, item in enumerate(value)]


def _positions(prefix: str, key: str, value, n: int) -> list[list[float]]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in value):
        raise SpecError(f"{prefix}{key}: expected a list of {n} [x, y] pairs in m (one per wheel), got {value!r}")
    if len(value) != n:
        raise SpecError(f"{prefix}{key}: expected {n} [x, y] pairs (one per wheel), got {len(value)}")
    return [[_number(prefix, f"{key}[{i}][{j}]", c, _ANY) for j, c in enumerate(p)] for i, p in enumerate(value)]


def _build(table: dict, dtype) -> Robot:
    """The Robot of a checked table (ValueError from the builders' and Robot's own checks)."""
    layout, n = table["layout"], wheel_count(table)
    robot = _custom(table, n, dtype) if layout == "custom" else _from_builder(table, n, dtype)
    if "wheel_direction" not in table:
        return robot
    # A joint mounted the other way round: its positive speed rolls the wheel backwards, which is
    # the same wheel with its rolling direction τ_i turned by π (the roller axis's line is kept).
    reversed_ = np.broadcast_to(np.asarray(table["wheel_direction"], float) < 0, (n,))
    return robot.replace(wheel_angle=robot.wheel_angle + jnp.asarray(np.where(reversed_, math.pi, 0.0),
                                                                      robot.wheel_angle.dtype))


def _from_builder(table: dict, n: int, dtype) -> Robot:
    layout = table["layout"]
    common = dict(
        inertia=table.get("inertia"),
        rolling_friction=table.get("rolling_friction", 0.0),
        wheel_inertia=table.get("wheel_inertia", 0.0),
        viscous_friction=table.get("viscous_friction", 0.0),
        friction_width=table.get("friction_width", DEFAULT_FRICTION_WIDTH),
        dtype=dtype,
    )
    robot = _builder(layout, table, n, common)
    if "gravity" in table:
        robot = robot.replace(gravity=jnp.asarray(table["gravity"], robot.mass.dtype))
    if "roller_angle" not in table:
        return robot
    roller = np.asarray(table["roller_angle"], dtype=float)
    if layout == "mecanum" and roller.ndim == 0:
        # One value keeps the X pattern (the rollers' signs make the wheels push diagonally).
        roller = np.sign(np.asarray(robot.roller_angle, dtype=float)) * abs(float(roller))
    return robot.replace(roller_angle=jnp.broadcast_to(jnp.asarray(roller, robot.wheel_angle.dtype), (n,)))


def _builder(layout: str, table: dict, n: int, common: dict) -> Robot:
    if layout == "omni":
        robot = omni(n, table["wheel_radius"], table["wheel_distance"], table["mass"],
                     angle_offset=table.get("angle_offset", 0.0), **common)
    elif layout == "mecanum":
        robot = mecanum(table["half_length"], table["half_width"], table["wheel_radius"], table["mass"], **common)
    else:
        robot = from_seed(table["alpha"], table["wheel_distance"], table["wheel_radius"], table["mass"], **common)
    return robot


def _custom(table: dict, n: int, dtype) -> Robot:
    dtype = jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)
    position = np.asarray(table["wheel_position"], dtype=float)
    inertia = table.get("inertia")
    if inertia is None:  # eq 2.2 with R the farthest wheel, as the builders do
        inertia = 0.5 * table["mass"] * float(np.max(np.hypot(position[:, 0], position[:, 1]))) ** 2

    def per_wheel(value):
        return jnp.broadcast_to(jnp.asarray(value, dtype), (n,))

    def shared_or_per_wheel(value):  # friction may be one shared value: keep its shape ()
        return per_wheel(value) if isinstance(value, list) else jnp.asarray(value, dtype)

    return Robot(
        wheel_position=jnp.asarray(position, dtype),
        wheel_angle=jnp.asarray(table["wheel_angle"], dtype),
        wheel_radius=per_wheel(table["wheel_radius"]),
        roller_angle=per_wheel(table.get("roller_angle", 0.0)),
        mass=jnp.asarray(table["mass"], dtype),
        inertia=jnp.asarray(inertia, dtype),
        rolling_friction=shared_or_per_wheel(table.get("rolling_friction", 0.0)),
        wheel_inertia=per_wheel(table.get("wheel_inertia", 0.0)),
        viscous_friction=shared_or_per_wheel(table.get("viscous_friction", 0.0)),
        friction_width=jnp.asarray(table.get("friction_width", DEFAULT_FRICTION_WIDTH), dtype),
        gravity=jnp.asarray(table.get("gravity", STANDARD_GRAVITY), dtype),
    )
