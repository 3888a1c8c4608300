"""Capability sweeps: largest feasible speed and acceleration scales, envelopes, and their spec and CLI.

Oracles: a numpy first-crossing search (a geometric grid over s, then bisection) on torques from
``tests/reference.py`` (the model written apart, per sample, in the world frame); the sweep
kernel ``omnijax.sweep.evaluate`` on the trajectories time-scaled by hand (the scale found is
the edge of its feasibility); closed forms of the envelope (top speed ω_max / max_i |K_i d|, the
motor's no-load speed V/(k_e G), B / max_i |T_i| from rest); vmap == loop.
"""

import json
import math

import jax
import numpy as np
import pytest

from omnijax import mecanum, omni
from omnijax.actuators import make_actuator
from omnijax.errors import InputError
from omnijax.robot import from_seed
from omnijax.sweep import Limits, Trajectories, circles, concatenate, evaluate, pad_robots, sines
from omnijax.sweep.capability import DriveLimits, capability, drive_limits, envelopes, first_crossing
from tests import reference

# float64 throughout (conftest). Both searches bisect to the last bits; they differ by the order
# in which the terms of T are summed (~1e-15 relative), which moves a crossing by about that over
# the slope of |T| there: 1e-8 leaves room for shallow crossings.
RTOL = 1e-8
# The same crossing seen through the sweep kernel: its tanh (omnijax.dynamics.fast_tanh) is
# within 6 ulp of jnp.tanh, and the scales ± this margin must fall on either side of its
# feasibility edge.
EDGE = 1e-6
# The reference's grid before its bisection: fine enough that no infeasible window of these
# smooth trajectories falls between two points (checked: halving it changes nothing).
GRID = np.geomspace(1e-3, 1e2, 3000)
DT = 0.02
DURATION = 1.0

MOTOR = dict(torque_constant=0.03, gear_ratio=10.0, efficiency=0.8, resistance=1.5, back_emf=0.03)


def _robots():
    rng = np.random.default_rng(7)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 5))
    return [
        omni(3, 0.05, 0.2, 10.0, rolling_friction=0.004, wheel_inertia=1e-3, viscous_friction=0.02),
        mecanum(0.2, 0.15, 0.04, 8.0, wheel_inertia=2e-4, rolling_friction=0.003),
        from_seed(angles, rng.uniform(0.15, 0.25, 5), rng.uniform(0.04, 0.06, 5), 12.0,
                  rolling_friction=[0.01, 0.0, 0.02, 0.01, 0.005], wheel_inertia=5e-4, viscous_friction=0.01),
        omni(6, 0.06, 0.25, 15.0, rolling_friction=0.002, angle_offset=0.3),
    ]


def _trajectories():
    return concatenate([sines(3, DURATION, DT, amplitude=(0.4, 0.4, 0.8), frequency=(0.3, 1.0), seed=3),
                        circles(1, DURATION, DT, radius=0.6, speed=0.8, heading="spin", spin_rate=1.5)])


def _limits():
    actuator = make_actuator("voltage", 1, **MOTOR)
    return drive_limits(Limits(max_wheel_speed=60.0, max_torque=1.2), actuator, max_current=4.0, max_voltage=12.0)


def _reference_parts(robot, trajectories, j):
    """(T, N) the s²-part of the torque and the wheel speeds at s = 1, from the numpy reference."""
    frictionless = robot.replace(rolling_friction=0.0 * np.asarray(robot.rolling_friction),
                                 viscous_friction=0.0 * np.asarray(robot.viscous_friction))
    pose, rate, accel = (np.asarray(getattr(trajectories, k)[j]) for k in ("pose", "rate", "accel"))
    inertial = np.stack([reference.wheel_torques(frictionless, p, q, a) for p, q, a in zip(pose, rate, accel)])
    speeds = np.stack([reference.wheel_speeds_world(robot, p, q) for p, q in zip(pose, rate)])
    return inertial, speeds


def _reference_scale(robot, inertial, speeds, damping, bound):
    """The first s at which some |s² L + friction(s ω) + c s ω| reaches B: grid, then bisection."""

    def crossed(s):
        s = np.asarray(s)[..., None, None]
        torque = s**2 * inertial + reference.friction(robot, s * speeds) + damping * s * speeds
        return np.any(np.abs(torque) >= bound, axis=(-1, -2))

    hits = crossed(GRID)
    if not hits.any():
        return math.inf
    first = int(np.argmax(hits))
    low, high = (0.0 if first == 0 else GRID[first - 1]), GRID[first]
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        low, high = (low, middle) if crossed(middle) else (middle, high)
    return high


@pytest.fixture(scope="module")
def lines():
    """Robots, trajectories, the three lines and their capability (one compilation for the module)."""
    robots, trajectories, limits = _robots(), _trajectories(), _limits()
    return robots, trajectories, limits, capability(robots, trajectories, limits=limits, dtype=np.float64)


def test_speed_scale_matches_a_numpy_bisection_with_friction_and_a_voltage_line(lines):
    robots, trajectories, limits, result = lines
    assert limits.names == ("torque", "current", "voltage")
    assert result.limit_names == ("wheel_speed", "torque", "current", "voltage")
    binding = set()
    for i, robot in enumerate(robots):
        for j in range(trajectories.count):
            inertial, speeds = _reference_parts(robot, trajectories, j)
            by_speed = 60.0 / np.max(np.abs(speeds))
            expected = [by_speed] + [_reference_scale(robot, inertial, speeds, c, b)
                                     for c, b in zip(limits.damping, limits.bound)]
            np.testing.assert_allclose(result.limit_scales[i, j], expected, rtol=RTOL)
            binding.add(result.limit_names[result.binding[i, j]])
    np.testing.assert_allclose(result.speed_scale, result.limit_scales.min(axis=2), rtol=0)
    np.testing.assert_array_equal(result.metrics["speed_scale"], result.speed_scale.min(axis=1))
    assert len(binding) >= 2  # the set exercises more than one limit


def test_the_scales_are_the_edges_of_the_sweep_kernels_feasibility():
    robots, trajectories = _robots(), _trajectories()
    limits = Limits(max_wheel_speed=50.0, max_torque=0.8)
    # The sweep kernel checks speed and torque alone: current and voltage lines out of reach
    # (the same three lines as the module's fixture, so the same compiled kernel).
    loose = drive_limits(limits, make_actuator("voltage", 1, **MOTOR), max_current=1e9, max_voltage=1e9)
    result = capability(robots, trajectories, limits=loose, dtype=np.float64)
    assert set(result.limit_names[k] for k in result.binding.ravel()) <= {"wheel_speed", "torque"}
    padded, mask = pad_robots(robots, dtype=np.float64)
    n = trajectories.count
    below, above = 1.0 - EDGE, 1.0 + EDGE
    pose, rate, accel = (np.tile(np.asarray(getattr(trajectories, k)), (2, 1, 1)) for k in ("pose", "rate", "accel"))
    for i in range(len(robots)):
        one = jax.tree.map(lambda x: x[i:i + 1], padded)
        # Speed scale: every trajectory time-scaled by s*(1 ∓ EDGE), all in one call of the kernel.
        s = np.concatenate([result.speed_scale[i] * below, result.speed_scale[i] * above])[:, None, None]
        scaled = Trajectories(pose, s * rate, s**2 * accel, trajectories.dt)
        feasible = evaluate(one, scaled, mask=mask[i:i + 1], limits=limits, per_trajectory=True,
                            dtype=np.float64).per_trajectory["feasible"][0]
        np.testing.assert_array_equal(feasible, [True] * n + [False] * n)
        # Acceleration scale: the accelerations alone scaled, against the torque limit (every
        # trajectory here is within the speed limit as given: the scale is positive and finite).
        a = np.concatenate([result.accel_scale[i] * below, result.accel_scale[i] * above])[:, None, None]
        assert np.all(np.isfinite(a) & (a > 0))
        at_speed = Trajectories(pose, rate, a * accel, trajectories.dt)
        torque = evaluate(one, at_speed, mask=mask[i:i + 1], limits=limits, per_trajectory=True,
                          dtype=np.float64).per_trajectory["peak_torque"][0]
        assert np.all(torque[:n] <= 0.8) and np.all(torque[n:] > 0.8)


def test_first_crossing_takes_the_first_of_two_windows_and_closed_forms():
    # Columns (one call): u(s) = −s² + 3 s + 0.9 tanh(100 s) against B = 2 rises to 2 at s₁ < 1,
    # comes back below and then falls through −2: the first crossing is s₁, not the end of the
    # later feasible window. Without the tanh term the crossings are the quadratic's roots:
    # 2 s² + s = 3 → 1; braking −s² + 0.5 s = −1 → (0.5 + √4.25)/2; 8 s² = 8 → 1. Rolling
    # friction below the bound and nothing else: never.
    inertial = np.array([-1.0, 2.0, -1.0, 8.0, 0.0])
    omega = np.array([1.0, 1.0, 1.0, 0.0, 1.0])
    rolling = np.array([0.9, 0.0, 0.0, 0.0, 0.5])
    damping = np.array([3.0, 1.0, 0.5, 0.0, 0.0])
    bound = np.array([2.0, 3.0, 1.0, 8.0, 1.0])
    width = np.array([100.0, 20.0, 20.0, 20.0, 20.0])
    found = np.asarray(first_crossing(inertial, omega, rolling, damping, bound, width))
    grid = np.linspace(0, 4, 400001)
    u = -grid**2 + 3 * grid + 0.9 * np.tanh(100 * grid)
    assert found[0] == pytest.approx(grid[np.argmax(np.abs(u) >= 2.0)], abs=2e-5) and found[0] < 1.0
    np.testing.assert_allclose(found[1:4], [1.0, (0.5 + math.sqrt(4.25)) / 2, 1.0], rtol=1e-14)
    assert math.isinf(found[4])


def test_one_call_equals_a_loop_over_robots(lines):
    robots, trajectories, limits, together = lines
    alone = capability(robots, trajectories, limits=limits, dtype=np.float64, chunk_robots=1)  # a call each
    np.testing.assert_allclose(together.limit_scales, alone.limit_scales, rtol=1e-12)
    np.testing.assert_allclose(together.accel_scale, alone.accel_scale, rtol=1e-12)
    # Envelopes: each robot's rows do not depend on its place in the batch (the order reversed,
    # one compilation for both calls).
    envelope = envelopes(robots, limits=limits, directions=8, dtype=np.float64)
    backwards = envelopes(robots[::-1], limits=limits, directions=8, dtype=np.float64)
    np.testing.assert_allclose(envelope.speed, backwards.speed[::-1], rtol=1e-12)
    # At the top speed the binding wheel sits on its line: 0 acceleration to rounding there.
    np.testing.assert_allclose(envelope.accel_at, backwards.accel_at[::-1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(envelope.brake_at, backwards.brake_at[::-1], rtol=1e-12, atol=1e-12)


def _unit_speeds(robot, directions):
    """(D, N) wheel speeds per m/s along each body direction (the reference, pose 0)."""
    return np.stack([reference.wheel_speeds_world(robot, np.zeros(3), np.array([math.cos(t), math.sin(t), 0.0]))
                     for t in directions])


ENVELOPE_ROBOTS = (omni(3, 0.05, 0.2, 10.0), omni(4, 0.04, 0.2, 10.0, angle_offset=0.2), mecanum(0.2, 0.15, 0.05, 9.0))


def test_envelope_top_speeds_are_the_closed_forms():
    robots = list(ENVELOPE_ROBOTS)
    # The wheel speed alone binds (a torque line out of reach keeps the one compiled kernel).
    speed_only = envelopes(robots, limits=Limits(max_wheel_speed=40.0, max_torque=1e9), directions=12,
                           dtype=np.float64)
    actuator = make_actuator("voltage", 1, **MOTOR)
    no_load = 12.0 / (MOTOR["back_emf"] * MOTOR["gear_ratio"])  # rad/s at the wheel
    voltage = envelopes(robots, limits=drive_limits(None, actuator, max_voltage=12.0), directions=12,
                        dtype=np.float64)
    for i, robot in enumerate(robots):
        peak = np.max(np.abs(_unit_speeds(robot, speed_only.directions)), axis=1)
        np.testing.assert_allclose(speed_only.speed[i], 40.0 / peak, rtol=1e-12)
        np.testing.assert_allclose(voltage.speed[i], no_load / peak, rtol=RTOL)
        spin = reference.wheel_speeds_world(robot, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        assert speed_only.yaw_rate[i] == pytest.approx(40.0 / np.max(np.abs(spin)), rel=1e-12)
    np.testing.assert_allclose(speed_only.metrics["speed_all_directions"], speed_only.speed.min(axis=1))


def test_envelope_with_friction_and_accelerations_against_the_reference():
    robot = omni(4, 0.05, 0.2, 10.0, rolling_friction=0.004, viscous_friction=0.02, wheel_inertia=1e-3)
    bound = 1.0
    # Checked on the first robot; the others make the batch of the closed-form test (one compilation).
    envelope = envelopes([robot, *ENVELOPE_ROBOTS[1:]], limits=Limits(max_torque=bound), directions=12, speeds=9,
                         dtype=np.float64)
    rolling = 10.0 * reference.GRAVITY * 0.004 / 4
    for d, theta in enumerate(envelope.directions):
        direction = np.array([math.cos(theta), math.sin(theta), 0.0])
        per_speed = reference.wheel_speeds_world(robot, np.zeros(3), direction)
        # Top speed: the first wheel whose b|ω| + C tanh(|ω|/ε) reaches B (bisection here).
        low, high = 0.0, 100.0
        for _ in range(200):
            middle = 0.5 * (low + high)
            torque = 0.02 * middle * np.abs(per_speed) + rolling * np.tanh(middle * np.abs(per_speed) / 0.05)
            low, high = (low, middle) if np.max(torque) >= bound else (middle, high)
        assert envelope.speed[0, d] == pytest.approx(high, rel=RTOL)
        per_accel = reference.wheel_torques(robot.replace(rolling_friction=0.0, viscous_friction=0.0), np.zeros(3),
                                            np.zeros(3), direction)
        assert envelope.accel[0, d] == pytest.approx(bound / np.max(np.abs(per_accel)), rel=1e-12)
        for k, v in enumerate(envelope.speeds[0, d]):
            rest = reference.friction(robot, v * per_speed)
            # Largest α with |α T₁ + rest| ≤ B on every wheel (T₁ the torque per m/s² along θ).
            up = np.min([(bound - np.sign(t) * h) / abs(t) for t, h in zip(per_accel, rest) if t != 0])
            down = np.min([(bound + np.sign(t) * h) / abs(t) for t, h in zip(per_accel, rest) if t != 0])
            assert envelope.accel_at[0, d, k] == pytest.approx(max(up, 0.0), rel=1e-9, abs=1e-12)
            assert envelope.brake_at[0, d, k] == pytest.approx(max(down, 0.0), rel=1e-9, abs=1e-12)


def test_limits_are_checked_with_errors_that_name_the_argument():
    with pytest.raises(InputError, match="limits.max_current: needs a motor model"):
        drive_limits(Limits(), None, max_current=3.0)
    with pytest.raises(InputError, match="limits.max_voltage: needs an actuator of kind 'voltage'"):
        drive_limits(None, make_actuator("current", 3, torque_constant=0.02), max_voltage=12.0)
    with pytest.raises(InputError, match="limits.max_current: expected a number > 0, got -1"):
        drive_limits(None, make_actuator("current", 3, torque_constant=0.02), max_current=-1.0)
    with pytest.raises(InputError, match="actuator.gear_ratio: expected one motor for every wheel"):
        drive_limits(None, make_actuator("current", 3, torque_constant=0.02, gear_ratio=[10, 10, 12]),
                     max_current=2.0)
    with pytest.raises(InputError, match="limits.max_wheel_speed: expected a number > 0"):
        DriveLimits(max_wheel_speed=0.0)
    with pytest.raises(InputError, match="limits.torque: expected a finite bound > 0"):
        DriveLimits(names=("torque",), damping=(0.0,), bound=(-1.0,))
    with pytest.raises(InputError, match="limits: expected a DriveLimits or a Limits, got dict"):
        capability([omni(3, 0.05, 0.2, 10.0)], _trajectories(), limits={"max_torque": 1.0})
    with pytest.raises(InputError, match="trajectories: expected a Trajectories, got list"):
        capability([omni(3, 0.05, 0.2, 10.0)], [1, 2])
    with pytest.raises(InputError, match="directions: expected an integer >= 1, got 0"):
        envelopes([omni(3, 0.05, 0.2, 10.0)], directions=0)
    # A current limit through a gearbox: B = η G k_t i_max.
    lines = drive_limits(None, make_actuator("current", 4, torque_constant=0.02, gear_ratio=15.0, efficiency=0.9),
                         max_current=3.0)
    assert lines.names == ("current",) and lines.bound[0] == pytest.approx(0.9 * 15.0 * 0.02 * 3.0)


# ----------------------------------------------------------------------------- spec and command

CAPABILITY_SPEC = """
[robots]
layout = ["omni", "mecanum"]
n_wheels = [3, 4]
wheel_radius = 0.05
mass = 8.0
mass_per_wheel = 0.5
rolling_friction = 0.002
viscous_friction = 0.001

[trajectories]
duration = 1.0
rate = 50.0
[[trajectories.sines]]
count = 3
amplitude = [0.5, 0.5, 0.5]
frequency = [0.2, 0.8]

[limits]
max_wheel_speed = 80.0
max_torque = 0.6

[capability]
directions = 8
speeds = 4

[actuator]
torque_constant = 0.03
gear_ratio = 10.0
efficiency = 0.8
resistance = 1.5
back_emf = 0.03
max_current = 4.0
max_voltage = 12.0
"""


def _spec_dict(text=CAPABILITY_SPEC, **tables):
    import tomllib

    data = tomllib.loads(text)
    for name, table in tables.items():
        if table is None:
            data.pop(name, None)
        else:
            data[name] = table
    return data


def test_spec_capability_tables_and_their_errors():
    from omnijax.errors import SpecError
    from omnijax.sweep.spec import load_spec

    spec = load_spec(_spec_dict())
    assert spec.capability.metrics == ("speed_scale", "accel_scale", "envelope")
    assert spec.capability.limits.names == ("torque", "current", "voltage")
    # The voltage line of the [actuator] table: c = η k_t k_e G²/R, B = η G k_t V/R.
    assert spec.capability.limits.damping[2] == pytest.approx(0.8 * 0.03 * 0.03 * 100.0 / 1.5)
    assert spec.capability.limits.bound[2] == pytest.approx(0.8 * 10.0 * 0.03 * 12.0 / 1.5)
    assert spec.metric == "peak_torque"  # design metrics on by default: the old default ranking
    assert load_spec(_spec_dict(capability={"design_metrics": False})).metric == "speed_scale"
    cases = [
        (dict(capability={"bogus": 1}), "capability.bogus: unknown key"),
        (dict(capability={"metrics": ["speed"]}), "capability.metrics: expected a list of"),
        (dict(capability={"speeds": 1}), "capability.speeds: expected an integer >= 2"),
        (dict(capability=None), r"\[actuator\]: only used by a capability sweep"),
        (dict(actuator={"torque_constant": 0.03}), r"\[actuator\]: expected max_current or max_voltage"),
        (dict(actuator={"torque_constant": 0.03, "max_voltage": 12.0}),
         "actuator: resistance: expected a value in Ω"),
        (dict(actuator={"max_current": 3.0}), "actuator: torque_constant: expected a value in N·m/A"),
        (dict(actuator={"torque_constant": -1.0, "max_current": 3.0}), "actuator.torque_constant: expected a number > 0"),
        (dict(sweep={"metric": "top_speed"}, capability={"metrics": ["envelope"]}), "sweep.metric: expected one of"),
    ]
    for tables, message in cases:
        with pytest.raises(SpecError, match=message):
            load_spec(_spec_dict(**tables))
    robots = _spec_dict()["robots"]
    with pytest.raises(SpecError, match="robots.mass_per_wheel: expected a number >= 0"):
        load_spec(_spec_dict(robots={**robots, "mass_per_wheel": -0.1}))
    trajectories = _spec_dict()["trajectories"]
    with pytest.raises(SpecError, match=r"trajectories.logs\[0\].path: no such file"):
        load_spec(_spec_dict(trajectories={**trajectories, "logs": [{"path": "/nonexistent.mcap"}]}))
    with pytest.raises(SpecError, match=r"trajectories.logs\[0\].window: unknown key"):
        load_spec(_spec_dict(trajectories={**trajectories, "logs": [{"path": "x", "window": 1}]}))


def test_mass_tied_to_the_wheel_count():
    from omnijax.sweep.spec import build_robots, load_spec

    layouts, robots = build_robots(load_spec(_spec_dict()))
    assert [(layout["layout"], layout.get("n_wheels")) for layout in layouts] == [("omni", 3), ("omni", 4),
                                                                                ("mecanum", None)]
    for layout, robot in zip(layouts, robots):
        assert float(robot.mass) == pytest.approx(8.0 + 0.5 * robot.n_wheels) == layout["mass"]
        assert float(robot.inertia) == pytest.approx(0.5 * float(robot.mass) * float(
            np.max(np.linalg.norm(np.asarray(robot.wheel_position), axis=1))) ** 2)  # eq 2.2 of the total mass


def test_trajectories_from_a_recorded_log(tmp_path):
    from omnijax.logs import JointStates, Log, PoseTrack, write_log
    from omnijax.sweep.spec import build_trajectories, load_spec

    t = np.arange(0.0, 5.0, 0.01)  # a 100 Hz track of a known smooth pose
    pose = np.stack([0.5 * np.sin(0.8 * t), 0.3 * t, 0.2 * t**2 / 5.0], axis=1)
    zeros = np.zeros((t.size, 3))
    write_log(tmp_path / "run.mcap", Log(JointStates(t, zeros, zeros, zeros, ("a", "b", "c")), PoseTrack(t, pose)))
    spec_path = tmp_path / "s.toml"  # the log's path is resolved against the spec's folder
    spec_path.write_text('[trajectories]\nduration = 2.0\nrate = 50.0\n'
                         '[[trajectories.logs]]\npath = "run.mcap"\nsmoothing = 0.2\nstart = 0.5\n')
    spec = load_spec(str(spec_path))
    assert spec.trajectories["logs"][0]["path"] == str(tmp_path / "run.mcap")
    labels, windows = build_trajectories(spec, dtype=np.float64)
    assert windows.count == 2 and labels == ["log:run.mcap"] * 2  # (5 − 0.5) s holds two 2.02 s windows
    times = 0.5 + np.arange(2 * 101).reshape(2, 101) * 0.02
    exact = np.stack([0.5 * np.sin(0.8 * times), 0.3 * times, 0.04 * times**2], axis=-1)
    rate = np.stack([0.4 * np.cos(0.8 * times), 0.3 + 0 * times, 0.08 * times], axis=-1)
    accel = np.stack([-0.32 * np.sin(0.8 * times), 0 * times, 0.08 + 0 * times], axis=-1)
    # A cubic local fit over 0.2 s of a smooth track: errors of the fit's 4th-order term (and the
    # cubic resampling of 100 Hz samples) only, far below these bounds.
    np.testing.assert_allclose(windows.pose, exact, atol=1e-5)
    np.testing.assert_allclose(windows.rate, rate, atol=1e-4)
    np.testing.assert_allclose(windows.accel, accel, atol=1e-2)


def test_sweep_command_writes_capability_results(tmp_path, capsys):
    from omnijax.cli import main
    from omnijax.sweep.spec import build_robots, build_trajectories, load_spec

    path = tmp_path / "spec.toml"
    path.write_text(CAPABILITY_SPEC.replace("[capability]", "[capability]\ndesign_metrics = false"))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 0  # ranked by speed_scale (the default here)
    printed = capsys.readouterr().out
    assert "speed_scale [1]" in printed and "envelope.png" in printed
    document = json.loads((out / "sweep.json").read_text())
    section = document["capability"]
    assert section["limit_names"] == ["wheel_speed", "torque", "current", "voltage"]
    assert len(section["speed_scale"]) == 3 and len(section["speed_scale"][0]) == 3
    assert len(section["envelope"]["speed"][0]) == 8
    assert (out / "envelope.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "capability.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 3 and rows[0].startswith("layout_index,")
    # The same numbers as the library called directly (float32, the spec's dtype).
    spec = load_spec(str(path))
    _, robots = build_robots(spec)
    _, trajectories = build_trajectories(spec, dtype="float32")
    direct = capability(robots, trajectories, limits=spec.capability.limits, dtype=np.float32)
    np.testing.assert_allclose(section["speed_scale"], direct.speed_scale, rtol=1e-6)
    # A trajectory at rest reaches no limit at any scale: inf, bound by nothing, top speed 0.
    still = Trajectories(trajectories.pose.at[0].set(0.0), trajectories.rate.at[0].set(0.0),
                         trajectories.accel.at[0].set(0.0), trajectories.dt)
    resting = capability(robots, still, limits=spec.capability.limits, dtype=np.float32)
    assert np.all(np.isinf(resting.speed_scale[:, 0])) and np.all(resting.binding[:, 0] == -1)
    assert np.all(resting.top_speed[:, 0] == 0.0)
    np.testing.assert_allclose(resting.speed_scale[:, 1:], direct.speed_scale[:, 1:], rtol=1e-6)
    scales = [layout["speed_scale"] for layout in document["layouts"]]
    assert document["best"] == list(np.argsort(-np.asarray(scales), kind="stable"))[: len(document["best"])] or \
        all(not layout["meets_limits"] for layout in document["layouts"])
    assert "peak_torque" not in document["layouts"][0]  # design_metrics = false: the capability alone
