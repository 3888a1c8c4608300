"""omnijax.export: ros2_control parameters, the URDF inertial and the feedforward gains.

Checked against what the consuming software computes (the ros2_controllers odometry written
out here in numpy from its documented formulas), against the core models' inverse dynamics, and
the gains' standard errors against finite differences.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ElementTree

import jax
import numpy as np
import pytest

from omnijax import export
from omnijax.actuators import effort_for_torque, make_actuator
from omnijax.dynamics import wheel_torques_body
from omnijax.errors import InputError
from omnijax.kinematics import wheel_speeds
from omnijax.robot import STANDARD_GRAVITY, mecanum, omni

# Exact kinematics in float64: the controllers' formulas against ours agree to rounding.
KINEMATIC_TOLERANCE = 1e-12
# A friction width of 1e-9 rad/s makes tanh(ω/ε) the sign to 1e-300 at the speeds used here
# (|ω| > 1 rad/s), so the smooth model equals the gains' exact-sign form.
SHARP_WIDTH = 1e-9
GAIN_TOLERANCE = 1e-10
# Central differences with step 1e-6 of O(1) parameters: truncation ~1e-12, rounding ~1e-10.
DIFFERENCE_TOLERANCE = 1e-6
TWISTS = np.array([[0.3, -0.2, 0.5], [-1.0, 0.4, -0.1], [0.0, 0.0, 1.0]])


def _ros_mecanum_odometry(params, speeds_by_name):
    """The body twist of mecanum_drive_controller's odometry (its update(), centre frame = base frame)."""
    kin = params["parameters"]
    name = {c: kin[f"{c}_wheel_command_joint_name"] for c in ("front_left", "front_right", "rear_left", "rear_right")}
    fl, fr, rl, rr = (speeds_by_name[name[c]] for c in ("front_left", "front_right", "rear_left", "rear_right"))
    r = kin["kinematics.wheels_radius"]
    lxy = kin["kinematics.sum_of_robot_center_projection_on_X_Y_axis"]
    return np.array([0.25 * r * (fl + rl + rr + fr), 0.25 * r * (-fl + rl - rr + fr),
                     0.25 * r / lxy * (-fl - rl + rr + fr)])


def _ros_omni_odometry(params, speeds_by_name):
    """The body twist of omni_wheel_drive_controller's odometry (compute_robot_velocity: least squares)."""
    kin = params["parameters"]
    n = len(kin["wheel_names"])
    theta = kin["wheel_offset"] + 2 * np.pi * np.arange(n) / n
    a = np.stack([np.sin(theta), -np.cos(theta), -kin["robot_radius"] * np.ones(n)], axis=1)
    omega = np.array([speeds_by_name[w] for w in kin["wheel_names"]])
    return np.linalg.lstsq(a, omega * kin["wheel_radius"], rcond=None)[0]


def _speeds_by_name(robot, names, twist):
    return dict(zip(names, np.asarray(wheel_speeds(robot, np.asarray(twist)), float)))


def test_mecanum_parameters_reproduce_the_fitted_kinematics():
    robot = mecanum(0.2, 0.15, 0.05, 9.0)
    names = ["fl", "fr", "rl", "rr"]
    params = export.controller_parameters(robot, names)
    assert params["controller"] == "mecanum_drive_controller"
    assert params["reversed"] == [] and params["max_relative_mismatch"] < KINEMATIC_TOLERANCE
    assert params["parameters"]["kinematics.sum_of_robot_center_projection_on_X_Y_axis"] == pytest.approx(0.35)
    for twist in TWISTS:
        back = _ros_mecanum_odometry(params, _speeds_by_name(robot, names, twist))
        np.testing.assert_allclose(back, twist, atol=KINEMATIC_TOLERANCE)
    text = export.ros2_control_yaml(params)
    assert text.splitlines()[-1].strip().startswith("theta:") and "wheels_radius: 0.05\n" in text


def test_mecanum_radii_spread_is_measured_and_the_mean_radius_has_its_error():
    robot = mecanum(0.2, 0.15, np.array([0.05, 0.0502, 0.0499, 0.0503]), 9.0)
    names = ["fl", "fr", "rl", "rr"]
    covariance = np.diag([1e-4, 4e-12, 1e-12, 9e-12, 4e-12])
    params = export.controller_parameters(robot, names, covariance,
                                          ["mass"] + [f"wheel_radius[{i}]" for i in range(4)])
    assert params["parameters"]["kinematics.wheels_radius"] == pytest.approx(0.0501)
    # the wheel whose radius is furthest from the mean (0.0499 against 0.0501) sets the mismatch
    assert params["max_relative_mismatch"] == pytest.approx(abs(0.0499 / 0.0501 - 1), rel=1e-9)
    assert params["wheel_radius_standard_error"] == pytest.approx(math.sqrt(18e-12) / 4, rel=1e-12)


def test_omni_parameters_name_reversed_joints_and_reproduce_a_matching_layout():
    names = ["w0", "w1", "w2"]
    ours = omni(3, 0.05, 0.2, 10.0, angle_offset=0.3)
    params = export.controller_parameters(ours, names)
    assert params["controller"] == "omni_wheel_drive_controller"
    # omnijax's omni builder rolls its wheels anticlockwise for a positive speed; the controller clockwise
    assert sorted(params["reversed"]) == names and params["max_relative_mismatch"] < KINEMATIC_TOLERANCE
    # the same robot with every wheel's rolling direction turned round is the controller's own
    flipped = ours.replace(wheel_angle=np.asarray(ours.wheel_angle) + np.pi)
    params = export.controller_parameters(flipped, names)
    assert params["reversed"] == [] and params["max_relative_mismatch"] < KINEMATIC_TOLERANCE
    assert params["parameters"]["wheel_offset"] == pytest.approx(0.3)
    assert params["parameters"]["robot_radius"] == pytest.approx(0.2)
    for twist in TWISTS:
        back = _ros_omni_odometry(params, _speeds_by_name(flipped, names, twist))
        np.testing.assert_allclose(back, twist, atol=KINEMATIC_TOLERANCE)


def test_layouts_no_controller_models_are_refused_before_a_fit():
    skewed = mecanum(0.2, 0.15, 0.05, 9.0)
    skewed = skewed.replace(roller_angle=np.array([0.5, -0.5, -0.5, 0.5]))
    with pytest.raises(InputError, match="--export ros2_control.*roller angles"):
        export.check_exportable(skewed, ("ros2_control",))
    uneven = omni(3, 0.05, 0.2, 10.0)
    position = np.asarray(uneven.wheel_position).copy()
    position[0] *= 1.1
    with pytest.raises(InputError, match="evenly spaced on one circle"):
        export.check_exportable(uneven.replace(wheel_position=position), ("ros2_control",))
    export.check_exportable(skewed, ("urdf", "sysid"))  # only the controller needs an ideal layout


def test_parse_formats():
    assert export.parse_formats(["urdf,sysid", "urdf", " ros2_control "]) == ("urdf", "sysid", "ros2_control")
    assert export.parse_formats(None) == ()
    with pytest.raises(InputError, match="--export: expected one of ros2_control, urdf, sysid.*'yaml'"):
        export.parse_formats(["yaml"])


@pytest.fixture(scope="module")
def robot_and_motor():
    robot = mecanum(0.2, 0.15, np.array([0.05, 0.051, 0.049, 0.05]), 9.0, inertia=0.3,
                    rolling_friction=np.array([0.001, 0.002, 0.0015, 0.001]), wheel_inertia=2e-4,
                    viscous_friction=0.003)
    motor = make_actuator("voltage", 4, torque_constant=0.02, gear_ratio=19.2, efficiency=0.8, resistance=1.1,
                          back_emf=0.021, direction=[1, -1, 1, 1], offset=0.05)
    return robot, motor


def test_gains_reproduce_the_inverse_dynamics_through_the_motor(robot_and_motor):
    robot, motor = robot_and_motor
    gains = export.feedforward_gains(robot, motor)
    assert gains["effort_unit"] == "V" and gains["axes"]["yaw"]["kA"]["unit"] == "V per rad/s²"
    sharp = robot.replace(friction_width=SHARP_WIDTH)
    for k, axis in enumerate(export.formats.AXES):
        g = {name: np.array(gains["axes"][axis][name]["value"]) for name in ("kS", "kV", "kA")}
        for v, a in ((0.7, 1.3), (-0.4, 0.25), (1.1, -2.0)):
            unit = np.eye(3)[k]
            torque = wheel_torques_body(sharp, v * unit, a * unit)
            expected = effort_for_torque(motor, torque, wheel_speeds(robot, v * unit)) - motor.offset
            np.testing.assert_allclose(g["kS"] * np.sign(v) + g["kV"] * v + g["kA"] * a, expected,
                                       rtol=GAIN_TOLERANCE, atol=GAIN_TOLERANCE)


def test_voltage_kv_is_back_emf_and_viscous_friction(robot_and_motor):
    robot, motor = robot_and_motor
    gains = export.feedforward_gains(robot, motor)
    from omnijax.kinematics import wheel_jacobian

    jacobian = np.asarray(wheel_jacobian(robot))
    s, gear, kt, eff, res, ke = (np.asarray(getattr(motor, f)) for f in
                                 ("direction", "gear_ratio", "torque_constant", "efficiency", "resistance", "back_emf"))
    per_speed = s * (res * 0.003 / (eff * gear * kt) + ke * gear)  # V per rad/s of wheel speed
    for k, axis in enumerate(export.formats.AXES):
        np.testing.assert_allclose(gains["axes"][axis]["kV"]["value"], per_speed * jacobian[:, k], rtol=1e-12)


def test_gain_errors_by_the_delta_method(robot_and_motor):
    robot, motor = robot_and_motor
    free = ["mass", "inertia", "wheel_radius[1]", "rolling_friction[2]", "wheel_inertia", "time_offset"]
    rng = np.random.default_rng(0)
    root = rng.normal(size=(6, 6)) * np.array([0.01, 0.001, 1e-5, 1e-5, 1e-6, 1e-3])
    covariance = root.T @ root
    gains = export.feedforward_gains(robot, motor, covariance, free)

    def flat(delta):
        values = {"mass": robot.mass + delta[0], "inertia": robot.inertia + delta[1],
                  "wheel_radius": np.asarray(robot.wheel_radius) + np.eye(4)[1] * delta[2],
                  "rolling_friction": np.asarray(robot.rolling_friction) + np.eye(4)[2] * delta[3],
                  "wheel_inertia": np.asarray(robot.wheel_inertia) + delta[4]}
        g = export.feedforward_gains(robot.replace(**values), motor)
        return np.array([[g["axes"][a][n]["value"] for a in export.formats.AXES] for n in ("kS", "kV", "kA")])

    step = 1e-6
    with jax.enable_x64(True):
        columns = [(flat(step * e) - flat(-step * e)) / (2 * step) for e in np.eye(6)]
    jacobian = np.stack(columns, axis=-1)
    expected = np.sqrt(np.einsum("...p,pq,...q->...", jacobian, covariance, jacobian))
    for g, name in enumerate(("kS", "kV", "kA")):
        for k, axis in enumerate(export.formats.AXES):
            np.testing.assert_allclose(gains["axes"][axis][name]["standard_error"], expected[g, k],
                                       rtol=DIFFERENCE_TOLERANCE, atol=1e-14)


def test_torque_ks_error_is_the_mass_error_times_g_eta_over_n():
    robot = omni(3, 0.05, 0.2, 10.0, rolling_friction=0.002)
    gains = export.feedforward_gains(robot, None, np.array([[0.04]]), ["mass"])
    ks = np.array(gains["axes"]["yaw"]["kS"]["value"])
    np.testing.assert_allclose(ks, 10.0 * STANDARD_GRAVITY * 0.002 / 3, rtol=1e-12)
    np.testing.assert_allclose(gains["axes"]["yaw"]["kS"]["standard_error"], 0.2 * STANDARD_GRAVITY * 0.002 / 3,
                               rtol=1e-12)
    json.dumps(gains)  # JSON-ready


def test_urdf_fragment_parses_and_holds_the_estimates_exactly():
    robot = omni(3, 0.05, 0.2, 11.99, inertia=0.2143, rolling_friction=0.002, wheel_inertia=2e-4,
                 viscous_friction=0.001)
    text = export.urdf_inertial(robot, ["a", "b", "c"], standard_errors={"mass": 0.004})
    root = ElementTree.fromstring(text.split("?>", 1)[1])
    inertial = root.find("link/inertial")
    assert float(inertial.find("mass").get("value")) == 11.99
    inertia = inertial.find("inertia")
    assert float(inertia.get("izz")) == 0.2143
    assert float(inertia.get("ixx")) + float(inertia.get("iyy")) >= float(inertia.get("izz"))
    joints = root.findall("joint")
    assert [j.get("name") for j in joints] == ["a", "b", "c"]
    for joint in joints:
        dynamics = joint.find("dynamics")
        assert float(dynamics.get("damping")) == 0.001
        assert float(dynamics.get("friction")) == pytest.approx(11.99 * STANDARD_GRAVITY * 0.002 / 3, rel=1e-15)
    assert "standard error 0.004 kg" in text
