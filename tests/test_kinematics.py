"""Kinematics against the seed's equations, the textbook mecanum formula and identities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import omnijax as oj
from tests import reference

EXACT = 1e-12  # float64 round-off of a handful of operations on O(1)-O(100) numbers


def random_robot(n, rng, roller=False):
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radius = rng.uniform(0.1, 0.3, n)
    position = radius[:, None] * np.stack([np.cos(angles), np.sin(angles)], -1)
    return oj.Robot(
        wheel_position=position + rng.normal(0, 0.02, (n, 2)),
        wheel_angle=angles + rng.normal(0, 0.3, n),
        wheel_radius=rng.uniform(0.03, 0.08, n),
        roller_angle=rng.uniform(-0.8, 0.8, n) if roller else np.zeros(n),
        mass=np.array(rng.uniform(5, 20)),
        inertia=np.array(rng.uniform(0.1, 1.0)),
        rolling_friction=np.array(rng.uniform(0, 0.01)),
        wheel_inertia=rng.uniform(0, 1e-3, n),
    )


def test_seed_eq_1_7_with_concrete_numbers():
    # Three wheels, α = (0°, 120°, 240°), R = 0.2 m, r = 0.05 m, at φ = 30°, q̇ = (1, 2, 0.5):
    # ω_1 = (−sin 30° · 1 + cos 30° · 2 + 0.2 · 0.5) / 0.05 = (−0.5 + 1.7320508 + 0.1) / 0.05
    robot = oj.from_seed(np.deg2rad([0.0, 120.0, 240.0]), 0.2, 0.05, 10.0)
    pose = jnp.array([3.0, -1.0, np.deg2rad(30.0)])
    rate = jnp.array([1.0, 2.0, 0.5])
    expected = [
        (-np.sin(np.deg2rad(30 + a)) * 1.0 + np.cos(np.deg2rad(30 + a)) * 2.0 + 0.2 * 0.5) / 0.05
        for a in (0.0, 120.0, 240.0)
    ]
    np.testing.assert_allclose(expected[0], (-0.5 + np.sqrt(3) + 0.1) / 0.05, rtol=EXACT)
    np.testing.assert_allclose(oj.wheel_speeds_world(robot, pose, rate), expected, rtol=EXACT)


@pytest.mark.parametrize("n", [3, 4, 5, 8])
def test_against_the_numpy_reference(n):
    rng = np.random.default_rng(n)
    robot = random_robot(n, rng, roller=True)
    for _ in range(5):
        pose, rate = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(
            oj.wheel_speeds_world(robot, pose, rate),
            reference.wheel_speeds_world(robot, pose, rate), rtol=1e-10, atol=EXACT)


def test_body_frame_wheel_speeds_do_not_depend_on_heading():
    # erratum 1.8: the same body motion at any heading turns the wheels the same way
    robot = random_robot(4, np.random.default_rng(0), roller=True)
    twist = jnp.array([0.4, -0.3, 0.7])
    headings = jnp.linspace(-3, 3, 7)
    poses = jnp.stack([jnp.zeros(7), jnp.zeros(7), headings], -1)
    world = oj.wheel_speeds_world(robot, poses, oj.body_to_world(poses, jnp.broadcast_to(twist, (7, 3))))
    np.testing.assert_allclose(world, jnp.broadcast_to(oj.wheel_speeds(robot, twist), (7, 4)), atol=EXACT)
    # while the seed's diag(cos φ, cos φ, 1) would not (its wheel speeds change with φ)
    seed_rate = jnp.stack([jnp.cos(headings) * twist[0], jnp.cos(headings) * twist[1], jnp.full(7, twist[2])], -1)
    assert np.ptp(np.asarray(oj.wheel_speeds_world(robot, poses, seed_rate)), axis=0).max() > 0.1


def test_textbook_mecanum_formula():
    a, b, r = 0.21, 0.17, 0.04
    robot = oj.mecanum(a, b, r, 9.0)
    rng = np.random.default_rng(1)
    for vx, vy, w in rng.normal(size=(5, 3)):
        expected = np.array([vx - vy - (a + b) * w, vx + vy + (a + b) * w,
                             vx + vy - (a + b) * w, vx - vy + (a + b) * w]) / r
        np.testing.assert_allclose(oj.wheel_speeds(robot, jnp.array([vx, vy, w])), expected, rtol=1e-12, atol=EXACT)


@pytest.mark.parametrize("n", [3, 4, 6])
def test_body_twist_inverts_wheel_speeds(n):
    robot = random_robot(n, np.random.default_rng(10 + n), roller=True)
    twists = jnp.asarray(np.random.default_rng(2).normal(size=(2, 5, 3)))
    np.testing.assert_allclose(oj.body_twist(robot, oj.wheel_speeds(robot, twists)), twists, atol=1e-10)


def test_body_twist_is_least_squares_for_inconsistent_speeds():
    robot = random_robot(5, np.random.default_rng(3))
    speeds = jnp.asarray(np.random.default_rng(4).normal(size=5))
    expected = np.linalg.lstsq(np.asarray(oj.wheel_jacobian(robot)), np.asarray(speeds), rcond=None)[0]
    np.testing.assert_allclose(oj.body_twist(robot, speeds), expected, atol=1e-12)


def test_odometry_of_a_constant_twist_is_a_circle():
    robot = oj.omni(3, 0.05, 0.2, 10.0)
    v, w, duration = 0.5, 0.8, 3.0
    times = jnp.linspace(0.0, duration, 31)
    angles = times[:, None] * oj.wheel_speeds(robot, jnp.array([v, 0.0, w]))
    pose0 = jnp.array([1.0, 2.0, 0.3])
    poses = oj.odometry(robot, angles, pose0)
    # closed form: a circle of radius v/w, from (1, 2) heading 0.3
    phi = 0.3 + w * times
    x = 1.0 + v / w * (jnp.sin(phi) - jnp.sin(0.3))
    y = 2.0 - v / w * (jnp.cos(phi) - jnp.cos(0.3))
    np.testing.assert_allclose(poses, jnp.stack([x, y, phi], -1), atol=1e-12)


def test_frame_maps_are_inverse_rotations():
    rng = np.random.default_rng(5)
    pose, vector = jnp.asarray(rng.normal(size=(4, 3))), jnp.asarray(rng.normal(size=(4, 3)))
    np.testing.assert_allclose(oj.world_to_body(pose, oj.body_to_world(pose, vector)), vector, atol=EXACT)
    np.testing.assert_allclose(jnp.linalg.norm(oj.body_to_world(pose, vector)[:, :2], axis=-1),
                               jnp.linalg.norm(vector[:, :2], axis=-1), rtol=EXACT)
    np.testing.assert_allclose(oj.wrap_angle(jnp.array([3 * np.pi, -3.5 * np.pi])), [-np.pi, 0.5 * np.pi], atol=EXACT)


def test_quaternion_to_yaw():
    yaw = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    quaternion = np.stack([np.zeros(5), np.zeros(5), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    np.testing.assert_allclose(oj.quaternion_to_yaw(quaternion), yaw, atol=EXACT)


def test_kinematics_broadcast_over_leading_axes_and_vmap_over_robots():
    rng = np.random.default_rng(6)
    robots = [random_robot(4, rng, roller=True) for _ in range(3)]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *robots)
    twists = jnp.asarray(rng.normal(size=(2, 7, 3)))
    batched = jax.vmap(oj.wheel_speeds, in_axes=(0, None))(stacked, twists)
    assert batched.shape == (3, 2, 7, 4)
    for k, robot in enumerate(robots):
        np.testing.assert_allclose(batched[k], oj.wheel_speeds(robot, twists), atol=EXACT)


def test_prefix_sum_equals_numpy_cumsum_on_any_axis():
    # the CPU scan and the built-in cumulative sum: the same sums, one order (a running total)
    rng = np.random.default_rng(7)
    values = rng.normal(size=(4, 50, 3))
    for axis in (0, 1, -1):
        np.testing.assert_allclose(oj.kinematics.prefix_sum(values, axis=axis), np.cumsum(values, axis=axis),
                                   rtol=0, atol=EXACT)
    eager = oj.kinematics.prefix_sum(values, axis=1)
    np.testing.assert_array_equal(jax.jit(lambda v: oj.kinematics.prefix_sum(v, axis=1))(values), eager)
    # its gradient is the reversed running sum of the cotangent
    grad = jax.grad(lambda v: jnp.sum(oj.kinematics.prefix_sum(v, axis=1) * np.arange(50.0)[:, None]))(values)
    np.testing.assert_allclose(grad[0, :, 0], np.cumsum(np.arange(50.0)[::-1])[::-1], atol=EXACT)


def test_integrate_twist_with_given_headings_equals_the_summed_ones():
    rng = np.random.default_rng(8)
    increments = rng.normal(0, 0.05, (2, 40, 3))
    pose0 = np.array([[1.0, -2.0, 0.4], [0.0, 0.5, -3.0]])
    headings = pose0[:, None, 2] + np.concatenate([np.zeros((2, 1)), np.cumsum(increments[..., 2], -1)], -1)
    summed = oj.kinematics.integrate_twist(pose0, increments)
    given = oj.kinematics.integrate_twist(pose0, increments, headings=headings)
    np.testing.assert_allclose(given, summed, atol=EXACT)
    np.testing.assert_allclose(summed[:, :, 2], headings, atol=EXACT)
    # a straight step of length 1 at heading φ moves (cos φ, sin φ)
    one = oj.kinematics.integrate_twist(np.array([0.0, 0.0, 0.7]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(one[-1], [np.cos(0.7), np.sin(0.7), 0.7], atol=EXACT)


def _varying_twist_path(step, duration=4.0):
    """(reference end pose, constant-twist path end, second-order path end) of a twist that turns
    while its speed changes, sampled in steps of ``step`` s; the reference is a numpy RK4 of the
    pose ODE at 1/50 of the step."""
    def twist(t):
        return np.stack([0.8 + 0.5 * np.sin(1.3 * t), 0.3 * np.cos(0.7 * t), 2.0 * np.sin(0.9 * t) + 0.5], -1)

    def integral(t0, t1):  # ∫ twist dt, exactly
        return np.stack([0.8 * (t1 - t0) - 0.5 / 1.3 * (np.cos(1.3 * t1) - np.cos(1.3 * t0)),
                         0.3 / 0.7 * (np.sin(0.7 * t1) - np.sin(0.7 * t0)),
                         -2.0 / 0.9 * (np.cos(0.9 * t1) - np.cos(0.9 * t0)) + 0.5 * (t1 - t0)], -1)

    def rate(t, pose):
        v = twist(t)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])

    pose, h = np.zeros(3), step / 50
    for t in np.arange(int(round(duration / h))) * h:
        k1 = rate(t, pose)
        k2 = rate(t + h / 2, pose + h / 2 * k1)
        k3 = rate(t + h / 2, pose + h / 2 * k2)
        k4 = rate(t + h, pose + h * k3)
        pose = pose + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    edges = np.arange(int(round(duration / step)) + 1) * step
    increments = jnp.asarray(integral(edges[:-1], edges[1:]))
    constant = oj.kinematics.integrate_twist(jnp.zeros(3), increments)[-1]
    second = oj.kinematics.integrate_twist(jnp.zeros(3), oj.kinematics.second_order_increments(increments))[-1]
    return pose, np.asarray(constant), np.asarray(second)


def test_second_order_increments_follow_a_changing_twist_to_third_order():
    errors = {}
    for step in (0.02, 0.01):
        reference_pose, constant, second = _varying_twist_path(step)
        np.testing.assert_allclose(constant[2], reference_pose[2], atol=1e-9)  # the heading is exact either way
        np.testing.assert_allclose(second[2], constant[2], atol=EXACT)
        errors[step] = (np.hypot(*(constant - reference_pose)[:2]), np.hypot(*(second - reference_pose)[:2]))
    (c2, s2), (c1, s1) = errors[0.02], errors[0.01]
    assert 3.5 < c2 / c1 < 4.5  # constant twists: second order in the step
    assert s2 / s1 > 6.5  # the Magnus term: third order (8 when halved)
    assert s1 < 0.02 * c1
    # a constant twist needs no correction, and a step without both neighbours keeps its increment
    steady = jnp.tile(jnp.array([0.01, 0.002, 0.03]), (5, 1))
    np.testing.assert_allclose(oj.kinematics.second_order_increments(steady), steady, atol=EXACT)
    ramp = jnp.asarray(np.random.default_rng(3).normal(0, 0.05, (6, 3)))
    kept = oj.kinematics.second_order_increments(ramp, interior=jnp.zeros(6))
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(ramp))


def test_interior_steps_need_both_neighbours_on_the_same_valid_stretch():
    from omnijax.identify.kinematic import interior_steps

    segment = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1])
    # steps 1 and 2 (of 0..4 in segment 0), step 6 (of 5..8 in segment 1); ends and the cut keep Δ_k
    np.testing.assert_array_equal(interior_steps(segment), [0, 1, 1, 0, 0, 0, 1, 0])
    valid = np.ones(9, bool)
    valid[2] = False  # an invalid sample ends the steps that reach it as a neighbour
    np.testing.assert_array_equal(interior_steps(segment, valid), [0, 0, 0, 0, 0, 0, 1, 0])
    assert interior_steps(np.array([0, 0, 0])).tolist() == [0, 0]
