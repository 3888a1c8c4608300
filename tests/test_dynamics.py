"""Dynamics against the numpy reference, identities, the friction sign and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import omnijax as oj
from tests import reference
from tests.test_kinematics import random_robot

REFERENCE = 1e-10  # library (body frame, 3×3 solves) vs reference (world frame, pinv) in float64
IDENTITY = 1e-10  # forward∘inverse: two 3×3 solves of condition ~1e3 in float64
FLOAT32 = 2e-4  # relative: float32 round-off through a 3×3 solve of condition ~1e2
# check_grads compares with central differences; a step of 1e-6 keeps the truncation error
# (step squared times the third derivative) below 1e-9 even for the wheel radius (0.05 m) and
# across the friction sign's width (0.05 rad/s), and the round-off (1e-16 / step) near 1e-10.
FD_STEP = 1e-6
GRADIENT = 1e-6


def sample_state(rng, shape=()):
    return (jnp.asarray(rng.normal(size=shape + (3,))),
            jnp.asarray(rng.normal(size=shape + (3,))),
            jnp.asarray(rng.normal(size=shape + (3,))))


@pytest.mark.parametrize("n", [3, 4, 5, 8])
def test_inverse_and_forward_dynamics_against_the_numpy_reference(n):
    rng = np.random.default_rng(n)
    robot = random_robot(n, rng, roller=True).replace(viscous_friction=np.array(0.01))
    for _ in range(4):
        pose, rate, accel = (np.asarray(x) for x in sample_state(rng))
        torques = oj.wheel_torques(robot, pose, rate, accel)
        np.testing.assert_allclose(torques, reference.wheel_torques(robot, pose, rate, accel),
                                   rtol=REFERENCE, atol=REFERENCE)
        arbitrary = rng.normal(size=n)  # with null-space components when n > 3
        np.testing.assert_allclose(oj.body_acceleration(robot, pose, rate, arbitrary),
                                   reference.pose_acceleration(robot, pose, rate, arbitrary),
                                   rtol=REFERENCE, atol=REFERENCE)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 8])
def test_forward_of_inverse_is_identity_with_wheel_inertia(n):
    rng = np.random.default_rng(100 + n)
    robot = random_robot(n, rng, roller=True).replace(wheel_inertia=np.full(n, 5e-3))
    pose, rate, accel = sample_state(rng, (6,))
    torques = oj.wheel_torques(robot, pose, rate, accel)
    np.testing.assert_allclose(oj.body_acceleration(robot, pose, rate, torques), accel, atol=IDENTITY)
    # and in the body frame
    twist, twist_rate = rate, accel
    body = oj.wheel_torques_body(robot, twist, twist_rate)
    np.testing.assert_allclose(oj.twist_rate(robot, twist, body), twist_rate, atol=IDENTITY)


def test_null_space_torques_move_nothing_and_min_norm_forces():
    robot = random_robot(5, np.random.default_rng(7))
    matrix = np.asarray(oj.wrench_matrix(robot))
    wrench = np.array([3.0, -2.0, 0.5])
    forces = np.asarray(oj.force_distribution(robot)) @ wrench
    np.testing.assert_allclose(matrix @ forces, wrench, atol=1e-12)
    null = np.linalg.svd(matrix)[2][3:]  # (2, 5) basis of the null space of A_b
    for direction in null:
        # other force sets with the same wrench are longer: the pseudo-inverse is minimum-norm
        assert np.linalg.norm(forces + 0.1 * direction) > np.linalg.norm(forces)
        np.testing.assert_allclose(forces @ direction, 0.0, atol=1e-12)
        # torques along ρ ⊙ null directions do not accelerate the body
        rho = np.asarray(robot.wheel_radius)
        state = (np.zeros(3), np.array([0.2, 0.1, 0.3]))
        torques = np.asarray(oj.wheel_torques(robot, *state, np.array([0.1, 0.2, 0.3])))
        np.testing.assert_allclose(oj.body_acceleration(robot, *state, torques + rho * direction),
                                   oj.body_acceleration(robot, *state, torques), atol=1e-12)


def test_rolling_friction_opposes_rotation():
    robot = oj.omni(3, 0.05, 0.2, 10.0, rolling_friction=0.002)
    lever_torque = 10.0 * 9.80665 * 0.002 / 3
    speeds = jnp.array([5.0, -5.0, 0.0])
    friction = oj.wheel_friction(robot, speeds)
    np.testing.assert_allclose(friction, [lever_torque, -lever_torque, 0.0], rtol=1e-8)
    # driving at constant speed needs exactly the friction torque, of the sign of the motion
    twist = jnp.array([0.3, 0.0, 0.0])
    torques = oj.wheel_torques_body(robot, twist, jnp.zeros(3))
    speeds = oj.wheel_speeds(robot, twist)
    np.testing.assert_allclose(torques, lever_torque * np.tanh(np.asarray(speeds) / 0.05), rtol=1e-12)
    assert np.all(np.sign(torques) == np.sign(speeds))
    # the smooth sign has a finite slope 1/ε at zero speed
    slope = jax.grad(lambda w: oj.smooth_sign(w, 0.05))(0.0)
    np.testing.assert_allclose(slope, 20.0)


def test_float32_in_float32_out_and_float64_in_float64_out():
    for dtype in (jnp.float32, jnp.float64):
        robot = oj.mecanum(0.2, 0.15, 0.05, 8.0, wheel_inertia=1e-3, rolling_friction=1e-3, dtype=dtype)
        pose, rate, accel = (x.astype(dtype) for x in sample_state(np.random.default_rng(0), (3,)))
        torques = oj.wheel_torques(robot, pose, rate, accel)
        outputs = [torques, oj.body_acceleration(robot, pose, rate, torques),
                   oj.wheel_speeds_world(robot, pose, rate), oj.body_twist(robot, torques),
                   oj.simulate(robot, pose[0], rate[0], torques, dtype(0.01))[1]]
        assert all(output.dtype == dtype for output in outputs), [o.dtype for o in outputs]
    robot64 = oj.mecanum(0.2, 0.15, 0.05, 8.0, wheel_inertia=1e-3, dtype=jnp.float64)
    robot32 = oj.mecanum(0.2, 0.15, 0.05, 8.0, wheel_inertia=1e-3, dtype=jnp.float32)
    np.testing.assert_allclose(oj.wheel_torques(robot32, *(x.astype(jnp.float32) for x in (pose, rate, accel))),
                               oj.wheel_torques(robot64, pose, rate, accel), rtol=FLOAT32, atol=FLOAT32)


def test_jit_equals_eager_and_vmap_equals_loop():
    rng = np.random.default_rng(11)
    robots = [random_robot(4, rng, roller=True) for _ in range(3)]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *robots)
    pose, rate, accel = sample_state(rng, (5,))
    batched = jax.vmap(oj.wheel_torques, in_axes=(0, None, None, None))(stacked, pose, rate, accel)
    jitted = jax.jit(oj.wheel_torques)
    for k, robot in enumerate(robots):
        eager = oj.wheel_torques(robot, pose, rate, accel)
        np.testing.assert_allclose(batched[k], eager, atol=1e-12)
        np.testing.assert_allclose(jitted(robot, pose, rate, accel), eager, atol=1e-12)
    forward = jax.vmap(oj.body_acceleration, in_axes=(0, None, None, 0))(stacked, pose, rate, batched)
    np.testing.assert_allclose(forward, jnp.broadcast_to(accel, (3, 5, 3)), atol=IDENTITY)


PARAMETERS = ["wheel_position", "wheel_angle", "wheel_radius", "roller_angle", "mass", "inertia",
              "rolling_friction", "wheel_inertia", "viscous_friction", "friction_width", "gravity"]


@pytest.fixture(scope="module")
def gradient_problem():
    """Torques and forward accelerations as jitted functions of every robot parameter, flattened."""
    from jax.flatten_util import ravel_pytree

    robot = oj.mecanum(0.2, 0.15, 0.05, 8.0, inertia=0.4, wheel_inertia=1e-3, rolling_friction=2e-3,
                       viscous_friction=0.01, dtype=jnp.float64)
    # the second sample stands still: every wheel at ω = 0, the kink of the friction sign
    pose = jnp.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]])
    rate = jnp.array([[0.3, -0.2, 0.5], [0.0, 0.0, 0.0]])
    accel = jnp.array([[0.2, 0.1, -0.4], [0.5, -0.3, 0.2]])
    vector, unravel = ravel_pytree(robot)
    held_torques = oj.wheel_torques(robot, pose, rate, accel)

    def outputs(parameters):
        robot_ = unravel(parameters)
        return jnp.concatenate([oj.wheel_torques(robot_, pose, rate, accel).ravel(),
                                oj.body_acceleration(robot_, pose, rate, held_torques).ravel()])

    names = [jax.tree_util.keystr(path)[1:] for path, leaf in jax.tree_util.tree_flatten_with_path(robot)[0]
             for _ in range(np.size(leaf))]
    return jax.jit(outputs), vector, names


def test_gradients_by_check_grads_fwd_and_rev(gradient_problem):
    outputs, vector, _ = gradient_problem
    check_grads(outputs, (vector,), order=1, modes=("fwd", "rev"), atol=GRADIENT, rtol=GRADIENT, eps=FD_STEP)


def test_gradients_for_every_parameter_including_zero_wheel_speed(gradient_problem):
    # check_grads above tests one random direction; here every parameter's column of the
    # Jacobian, forward and reverse mode, against its own central difference.
    outputs, vector, names = gradient_problem
    forward, reverse = jax.jacfwd(outputs)(vector), jax.jacrev(outputs)(vector)
    assert set(names) == set(PARAMETERS)
    for k, name in enumerate(names):
        step = jnp.zeros_like(vector).at[k].set(FD_STEP)
        difference = (outputs(vector + step) - outputs(vector - step)) / (2 * FD_STEP)
        scale = 1.0 + float(jnp.max(jnp.abs(difference)))
        assert np.all(np.isfinite(forward[:, k])), name
        np.testing.assert_allclose(forward[:, k], difference, atol=GRADIENT * scale, err_msg=name)
        np.testing.assert_allclose(reverse[:, k], forward[:, k], atol=1e-12 * scale, err_msg=name)


def test_gradient_with_respect_to_the_motion_is_finite_at_rest():
    robot = oj.omni(3, 0.05, 0.2, 10.0, rolling_friction=1e-3, dtype=jnp.float64)
    zero = jnp.zeros(3)
    check_grads(jax.jit(lambda rate: oj.wheel_torques(robot, zero, rate, zero)), (zero,), order=2,
                modes=("fwd", "rev"), atol=GRADIENT, rtol=GRADIENT, eps=FD_STEP)
