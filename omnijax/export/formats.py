"""The export formats of a fit (``omnijax.export``): ros2_control parameters, a URDF inertial, feedforward gains.

``omnijax fit --export ros2_control,urdf,sysid`` writes, beside ``report.json``:

- ``ros2_control.yaml``: the parameters of ros2_controllers' ``mecanum_drive_controller`` (four
  mecanum wheels: ``kinematics.wheels_radius`` and ``sum_of_robot_center_projection_on_X_Y_axis``
  = l_x + l_y) or ``omni_wheel_drive_controller`` (N omni wheels evenly spaced on a circle:
  ``wheel_radius``, ``robot_radius``, ``wheel_offset`` and ``wheel_names`` anticlockwise).
  Each controller has one wheel radius: it gets the mean of the fitted radii, with its standard
  error from the fit's covariance. How far the controller's own kinematics (one radius, an ideal
  layout, every joint's positive direction as it assumes) is from the fitted one is measured
  and written in the file; where a joint turns the other way than the controller assumes, the
  file says which and a warning is returned.
- ``inertial.urdf``: the base link's ``<inertial>`` (mass, yaw inertia about the centre of mass)
  and, per wheel joint, its ``<dynamics>`` (viscous damping, Coulomb friction torque), with the
  wheel spin inertia in a comment. A planar log cannot tell the roll and pitch inertias: they
  are written as I_zz / 2 each (a thin plate's, which satisfies the triangle inequality) and
  the file says so.
- ``sysid.json``: feedforward gains in the form of WPILib SysId, per axis of body motion
  (x, y in m/s, yaw in rad/s) and per wheel, in the logged effort's unit (V for a voltage log):

      u_i = kS_i sgn(v) + kV_i v + kA_i a        for a motion v(t) along one body axis,

  from the fitted model (at the centre of mass, no rotation during translation):

      τ_i = (M g η_i / N) sgn(ω_i) + b_i ω_i + (ρ_i f_i + J_w,i K_ik) a,   ω_i = K_ik v,
      f = A_b⁺ B e_k   (the minimum-norm wheel forces of a unit acceleration along axis k),

  then through the actuator's inverse (``omnijax.actuators.effort_for_torque``), which is affine
  in the torque and the wheel speed. For a voltage motor this is
  kV_i = s (R b_i / (η G k_t) + k_e G) K_ik: back-EMF and viscous friction. The standard error
  of every gain comes from the fit's covariance by the delta method (``jax.jacfwd``).

The exact kinematics of the fitted robot (any N, any layout, per-wheel radii) is in report.json;
these files are what the named software can express of it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Sequence
from xml.sax.saxutils import quoteattr

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.actuators import Actuator, effort_for_torque, make_actuator
from omnijax.dynamics import force_distribution, rolling_resistance
from omnijax.errors import InputError
from omnijax.kinematics import wheel_jacobian
from omnijax.robot import Robot, effective_geometry

from omnijax.export import FILE_NAMES

__all__ = ["check_exportable", "controller_kind", "controller_parameters", "ros2_control_yaml", "urdf_inertial",
           "feedforward_gains", "write_exports"]

AXES = ("x", "y", "yaw")
_VELOCITY_UNITS = {"x": "m/s", "y": "m/s", "yaw": "rad/s"}
_EFFORT_UNITS = {"torque": "N·m", "current": "A", "voltage": "V", "duty": "duty (fraction of the supply voltage)"}
MECANUM_ROLLER = math.pi / 4
# The layout checks: a controller's ideal layout is matched when angles agree to 1e-6 rad and lengths
# to 1e-6 relative; fitted robots come from specs written to a few digits, so this only separates
# "this layout" from "another layout", not rounding.
LAYOUT_TOLERANCE = 1e-6
# Below this fraction of the largest entry a wheel-speed coefficient counts as 0 (the wheel does not
# turn for that axis): a gain's sign is undefined there, and it gets kS = 0.
ZERO_COEFFICIENT = 1e-12


def _layout(robot: Robot) -> dict:
    """The geometry a controller needs: wheel positions, rolling angles, roller angles (numpy)."""
    return {"position": np.asarray(robot.wheel_position, float), "angle": np.asarray(robot.wheel_angle, float),
            "roller": np.broadcast_to(np.asarray(robot.roller_angle, float), np.shape(robot.wheel_radius))}


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def controller_kind(robot: Robot) -> str:
    """``"mecanum_drive_controller"`` or ``"omni_wheel_drive_controller"``: the ros2_controllers
    controller whose model is this robot's layout; InputError naming what does not fit either."""
    geometry = _layout(robot)
    n = robot.n_wheels
    rollers = geometry["roller"]
    if np.all(np.abs(rollers) < LAYOUT_TOLERANCE):
        radii = np.hypot(*geometry["position"].T)
        spread = float(np.ptp(radii) / np.mean(radii))
        azimuth = np.sort(np.mod(np.arctan2(geometry["position"][:, 1], geometry["position"][:, 0]), 2 * np.pi))
        gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * np.pi]))
        if spread > LAYOUT_TOLERANCE or np.max(np.abs(gaps - 2 * np.pi / n)) > LAYOUT_TOLERANCE:
            raise InputError(
                "--export ros2_control: omni_wheel_drive_controller needs the wheels evenly spaced on one circle; "
                f"this robot's wheels sit at distances {np.round(radii, 6).tolist()} m from the centre of mass, "
                f"{np.round(np.degrees(gaps), 4).tolist()} degrees apart")
        return "omni_wheel_drive_controller"
    if n == 4 and np.all(np.abs(np.abs(rollers) - MECANUM_ROLLER) < LAYOUT_TOLERANCE):
        return "mecanum_drive_controller"
    raise InputError(
        "--export ros2_control: expected 4 mecanum wheels (rollers at ±45°, mecanum_drive_controller) or omni "
        f"wheels (rollers at 0°, omni_wheel_drive_controller); this robot has {n} wheels with roller angles "
        f"{np.round(np.degrees(rollers), 4).tolist()}°")


def check_exportable(robot: Robot, formats: Sequence[str]) -> None:
    """Refuse, before a fit, an export this robot's layout cannot have (InputError naming why)."""
    if "ros2_control" in formats:
        controller_kind(robot)


def _mean_radius_and_error(robot: Robot, covariance: np.ndarray | None, free_names: Sequence[str]):
    """(mean wheel radius m, its standard error m or None): 1ᵀ Σ 1 / N² over the radii's block."""
    radii = np.asarray(robot.wheel_radius, float)
    mean = float(np.mean(radii))
    if covariance is None:
        return mean, None
    index = [i for i, name in enumerate(free_names) if name == "wheel_radius" or name.startswith("wheel_radius[")]
    if not index:
        return mean, None
    weights = np.zeros(len(free_names))
    for i in index:
        # a shared radius is every wheel's: weight 1; per-wheel radii enter the mean with 1/N each
        weights[i] = 1.0 if free_names[i] == "wheel_radius" else 1.0 / robot.n_wheels
    return mean, float(math.sqrt(max(weights @ covariance @ weights, 0.0)))


def controller_parameters(robot: Robot, joint_names: Sequence[str], covariance: np.ndarray | None = None,
                          free_names: Sequence[str] = ()) -> dict:
    """The ros2_controllers parameters of this robot, and how exactly they express it.

    Arguments:
        robot: the fitted robot.
        joint_names: (N,) the wheel joints' names, in the robot's wheel order.
        covariance: (P, P) the fit's covariance over ``free_names`` (None: no standard errors).
        free_names: (P,) its parameter names ("wheel_radius[0]", ...).

    Returns a dict: ``controller`` (its name), ``parameters`` (name -> value, as the controller
    reads them), ``wheel_radius_standard_error`` (m or None), ``max_relative_mismatch`` (the
    largest relative difference between a wheel's speed from the controller's kinematics and
    from the fitted one, over body twists of unit norm per wheel row), ``reversed`` (joint
    names whose positive direction is the opposite of the controller's) and ``notes``.
    """
    kind = controller_kind(robot)
    n = robot.n_wheels
    if len(joint_names) != n:
        raise InputError(f"joint_names: expected {n} names (one per wheel), got {len(joint_names)}")
    jacobian = np.asarray(wheel_jacobian(robot), float)  # (N, 3): wheel speed per body twist
    position = _layout(robot)["position"]
    radius, radius_error = _mean_radius_and_error(robot, covariance, free_names)
    notes: list[str] = []
    if kind == "omni_wheel_drive_controller":
        azimuth = np.arctan2(position[:, 1], position[:, 0])
        first = int(np.argmin(np.abs(_wrap(azimuth))))
        order = sorted(range(n), key=lambda i: np.mod(azimuth[i] - azimuth[first], 2 * np.pi))
        theta0 = float(_wrap(azimuth[first]))
        robot_radius = float(np.mean(np.hypot(*position.T)))
        theta = theta0 + 2 * np.pi * np.arange(n) / n
        # the controller's rows: ω_j r = v_x sin θ_j − v_y cos θ_j − R ω  (its odometry's A matrix)
        model = np.stack([np.sin(theta), -np.cos(theta), -robot_radius * np.ones(n)], axis=1) / radius
        parameters = {"wheel_names": [joint_names[i] for i in order], "wheel_offset": theta0,
                      "robot_radius": robot_radius, "wheel_radius": radius}
        notes.append("wheel_offset is the first wheel's azimuth from the body X axis; wheel_names go anticlockwise")
    else:
        corners = {}
        for i, (x, y) in enumerate(position):
            corners[("front" if x > 0 else "rear") + "_" + ("left" if y > 0 else "right")] = i
        if len(corners) != 4:
            raise InputError("--export ros2_control: mecanum_drive_controller needs one wheel in each quadrant of the "
                             f"body frame; the wheels sit at {np.round(position, 6).tolist()} m")
        centre = position.mean(axis=0)
        half = np.abs(position - centre)
        projection = float(np.mean(half[:, 0] + half[:, 1]))
        order = [corners[c] for c in ("front_left", "rear_left", "rear_right", "front_right")]
        # the controller's inverse kinematics (the inverse of its odometry), at its centre frame
        rows = {"front_left": (1, -1, -1), "rear_left": (1, 1, -1), "rear_right": (1, -1, 1), "front_right": (1, 1, 1)}
        model = np.array([rows[c] for c in ("front_left", "rear_left", "rear_right", "front_right")], float)
        model[:, 2] *= projection
        # The controller turns a base_link twist into one at the wheels' centre c (in the body frame):
        # v_c = v + ω × c, which adds −s_x c_y + s_y c_x to each row's yaw column.
        model[:, 2] += -model[:, 0] * centre[1] + model[:, 1] * centre[0]
        model /= radius
        parameters = {f"{c}_wheel_command_joint_name": joint_names[corners[c]]
                      for c in ("front_left", "front_right", "rear_right", "rear_left")}
        parameters["kinematics.wheels_radius"] = radius
        parameters["kinematics.sum_of_robot_center_projection_on_X_Y_axis"] = projection
        parameters["kinematics.base_frame_offset.x"] = float(-centre[0])
        parameters["kinematics.base_frame_offset.y"] = float(-centre[1])
        parameters["kinematics.base_frame_offset.theta"] = 0.0
        notes.append("base_frame_offset puts base_link at the centre of mass the fit used (the body frame's "
                     "origin); change it if your base_link is elsewhere")
    fitted = jacobian[order]
    reversed_joints = [joint_names[order[j]] for j in range(n) if float(fitted[j] @ model[j]) < 0]
    aligned = np.where(np.array([float(fitted[j] @ model[j]) < 0 for j in range(n)])[:, None], -fitted, fitted)
    mismatch = float(np.max(np.linalg.norm(aligned - model, axis=1) / np.linalg.norm(fitted, axis=1)))
    if reversed_joints:
        notes.append(f"joint(s) {', '.join(reversed_joints)} turn the other way than {kind} assumes (a positive "
                     "joint speed drives the robot the opposite way): flip their axes in the URDF, or the "
                     "controller drives the robot wrong")
    return {"controller": kind, "parameters": parameters, "wheel_radius_standard_error": radius_error,
            "max_relative_mismatch": mismatch, "reversed": reversed_joints, "notes": notes}


def _number(value: float) -> str:
    """A float as YAML/XML reads it back exactly (the shortest repr)."""
    return repr(float(value))


def ros2_control_yaml(params: dict, *, source: str = "") -> str:
    """The ros2_control YAML text of :func:`controller_parameters`' result (nested keys, comments)."""
    kind = params["controller"]
    lines = [f"# {kind} parameters from an omnijax fit" + (f" of {source}" if source else ""),
             "# Merge into your controller_manager configuration (the controller's name is the top key)."]
    error = params["wheel_radius_standard_error"]
    lines.append("# wheel radius: the mean of the fitted radii" +
                 (f", standard error {error:.3g} m" if error is not None else ""))
    lines.append(f"# the controller's kinematics differs from the fitted one by at most "
                 f"{100 * params['max_relative_mismatch']:.3g} % of a wheel speed (one radius for all wheels, "
                 "its ideal layout)")
    for note in params["notes"]:
        lines.append(f"# note: {note}")
    lines += [f"{kind}:", "  ros__parameters:"]
    nested: dict = {}
    for key, value in params["parameters"].items():
        node = nested
        *parents, leaf = key.split(".")
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value

    def emit(node: dict, indent: int) -> None:
        for key, value in node.items():
            pad = " " * indent
            if isinstance(value, dict):
                lines.append(f"{pad}{key}:")
                emit(value, indent + 2)
            elif isinstance(value, str):
                lines.append(f"{pad}{key}: {json.dumps(value)}")
            elif isinstance(value, list):
                lines.append(f"{pad}{key}: [{', '.join(json.dumps(v) for v in value)}]")
            else:
                lines.append(f"{pad}{key}: {_number(value)}")

    emit(nested, 4)
    return "\n".join(lines) + "\n"


def _estimate(result, name: str):
    try:
        parameter = result.parameter(name)
    except KeyError:
        return None
    return parameter


def urdf_inertial(robot: Robot, joint_names: Sequence[str], *, standard_errors: dict | None = None,
                  source: str = "") -> str:
    """A URDF fragment: the base link's ``<inertial>`` and each wheel joint's ``<dynamics>``.

    Arguments:
        robot: the fitted robot.
        joint_names: (N,) the wheel joints' names.
        standard_errors: name -> standard error ("mass", "inertia"), written in comments.
        source: the log's name for the header comment.
    """
    errors = standard_errors or {}
    mass, inertia = float(robot.mass), float(robot.inertia)
    n = robot.n_wheels

    def per_wheel(value):
        return np.broadcast_to(np.asarray(value, float), (n,))

    coulomb = mass * float(robot.gravity) * per_wheel(robot.rolling_friction) / n  # rolling resistance, eq 2.12
    damping = per_wheel(robot.viscous_friction)
    spin = per_wheel(robot.wheel_inertia)

    def with_error(name, unit):
        error = errors.get(name)
        return f" (standard error {error:.3g} {unit})" if error is not None else ""

    lines = ['<?xml version="1.0"?>',
             f"<!-- omnijax fit{' of ' + source if source else ''}: merge these elements into your robot's URDF. -->",
             '<robot name="omnijax_fit">',
             "  <!-- The whole robot's mass and its yaw inertia about the centre of mass, wheels included: if your",
             "       wheel links carry inertials of their own, subtract them here. The origin is the centre of mass",
             "       the fit used (the frame the wheel positions are given in). A planar log does not tell ixx and",
             "       iyy: they are izz/2 each (a thin plate's), replace them if you know them. -->",
             '  <link name="base_link">',
             "    <inertial>",
             '      <origin xyz="0 0 0" rpy="0 0 0"/>',
             f"      <!-- mass {mass:.6g} kg{with_error('mass', 'kg')}; izz {inertia:.6g} kg·m²"
             f"{with_error('inertia', 'kg·m²')} -->",
             f"      <mass value={quoteattr(_number(mass))}/>",
             f"      <inertia ixx={quoteattr(_number(inertia / 2))} ixy=\"0\" ixz=\"0\" "
             f"iyy={quoteattr(_number(inertia / 2))} iyz=\"0\" izz={quoteattr(_number(inertia))}/>",
             "    </inertial>",
             "  </link>",
             "  <!-- Each wheel joint: viscous damping b (N·m·s/rad) and the rolling resistance as a Coulomb",
             "       friction torque M g η / N (N·m). The wheel's spin inertia J_w about its axle includes the",
             "       motor rotor's, reflected through the gearbox (J_rotor G²). -->"]
    for i, name in enumerate(joint_names):
        lines.append(f"  <!-- {name}: spin inertia J_w = {spin[i]:.6g} kg·m² -->")
        lines.append(f"  <joint name={quoteattr(name)}>")
        lines.append(f"    <dynamics damping={quoteattr(_number(damping[i]))} friction={quoteattr(_number(coulomb[i]))}/>")
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _axis_gains(robot: Robot, actuator: Actuator):
    """(kS, kV, kA) each (3, N): axis k's gains of wheel i in the effort's unit (module docstring)."""
    n = robot.n_wheels
    jacobian = wheel_jacobian(robot)  # (N, 3)
    _, effective_radius, _ = effective_geometry(robot)
    masses = jnp.stack([robot.mass, robot.mass, robot.inertia])
    forces = force_distribution(robot) * masses  # (N, 3): wheel forces per unit body acceleration
    inertial = effective_radius[:, None] * forces + jnp.broadcast_to(robot.wheel_inertia, (n,))[:, None] * jacobian
    scale = jnp.max(jnp.abs(jacobian))
    sign = jnp.where(jnp.abs(jacobian) > ZERO_COEFFICIENT * scale, jnp.sign(jacobian), 0.0)
    coulomb = jnp.broadcast_to(rolling_resistance(robot, n), (n,))[:, None] * sign
    viscous = jnp.broadcast_to(robot.viscous_friction, (n,))[:, None] * jacobian
    zero = jnp.zeros((3, n), jacobian.dtype)
    base = effort_for_torque(actuator, zero, zero)

    def linear(torque, speed):  # the effort's part that is linear in (torque, wheel speed)
        return effort_for_torque(actuator, torque, speed) - base

    return linear(coulomb.T, zero), linear(viscous.T, jacobian.T), linear(inertial.T, zero)


def _perturbed_actuator(actuator: Actuator, free_names: Sequence[str], delta) -> Actuator:
    """``actuator`` with ``delta`` (P,) added to the motor constants among ``free_names``."""
    from omnijax.identify.parameters import TABLE

    fields = {}
    for k, name in enumerate(free_names):
        match = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", name)
        owner, index = match.group(1), match.group(2)
        if owner not in TABLE or not TABLE[owner].actuator:
            continue
        field = TABLE[owner].actuator
        value = fields.get(field, jnp.asarray(getattr(actuator, field), delta.dtype))
        fields[field] = value + delta[k] if index is None else value.at[int(index)].add(delta[k])
    return dataclasses.replace(actuator, **fields) if fields else actuator


def _perturbed(robot: Robot, free_names: Sequence[str], delta):
    """``robot`` with ``delta`` (P,) added to its free fields (names as the fit's covariance has them)."""
    fields = {}
    for k, name in enumerate(free_names):
        match = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", name)
        field, index = match.group(1), match.group(2)
        if field not in Robot.__dataclass_fields__:
            continue  # the clock offset, the layout's lengths and the motor constants move no robot field
        value = fields.get(field, jnp.asarray(getattr(robot, field), delta.dtype))
        if index is None:
            value = value + delta[k]
        else:
            value = jnp.broadcast_to(value, (robot.n_wheels,)).at[int(index)].add(delta[k])
        fields[field] = value
    leaves = {f: getattr(robot, f) for f in Robot.__dataclass_fields__}
    leaves.update(fields)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(robot), [leaves[f] for f in Robot.__dataclass_fields__])


def feedforward_gains(robot: Robot, actuator: Actuator | None = None, covariance: np.ndarray | None = None,
                      free_names: Sequence[str] = (), joint_names: Sequence[str] | None = None) -> dict:
    """SysId-style feedforward gains per body axis and wheel, with standard errors (module docstring).

    Arguments:
        robot: the fitted robot.
        actuator: the wheels' :class:`omnijax.actuators.Actuator` (None: the effort is the wheel torque).
        covariance: (P, P) the fit's covariance over ``free_names`` (None: no standard errors).
        free_names: (P,) its parameter names.
        joint_names: (N,) the wheels' names for the output (default wheel0, wheel1, ...).

    Returns a JSON-ready dict: the model, the effort's unit, the wheels, and per axis
    {"kS", "kV", "kA"} each {"value": (N,), "standard_error": (N,) or None, "unit"}.
    """
    n = robot.n_wheels
    if actuator is None:
        actuator = make_actuator("torque", n)
    if actuator.n_wheels != n:
        raise InputError(f"actuator: expected one for {n} wheels, got one for {actuator.n_wheels}")
    names = list(joint_names) if joint_names is not None else [f"wheel{i}" for i in range(n)]
    with jax.enable_x64(True):
        gains = [np.asarray(g, float) for g in _axis_gains(robot, actuator)]
        errors = [None, None, None]
        if covariance is not None and len(free_names):
            def stacked(delta):
                return jnp.stack(_axis_gains(_perturbed(robot, free_names, delta),
                                             _perturbed_actuator(actuator, free_names, delta)))

            jacobian = np.asarray(jax.jacfwd(stacked)(jnp.zeros(len(free_names))), float)  # (3, 3, N, P)
            variance = np.einsum("...p,pq,...q->...", jacobian, np.asarray(covariance, float), jacobian)
            errors = list(np.sqrt(np.maximum(variance, 0.0)))
    effort_unit = _EFFORT_UNITS[actuator.kind]
    axes = {}
    for k, axis in enumerate(AXES):
        velocity = _VELOCITY_UNITS[axis]
        accel = velocity.replace("/s", "/s²")
        units = {"kS": effort_unit, "kV": f"{effort_unit} per {velocity}", "kA": f"{effort_unit} per {accel}"}
        axes[axis] = {
            "velocity_unit": velocity,
            **{gain: {"value": gains[g][k].tolist(),
                      "standard_error": None if errors[g] is None else errors[g][k].tolist(),
                      "unit": units[gain]} for g, gain in enumerate(("kS", "kV", "kA"))}}
    return {
        "model": "u_i = kS_i sgn(v) + kV_i v + kA_i a: wheel i's effort for a motion along one body axis "
                 "(velocity v, acceleration a, at the centre of mass, no rotation while translating)",
        "effort": actuator.kind, "effort_unit": effort_unit, "wheels": names, "axes": axes,
        "notes": ["kS_i carries the sign of wheel i's motion for a positive v; a wheel that does not turn for "
                  "an axis has kS_i = 0 there",
                  "the wheel spin inertia J_w in kA includes the motor rotor's, reflected through the gearbox"]}


def write_exports(folder: Path, formats: Sequence[str], result, *, joint_names: Sequence[str] | None,
                  actuator: Actuator | None = None, source: str = "") -> tuple[list[Path], list[str]]:
    """Write the ``formats`` of a :class:`omnijax.identify.FitResult` into ``folder``; (paths, warnings)."""
    robot = result.robot
    names = list(joint_names) if joint_names is not None else [f"wheel{i}" for i in range(robot.n_wheels)]
    covariance = np.asarray(result.covariance, float) if np.size(result.covariance) else None
    free = list(result.free_names)
    written, warnings = [], []
    for name in formats:
        path = Path(folder) / FILE_NAMES[name]
        if name == "ros2_control":
            params = controller_parameters(robot, names, covariance, free)
            text = ros2_control_yaml(params, source=source)
            if params["reversed"]:
                warnings.append(f"--export ros2_control: {params['notes'][-1]}")
        elif name == "urdf":
            errors = {key: getattr(_estimate(result, key), "standard_error", None) for key in ("mass", "inertia")}
            text = urdf_inertial(robot, names, standard_errors=errors, source=source)
        else:
            # the fit's own (its fitted motor constants, and errors complete where the torque scale is open)
            gains = getattr(result, "feedforward", None) or feedforward_gains(robot, actuator, covariance, free, names)
            text = json.dumps(gains, indent=2, ensure_ascii=False) + "\n"
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written, warnings
