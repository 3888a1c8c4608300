"""Robot pytree, builders and validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import omnijax as oj


def eight_keyword_robot(**overrides):
    fields = dict(
        wheel_position=np.array([[0.2, 0.0], [-0.1, 0.17], [-0.1, -0.17]]),
        wheel_angle=np.array([0.0, 2.0, 4.0]),
        wheel_radius=np.full(3, 0.05),
        roller_angle=np.zeros(3),
        mass=np.array(10.0),
        inertia=np.array(0.3),
        rolling_friction=np.array(0.001),
        wheel_inertia=np.full(3, 1e-4),
    )
    fields.update(overrides)
    return oj.Robot(**fields)


def test_eight_keyword_construction_takes_defaults_for_the_rest():
    robot = eight_keyword_robot()
    assert robot.n_wheels == 3
    assert float(robot.viscous_friction) == 0.0
    assert float(robot.friction_width) > 0


def test_omni_builder_tangential_layout_and_eq_2_2_inertia():
    robot = oj.omni(4, 0.05, 0.25, 12.0, angle_offset=0.1)
    theta = 0.1 + np.arange(4) * np.pi / 2
    np.testing.assert_allclose(robot.wheel_position, 0.25 * np.stack([np.cos(theta), np.sin(theta)], -1))
    np.testing.assert_allclose(robot.wheel_angle, theta)
    np.testing.assert_allclose(robot.inertia, 0.5 * 12.0 * 0.25**2)
    # the lever of a tangential wheel is its distance R (the seed's R_i)
    np.testing.assert_allclose(oj.wrench_matrix(robot)[2], np.full(4, 0.25), rtol=1e-12)


def test_from_seed_matches_omni_for_the_symmetric_layout():
    alpha = 2 * np.pi * np.arange(3) / 3
    a, b = oj.from_seed(alpha, 0.2, 0.05, 10.0), oj.omni(3, 0.05, 0.2, 10.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, atol=1e-15)


def test_per_wheel_friction_and_radius_are_kept():
    robot = oj.omni(3, [0.05, 0.051, 0.049], 0.2, 10.0, rolling_friction=[1e-3, 2e-3, 3e-3])
    assert robot.rolling_friction.shape == (3,)
    np.testing.assert_allclose(robot.wheel_radius, [0.05, 0.051, 0.049])


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(wheel_position=np.zeros((2, 2)), wheel_angle=np.zeros(2), wheel_radius=np.ones(2),
              roller_angle=np.zeros(2), wheel_inertia=np.zeros(2)), "at least 3 wheels"),
        (dict(wheel_radius=np.ones(4)), "wheel_radius: expected shape"),
        (dict(wheel_position=np.zeros((3, 3))), "wheel_position: expected shape"),
        (dict(rolling_friction=np.ones(2)), "rolling_friction"),
        (dict(mass=np.array(-1.0)), "mass: expected finite values > 0"),
        (dict(wheel_radius=np.array([0.05, 0.0, 0.05])), "wheel_radius"),
        (dict(roller_angle=np.full(3, np.pi / 2)), "roller_angle"),
        # every wheel rolling along the same line: no torque about the centre, rank 2
        (dict(wheel_position=np.array([[0.0, 0.0], [0.0, 0.1], [0.0, -0.1]]),
              wheel_angle=np.full(3, -np.pi / 2)), "rank 2 < 3"),
    ],
)
def test_invalid_robots_raise_value_errors_naming_the_problem(overrides, message):
    with pytest.raises(ValueError, match=message):
        eight_keyword_robot(**overrides)


@pytest.mark.parametrize("call, message", [
    (lambda: oj.omni(2, 0.05, 0.2, 1.0), "n_wheels"),
    (lambda: oj.omni(3, 0.05, -0.2, 1.0), "wheel_distance"),
    (lambda: oj.mecanum(0.2, 0.0, 0.05, 1.0), "half_width"),
    (lambda: oj.from_seed([0.0, 1.0], 0.2, 0.05, 1.0), "alpha"),
])
def test_builders_validate_their_arguments(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_stacking_robots_makes_a_validated_batch():
    robots = [oj.omni(3, 0.05 + 0.01 * k, 0.2, 10.0) for k in range(4)]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *robots)
    assert stacked.wheel_position.shape == (4, 3, 2)
    first = jax.tree.map(lambda leaf: leaf[0], stacked)
    np.testing.assert_allclose(first.wheel_radius, robots[0].wheel_radius)
    leaves, treedef = jax.tree.flatten(stacked)
    leaves[0] = leaves[0].at[3].set(0.0)  # robot 3: every wheel at the centre, no torque lever
    bad = jax.tree.unflatten(treedef, leaves)
    with pytest.raises(ValueError, match=r"rank .* \(robot \(3,\) of the batch\)"):
        oj.robot.validate(bad)


def test_validation_stays_out_of_the_way_of_transformations():
    robot = oj.omni(3, 0.05, 0.2, 10.0)
    twist = jnp.array([0.1, 0.2, 0.3])
    # in_axes prefixes put ints and None into the Robot's fields
    in_axes = oj.Robot(*([None] * 11))
    assert jax.vmap(oj.wheel_speeds, in_axes=(in_axes, 0))(robot, twist[None]).shape == (1, 3)
    grad = jax.grad(lambda r: jnp.sum(oj.wheel_speeds(r, twist)))(robot)
    assert isinstance(grad, oj.Robot) and float(grad.mass) == 0.0  # a cotangent, not a robot
    zeros = jax.tree.map(jnp.zeros_like, robot)  # as an optimiser state holds it
    assert float(zeros.wheel_radius.sum()) == 0.0
    assert jax.jit(lambda r: r.replace(mass=r.mass * 2))(robot).mass == 20.0
    flat = jax.tree_util.tree_flatten_with_path(robot)[0]
    assert [jax.tree_util.keystr(path) for path, _ in flat][:2] == [".wheel_position", ".wheel_angle"]


def test_builder_dtype():
    assert oj.omni(3, 0.05, 0.2, 10.0, dtype=jnp.float32).mass.dtype == jnp.float32
    assert oj.omni(3, 0.05, 0.2, 10.0, dtype=jnp.float64).mass.dtype == jnp.float64


def test_public_api_is_complete_and_lazy():
    import subprocess
    import sys

    for name in oj.__all__:
        assert getattr(oj, name) is not None, name
    code = "import sys, omnijax, omnijax.logs; print('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"
