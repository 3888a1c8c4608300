"""omnijax.actuators: effort → wheel torque for each kind, against closed forms and identities."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from omnijax.actuators import KINDS, effort_for_torque, make_actuator, motor_current, wheel_torque
from omnijax.errors import InputError

ROUNDOFF = 1e-12  # float64 arithmetic of a handful of products: rounding only
N = 3
MOTOR = dict(torque_constant=0.025, gear_ratio=[19.0, 19.0, 27.0], efficiency=0.85, resistance=1.3, back_emf=0.024)


def _actuator(kind, **extra):
    params = {"torque": {}, "current": dict(torque_constant=MOTOR["torque_constant"], gear_ratio=MOTOR["gear_ratio"],
                                            efficiency=MOTOR["efficiency"]),
              "voltage": dict(MOTOR), "duty": dict(MOTOR, supply_voltage=12.0)}[kind]
    return make_actuator(kind, N, **{**params, **extra})


def test_torque_is_the_effort_with_its_direction_and_offset():
    actuator = make_actuator("torque", N, offset=[0.1, 0.0, -0.2], direction=[1, -1, 1])
    np.testing.assert_allclose(wheel_torque(actuator, np.array([1.0, 2.0, 3.0])), [0.9, -2.0, 3.2], rtol=ROUNDOFF)


def test_current_through_a_gearbox():
    actuator = _actuator("current")
    current = np.array([2.0, -1.0, 0.5])
    # τ = η G k_t i, wheel by wheel
    want = 0.85 * np.array([19.0, 19.0, 27.0]) * 0.025 * current
    np.testing.assert_allclose(wheel_torque(actuator, current), want, rtol=ROUNDOFF)


def test_a_dc_motor_stalls_at_v_over_r_and_spins_free_at_v_over_ke():
    actuator = _actuator("voltage")
    volts = np.full(N, 6.0)
    gear = np.array(MOTOR["gear_ratio"])
    stall = wheel_torque(actuator, volts, np.zeros(N))
    np.testing.assert_allclose(stall, 0.85 * gear * 0.025 * 6.0 / 1.3, rtol=ROUNDOFF)
    no_load_speed = 6.0 / (0.024 * gear)  # wheel rad/s where the back-EMF cancels the voltage
    np.testing.assert_allclose(wheel_torque(actuator, volts, no_load_speed), 0.0, atol=ROUNDOFF)
    # and the torque falls linearly in between (the motor's speed–torque line)
    half = wheel_torque(actuator, volts, no_load_speed / 2)
    np.testing.assert_allclose(half, stall / 2, rtol=1e-12)


def test_duty_is_voltage_times_the_supply():
    speed = np.array([3.0, -1.0, 0.2])
    duty = np.array([0.5, -0.25, 0.1])
    np.testing.assert_allclose(wheel_torque(_actuator("duty"), duty, speed),
                               wheel_torque(_actuator("voltage"), duty * 12.0, speed), rtol=ROUNDOFF)


def test_a_reversed_motor_flips_torque_and_back_emf():
    speed, volts = np.array([2.0, 2.0, 2.0]), np.array([5.0, 5.0, 5.0])
    forward = wheel_torque(_actuator("voltage"), volts, speed)
    reversed_ = wheel_torque(_actuator("voltage", direction=-1), -volts, speed)
    # the reversed motor given the opposite voltage drives the wheel exactly as the forward one
    np.testing.assert_allclose(reversed_, forward, rtol=ROUNDOFF)
    np.testing.assert_allclose(motor_current(_actuator("voltage", direction=-1), -volts, speed),
                               -motor_current(_actuator("voltage"), volts, speed), rtol=ROUNDOFF)


@pytest.mark.parametrize("kind", KINDS)
def test_effort_for_torque_inverts_wheel_torque(kind):
    actuator = _actuator(kind, offset=0.05)
    rng = np.random.default_rng(4)
    effort, speed = rng.normal(size=(7, N)), rng.normal(size=(7, N)) * 5  # leading axes broadcast
    torque = wheel_torque(actuator, effort, speed)
    assert torque.shape == (7, N)
    np.testing.assert_allclose(effort_for_torque(actuator, torque, speed), effort, rtol=1e-11, atol=1e-13)


def test_jit_equals_eager_and_vmap_over_actuators_equals_a_loop():
    with jax.enable_x64(True):
        speed, volts = jnp.array([1.0, -2.0, 4.0]), jnp.array([6.0, -3.0, 9.0])
        actuators = [_actuator("voltage", resistance=r) for r in (0.8, 1.3, 2.0)]
        eager = np.stack([wheel_torque(a, np.asarray(volts), np.asarray(speed)) for a in actuators])
        stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(leaf) for leaf in leaves]), *actuators)
        batched = jax.jit(jax.vmap(wheel_torque, in_axes=(0, None, None)))(stacked, volts, speed)
        np.testing.assert_allclose(batched, eager, rtol=ROUNDOFF)


def test_gradients_match_finite_differences():
    with jax.enable_x64(True):
        actuator = jax.tree.map(jnp.asarray, _actuator("duty"))
        speed = jnp.array([1.0, -2.0, 4.0])

        # the motor constants as multiples of their values, so that one finite-difference step
        # is the same relative change for each (their magnitudes differ by 50×)
        def torque_sum(torque_constant, resistance, back_emf, duty):
            changed = dataclasses.replace(actuator, torque_constant=torque_constant * actuator.torque_constant,
                                          resistance=resistance * actuator.resistance,
                                          back_emf=back_emf * actuator.back_emf)
            return jnp.sum(wheel_torque(changed, duty, speed) ** 2)

        ones = jnp.ones(N)
        check_grads(torque_sum, (ones, 1.1 * ones, 0.9 * ones, jnp.array([0.3, -0.6, 0.9])), order=2,
                    modes=("fwd", "rev"))


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="pwm"), "kind: expected one of torque, current, voltage, duty"),
    (dict(kind="current"), "torque_constant: expected a value"),
    (dict(kind="voltage", torque_constant=0.02, resistance=1.0), "back_emf: expected a value"),
    (dict(kind="duty", torque_constant=0.02, resistance=1.0, back_emf=0.02), "supply_voltage: expected a value"),
    (dict(kind="torque", torque_constant=0.02), "torque_constant: not used by an effort of kind 'torque'"),
    (dict(kind="current", torque_constant=[0.02, 0.03]), "torque_constant: expected one value or 3"),
    (dict(kind="current", torque_constant=-0.02), "torque_constant: expected positive finite values"),
    (dict(kind="current", torque_constant=0.02, efficiency=1.2), "efficiency: expected values ≤ 1.0"),
    (dict(kind="torque", direction=[1, 0, 1]), r"direction: expected \+1 or −1"),
])
def test_bad_arguments_name_themselves(kwargs, message):
    kind = kwargs.pop("kind")
    with pytest.raises(InputError, match=message):
        make_actuator(kind, N, **kwargs)


def test_voltage_without_speeds_is_an_error_not_a_stall():
    with pytest.raises(InputError, match="wheel_speed: expected the wheel speeds"):
        wheel_torque(_actuator("voltage"), np.ones(N))
