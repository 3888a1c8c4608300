"""Fit specs: the sample specs load and match their truth's geometry; bad specs fail naming the key.

Bad-input cases are real TOML files written to tmp_path (and one file that is not TOML).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from omnijax.errors import SpecError
from omnijax.identify import load_spec

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ["omni3", "omni3_short", "omni3_json", "omni4", "mecanum4"]
GEOMETRY_TOL = 1e-9  # m, rad: the spec's builder must reproduce the simulated layout to rounding

MINIMAL = """
[robot]
layout = "omni"
n_wheels = 3
wheel_distance = 0.2
wheel_radius = 0.05
mass = 10.0
"""


def _write(tmp_path, text, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", SAMPLES)
def test_sample_specs_match_their_truth_geometry(name):
    spec_path = ROOT / "fitting" / f"{name}.toml"
    truth_path = ROOT / "data" / f"{name}.truth.json"
    if not truth_path.is_file():
        pytest.skip(f"{truth_path} not there")
    spec = load_spec(spec_path)
    truth = json.loads(truth_path.read_text())["robot"]
    assert spec.robot.n_wheels == truth["n_wheels"]
    np.testing.assert_allclose(np.asarray(spec.robot.wheel_position), truth["wheel_position"], atol=GEOMETRY_TOL)
    beta = np.asarray(spec.robot.wheel_angle) + np.asarray(spec.robot.roller_angle)
    beta_truth = np.asarray(truth["wheel_angle"]) + np.asarray(truth["roller_angle"])
    # Angles agree modulo 2π (the rolling direction is what matters).
    np.testing.assert_allclose(np.cos(beta), np.cos(beta_truth), atol=GEOMETRY_TOL)
    np.testing.assert_allclose(np.sin(beta), np.sin(beta_truth), atol=GEOMETRY_TOL)
    np.testing.assert_allclose(np.asarray(spec.robot.roller_angle), truth["roller_angle"], atol=GEOMETRY_TOL)
    assert spec.mapping["joint_names"] == truth["joint_names"]
    assert Path(spec.truth).resolve() == truth_path.resolve()


def test_minimal_spec_defaults(tmp_path):
    spec = load_spec(_write(tmp_path, MINIMAL))
    assert spec.parameters["mass"].free and spec.parameters["wheel_inertia"].free
    assert spec.parameters["wheel_radius"].per_wheel
    assert not spec.parameters["viscous_friction"].free
    assert spec.parameters["time_offset"].free
    assert spec.noise.torque is None  # "estimate"
    assert spec.method.dynamic == "impulse" and spec.method.covariance == "sandwich"
    assert spec.truth is None and spec.mapping == {}
    # J defaults to ½ M R² (eq 2.2): 0.5 · 10 · 0.2².
    assert float(spec.robot.inertia) == pytest.approx(0.2)
    assert np.asarray(spec.robot.mass).dtype == np.float64


def test_the_auto_odometry_window_follows_the_log_length(tmp_path):
    """60 s windows up to 10 minutes, then shorter as 1/T, 20 s from 30 minutes on; a number or
    "auto" in the spec."""
    from types import SimpleNamespace

    from omnijax.identify.kinematic import DEFAULT_WINDOW_S, LONG_LOG_S, LONG_WINDOW_S, kinematic_window

    auto = load_spec(_write(tmp_path, MINIMAL))
    assert auto.method.kinematic_window is None
    assert load_spec(_write(tmp_path, MINIMAL + "[method]\nkinematic_window = 'auto'\n")).method == auto.method
    fixed = load_spec(_write(tmp_path, MINIMAL + "[method]\nkinematic_window = 45\n"))

    def log(seconds):
        return SimpleNamespace(pose=SimpleNamespace(time=np.linspace(3.0, 3.0 + seconds, 50)), joints=None)

    assert kinematic_window(auto, log(600.0)) == DEFAULT_WINDOW_S
    assert kinematic_window(auto, log(1200.0)) == pytest.approx(30.0)
    assert kinematic_window(auto, log(LONG_LOG_S)) == pytest.approx(LONG_WINDOW_S)
    assert kinematic_window(auto, log(3 * LONG_LOG_S)) == LONG_WINDOW_S
    assert kinematic_window(fixed, log(LONG_LOG_S * 3)) == 45.0


@pytest.mark.parametrize(
    "extra, fragment",
    [
        ("colour = 1\n", "colour: unknown key"),
        ("[method]\nmax_iterations = 'ten'\n", "[method] max_iterations: expected an integer >= 1, got 'ten'"),
        ("[method]\nmax_iteration = 10\n", "[method] max_iteration: unknown key"),
        ("[method]\ndynamic = 'magic'\n", "[method] dynamic: expected one of 'impulse', 'savgol'"),
        ("[method]\nkinematic_window = 0.001\n", "[method] kinematic_window: expected \"auto\", 0 (the whole log) or a number >= 0.02"),
        ("[method]\nkinematic_window = 'long'\n", "[method] kinematic_window: expected \"auto\", 0 (the whole log) or a number >= 0.02"),
        ("[noise]\ntorque = 'guess'\n", "[noise] torque: expected one of 'estimate'"),
        ("[noise]\ntorque = -0.1\n", "[noise] torque: expected a number > 0"),
        ("[parameters.mass]\nfree = 'yes'\n", "[parameters.mass] free: expected true or false"),
        ("[parameters.mass]\nper_wheel = true\n", "[parameters.mass] per_wheel: expected false"),
        ("[parameters.mass]\nprior_mean = 10.0\n", "[parameters.mass] prior_sd: expected a value"),
        ("[parameters.mass]\nlower = 20.0\n", "[parameters.mass] lower: expected bounds that hold the initial value"),
        ("[parameters.speed]\nfree = true\n", "[parameters] speed: unknown key"),
        ("[parameters.mass]\ninitial = 3.0\n", "[parameters.mass] initial: expected no 'initial' here"),
        ("[torque]\nsource = 'current'\n", "[torque] torque_constant: expected a value in N·m/A"),
        ("[torque]\nsource = 'current'\ntorque_constant = [0.1, 0.1]\n", "[torque] torque_constant: expected a number or a list of 3 numbers"),
        ("[torque]\nsource = 'voltage'\ntorque_constant = 0.02\nback_emf = 0.02\n", "[torque] resistance: expected a value in Ω"),
        ("[torque]\nsource = 'duty'\ntorque_constant = 0.02\nresistance = 1.0\nback_emf = 0.02\n", "[torque] supply_voltage: expected a value in V"),
        ("[torque]\nsource = 'current'\ntorque_constant = 0.02\nefficiency = 1.5\n", "[torque] efficiency: expected values ≤ 1.0"),
        ("[torque]\ngear_ratio = 20\nresistance = 1.0\n", "[torque] resistance: not used by an effort of kind 'torque'"),
        ("[torque]\nsource = 'pwm'\n", "[torque] source: expected one of 'effort', 'torque', 'current', 'voltage', 'duty'"),
        ("[method]\nconsistency = 'yes'\n", "[method] consistency: expected true or false"),
        ("[method]\nfree_run = 1\n", "[method] free_run: expected true or false"),
        ("[method]\nconsistency_blocks = 1\n", "[method] consistency_blocks: expected an integer from 2 to 12"),
        ("[method]\nconsistency_blocks = 3.0\n", "[method] consistency_blocks: expected an integer from 2 to 12"),
    ],
)
def test_bad_values_name_the_key(tmp_path, extra, fragment):
    # Tables must come after the top-level keys in TOML: put bare keys first.
    text = extra + MINIMAL if not extra.startswith("[") else MINIMAL + extra
    path = _write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    assert fragment in message, message
    assert str(path) in message
    assert "\n" not in message


@pytest.mark.parametrize(
    "robot, fragment",
    [
        ({"layout": "triangle"}, "[robot] layout: expected one of 'omni', 'mecanum', 'custom', 'seed'"),
        ({"mass": -1.0}, "[robot] mass: expected a number > 0"),
        ({"n_wheels": 2}, "[robot] n_wheels: expected an integer >= 3"),
        ({"wheel_radius": [0.05, 0.05]}, "[robot] wheel_radius: expected one value or 3 (one per wheel), got 2"),
        ({"wheel_distance": None}, "[robot] wheel_distance: expected a value"),
        ({"mass": None}, "[robot] mass: expected a value (required for layout 'omni')"),
        ({"half_length": 0.2}, "[robot] half_length: unknown key for layout 'omni'"),
        ({"wheels": 3}, "[robot] wheels: expected n_wheels or its deprecated name wheels, not both"),
    ],
)
def test_bad_robot_tables(robot, fragment):
    base = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 10.0}
    base.update(robot)
    base = {k: v for k, v in base.items() if v is not None}
    with pytest.raises(SpecError) as info:
        load_spec({"robot": base})
    assert fragment in str(info.value), str(info.value)


def test_custom_layout_with_rank_deficient_wheels_is_a_spec_error():
    # Three wheels all rolling along X_l cannot produce a lateral force: rank 2.
    robot = {"layout": "custom", "wheel_position": [[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]],
             "wheel_angle": [-1.5707963267948966] * 3, "wheel_radius": 0.05, "mass": 10.0}
    with pytest.raises(SpecError, match=r"\[robot\] layout: Robot: the wheel layout's wrench matrix has rank 2"):
        load_spec({"robot": robot})


def test_deprecated_wheels_key_gives_a_note_and_the_same_spec(tmp_path):
    old = _write(tmp_path, MINIMAL.replace("n_wheels = 3", "wheels = 3"), "old.toml")
    notes = []
    spec = load_spec(old, notes=notes)
    assert notes == [f"fit spec {old}: [robot] wheels is deprecated: write n_wheels = 3"]
    new = load_spec(_write(tmp_path, MINIMAL), notes=notes)
    assert len(notes) == 1  # the new key gives none
    for field in ("wheel_position", "wheel_angle", "wheel_radius", "mass", "inertia"):
        np.testing.assert_array_equal(np.asarray(getattr(spec.robot, field)), np.asarray(getattr(new.robot, field)))
    with pytest.warns(FutureWarning, match="wheels is deprecated"):
        load_spec(old)


def test_not_toml_and_missing_file(tmp_path):
    broken = _write(tmp_path, "[robot\nmass = ", "broken.toml")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(broken)
    with pytest.raises(SpecError, match="no such file"):
        load_spec(tmp_path / "absent.toml")


def test_geometry_lengths_are_parameters_only_where_freed():
    import jax

    from omnijax.identify.parameters import robot_of
    from omnijax.identify.problem import layout_of

    base = {"robot": {"layout": "mecanum", "half_length": 0.2, "half_width": 0.15, "wheel_radius": 0.05, "mass": 9.0}}
    held = load_spec(base)
    assert not any(name in ("wheel_distance", "half_length", "half_width") for name, _ in layout_of(held).entries)
    freed = load_spec(dict(base, parameters={"half_width": {"free": True}}))
    layout = layout_of(freed)
    values = {name: np.full(size, 1.0) for name, size in layout.entries}
    values["half_width"] = np.array([0.17])
    with jax.enable_x64(True):
        robot, _ = robot_of(freed.robot, layout, layout.to_internal(layout.flatten(values)))
    np.testing.assert_allclose(np.abs(np.asarray(robot.wheel_position)), [[0.2, 0.17]] * 4, rtol=1e-12)
    with pytest.raises(SpecError, match=r"\[parameters.half_width\] free: expected false while half_length is free"):
        load_spec(dict(base, parameters={"half_width": {"free": True}, "half_length": {"free": True}}))
    with pytest.raises(SpecError, match=r"\[parameters.wheel_distance\] free: expected false while half_length"):
        load_spec(dict(base, parameters={"wheel_distance": {"free": True}, "half_length": {"free": True}}))


def test_truth_of_the_layout_lengths_from_wheel_positions(tmp_path):
    from omnijax.identify.report import load_truth

    path = tmp_path / "truth.json"
    path.write_text('{"robot": {"mass": 9.0, "wheel_position": [[0.2, 0.15], [0.2, -0.15], [-0.2, 0.15], [-0.2, -0.15]]}}')
    truth = load_truth(path)
    assert truth["half_length"] == pytest.approx(0.2) and truth["half_width"] == pytest.approx(0.15)
    assert truth["wheel_distance[3]"] == pytest.approx(0.25)
