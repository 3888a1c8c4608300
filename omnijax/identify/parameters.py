"""The parameter table of a fit: every estimable quantity, its unit, its transform, its scale.

θ is a pytree keyed by parameter name — the ``Robot`` field names (``mass``, ``inertia``,
``wheel_radius``, ...) plus quantities outside the robot (``time_offset``) — each value an
array of shape ``(size,)`` (``size`` = N for a per-wheel parameter, else 1) in *internal*
coordinates. The solver works on θ flattened in table order (:class:`Layout`).

One transform per parameter, chosen by what its truth can be:

- ``log``: strictly positive (mass, yaw inertia, radii, the friction width): p = exp(θ). A
  log step is a relative step, so one damping suits parameters that differ by orders of
  magnitude, and the standard error of θ is a relative one.
- ``nonnegative``: a quantity whose truth can be exactly 0 (wheel spin inertia, rolling and
  viscous friction): p = θ, bounded below by 0 (and by the spec's bounds). A log cannot
  represent 0 — an estimate would creep towards −∞ in θ with an ever larger relative error —
  so these are linear; an estimate that ends on its bound is reported as such.
- ``signed``: any real value (the clock offset): p = θ.

Each parameter also has a *scale*: the size of a change that matters, used by the
identifiability test (a direction whose standard error exceeds a fraction of it is not
pinned down) and by the solver's step tolerance. It is 1 in log coordinates (relative), a
typical magnitude for the robot for ``nonnegative`` ones, and 10 ms for the clock offset.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp
import numpy as np

from omnijax.robot import Robot

__all__ = ["LOG", "NONNEGATIVE", "SIGNED", "Parameter", "TABLE", "GEOMETRY", "ACTUATOR", "Layout", "robot_of", "geometry_values",
           "initial_value"]

LOG = "log"
NONNEGATIVE = "nonnegative"
SIGNED = "signed"


def _mean_radius(robot: Robot) -> float:
    return float(np.mean(np.asarray(robot.wheel_radius, float)))


def _wheel_load_torque(robot: Robot) -> float:
    """N·m, the normal force of one wheel times its radius: the unit of every wheel friction."""
    return float(robot.mass) * float(robot.gravity) / robot.n_wheels * _mean_radius(robot)


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One row of the table.

    Attributes:
        name: the key in θ (a ``Robot`` field name where the quantity is one).
        unit: its SI unit.
        transform: ``LOG``, ``NONNEGATIVE`` or ``SIGNED`` (module docstring).
        free_default: estimated unless the spec says otherwise.
        per_wheel_default: one value per wheel unless the spec says otherwise.
        can_be_per_wheel: whether one value per wheel is allowed.
        typical: robot -> a magnitude of the physical value that counts as large (the scale of
            a ``NONNEGATIVE`` or ``SIGNED`` parameter; unused for ``LOG``).
        robot_field: whether it is a field of ``Robot`` (else an extra of the fit, or geometry).
        geometry: a length of the layout that scales the wheel positions (:data:`GEOMETRY`).
        actuator: for a motor constant of ``[torque]`` (:data:`ACTUATOR`), the
            :class:`omnijax.actuators.Actuator` field it is.
    """

    name: str
    unit: str
    transform: str
    free_default: bool
    per_wheel_default: bool
    can_be_per_wheel: bool
    typical: Callable[[Robot], float]
    robot_field: bool = True
    geometry: bool = False
    actuator: str | None = None  # the omnijax.actuators.Actuator field it sets (a motor constant)
    sensor: bool = False  # a sensor's mounting (the IMU's lever arm): an entry only where freed or given


# The order of this table is the order of θ and of the report.
TABLE: dict[str, Parameter] = {p.name: p for p in (
    Parameter("mass", "kg", LOG, True, False, False, lambda robot: float(robot.mass)),
    Parameter("inertia", "kg·m²", LOG, True, False, False, lambda robot: float(robot.inertia)),
    Parameter("wheel_radius", "m", LOG, True, True, True, _mean_radius),
    # A rolling-resistance lever of 2 % of the radius, a spin inertia of 1 % of M r², and a
    # viscous torque of 1e-3 of the wheel load per rad/s are large for robots of every size.
    Parameter("rolling_friction", "m", NONNEGATIVE, True, False, True, lambda robot: 0.02 * _mean_radius(robot)),
    Parameter("wheel_inertia", "kg·m²", NONNEGATIVE, True, False, True,
              lambda robot: 0.01 * float(robot.mass) * _mean_radius(robot) ** 2),
    Parameter("viscous_friction", "N·m·s/rad", NONNEGATIVE, False, False, True,
              lambda robot: 1e-3 * _wheel_load_torque(robot)),
    Parameter("friction_width", "rad/s", LOG, False, False, False, lambda robot: float(robot.friction_width)),
    # The layout's lengths (held unless freed): they scale the wheel positions of [robot] about
    # the centre of mass. Kinematics sees each wheel's lever L_i = (p_i × l_i)_z, so a per-wheel
    # distance is identifiable, and of a mecanum X only half_length + half_width.
    Parameter("wheel_distance", "m", LOG, False, False, True, lambda robot: 1.0, robot_field=False, geometry=True),
    Parameter("half_length", "m", LOG, False, False, False, lambda robot: 1.0, robot_field=False, geometry=True),
    Parameter("half_width", "m", LOG, False, False, False, lambda robot: 1.0, robot_field=False, geometry=True),
    Parameter("time_offset", "s", SIGNED, True, False, False, lambda robot: 0.01, robot_field=False),
    # The motor constants of [torque] (held unless freed; an entry only where freed). With a
    # voltage effort only k_t/R enters the torque, so one of the two may be free; the back-EMF
    # acts as a viscous friction (a·k_e G ω) and shares its direction where both are free. A
    # 10 mV·s/rad back-EMF and a 10 m(A|V|N·m) offset are large for a small robot's motors.
    Parameter("torque_constant", "N·m/A", LOG, False, False, True, lambda robot: 1.0, robot_field=False,
              actuator="torque_constant"),
    Parameter("resistance", "Ω", LOG, False, False, True, lambda robot: 1.0, robot_field=False,
              actuator="resistance"),
    Parameter("back_emf", "V·s/rad", NONNEGATIVE, False, False, True, lambda robot: 0.01, robot_field=False,
              actuator="back_emf"),
    Parameter("effort_offset", "effort unit", SIGNED, False, False, True, lambda robot: 0.01, robot_field=False,
              actuator="offset"),
    # The IMU's position from the centre of mass, body frame (the accelerometer stream): held at
    # its [parameters.NAME] initial (default 0) unless freed; an entry only where freed or given.
    Parameter("imu_lever_x", "m", SIGNED, False, False, False, lambda robot: 0.01, robot_field=False, sensor=True),
    Parameter("imu_lever_y", "m", SIGNED, False, False, False, lambda robot: 0.01, robot_field=False, sensor=True),
)}
GEOMETRY = tuple(name for name, p in TABLE.items() if p.geometry)
ACTUATOR = tuple(name for name, p in TABLE.items() if p.actuator)


def geometry_values(robot: Robot) -> dict[str, np.ndarray]:
    """The layout's lengths of a robot's wheel positions (host): "wheel_distance" (N,) |p_i|,
    "half_length" () mean |x_i|, "half_width" () mean |y_i| (m)."""
    position = np.asarray(robot.wheel_position, float)
    return {"wheel_distance": np.hypot(position[:, 0], position[:, 1]),
            "half_length": np.mean(np.abs(position[:, 0])), "half_width": np.mean(np.abs(position[:, 1]))}


def initial_value(robot: Robot, name: str) -> np.ndarray:
    """The physical value of parameter ``name`` in ``robot`` (host): a field, or a layout length."""
    if TABLE[name].geometry:
        return np.asarray(geometry_values(robot)[name], float)
    return np.asarray(getattr(robot, name), float)


def _scaled_positions(base: Robot, geometry: dict):
    """``base``'s wheel positions (N, 2) scaled to the layout lengths ``geometry`` (traceable)."""
    position = jnp.asarray(base.wheel_position)
    if "wheel_distance" in geometry:
        distance = jnp.hypot(position[:, 0], position[:, 1])
        value = geometry["wheel_distance"]
        # a shared distance scales every wheel alike (the layout's shape kept), per wheel each its own
        scale = value[0] / jnp.mean(distance) if value.shape[0] == 1 else value / distance
        position = position * scale[..., None] if value.shape[0] > 1 else position * scale
    columns = [position[:, 0], position[:, 1]]
    for axis, name in ((0, "half_length"), (1, "half_width")):
        if name in geometry:
            columns[axis] = columns[axis] * (geometry[name][0] / jnp.mean(jnp.abs(columns[axis])))
    return jnp.stack(columns, axis=-1)


@dataclasses.dataclass(frozen=True)
class Layout:
    """The static shape of θ: (name, size) per parameter in table order, and the wheel count.

    Hashable, so it is part of a compiled function's static structure.
    """

    entries: tuple[tuple[str, int], ...]
    n_wheels: int

    @property
    def size(self) -> int:
        """P, the length of flattened θ."""
        return sum(size for _, size in self.entries)

    def slices(self) -> dict[str, slice]:
        """name -> its slice of flattened θ."""
        out, start = {}, 0
        for name, size in self.entries:
            out[name] = slice(start, start + size)
            start += size
        return out

    def scalar_names(self) -> list[str]:
        """The name of every entry of flattened θ: "mass", "wheel_radius[0]", ..."""
        names = []
        for name, size in self.entries:
            names.extend([name] if size == 1 else [f"{name}[{i}]" for i in range(size)])
        return names

    def owners(self) -> list[str]:
        """The parameter name owning each entry of flattened θ."""
        return [name for name, size in self.entries for _ in range(size)]

    def transforms(self) -> np.ndarray:
        """(P,) the transform of each entry."""
        return np.array([TABLE[name].transform for name, size in self.entries for _ in range(size)])

    def indices(self, names) -> np.ndarray:
        """The entries of flattened θ that belong to the parameters ``names`` (sorted)."""
        slices = self.slices()
        picked = [np.arange(slices[n].start, slices[n].stop) for n in names if n in slices]
        return np.sort(np.concatenate(picked)) if picked else np.zeros(0, int)

    def mask(self, names) -> np.ndarray:
        """(P,) bool: True on the entries of ``names``."""
        out = np.zeros(self.size, bool)
        out[self.indices(names)] = True
        return out

    # --- values

    def flatten(self, values: dict) -> np.ndarray:
        """Flattened θ (P,) from {name: (size,) or scalar} (host)."""
        return np.concatenate([np.broadcast_to(np.asarray(values[name], float), (size,)) for name, size in self.entries])

    def unflatten(self, x) -> dict:
        """{name: (size,)} from flattened θ (P,) (traceable)."""
        return {name: x[sl] for name, sl in self.slices().items()}

    def to_internal(self, physical: np.ndarray) -> np.ndarray:
        """Internal θ (P,) from physical values (P,) (host)."""
        physical = np.asarray(physical, float)
        kinds = self.transforms()
        with np.errstate(divide="ignore"):
            return np.where(kinds == LOG, np.log(np.where(kinds == LOG, physical, 1.0)), physical)

    def to_physical(self, x):
        """Physical values (P,) of internal θ (P,) (traceable)."""
        return jnp.where(jnp.asarray(self.transforms() == LOG), jnp.exp(x), x)

    def derivative(self, x):
        """dp/dθ (P,) at internal θ (P,): p for log entries (σ_p = p σ_θ), else 1 (traceable)."""
        return jnp.where(jnp.asarray(self.transforms() == LOG), jnp.exp(x), jnp.ones_like(x))

    def scales(self, robot: Robot) -> np.ndarray:
        """(P,) the scale of each entry in internal units (module docstring)."""
        out = []
        for name, size in self.entries:
            p = TABLE[name]
            out.extend([1.0 if p.transform == LOG else float(p.typical(robot))] * size)
        return np.array(out)


def robot_of(base: Robot, layout: Layout, x):
    """(robot, extras) at internal θ (P,): ``base`` with the fitted fields replaced (traceable).

    ``extras`` holds the physical values of the parameters that are not ``Robot`` fields
    ({"time_offset": ()}, a motor constant () shared or (N,) per wheel).
    """
    physical = layout.to_physical(x)
    values = layout.unflatten(physical)
    n = layout.n_wheels
    fields, extras, geometry = {}, {}, {}
    for name, size in layout.entries:
        value = values[name]
        if TABLE[name].geometry:
            geometry[name] = value
        elif not TABLE[name].robot_field:
            extras[name] = value[0] if size == 1 else value
        elif name in ("mass", "inertia", "friction_width"):
            fields[name] = value[0]
        elif name in ("wheel_radius", "wheel_inertia"):
            fields[name] = jnp.broadcast_to(value, (n,))
        else:  # rolling and viscous friction: shared () or per wheel (N,), as Robot takes them
            fields[name] = value[0] if size == 1 else value
    if geometry:
        fields["wheel_position"] = _scaled_positions(base, geometry)
    return _replace(base, fields), extras


def _replace(robot: Robot, fields: dict) -> Robot:
    """``robot`` with ``fields`` replaced, through the pytree (no host validation of tracers)."""
    import jax

    leaves = {f.name: getattr(robot, f.name) for f in dataclasses.fields(robot)}
    leaves.update(fields)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(robot),
                                        [leaves[f.name] for f in dataclasses.fields(robot)])
