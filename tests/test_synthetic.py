"""omnijax.synthetic and ``omnijax simulate``: physics consistency, noise, determinism, samples.

Every simulated log here shares one sample layout (4 s, 1 ms steps, joints at 1 kHz, poses at
100 Hz, 4 wheels), so the rollout compiles once for the module. Joints at the simulation rate
mean every applied torque is logged, and the forward model can be re-run from the log itself.
"""

import copy
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax import odometry, simulate, step, synthetic, wheel_speeds_world, wrench_matrix
from omnijax.cli import main
from omnijax.errors import SpecError
from omnijax.robot import effective_geometry

DATA = Path(__file__).resolve().parent.parent / "data"
SAMPLES = ("omni3", "omni3_short", "omni3_json", "omni4", "mecanum4")

# Re-simulating 4 s from the logged torques with one 1 ms RK4 step where the log was made with
# two 0.5 ms steps: the RK4 error near the friction kink (tanh over ±0.05 rad/s, crossed in a
# few ms) dominates; measured ~3e-8 m / rad, allowed 30x that.
INTEGRATION_TOL = 1e-6
# Wheel speeds of the re-simulated half-step state vs the logged ones: same error, divided by
# a wheel radius and differentiated once; measured ~7e-7 rad/s.
SPEED_TOL = 2e-5
# An estimated standard deviation from n independent samples has relative error 1/sqrt(2n):
# with n >= 800 that is 2.5 %; allowed 4 of those.
STD_RTOL = 0.10
# Read-back digest means vs truth: float64 round-off (quaternion -> yaw), far below the noise.
DIGEST_RTOL = 1e-9

ZERO_NOISE = {
    "pose_position_m": 0.0,
    "pose_angle_rad": 0.0,
    "wheel_angle_rad": 0.0,
    "wheel_speed_rad_s": 0.0,
    "effort_nm": 0.0,
}
NOISE = {
    "pose_position_m": 1e-3,
    "pose_angle_rad": 2e-3,
    "wheel_angle_rad": 5e-4,
    "wheel_speed_rad_s": 0.02,
    "effort_nm": 0.01,
}
BASE = {
    "duration_s": 4.0,
    "sim_dt_s": 0.001,
    "rates": {"joint_hz": 1000.0, "pose_hz": 100.0},
    "robot": {
        "layout": "omni",
        "n_wheels": 4,
        "wheel_distance": 0.25,
        "wheel_radius": [0.060, 0.0603, 0.0598, 0.0601],
        "mass": 15.0,
        "inertia": 0.42,
        "rolling_friction": 1.5e-3,
        "wheel_inertia": 3e-4,
        "viscous_friction": 0.01,
    },
    "drive": {"start_pose": [0.3, -0.2, 2.9], "ramp_s": 1.0, "max_frequency_hz": 1.5, "spin_rate_rad_s": 0.5},
    "controller": {"internal_torque_nm": 0.3},
    "clock": {"offset_s": 0.004},
    "noise": ZERO_NOISE,
}
MECANUM = {
    "layout": "mecanum",
    "half_length": 0.2,
    "half_width": 0.15,
    "wheel_radius": 0.05,
    "mass": 10.0,
    "inertia": 0.29,
    "rolling_friction": 2e-3,
    "wheel_inertia": 2.5e-4,
    "viscous_friction": 0.01,
}


def _spec(robot=None, noise=None, **sections):
    """BASE with a robot and noise section replaced and other sections updated."""
    spec = copy.deepcopy(BASE)
    if robot is not None:
        spec["robot"] = dict(robot)
    if noise is not None:
        spec["noise"] = dict(noise)
    for section, values in sections.items():
        spec.setdefault(section, {}).update(values)
    return spec


@pytest.fixture(scope="module", params=["omni4", "mecanum4"])
def clean(request):
    spec = _spec(robot=MECANUM if request.param == "mecanum4" else None)
    log, truth = synthetic.make_log(spec, seed=7)
    robot = synthetic.build_robot(synthetic.parse_spec(spec), dtype=jnp.float64)
    return spec, log, truth, robot


def _resimulate(robot, log, dt):
    """Forward model from the first logged pose, at rest, under the logged torques."""
    poses, rates = simulate(robot, log.pose.pose[0], jnp.zeros(3), log.joints.effort, dt)
    return np.asarray(poses), np.asarray(rates)


def test_logged_torques_drive_the_forward_model_to_the_logged_poses(clean):
    spec, log, _, robot = clean
    dt = spec["sim_dt_s"]
    poses, _ = _resimulate(robot, log, dt)
    every = round(1.0 / (spec["rates"]["pose_hz"] * dt))
    assert poses.shape[0] == log.pose.time.size * every
    np.testing.assert_allclose(poses[::every], log.pose.pose, rtol=0, atol=INTEGRATION_TOL)
    # the log is not trivially still: it moved and turned
    assert np.ptp(log.pose.pose[:, :2], axis=0).min() > 0.05
    assert np.ptp(log.pose.pose[:, 2]) > 0.5


def test_wheel_speeds_and_angles_come_from_the_body_motion(clean):
    spec, log, _, robot = clean
    dt = spec["sim_dt_s"]
    poses, rates = _resimulate(robot, log, dt)
    mid_pose, speeds, dead = _mid_step_check(robot, poses, rates, log.joints.effort, log.joints.position, dt)
    np.testing.assert_allclose(log.joints.velocity, speeds, rtol=0, atol=SPEED_TOL)
    # dead reckoning from the logged angles retraces the motion (exact arcs over 1 ms)
    np.testing.assert_allclose(dead, mid_pose, rtol=0, atol=INTEGRATION_TOL)


@jax.jit
def _mid_step_jit(robot, poses, rates, torques, angles, dt):
    # joints are sampled at the middle of each step: half a step from the re-simulated state
    mid_pose, mid_rate = step(robot, poses, rates, torques, 0.5 * dt)
    return mid_pose, wheel_speeds_world(robot, mid_pose, mid_rate), odometry(robot, angles, mid_pose[0])


def _mid_step_check(*args):
    return tuple(np.asarray(a) for a in _mid_step_jit(*args))


def test_joint_stamps_carry_the_clock_offset_and_half_step_phase(clean):
    spec, log, truth, _ = clean
    dt = spec["sim_dt_s"]
    k = np.arange(log.joints.time.size)
    np.testing.assert_allclose(log.joints.time, k * dt + 0.5 * dt + 0.004, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log.pose.time, np.arange(log.pose.time.size) / 100.0, rtol=0, atol=1e-12)
    assert truth["clock_offset_s"] == 0.004 and truth["joint_sample_phase_s"] == 0.5 * dt
    assert log.time_origin_ns == 1_700_000_000_000_000_000
    assert -np.pi < log.pose.pose[0, 2] <= np.pi  # as a reader unwrapping quaternions returns it


def test_internal_torques_move_nothing_and_lie_in_the_null_space(clean):
    spec, log, _, robot = clean
    quiet = _spec(robot=spec["robot"], controller={"internal_torque_nm": 0.0})
    log0, _ = synthetic.make_log(quiet, seed=7)
    np.testing.assert_allclose(log.pose.pose, log0.pose.pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log.joints.velocity, log0.joints.velocity, rtol=0, atol=1e-10)
    internal = log.joints.effort - log0.joints.effort
    rms = np.sqrt(np.mean(internal**2))
    assert 0.1 < rms < 0.6  # asked for 0.3 N·m per wheel, a random sum of 5 sines over 4 s
    _, rho, _ = effective_geometry(robot)
    wrench = internal / np.asarray(rho) @ np.asarray(wrench_matrix(robot)).T
    assert np.abs(wrench).max() < 1e-9 * rms


def test_noise_statistics_match_the_spec(clean):
    spec, log, _, _ = clean
    noisy_spec = copy.deepcopy(spec)
    noisy_spec["noise"] = NOISE
    noisy, _ = synthetic.make_log(noisy_spec, seed=7)
    checks = [
        (noisy.pose.pose[:, :2] - log.pose.pose[:, :2], NOISE["pose_position_m"]),
        (noisy.pose.pose[:, 2] - log.pose.pose[:, 2], NOISE["pose_angle_rad"]),
        (noisy.joints.position - log.joints.position, NOISE["wheel_angle_rad"]),
        (noisy.joints.velocity - log.joints.velocity, NOISE["wheel_speed_rad_s"]),
        (noisy.joints.effort - log.joints.effort, NOISE["effort_nm"]),
    ]
    for error, sigma in checks:
        n = error.size
        assert np.std(error) == pytest.approx(sigma, rel=STD_RTOL)
        assert abs(np.mean(error)) < 5 * sigma / np.sqrt(n)
    # independent streams: pose noise uncorrelated with effort noise
    e = (noisy.joints.effort - log.joints.effort)[::10, 0][: noisy.pose.time.size]
    p = (noisy.pose.pose - log.pose.pose)[: e.size, 0]
    assert abs(np.corrcoef(e, p)[0, 1]) < 5 / np.sqrt(e.size)


def test_same_seed_same_log_and_vmap_equals_one_by_one():
    spec = _spec(noise=NOISE)
    a, truth_a = synthetic.make_log(spec, seed=5)
    b, _ = synthetic.make_log(spec, seed=5)
    c, _ = synthetic.make_log(spec, seed=6)
    for name in ("position", "velocity", "effort"):
        np.testing.assert_array_equal(getattr(a.joints, name), getattr(b.joints, name))
    np.testing.assert_array_equal(a.pose.pose, b.pose.pose)
    assert np.abs(a.joints.effort - c.joints.effort).max() > 0.01
    batch = synthetic.make_logs(spec, [5, 6])
    np.testing.assert_allclose(batch[0][0].joints.effort, a.joints.effort, rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch[1][0].pose.pose, c.pose.pose, rtol=0, atol=1e-12)
    assert batch[0][1]["signals"]["joints"]["effort_mean"] == pytest.approx(
        truth_a["signals"]["joints"]["effort_mean"], rel=1e-12
    )


def test_a_drive_seed_shares_the_trajectory_across_noise_seeds():
    spec = _spec(drive={"seed": 11}, controller={"internal_torque_nm": 0.0})
    a, ta = synthetic.make_log(spec, seed=1)
    b, tb = synthetic.make_log(spec, seed=2)
    np.testing.assert_allclose(a.pose.pose, b.pose.pose, rtol=0, atol=1e-12)
    assert ta["drive_seed"] == tb["drive_seed"] == 11


def test_heading_starts_within_one_turn_and_encoders_quantise():
    counts = 1024
    quantum = 2 * np.pi / counts
    spec = _spec(drive={"start_pose": [0.0, 0.0, 4.0]}, noise=dict(ZERO_NOISE, encoder_counts_per_rev=counts))
    log, _ = synthetic.make_log(spec, seed=7)
    base, _ = synthetic.make_log(_spec(drive={"start_pose": [0.0, 0.0, 4.0]}), seed=7)
    assert log.pose.pose[0, 2] == pytest.approx(4.0 - 2 * np.pi, abs=1e-12)
    error = log.joints.position - base.joints.position
    assert np.abs(error).max() <= quantum / 2 + 1e-12
    assert np.std(error) == pytest.approx(quantum / np.sqrt(12), rel=STD_RTOL)
    np.testing.assert_allclose(np.round(log.joints.position / quantum), log.joints.position / quantum, atol=1e-9)


def test_drive_respects_its_bounds(clean):
    spec, _, truth, _ = clean
    drive = synthetic.parse_spec(spec)["drive"]
    motion = truth["motion"]
    # the controller tracks the reference to a few per cent (from rest, PD at 5 rad/s)
    assert motion["max_speed_m_s"] <= 1.05 * drive["max_speed_m_s"]
    assert motion["max_rate_rad_s"] <= 1.05 * drive["max_rate_rad_s"]


def test_dropouts_remove_messages():
    spec = _spec(dropouts={"pose_fraction": 0.2, "joint_windows": [[1.0, 1.5]]})
    log, truth = synthetic.make_log(spec, seed=3)
    true_joint = log.joints.time - 0.004
    assert not np.any((true_joint >= 1.0) & (true_joint < 1.5))
    assert log.joints.time.size == 4000 - 500
    kept = log.pose.time.size / 400
    assert 0.7 < kept < 0.9
    assert truth["signals"]["pose"]["count"] == log.pose.time.size


def test_truth_holds_the_parameters_and_the_spec(clean):
    spec, log, truth, robot = clean
    assert truth["spec"] == synthetic.parse_spec(spec)
    assert truth["robot"]["mass"] == float(robot.mass)
    np.testing.assert_allclose(truth["robot"]["wheel_radius"], np.asarray(robot.wheel_radius))
    assert truth["signals"] == synthetic.signal_digest(log)
    assert truth["noise"]["effort_nm"] == 0.0
    json.dumps(truth)  # JSON-ready


@pytest.mark.parametrize(
    "spec,key",
    [
        ({"robot": {"masss": 3.0}}, "robot.masss"),
        ({"duration": 3.0}, "duration"),
        ({"noise": {"effort_nm": -1.0}}, "noise.effort_nm"),
        ({"robot": {"mass": "heavy"}}, "robot.mass"),
        ({"robot": {"half_length": 0.2}}, "robot.half_length"),
        ({"robot": {"wheel_radius": [0.05, 0.05]}}, "robot.wheel_radius"),
        ({"robot": {"layout": "tank"}}, "robot.layout"),
        ({"robot": {"builder": "omni", "layout": "omni"}}, "robot.builder"),
        ({"rates": {"pose_hz": 120.0}}, "rates.pose_hz"),
        ({"robot": {"layout": "seed", "alpha": [0.0, 0.0, 0.0], "wheel_distance": 0.2}}, "robot.layout"),
        ({"drive": {"spin_rate_rad_s": 5.0}}, "drive.spin_rate_rad_s"),
        ({"dropouts": {"pose_windows": [[2.0, 1.0]]}}, "dropouts.pose_windows[0]"),
        ({"seed": -1}, "seed"),
        ({"effort": {"source": "current"}}, "effort.torque_constant"),
        ({"effort": {"source": "amps"}}, "effort.source"),
        ({"effort": {"source": "duty", "torque_constant": 0.02, "resistance": 1.0, "back_emf": 0.02}},
         "effort.supply_voltage"),
        ({"effort": {"source": "current", "torque_constant": [0.02, 0.02]}}, "effort.torque_constant"),
        ({"effort": {"resistance": 1.0}}, "effort.resistance"),
    ],
)
def test_spec_errors_name_the_key(spec, key):
    with pytest.raises(SpecError) as error:
        synthetic.build_robot(synthetic.parse_spec(spec))
    assert str(error.value).startswith(f"{key}")


def test_deprecated_builder_key_gives_a_note_and_the_same_spec():
    old = dict(MECANUM)
    old["builder"] = old.pop("layout")
    notes = []
    parsed = synthetic.parse_spec(_spec(robot=old), notes=notes)
    assert notes == ['robot.builder is deprecated: write layout = "mecanum"']
    assert parsed == synthetic.parse_spec(_spec(robot=MECANUM), notes=notes)
    assert len(notes) == 1 and "builder" not in parsed["robot"]
    with pytest.warns(FutureWarning, match="robot.builder is deprecated"):
        synthetic.parse_spec(_spec(robot=old))


def test_written_samples_read_back_as_their_truth():
    from omnijax.logs import read_log

    for name in SAMPLES:
        path = DATA / f"{name}.mcap"
        assert path.stat().st_size < 2_000_000
        truth = json.loads((DATA / f"{name}.truth.json").read_text())
        digest = synthetic.signal_digest(read_log(path))
        assert digest["joints"]["names"] == truth["signals"]["joints"]["names"]
        for stream in ("joints", "pose"):
            for field, value in truth["signals"][stream].items():
                if field == "names":
                    continue
                assert digest[stream][field] == pytest.approx(value, rel=DIGEST_RTOL, abs=DIGEST_RTOL), (name, field)
        assert truth["spec"] == synthetic.load_spec(DATA / f"{name}.toml")


def test_short_sample_is_up_to_date_with_the_code():
    from omnijax.logs import read_log

    log, _ = synthetic.make_log(synthetic.load_spec(DATA / "omni3_short.toml"))
    read = read_log(DATA / "omni3_short.mcap")
    shift = (log.time_origin_ns - read.time_origin_ns) / 1e9
    np.testing.assert_allclose(read.joints.time, log.joints.time + shift, rtol=0, atol=1e-9)
    np.testing.assert_allclose(read.joints.effort, log.joints.effort, rtol=0, atol=1e-9)
    np.testing.assert_allclose(read.pose.pose, log.pose.pose, rtol=0, atol=1e-9)


def _write_toml(path, text):
    path.write_text(text)
    return path


SPEC_TOML = """
name = "cli"
duration_s = 4.0
[robot]
n_wheels = 4
wheel_distance = 0.25
wheel_radius = 0.06
mass = 15.0
inertia = 0.42
rolling_friction = 1.5e-3
wheel_inertia = 3e-4
viscous_friction = 0.01
[rates]
joint_hz = 1000.0
[drive]
ramp_s = 1.0
"""


def test_cli_writes_the_log_and_its_truth(tmp_path, capsys):
    from omnijax.logs import read_log

    spec = _write_toml(tmp_path / "s.toml", SPEC_TOML)
    out = tmp_path / "run.mcap"
    assert main(["simulate", "--spec", str(spec), "--out", str(out), "--seed", "4", "--encoding", "json"]) == 0
    truth = json.loads((tmp_path / "run.truth.json").read_text())
    assert truth["seed"] == 4 and truth["file"]["encoding"] == "json"
    log = read_log(out)
    assert log.joints.time.size == truth["signals"]["joints"]["count"] == 4000
    assert "wrote" in capsys.readouterr().err


def test_cli_bad_spec_exits_2_naming_the_key(tmp_path, capsys):
    spec = _write_toml(tmp_path / "bad.toml", SPEC_TOML.replace("mass = 15.0", "mas = 15.0"))
    assert main(["simulate", "--spec", str(spec), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "robot.mas: unknown key" in err and "bad.toml" in err
    assert not (tmp_path / "x.mcap").exists()
    assert main(["simulate", "--spec", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "none.toml: no such file" in capsys.readouterr().err  # the same words as every spec reader
    broken = _write_toml(tmp_path / "broken.toml", "[robot\nmass = 1")
    assert main(["simulate", "--spec", str(broken), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
