"""Fitting the motor constants of [torque] (omnijax.identify with a freed torque_constant).

A voltage log from omnijax.synthetic (k_t, R, k_e, G, η known to the simulator): with the robot
weighed (mass held) the fit finds k_t; with mass free too the torque's scale is not in the log,
so M, J, J_w and k_t are reported as not identifiable, and the SysId gains kS/kV/kA, which do
not depend on that scale, are reported with their errors and match the true ones.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from omnijax import synthetic
from omnijax.actuators import make_actuator
from omnijax.errors import SpecError
from omnijax.export.formats import feedforward_gains
from omnijax.identify import fit, load_spec

ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 12.0,
         "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
MOTOR = {"torque_constant": 0.03, "gear_ratio": 19.2, "efficiency": 0.85, "resistance": 1.2, "back_emf": 0.03}
GUESS_KT = 0.025  # N·m/A: a datasheet 17 % off
# A unit test must not fail by chance: 3.5 standard errors (as test_identify_fit).
Z_LIMIT = 3.5
# The issue's bar for kS/kV/kA from a voltage-only log (measured: within 0.2 % on 30 s logs).
GAIN_RTOL = 0.02


@pytest.fixture(scope="module")
def voltage_log():
    spec = {"duration_s": 12.0, "robot": ROBOT, "effort": {"source": "voltage", **MOTOR}}
    return synthetic.make_log(spec, 11)


def _spec(**parameters):
    return load_spec({"robot": dict(ROBOT, mass=12.0 if "mass" in parameters else 11.0),
                      "torque": {"source": "voltage", **dict(MOTOR, torque_constant=GUESS_KT)},
                      "parameters": {"torque_constant": {"free": True}, **parameters}})


def test_a_weighed_robot_gives_the_torque_constant(voltage_log):
    log, truth = voltage_log
    result = fit(log, _spec(mass={"free": False}))
    p = result.parameter("torque_constant")
    assert p.free and p.identifiable and p.unit == "N·m/A"
    assert abs(p.value - MOTOR["torque_constant"]) < Z_LIMIT * p.standard_error
    assert p.standard_error < 0.005 * MOTOR["torque_constant"]
    inertia = result.parameter("inertia")
    assert abs(inertia.value - truth["robot"]["inertia"]) < Z_LIMIT * inertia.standard_error


# Wheel-torque noise (N·m, before the motor's inverse) for the errors-in-variables test: with the
# balance's noise held in N·s, this much noise on a 60 s log attenuated the free k_t by 18–24 %
# (measured on three seeds, 2.1–2.5 of its standard errors); in effort units it is unbiased.
NOISY_EFFORT_NM = 0.3
KT_NOISY_RTOL = 0.12  # the fix's k_t error on this log: ~1 standard error (≈ 7 %) at most


@pytest.fixture(scope="module")
def noisy_current_log():
    spec = {"duration_s": 60.0, "robot": ROBOT, "noise": {"effort_nm": NOISY_EFFORT_NM},
            "effort": {"source": "current", **{k: MOTOR[k] for k in ("torque_constant", "gear_ratio", "efficiency")}}}
    return synthetic.make_log(spec, 12)


def _current_spec(guess):
    motor = {"torque_constant": guess, "gear_ratio": MOTOR["gear_ratio"], "efficiency": MOTOR["efficiency"]}
    return load_spec({"robot": ROBOT, "torque": {"source": "current", **motor},
                      "parameters": {"torque_constant": {"free": True}, "mass": {"free": False}}})


def test_a_free_torque_constant_is_not_attenuated_by_the_effort_noise(noisy_current_log):
    log, _ = noisy_current_log
    low, high = fit(log, _current_spec(GUESS_KT)), fit(log, _current_spec(0.035))
    p = low.parameter("torque_constant")
    assert abs(p.value - MOTOR["torque_constant"]) < Z_LIMIT * p.standard_error
    assert abs(p.value / MOTOR["torque_constant"] - 1.0) < KT_NOISY_RTOL
    # The estimate does not depend on where the gain started, and the balance's noise is
    # reported in N·s at the fitted gain: the same from either start.
    q = high.parameter("torque_constant")
    np.testing.assert_allclose(q.value, p.value, rtol=1e-6)
    noise = {s.name: s.noise_estimate for s in low.residuals}
    for s in high.residuals:
        np.testing.assert_allclose(s.noise_estimate, noise[s.name], rtol=1e-5, err_msg=s.name)


def test_without_a_scale_the_gains_are_reported_and_the_scaled_values_are_not(voltage_log):
    log, truth = voltage_log
    result = fit(log, _spec())
    for name in ("mass", "inertia", "wheel_inertia", "torque_constant"):
        p = result.parameter(name)
        assert p.free and not p.identifiable and p.standard_error is None, name
    assert any("torque scale is not in the log" in w for w in result.identifiability.warnings)
    assert not any(w.startswith("torque_constant is fixed") for w in result.identifiability.warnings)
    for name in ("rolling_friction", "wheel_radius[0]"):  # what the scale leaves alone stays reported
        assert result.parameter(name).identifiable
    # the true gains, from the simulator's robot and motors
    robot = dataclasses.replace(result.robot, mass=np.float64(truth["robot"]["mass"]),
                                inertia=np.float64(truth["robot"]["inertia"]),
                                wheel_radius=np.asarray(truth["robot"]["wheel_radius"], float) * np.ones(3),
                                rolling_friction=np.float64(truth["robot"]["rolling_friction"]),
                                wheel_inertia=np.asarray(truth["robot"]["wheel_inertia"], float) * np.ones(3))
    want = feedforward_gains(robot, make_actuator("voltage", 3, **MOTOR))
    got = result.feedforward
    assert got is not None and got["effort_unit"] == "V"
    for axis in ("x", "y", "yaw"):
        for key in ("kS", "kV", "kA"):
            w = np.asarray(want["axes"][axis][key]["value"])
            g = np.asarray(got["axes"][axis][key]["value"])
            se = np.asarray(got["axes"][axis][key]["standard_error"])
            turning = np.abs(w) > 1e-9 * np.abs(w).max()
            np.testing.assert_allclose(g[turning], w[turning], rtol=GAIN_RTOL, err_msg=f"{axis} {key}")
            assert np.all(np.abs(g - w)[turning] < Z_LIMIT * se[turning] + 1e-12), (axis, key)


@pytest.mark.parametrize("torque, parameters, message", [
    ({"source": "torque"}, {"torque_constant": {"free": True}}, r"parameters.torque_constant\] free.*has no torque_constant"),
    ({"source": "current", "torque_constant": 0.03}, {"back_emf": {"free": True}}, r"has no back_emf"),
    ({"source": "voltage", **MOTOR}, {"torque_constant": {"free": True}, "resistance": {"free": True}}, r"k_t/R"),
])
def test_freeing_a_constant_the_effort_cannot_tell_is_refused(torque, parameters, message):
    with pytest.raises(SpecError, match=message):
        load_spec({"robot": ROBOT, "torque": torque, "parameters": parameters})


def test_a_simulated_truth_names_the_motor_and_imu_constants_as_the_fit_does(voltage_log, tmp_path):
    import json

    from omnijax.identify.report import load_truth

    _, truth = voltage_log
    path = tmp_path / "truth.json"
    path.write_text(json.dumps({**truth, "sensor_parameters": {"imu_lever_arm": [0.05, -0.03]}}))
    flat = load_truth(path)
    assert flat["torque_constant"] == MOTOR["torque_constant"] and flat["back_emf"] == MOTOR["back_emf"]
    assert flat["resistance"] == MOTOR["resistance"]
    assert (flat["imu_lever_x"], flat["imu_lever_y"]) == (0.05, -0.03)


def test_a_current_logged_in_milliamps_is_reported_as_implausible():
    # the torque constant then fits 1000× small, a number as confident as the right one
    log, _ = synthetic.make_log({"duration_s": 10.0, "robot": ROBOT, "effort": {
        "source": "current", **{k: MOTOR[k] for k in ("torque_constant", "gear_ratio", "efficiency")}}}, 5)
    milliamps = dataclasses.replace(log, joints=dataclasses.replace(log.joints, effort=np.asarray(log.joints.effort) * 1e3))
    result = fit(milliamps, _current_spec(GUESS_KT))
    assert result.parameter("torque_constant").value < 1e-3 * GUESS_KT * 1.5
    warned = [w for w in result.identifiability.warnings if w.startswith("torque_constant")]
    assert warned and "in A?" in warned[0] and "mA" in warned[0], result.identifiability.warnings
    # the right unit: no such warning
    assert not any(w.startswith("torque_constant =") for w in fit(log, _current_spec(GUESS_KT)).identifiability.warnings)
