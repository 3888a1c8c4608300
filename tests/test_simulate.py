"""Rollouts: closed forms, consistency with the single step, convergence order, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

import omnijax as oj

ROUND_OFF = 1e-11  # float64 accumulation over a few hundred RK4 steps


def test_constant_torque_spin_up_matches_the_closed_form():
    robot = oj.omni(3, 0.05, 0.2, 10.0, dtype=jnp.float64)  # J = 0.2 kg m², lever 0.2 m
    torque, dt, steps = 0.05, 0.01, 101
    poses, rates = oj.simulate(robot, jnp.zeros(3), jnp.zeros(3), jnp.full((steps, 3), torque), dt)
    times = dt * jnp.arange(steps)
    angular_acceleration = 3 * (torque / 0.05) * 0.2 / 0.2  # Σ f_i R / J
    np.testing.assert_allclose(rates[:, 2], angular_acceleration * times, atol=ROUND_OFF)
    np.testing.assert_allclose(poses[:, 2], 0.5 * angular_acceleration * times**2, atol=ROUND_OFF)
    np.testing.assert_allclose(poses[:, :2], 0.0, atol=ROUND_OFF)


def test_rollout_equals_a_loop_of_steps_and_tracks_inverse_dynamics():
    robot = oj.mecanum(0.2, 0.15, 0.05, 8.0, inertia=0.3, wheel_inertia=2e-3, rolling_friction=1e-3,
                       dtype=jnp.float64)
    dt, steps = 0.002, 400
    times = dt * jnp.arange(steps)
    # a smooth reference motion and the torques that drive it (midpoint of each hold interval)
    def reference(t):
        return jnp.stack([0.3 * jnp.sin(2 * t), 0.2 * (1 - jnp.cos(3 * t)), 0.5 * jnp.sin(t)], -1)
    rate = jax.vmap(jax.jacfwd(reference))
    accel = jax.vmap(jax.jacfwd(jax.jacfwd(reference)))
    middle = times + dt / 2
    torques = oj.wheel_torques(robot, reference(middle), rate(middle), accel(middle))
    poses, rates = oj.simulate(robot, reference(0.0), rate(jnp.zeros(1))[0], torques, dt)
    pose, pose_rate = reference(0.0), rate(jnp.zeros(1))[0]
    for k in range(0, 5):
        np.testing.assert_allclose(poses[k], pose, atol=ROUND_OFF)
        pose, pose_rate = oj.step(robot, pose, pose_rate, torques[k], dt)
    # zero-order hold of torques sampled mid-interval: O(dt²) drift over the run
    np.testing.assert_allclose(poses, reference(times), atol=1e-4)
    np.testing.assert_allclose(rates, rate(times), atol=1e-3)


def test_rk4_converges_at_fourth_order():
    # torque-free coasting on massless, frictionless wheels: no force, so the world rate is
    # constant, while the integrated body twist rotates (ν̇ = −ω × ν), which RK4 only approximates
    robot = oj.omni(4, 0.05, 0.2, 10.0, dtype=jnp.float64)
    twist = jnp.array([0.5, 0.2, 1.5])
    exact = 2.0 * twist
    errors = []
    for steps in (20, 40):
        poses, rates = oj.simulate(robot, jnp.zeros(3), twist, jnp.zeros((steps + 1, 4)), 2.0 / steps)
        errors.append(float(jnp.max(jnp.abs(poses[-1] - exact))))
    assert 12 < errors[0] / errors[1] < 20, errors  # 2⁴ = 16


def test_kinematic_rollout_equals_odometry():
    robot = oj.omni(3, 0.05, 0.2, 10.0, dtype=jnp.float64)
    speeds = jnp.asarray(np.random.default_rng(0).normal(size=(50, 3)))
    dt = 0.02
    poses = oj.simulate_kinematic(robot, jnp.array([1.0, 0.0, 0.2]), speeds, dt)
    angles = jnp.concatenate([jnp.zeros((1, 3)), jnp.cumsum(speeds * dt, axis=0)])
    odometry = oj.odometry(robot, angles, jnp.array([1.0, 0.0, 0.2]))
    np.testing.assert_allclose(poses, odometry[:-1], atol=ROUND_OFF)


def test_gradient_through_the_rollout_matches_finite_differences():
    robot = oj.omni(3, 0.05, 0.2, 10.0, wheel_inertia=1e-3, rolling_friction=1e-3, dtype=jnp.float64)
    torques = jnp.asarray(0.05 * np.random.default_rng(1).normal(size=(30, 3)))

    def final_heading(mass, inertia):
        poses, _ = oj.simulate(robot.replace(mass=mass, inertia=inertia), jnp.zeros(3), jnp.zeros(3), torques, 0.01)
        return poses[-1, 2] + poses[-1, 0]

    check_grads(final_heading, (robot.mass, robot.inertia), order=1, modes=("fwd", "rev"),
                              eps=1e-6, atol=1e-6, rtol=1e-6)


def test_omnijax_simulate_is_the_function_after_any_import_order():
    import importlib

    importlib.import_module("omnijax.rollout")
    importlib.import_module("omnijax.synthetic")
    assert callable(oj.simulate) and oj.simulate is oj.rollout.simulate
