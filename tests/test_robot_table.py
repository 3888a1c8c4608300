"""omnijax.robot_table: one robot table for fit, simulation and sweep specs.

Every robot is checked against the builder of omnijax.robot called directly (or a Robot
constructed field by field), and every error against its literal text.
"""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import synthetic
from omnijax.errors import SpecError
from omnijax.robot import Robot, from_seed, mecanum, omni
from omnijax.robot_table import (
    DEPRECATED, LAYOUT_KEYS, LAYOUTS, REQUIRED, ROBOT_KEYS, parse_table, robot_from_table, wheel_count,
)
from omnijax.sweep.spec import load_spec as load_sweep_spec

QUARTER = math.pi / 4


def assert_same_robot(got: Robot, expected: Robot):
    for field in dataclasses.fields(Robot):
        a, b = np.asarray(getattr(got, field.name)), np.asarray(getattr(expected, field.name))
        assert a.dtype == b.dtype, field.name
        np.testing.assert_array_equal(a, b, err_msg=field.name)


def build(table, **kw):
    return robot_from_table(table, prefix="robot.", dtype=jnp.float64, **kw)


def test_the_key_sets():
    assert LAYOUTS == ("omni", "mecanum", "custom", "seed")
    assert DEPRECATED == {"builder": "layout", "wheels": "n_wheels"}
    assert ROBOT_KEYS == {
        "layout", "n_wheels", "wheel_distance", "angle_offset", "half_length", "half_width", "wheel_position",
        "wheel_angle", "alpha", "roller_angle", "wheel_radius", "mass", "inertia", "rolling_friction",
        "wheel_inertia", "viscous_friction", "friction_width", "wheel_direction", "gravity",
    }
    assert REQUIRED <= ROBOT_KEYS and all(set(keys) <= ROBOT_KEYS for keys in LAYOUT_KEYS.values())


def test_omni_is_the_omni_builder():
    table = {"layout": "omni", "n_wheels": 4, "wheel_distance": 0.25, "angle_offset": 0.3,
             "wheel_radius": [0.06, 0.0603, 0.0598, 0.0601], "mass": 15, "inertia": 0.42,
             "rolling_friction": 1.5e-3, "wheel_inertia": 3e-4, "viscous_friction": [0.01, 0.0, 0.02, 0.0],
             "friction_width": 0.04}
    expected = omni(4, [0.06, 0.0603, 0.0598, 0.0601], 0.25, 15.0, angle_offset=0.3, inertia=0.42,
                    rolling_friction=1.5e-3, wheel_inertia=3e-4, viscous_friction=[0.01, 0.0, 0.02, 0.0],
                    friction_width=0.04, dtype=jnp.float64)
    assert_same_robot(build(table), expected)
    # Without optional keys: the builder's defaults (no friction, J = ½ M R²).
    assert_same_robot(build({"n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0}),
                      omni(3, 0.05, 0.2, 10.0, dtype=jnp.float64))


def test_omni_with_skewed_rollers():
    robot = build({"n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0, "roller_angle": 0.3})
    expected = omni(3, 0.05, 0.2, 10.0, dtype=jnp.float64)
    assert_same_robot(robot, expected.replace(roller_angle=jnp.full(3, 0.3)))
    per_wheel = build({"n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0,
                       "roller_angle": [0.1, -0.2, 0.3]})
    assert_same_robot(per_wheel, expected.replace(roller_angle=jnp.array([0.1, -0.2, 0.3])))


def test_mecanum_is_the_mecanum_builder():
    table = {"layout": "mecanum", "half_length": 0.2, "half_width": 0.15, "wheel_radius": 0.05, "mass": 10.0,
             "rolling_friction": 2e-3, "wheel_inertia": [2.5e-4, 2.4e-4, 2.6e-4, 2.5e-4]}
    expected = mecanum(0.2, 0.15, 0.05, 10.0, rolling_friction=2e-3, wheel_inertia=[2.5e-4, 2.4e-4, 2.6e-4, 2.5e-4],
                       dtype=jnp.float64)
    assert_same_robot(build(table), expected)
    np.testing.assert_allclose(np.asarray(expected.roller_angle), [-QUARTER, QUARTER, QUARTER, -QUARTER])
    # One roller angle keeps the X pattern's signs.
    assert_same_robot(build(dict(table, roller_angle=0.5)),
                      expected.replace(roller_angle=jnp.array([-0.5, 0.5, 0.5, -0.5])))


def test_seed_is_from_seed():
    alpha = [0.0, 2.0, 4.2]
    table = {"layout": "seed", "alpha": alpha, "wheel_distance": [0.2, 0.21, 0.19], "wheel_radius": 0.05,
             "mass": 8.0, "inertia": 0.2}
    assert_same_robot(build(table), from_seed(alpha, [0.2, 0.21, 0.19], 0.05, 8.0, inertia=0.2, dtype=jnp.float64))


def test_custom_is_the_robot_field_by_field():
    position = [[0.2, 0.1], [-0.2, 0.1], [0.0, -0.25]]
    angle = [0.3, 2.5, -1.6]
    table = {"layout": "custom", "wheel_position": position, "wheel_angle": angle, "roller_angle": [0.0, 0.2, -0.1],
             "wheel_radius": 0.05, "mass": 9.0, "rolling_friction": [0.001, 0.002, 0.001], "wheel_inertia": 1e-4}
    expected = Robot(
        wheel_position=np.array(position), wheel_angle=np.array(angle), wheel_radius=np.full(3, 0.05),
        roller_angle=np.array([0.0, 0.2, -0.1]), mass=np.float64(9.0),
        inertia=np.float64(0.5 * 9.0 * 0.25**2),  # ½ M R² with R the farthest wheel (eq 2.2)
        rolling_friction=np.array([0.001, 0.002, 0.001]), wheel_inertia=np.full(3, 1e-4),
        viscous_friction=np.float64(0.0), friction_width=np.float64(0.05),
    )
    assert_same_robot(build(table), expected)


def test_parse_table_fills_the_callers_defaults_for_its_layout_only():
    defaults = {"n_wheels": 3, "wheel_distance": 0.2, "half_length": 0.2, "half_width": 0.15, "wheel_radius": 0.05,
                "mass": 12.0}
    checked = parse_table({"layout": "mecanum", "mass": 10}, prefix="robot.", defaults=defaults)
    assert checked == {"layout": "mecanum", "half_length": 0.2, "half_width": 0.15, "wheel_radius": 0.05, "mass": 10.0}
    assert wheel_count(checked) == 4
    assert parse_table(checked, prefix="robot.", defaults=defaults) == checked
    with pytest.raises(SpecError) as info:
        parse_table({"layout": "mecanum", "mass": 10}, prefix="robot.")
    assert str(info.value) == "robot.half_length: expected a value (required for layout 'mecanum'), got None"


@pytest.mark.parametrize(
    "change, message",
    [
        ({"masss": 3.0}, "robot.masss: unknown key (expected one of angle_offset, friction_width, gravity, inertia, "
                         "layout, mass, n_wheels, roller_angle, rolling_friction, viscous_friction, wheel_direction, "
                         "wheel_distance, wheel_inertia, wheel_radius)"),
        ({"alpha": [0.0, 2.0, 4.0]}, "robot.alpha: unknown key for layout 'omni' (expected one of angle_offset, "
                                     "friction_width, gravity, inertia, layout, mass, n_wheels, roller_angle, "
                                     "rolling_friction, viscous_friction, wheel_direction, wheel_distance, "
                                     "wheel_inertia, wheel_radius)"),
        ({"layout": "tank"}, "robot.layout: expected one of 'omni', 'mecanum', 'custom', 'seed', got 'tank'"),
        ({"mass": -1.0}, "robot.mass: expected a number > 0, got -1.0"),
        ({"mass": "heavy"}, "robot.mass: expected a number > 0, got 'heavy'"),
        ({"n_wheels": 2}, "robot.n_wheels: expected an integer >= 3, got 2"),
        ({"n_wheels": 3.0}, "robot.n_wheels: expected an integer >= 3, got 3.0"),
        ({"wheel_distance": [0.2, 0.2, 0.2]}, "robot.wheel_distance: expected a number > 0, got [0.2, 0.2, 0.2]"),
        ({"rolling_friction": [0.0, -1e-3, 0.0]}, "robot.rolling_friction[1]: expected a number >= 0, got -0.001"),
        ({"roller_angle": 1.6}, "robot.roller_angle: expected an angle in rad with |δ| < π/2, got 1.6"),
        ({"friction_width": math.inf}, "robot.friction_width: expected a number > 0, got inf"),
        ({"wheel_radius": [0.05, 0.05]}, "robot.wheel_radius: expected one value or 3 (one per wheel), got 2"),
        ({"wheel_inertia": [0.0] * 4}, "robot.wheel_inertia: expected one value or 3 (one per wheel), got 4"),
        ({"mass": None}, "robot.mass: expected a value (required for layout 'omni'), got None"),
        ({"wheels": 3}, "robot.wheels: expected n_wheels or its deprecated name wheels, not both, got wheels = 3 "
                        "and n_wheels = 3"),
    ],
)
def test_errors_name_the_key_the_expected_and_the_actual(change, message):
    table = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0, **change}
    table = {key: value for key, value in table.items() if value is not None}
    with pytest.raises(SpecError) as info:
        build(table, notes=[])
    assert str(info.value) == message


@pytest.mark.parametrize(
    "table, message",
    [
        ({"layout": "seed", "alpha": [0.0, 2.0], "wheel_distance": 0.2},
         "robot.alpha: expected a list of >= 3 angles in rad (one per wheel), got [0.0, 2.0]"),
        ({"layout": "custom", "wheel_angle": [0.0, 2.0, 4.0], "wheel_position": [[0.1, 0.0], [0.0, 0.1]]},
         "robot.wheel_position: expected 3 [x, y] pairs (one per wheel), got 2"),
        ({"layout": "custom", "wheel_angle": [0.0, 2.0, 4.0], "wheel_position": [0.1, 0.0, 0.2]},
         "robot.wheel_position: expected a list of 3 [x, y] pairs in m (one per wheel), got [0.1, 0.0, 0.2]"),
        ({"layout": "mecanum", "half_length": 0.2, "half_width": 0.15, "roller_angle": [0.5, 0.5]},
         "robot.roller_angle: expected one value or 4 (one per wheel), got 2"),
    ],
)
def test_layout_specific_errors(table, message):
    with pytest.raises(SpecError) as info:
        build({"wheel_radius": 0.05, "mass": 10.0, **table})
    assert str(info.value) == message


def test_a_rank_deficient_layout_is_a_spec_error_on_layout():
    # Three wheels at the same angle roll along one direction: the wrench matrix has rank 1.
    table = {"layout": "seed", "alpha": [0.0, 0.0, 0.0], "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 3.0}
    with pytest.raises(SpecError) as info:
        build(table)
    message = str(info.value)
    assert message.startswith("robot.layout: Robot: the wheel layout's wrench matrix has rank 1 < 3"), message
    assert message.endswith("(robot {'layout': 'seed', 'wheel_distance': 0.2, 'alpha': [0.0, 0.0, 0.0], "
                            "'wheel_radius': 0.05, 'mass': 3.0})"), message


def test_deprecated_keys_give_a_note_and_the_same_robot():
    new = {"layout": "omni", "n_wheels": 4, "wheel_distance": 0.25, "wheel_radius": 0.06, "mass": 15.0}
    old = {"builder": "omni", "wheels": 4, "wheel_distance": 0.25, "wheel_radius": 0.06, "mass": 15.0}
    notes = []
    robot = build(old, notes=notes)
    assert notes == ['robot.builder is deprecated: write layout = "omni"',
                     "robot.wheels is deprecated: write n_wheels = 4"]
    assert_same_robot(robot, build(new, notes=notes))
    assert len(notes) == 2  # the new keys give none
    assert parse_table(old, prefix="robot.", notes=[]) == parse_table(new, prefix="robot.")
    with pytest.warns(FutureWarning, match="robot.wheels is deprecated: write n_wheels = 4"):
        build({"wheels": 4, "wheel_distance": 0.25, "wheel_radius": 0.06, "mass": 15.0})


def test_both_the_old_and_the_new_key_is_an_error():
    with pytest.raises(SpecError) as info:
        build({"builder": "omni", "layout": "mecanum", "wheel_radius": 0.05, "mass": 10.0})
    assert str(info.value) == ("robot.builder: expected layout or its deprecated name builder, not both, "
                               "got builder = \"omni\" and layout = \"mecanum\"")


def test_extra_keys_pass_through_unchecked():
    table = {"n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0, "joint_names": ["a", "b", "c"]}
    with pytest.raises(SpecError, match="robot.joint_names: unknown key"):
        parse_table(table, prefix="robot.")
    assert parse_table(table, prefix="robot.", extra_keys=("joint_names",))["joint_names"] == ["a", "b", "c"]


# The same mistake in the three spec kinds: (robot table, sweep [robots] table, message after the prefix)
SAME_MISTAKES = [
    ({"mass": -1.0}, {"mass": -1.0}, "mass: expected a number > 0, got -1.0"),
    ({"wheel_radius": [0.05, 0.05]}, {"wheel_radius": [[0.05, 0.05]]},
     "wheel_radius: expected one value or 3 (one per wheel), got 2"),
    ({"masss": 3.0}, {"masss": 3.0}, "masss: unknown key (expected one of angle_offset, friction_width, gravity, "
     "inertia, layout, mass, n_wheels, roller_angle, rolling_friction, viscous_friction, wheel_direction, wheel_distance, "
     "wheel_inertia, wheel_radius)"),
    ({"half_width": 0.15}, {"half_width": 0.15}, "half_width: unknown key for layout 'omni' (expected one of "
     "angle_offset, friction_width, gravity, inertia, layout, mass, n_wheels, roller_angle, rolling_friction, "
     "viscous_friction, wheel_direction, wheel_distance, wheel_inertia, wheel_radius)"),
    ({"n_wheels": 2}, {"n_wheels": [2, 3]}, "n_wheels: expected an integer >= 3, got 2"),
    ({"layout": "tank"}, {"layout": "tank"}, "layout: expected one of 'omni', 'mecanum', 'custom', 'seed', got 'tank'"),
]


@pytest.mark.parametrize("robot, robots, message", SAME_MISTAKES)
def test_the_three_spec_kinds_give_the_same_error_text(robot, robots, message):
    from omnijax.identify.spec import load_spec as load_fit_spec

    base = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0}
    with pytest.raises(SpecError) as fit_error:
        load_fit_spec({"robot": {**base, **robot}})
    assert str(fit_error.value) == f"fit spec <dict>: [robot] {message}"
    with pytest.raises(SpecError) as simulation_error:
        synthetic.parse_spec({"robot": {**base, **robot}})
    # The simulation also takes joint_names: the one key a simulation adds to the robot table.
    assert str(simulation_error.value) == f"robot.{message}".replace("inertia, layout,", "inertia, joint_names, layout,")
    with pytest.raises(SpecError) as sweep_error:
        load_sweep_spec({"robots": {**base, **robots}})
    # The sweep also takes mass_per_wheel (a mass tied to the wheel count).
    assert str(sweep_error.value) == f"sweep spec <dict>: robots.{message}".replace("mass, n_wheels,",
                                                                                     "mass, mass_per_wheel, n_wheels,")


def test_wheel_direction_reverses_a_wheels_speed_and_torque_only():
    from omnijax.dynamics import wheel_torques_body
    from omnijax.kinematics import wheel_jacobian

    table = {"layout": "mecanum", "half_length": 0.2, "half_width": 0.15, "wheel_radius": 0.05, "mass": 9.0,
             "rolling_friction": 0.002, "wheel_inertia": 2e-4}
    plain = robot_from_table(table, prefix="robot.")
    flipped = robot_from_table(dict(table, wheel_direction=[1, -1, 1, 1]), prefix="robot.")
    sign = np.array([1.0, -1.0, 1.0, 1.0])
    # exact up to sin/cos of α + π: a few ulp
    np.testing.assert_allclose(np.asarray(wheel_jacobian(flipped)), sign[:, None] * np.asarray(wheel_jacobian(plain)),
                               rtol=1e-12, atol=1e-12)
    twist, rate = np.array([0.4, -0.3, 0.8]), np.array([1.0, 0.5, -2.0])
    np.testing.assert_allclose(np.asarray(wheel_torques_body(flipped, twist, rate)),
                               sign * np.asarray(wheel_torques_body(plain, twist, rate)), rtol=1e-6, atol=1e-9)
    with pytest.raises(SpecError, match=r"robot\.wheel_direction\[2\]: expected \+1 or -1, got 0"):
        robot_from_table(dict(table, wheel_direction=[1, 1, 0, 1]), prefix="robot.")


def test_gravity_sets_the_wheels_normal_force():
    from omnijax.dynamics import rolling_resistance
    from omnijax.robot import STANDARD_GRAVITY

    table = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 12.0,
             "rolling_friction": 1e-3}
    earth = robot_from_table(table, prefix="robot.", dtype=jnp.float64)
    moon = robot_from_table({**table, "gravity": 1.62}, prefix="robot.", dtype=jnp.float64)
    assert float(earth.gravity) == STANDARD_GRAVITY
    np.testing.assert_allclose(rolling_resistance(moon, 3), 12.0 * 1.62 * 1e-3 / 3, rtol=1e-15)
    np.testing.assert_allclose(rolling_resistance(earth, 3), 12.0 * STANDARD_GRAVITY * 1e-3 / 3, rtol=1e-15)
    with pytest.raises(SpecError, match=r"robot.gravity: expected a number > 0, got -9.8"):
        robot_from_table({**table, "gravity": -9.8}, prefix="robot.")
