"""Simulated robot logs with known truth: the model drives a robot, sensors record it.

``make_log(spec, seed) -> (Log, truth)`` builds, in memory, what a real robot would log: wheel
joint states (angle, speed, torque) on the wheel computer's clock and a tracked pose on the
tracker's clock, both noisy, with optional dropouts. ``truth`` holds every parameter that made
it. ``omnijax simulate`` writes such a log as MCAP with ``truth.json`` beside it.

How a log is made
-----------------
1. A persistently exciting reference q_ref(t) = c + W(t) Σ_k a_k sin(2π f_k t + ψ_k) in x, y and
   φ (``n_sines`` frequencies per axis, one drawn log-uniformly in each of ``n_sines`` equal
   bins of log f between min_frequency_hz and max_frequency_hz; random phases; amplitudes
   ∝ f_k^(−amplitude_exponent): 1 gives every sine the same speed, smaller exponents put
   more acceleration in the fast sines), faded in from rest by the quintic ramp W over
   ``ramp_s``. The translation and the rotation are each scaled so that the bounds hold on the
   whole log: |x − c_x|, |y − c_y| ≤ amplitude_m, |(ẋ, ẏ)| ≤ max_speed_m_s,
   |(ẍ, ÿ)| ≤ max_accel_m_s2, |φ − c_φ| ≤ amplitude_rad, |φ̇| ≤ max_rate_rad_s,
   |φ̈| ≤ max_angular_accel_rad_s2. A steady turn at ``spin_rate_rad_s`` (faded in with the
   same ramp) may be added to φ: turning while translating excites the ω × v terms that
   tell the wheels' spin inertia apart from M and J (the amplitude bound then applies to
   the oscillation about the turn, the rate and acceleration bounds to the sum).
2. A computed-torque controller at the simulation rate 1/sim_dt_s: the inverse dynamics
   (``omnijax.wheel_torques``) of the commanded acceleration q̈_ref + kp (q_ref − q) +
   kd (q̇_ref − q̇), at the measured state — feed-forward and PD feedback mapped to the wheels
   through the model (the reference taken at the middle of the step the torque is held). For N > 3 wheels, internal torques are added: a smooth random signal
   (sums of sines up to ``internal_bandwidth_hz``, rms ``internal_torque_nm`` per wheel)
   projected onto the null space of A_b diag(1/ρ), so they move nothing (docs/model.md, eq 2.8).
3. The closed loop runs in a jitted ``lax.scan`` of the core's RK4 step
   (``omnijax.rollout.step``), torques held over each step of sim_dt_s. The controller
   computes step j's torque from the state at its start t_j and the reference at its middle
   t_j + dt/2, so the held torque is close to the value of a smooth torque at the middle of its
   step.
4. Sampling. Pose samples are the state at t = k / pose_hz. Joint samples are taken at the
   middle of a step, t = k / joint_hz + sim_dt_s/2, where the held torque is centred: the
   logged effort is the applied torque, the logged speed is ω = wheel_speeds_world(q, q̇) there
   and the logged angle is ∫ω dt from a random initial angle per wheel, integrated by the
   trapezoid rule on the simulation's (half-)steps: its error does not grow with time (it
   telescopes to about h²/12 · |Δω̇| ≈ 1e-6 rad), far below encoder noise. The joint stamps are the true sample times
   plus ``clock.offset_s`` (joint clock minus pose clock).
5. Noise, independent and Gaussian with the standard deviations of ``[noise]``: on x and y,
   on φ, on each wheel angle (after optional quantisation to ``encoder_counts_per_rev``, by
   rounding: adds a uniform error of std q/√12), speed and effort. The noise is drawn from
   standard normals in a fixed order, so two specs that differ only in noise levels give the
   same motion and noise that differs only in scale.
6. Dropouts remove messages: each independently with probability ``*_fraction``, and all
   whose true time falls in one of the ``*_windows``.
7. Optional streams, each where the spec has its table (they leave the rest of the log as it
   would be without them: their noise comes from random streams of their own):
   - ``[imu]``: sampled at the middle of a step (t = k / rate_hz + sim_dt_s/2), like the
     joints, from the state there and its acceleration under the held torque. Angular
     velocity (0, 0, ω + yaw-rate bias) + noise; specific force at the lever arm r in body
     axes, R(φ)ᵀ q̈ + α (−r_y, r_x) − ω² (r_x, r_y) + biases + noise on x, y and +g on z
     (planar: gravity along −z only); orientation the yaw quaternion of φ + offset + noise,
     or "not measured" (covariance[0] = −1). Stamped on the joint clock (or the pose clock).
   - ``[wheel_odometry]``: what the robot's drive controller publishes, on the joint clock at
     every encoder reading (no dropouts): the logged (noisy, quantised) wheel angles
     dead-reckoned with the kinematics of the controller's robot (radii and wheel positions
     scaled by its factors), from the zero pose in its ``odom`` frame (the frame's world pose is
     the true pose at the first reading, in the truth), and the body twist K⁺Δθ / Δt of
     each step (zero at the first reading).
   - ``[fused_pose]``: an EKF-like estimate on the same stamps: the wheel odometry's body
     velocity, the heading rate blended from the IMU's yaw rate (integrated at the IMU's rate,
     bias and noise kept) and the wheels' (``imu_weight``), and, every
     ``correction_period_s``, a pull of ``correction_gain`` toward a noisy true pose (an
     occasional absolute fix), the rest of the path carried along.
   An absolute pose at a low rate (a lidar localisation) is the tracked pose itself, with
   ``rates.pose_hz`` and ``[noise]`` set to it; ``log.write_pose = false`` leaves the tracked pose
   out of the log (wheels and IMU only).

Times in the Log are relative to ``Log.time_origin_ns`` = start_time_s (an epoch time, as ROS
stamps are), rounded to whole nanoseconds so that writing and reading the log keeps them
exactly. φ in the pose track is shifted by a multiple of 2π so that its first sample lies in
(−π, π], as a reader unwrapping quaternion yaws returns it.

Spec keys (a dict, as ``tomllib`` reads a TOML file; every key optional)
------------------------------------------------------------------------
Top level:
    name (str, "simulated"); seed (int ≥ 0, 0): noise, internal torques, initial wheel
    angles, and the drive unless ``drive.seed`` is set; duration_s (s, 60.0);
    sim_dt_s (s, 0.001): the simulation and controller step, it must divide both sample
    periods; start_time_s (s, 1.7e9): the epoch time of t = 0, ≥ |clock.offset_s|.
[robot]: the robot table of every spec (:mod:`omnijax.robot_table`), with these defaults
    layout ("omni" | "mecanum" | "custom" | "seed", "omni");
    omni: n_wheels (int ≥ 3, 3), wheel_distance (m, 0.2), angle_offset (rad, 0.0);
    mecanum: half_length (m, 0.2), half_width (m, 0.15);
    seed: alpha (list of N angles, rad, required), wheel_distance (m, 0.2, one or N values);
    custom: wheel_position (N [x, y] pairs, m, required), wheel_angle (N angles, rad,
    required);
    all: wheel_radius (m, 0.05, one or N values), mass (kg, 12.0), inertia (kg·m²; default
    ½ M R² of the farthest wheel), roller_angle (rad, one or N values; default the layout's),
    rolling_friction (m, 0.0, one or N values), wheel_inertia (kg·m², 0.0, one or N values),
    viscous_friction (N·m·s/rad, 0.0, one or N values), friction_width (rad/s, 0.05), gravity
    (m/s², 9.80665: the wheels' normal force M g / N);
    simulation only: joint_names (list of N str, wheel_0 ...). The old names ``builder``
    (for layout) and ``wheels`` (for n_wheels) are deprecated.
[drive]:
    kind ("sines"); start_pose ([x m, y m, φ rad], [0, 0, 0]): c; amplitude_m (0.5);
    amplitude_rad (1.5); max_speed_m_s (0.8); max_rate_rad_s (2.0); max_accel_m_s2 (2.0);
    max_angular_accel_rad_s2 (5.0); n_sines (int ≥ 1, 4); min_frequency_hz (0.05);
    max_frequency_hz (0.8); frequencies_hz (list, optional: the same frequencies for all
    three axes instead of random ones); amplitude_exponent (in [0, 2], 1.0);
    spin_rate_rad_s (rad/s, 0.0; |spin| < max_rate_rad_s); ramp_s
    (s > 0, 2.0); seed (int, optional: the
    drive's own seed, so that logs of different ``seed`` share one trajectory).
    An amplitude of 0 switches that motion off (a pure-translation log: amplitude_rad = 0).
[controller]:
    kp (1/s², 25.0); kd (1/s, 10.0); internal_torque_nm (N·m, 0.0); internal_bandwidth_hz
    (Hz, 1.0); internal_n_sines (int ≥ 1, 5).
[rates]:
    joint_hz (Hz, 100.0); pose_hz (Hz, 100.0).
[noise]: standard deviations
    pose_position_m (1e-3); pose_angle_rad (2e-3); wheel_angle_rad (5e-4);
    wheel_speed_rad_s (0.02); effort_nm (0.01); encoder_counts_per_rev (int ≥ 0, 0: none).
[effort]: what the joint states' effort field holds (``omnijax.actuators``; the fit spec's
    ``[torque]`` table takes the same keys)
    source ("torque" | "current" | "voltage" | "duty", "torque"); torque_constant (N·m/A);
    gear_ratio; efficiency; resistance (Ω); back_emf (V·s/rad); supply_voltage (V, for duty);
    offset; direction (±1): each one value or one per wheel, as the source needs them.
[clock]:
    offset_s (s, 0.0): the joint stream's clock minus the pose stream's clock (the
    ``offset`` of :func:`omnijax.signals.resample` that puts joints on the pose clock).
[dropouts]:
    joint_fraction, pose_fraction (in [0, 1), 0.0); joint_windows, pose_windows (lists of
    [start s, end s], []).
[log]: how ``omnijax simulate`` writes the file
    encoding ("ros2" | "json", "ros2"); pose_type ("pose_stamped" | "odometry" | "tf",
    "pose_stamped"); joint_topic (str, "/joint_states"); pose_topic (str, the writer's
    default for pose_type); frame_id (str, "world"); child_frame_id (str, "base_link");
    write_pose (bool, true: false writes no tracked pose).
[imu] (a log has an IMU only where the spec has this table, even empty):
    rate_hz (Hz, 200.0; a whole number of sim_dt_s); topic ("/imu/data"); frame_id
    ("imu_link"); clock ("joint" | "pose", "joint": the IMU's stamps carry clock.offset_s like
    the joints', or none like the pose's); lever_arm_m ([x, y] m, [0, 0]: the IMU from the
    centre of mass, body frame; its axes are the body's); yaw_rate_bias_rad_s (0.0);
    accel_bias_m_s2 ([x, y] m/s², [0, 0], body frame); gyro_noise_rad_s (2e-3) and
    accel_noise_m_s2 (0.02): σ per sample on each axis; orientation (bool, true: false marks
    it not measured); orientation_noise_rad (2e-3); orientation_offset_rad (0.0: the IMU's
    world frame turned from the pose's); gravity_m_s2 (9.80665).
[wheel_odometry] (a nav_msgs/Odometry, pose and twist, where the spec has this table):
    topic ("/wheel_odom"); frame_id ("odom"); wheel_radius_factor (1.0, one or N values: the
    controller's radii over the true ones); geometry_factor (1.0: its wheel positions over
    the true ones).
[fused_pose] (a nav_msgs/Odometry where the spec has this table):
    topic ("/odometry/filtered"); frame_id ("odom"); imu_weight (in [0, 1]; default 1 with an
    [imu] table, else 0; above 0 needs one); correction_period_s (s, 0.0: none);
    correction_gain (in (0, 1], 0.2); correction_position_m (0.02) and correction_angle_rad
    (0.01): the absolute fix's noise σ.
Every stream has a topic of its own (a clash is an error naming the key).

The truth of a log with any of these (or without the tracked pose) also has ``imu``,
``wheel_odometry`` and ``fused_pose`` (their settings; the controller's radii and positions;
the odom frame's world pose; the correction times), ``streams`` (each topic: its type, what it
is derived from, its clock offset to the pose clock) and ``sensor_parameters``, a flat table
in the fit's conventions: imu_yaw_rate_bias (rad/s), imu_accel_bias ([x, y] m/s²),
imu_lever_arm ([x, y] m), imu_time_offset (s, IMU clock minus joint clock).

An unknown key or a bad value raises :class:`omnijax.errors.SpecError` naming the key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import SpecError, read_toml
from omnijax.logs.types import ImuTrack, JointStates, Log, PoseTrack, TwistTrack
from omnijax.robot_table import parse_table, robot_from_table, wheel_count
from omnijax.robot import STANDARD_GRAVITY

__all__ = ["load_spec", "parse_spec", "build_robot", "make_log", "make_logs", "signal_digest"]


# --------------------------------------------------------------------------- the spec


def _number(low=None, high=None, *, low_open=False, high_open=False):
    def check(key, value):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SpecError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise SpecError(f"{key}: expected a finite number, got {value!r}")
        if low is not None and (value < low or (low_open and value == low)):
            raise SpecError(f"{key}: expected a number {'>' if low_open else '>='} {low}, got {value!r}")
        if high is not None and (value > high or (high_open and value == high)):
            raise SpecError(f"{key}: expected a number {'<' if high_open else '<='} {high}, got {value!r}")
        return value

    return check


def _integer(low=None):
    def check(key, value):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SpecError(f"{key}: expected an integer, got {value!r}")
        if low is not None and value < low:
            raise SpecError(f"{key}: expected an integer >= {low}, got {value!r}")
        return int(value)

    return check


def _choice(*options):
    def check(key, value):
        if value not in options:
            raise SpecError(f"{key}: expected one of {', '.join(map(repr, options))}, got {value!r}")
        return value

    return check


def _string(key, value):
    if not isinstance(value, str):
        raise SpecError(f"{key}: expected a string, got {value!r}")
    return value


def _boolean(key, value):
    if not isinstance(value, bool):
        raise SpecError(f"{key}: expected true or false, got {value!r}")
    return value


def _topic(key, value):
    value = _string(key, value)
    if not value:
        raise SpecError(f"{key}: expected a topic name, got an empty string")
    return value


def _numbers(element, length=None):
    def check(key, value):
        if not isinstance(value, (list, tuple)):
            raise SpecError(f"{key}: expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise SpecError(f"{key}: expected {length} numbers, got {len(value)}")
        return [element(f"{key}[{i}]", v) for i, v in enumerate(value)]

    return check


def _strings(key, value):
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise SpecError(f"{key}: expected a list of strings, got {value!r}")
    if len(set(value)) != len(value):
        raise SpecError(f"{key}: expected distinct names, got {list(value)!r}")
    return list(value)


def _windows(key, value):
    if not isinstance(value, (list, tuple)):
        raise SpecError(f"{key}: expected a list of [start, end] pairs in s, got {value!r}")
    out = []
    for i, pair in enumerate(value):
        start, end = _numbers(_number(), length=2)(f"{key}[{i}]", pair)
        if end <= start:
            raise SpecError(f"{key}[{i}]: expected start < end, got {pair!r}")
        out.append([start, end])
    return out


_POSITIVE = _number(0.0, low_open=True)
_NONNEG = _number(0.0)
_FRACTION = _number(0.0, 1.0, high_open=True)


def _one_or_many(element):
    """A number, or a list of numbers (one per wheel; the count is checked with the actuator)."""
    many = _numbers(element)

    def check(key, value):
        return many(key, value) if isinstance(value, (list, tuple)) else element(key, value)

    return check

# section -> key -> (default, checker); a default of None means "absent unless given"
_SCHEMA: dict[str, dict[str, tuple[Any, Any]] | None] = {
    "": {
        "name": ("simulated", _string),
        "seed": (0, _integer(0)),
        "duration_s": (60.0, _POSITIVE),
        "sim_dt_s": (0.001, _POSITIVE),
        "start_time_s": (1.7e9, _NONNEG),
    },
    "robot": None,  # the robot table of every spec: omnijax.robot_table, with _ROBOT_DEFAULTS
    "drive": {
        "kind": ("sines", _choice("sines")),
        "start_pose": ([0.0, 0.0, 0.0], _numbers(_number(), length=3)),
        "amplitude_m": (0.5, _NONNEG),
        "amplitude_rad": (1.5, _NONNEG),
        "max_speed_m_s": (0.8, _POSITIVE),
        "max_rate_rad_s": (2.0, _POSITIVE),
        "max_accel_m_s2": (2.0, _POSITIVE),
        "max_angular_accel_rad_s2": (5.0, _POSITIVE),
        "n_sines": (4, _integer(1)),
        "min_frequency_hz": (0.05, _POSITIVE),
        "max_frequency_hz": (0.8, _POSITIVE),
        "frequencies_hz": (None, _numbers(_POSITIVE)),
        "amplitude_exponent": (1.0, _number(0.0, 2.0)),
        "spin_rate_rad_s": (0.0, _number()),
        "ramp_s": (2.0, _POSITIVE),
        "seed": (None, _integer(0)),
    },
    "controller": {
        "kp": (25.0, _NONNEG),
        "kd": (10.0, _NONNEG),
        "internal_torque_nm": (0.0, _NONNEG),
        "internal_bandwidth_hz": (1.0, _POSITIVE),
        "internal_n_sines": (5, _integer(1)),
    },
    "rates": {"joint_hz": (100.0, _POSITIVE), "pose_hz": (100.0, _POSITIVE)},
    "noise": {
        "pose_position_m": (1e-3, _NONNEG),
        "pose_angle_rad": (2e-3, _NONNEG),
        "wheel_angle_rad": (5e-4, _NONNEG),
        "wheel_speed_rad_s": (0.02, _NONNEG),
        "effort_nm": (0.01, _NONNEG),
        "encoder_counts_per_rev": (0, _integer(0)),
    },
    "effort": {
        "source": ("torque", _choice("torque", "current", "voltage", "duty")),
        "torque_constant": (None, _one_or_many(_POSITIVE)),
        "gear_ratio": (None, _one_or_many(_POSITIVE)),
        "efficiency": (None, _one_or_many(_POSITIVE)),
        "resistance": (None, _one_or_many(_POSITIVE)),
        "back_emf": (None, _one_or_many(_POSITIVE)),
        "supply_voltage": (None, _POSITIVE),
        "offset": (None, _one_or_many(_number())),
        "direction": (None, _one_or_many(_number())),
    },
    "clock": {"offset_s": (0.0, _number())},
    "dropouts": {
        "joint_fraction": (0.0, _FRACTION),
        "pose_fraction": (0.0, _FRACTION),
        "joint_windows": ([], _windows),
        "pose_windows": ([], _windows),
    },
    "log": {
        "encoding": ("ros2", _choice("ros2", "json")),
        "pose_type": ("pose_stamped", _choice("pose_stamped", "odometry", "tf")),
        "joint_topic": ("/joint_states", _string),
        "pose_topic": (None, _string),
        "frame_id": ("world", _string),
        "child_frame_id": ("base_link", _string),
        "write_pose": (None, _boolean),  # absent: true
    },
    "imu": {
        "rate_hz": (200.0, _POSITIVE),
        "topic": ("/imu/data", _topic),
        "frame_id": ("imu_link", _string),
        "clock": ("joint", _choice("joint", "pose")),
        "lever_arm_m": ([0.0, 0.0], _numbers(_number(), length=2)),
        "yaw_rate_bias_rad_s": (0.0, _number()),
        "accel_bias_m_s2": ([0.0, 0.0], _numbers(_number(), length=2)),
        "gyro_noise_rad_s": (2e-3, _NONNEG),
        "accel_noise_m_s2": (0.02, _NONNEG),
        "orientation": (True, _boolean),
        "orientation_noise_rad": (2e-3, _NONNEG),
        "orientation_offset_rad": (0.0, _number()),
        "gravity_m_s2": (9.80665, _POSITIVE),
    },
    "wheel_odometry": {
        "topic": ("/wheel_odom", _topic),
        "frame_id": ("odom", _string),
        "wheel_radius_factor": (1.0, _one_or_many(_POSITIVE)),
        "geometry_factor": (1.0, _POSITIVE),
    },
    "fused_pose": {
        "topic": ("/odometry/filtered", _topic),
        "frame_id": ("odom", _string),
        "imu_weight": (None, _number(0.0, 1.0)),  # absent: 1 with an [imu] table, else 0
        "correction_period_s": (0.0, _NONNEG),
        "correction_gain": (0.2, _number(0.0, 1.0, low_open=True)),
        "correction_position_m": (0.02, _NONNEG),
        "correction_angle_rad": (0.01, _NONNEG),
    },
}

# The simulation's robot when a spec says nothing: a 3-wheel omni robot (each layout takes its keys)
_ROBOT_DEFAULTS = {
    "layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "angle_offset": 0.0, "half_length": 0.2,
    "half_width": 0.15, "wheel_radius": 0.05, "mass": 12.0, "rolling_friction": 0.0, "wheel_inertia": 0.0,
    "viscous_friction": 0.0, "friction_width": 0.05,
}
_ROBOT_EXTRA_KEYS = ("joint_names",)


def load_spec(path, *, notes: list | None = None) -> dict:
    """Read a simulation spec from a TOML file and check it (:func:`parse_spec`).

    Arguments:
        path: the TOML file.
        notes: a list that gets a sentence (naming the file) for each deprecated key;
            None: a FutureWarning instead.

    Returns:
        The complete spec (every key, defaults filled in).

    Raises:
        SpecError: the file cannot be read or parsed, or a key is unknown or bad; the message
            names the file and the key.
    """
    path = Path(path)
    raw = read_toml(path, "simulation spec")
    found: list[str] = []
    try:
        spec = parse_spec(raw, notes=found)
    except SpecError as error:
        raise SpecError(f"{path}: {error}") from None
    for sentence in found:
        if notes is None:
            warnings.warn(f"{path}: {sentence}", FutureWarning, stacklevel=2)
        else:
            notes.append(f"{path}: {sentence}")
    return spec


def parse_spec(spec: dict | None = None, *, notes: list | None = None) -> dict:
    """Check a simulation spec and fill in the defaults (the keys are in the module docstring).

    Arguments:
        spec: a nested dict as ``tomllib`` returns it (sections as sub-dicts), or None for all
            defaults. Not modified.
        notes: a list that gets a sentence for each deprecated key of [robot] (``builder``:
            write ``layout``); None: a FutureWarning instead.

    Returns:
        A new nested dict with every key of every section (``robot`` has the keys of its
        layout only, and ``joint_names``), values normalised (floats, lists). Parsing it again
        returns an equal dict.

    Raises:
        SpecError: naming the first unknown key or bad value, e.g. ``robot.mass``.

    >>> parse_spec({"robot": {"mass": 3}})["robot"]["mass"]
    3.0
    >>> parse_spec({"robot": {"masss": 3}})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    omnijax.errors.SpecError: robot.masss: unknown key (expected one of ...)
    """
    spec = {} if spec is None else spec
    if not isinstance(spec, dict):
        raise SpecError(f"spec: expected a table of sections, got {type(spec).__name__}")
    out: dict[str, Any] = {}
    for key in spec:
        if key not in _SCHEMA[""] and key not in _SCHEMA:
            known = sorted(set(_SCHEMA[""]) | set(_SCHEMA) - {""})
            raise SpecError(f"{key}: unknown key (expected one of {', '.join(known)})")
    for key, (default, check) in _SCHEMA[""].items():
        out[key] = check(key, spec[key]) if key in spec else default
    for section, schema in _SCHEMA.items():
        if not section:
            continue
        given = spec.get(section, {})
        if not isinstance(given, dict):
            raise SpecError(f"{section}: expected a table [{section}], got {given!r}")
        if schema is None:
            out[section] = _robot_section(given, notes)
            continue
        if section in _OPTIONAL_SECTIONS and not given:
            continue  # absent means its defaults; a spec without it stays as it was
        if section in SENSOR_SECTIONS and section not in spec:
            continue  # absent: no such stream (an empty table is one with every default)
        for key in given:
            if key not in schema:
                raise SpecError(f"{section}.{key}: unknown key (expected one of {', '.join(schema)})")
        values = {}
        for key, (default, check) in schema.items():
            if key in given:
                values[key] = check(f"{section}.{key}", given[key])
            elif default is not None:
                values[key] = default
        out[section] = values
    if "fused_pose" in out and "imu_weight" not in out["fused_pose"]:
        out["fused_pose"]["imu_weight"] = 1.0 if "imu" in out else 0.0
    _check_consistency(out)
    return out


def _robot_section(given: dict, notes: list | None) -> dict:
    """The checked [robot] table with the simulation's defaults, and its joint names."""
    robot = parse_table(given, prefix="robot.", defaults=_ROBOT_DEFAULTS, extra_keys=_ROBOT_EXTRA_KEYS, notes=notes)
    n = wheel_count(robot)
    names = _strings("robot.joint_names", robot["joint_names"]) if "joint_names" in robot else [
        f"wheel_{i}" for i in range(n)]
    if len(names) != n:
        raise SpecError(f"robot.joint_names: expected {n} names (one per wheel), got {len(names)}")
    robot["joint_names"] = names
    return robot


def _steps(rate_hz: float, dt: float, key: str) -> int:
    steps = 1.0 / (rate_hz * dt)
    n = int(round(steps))
    if n < 1 or abs(steps - n) > 1e-6 * steps:
        raise SpecError(
            f"{key}: the sample period 1/{rate_hz:g} s must be a whole number of sim_dt_s = {dt:g} s, "
            f"got {steps:.6g} steps"
        )
    return n


_OPTIONAL_SECTIONS = ("effort",)  # kept out of a parsed spec unless given (older specs and truths compare equal)
# Streams a log has only where the spec has their table (even an empty one)
SENSOR_SECTIONS = ("imu", "wheel_odometry", "fused_pose")


def effort_actuator(spec: dict):
    """The :class:`omnijax.actuators.Actuator` of a parsed spec's [effort] table (what the log's
    effort field holds: the wheel torque, or the motor current, voltage or duty behind it)."""
    from omnijax.actuators import make_actuator
    from omnijax.errors import InputError

    effort = dict(spec.get("effort", {}))
    source = effort.pop("source", "torque")
    try:
        return make_actuator(source, len(spec["robot"]["joint_names"]), **effort)
    except InputError as error:
        key, _, rest = str(error).partition(": ")
        raise SpecError(f"effort.{key}: {rest}") from None


def _check_sensors(spec: dict) -> None:
    """The sensor tables against each other: the fused pose's IMU, one topic per stream, per-wheel counts."""
    n = len(spec["robot"]["joint_names"])
    factor = spec.get("wheel_odometry", {}).get("wheel_radius_factor", 1.0)
    if isinstance(factor, list) and len(factor) not in (1, n):
        raise SpecError(f"wheel_odometry.wheel_radius_factor: expected one value or {n} (one per wheel), "
                        f"got {len(factor)}")
    fused = spec.get("fused_pose")
    if fused is not None and fused.get("imu_weight", 0.0) > 0 and "imu" not in spec:
        raise SpecError("fused_pose.imu_weight: the fused pose blends the IMU's yaw rate, but the spec has no "
                        "[imu] table (add one, or set imu_weight = 0)")
    log = spec["log"]
    topics = [("log.joint_topic", log["joint_topic"])]
    if log.get("write_pose", True):
        from omnijax.logs.writer import DEFAULT_TOPICS

        topics.append(("log.pose_topic", log.get("pose_topic") or DEFAULT_TOPICS[log["pose_type"]]))
    topics += [(f"{section}.topic", spec[section]["topic"]) for section in SENSOR_SECTIONS if section in spec]
    for k, (key, topic) in enumerate(topics):
        for other, seen in topics[:k]:
            if topic == seen:
                raise SpecError(f"{key}: expected a topic of its own, got {topic!r}, which {other} uses too")


def _check_consistency(spec: dict) -> None:
    effort_actuator(spec)
    _check_sensors(spec)
    dt = spec["sim_dt_s"]
    joint_steps = _steps(spec["rates"]["joint_hz"], dt, "rates.joint_hz")
    pose_steps = _steps(spec["rates"]["pose_hz"], dt, "rates.pose_hz")
    imu_steps = _steps(spec["imu"]["rate_hz"], dt, "imu.rate_hz") if "imu" in spec else 1
    if spec["duration_s"] < 2 * max(joint_steps, pose_steps, imu_steps) * dt:
        raise SpecError(f"duration_s: expected at least two samples of each stream, got {spec['duration_s']} s")
    drive = spec["drive"]
    if drive["min_frequency_hz"] > drive["max_frequency_hz"]:
        raise SpecError(
            f"drive.min_frequency_hz: expected <= drive.max_frequency_hz = {drive['max_frequency_hz']}, "
            f"got {drive['min_frequency_hz']}"
        )
    if drive.get("frequencies_hz") is not None and not drive["frequencies_hz"]:
        raise SpecError("drive.frequencies_hz: expected at least one frequency")
    if abs(drive["spin_rate_rad_s"]) >= drive["max_rate_rad_s"]:
        raise SpecError(
            f"drive.spin_rate_rad_s: expected |spin| < drive.max_rate_rad_s = {drive['max_rate_rad_s']}, "
            f"got {drive['spin_rate_rad_s']}"
        )
    offset = spec["clock"]["offset_s"]
    if spec["start_time_s"] < abs(offset):
        raise SpecError(f"start_time_s: expected >= |clock.offset_s| = {abs(offset)} (stamps must stay >= 0)")
    if abs(offset) > spec["duration_s"] / 2:
        raise SpecError(f"clock.offset_s: expected |offset| < duration_s / 2, got {offset}")


def build_robot(spec: dict, dtype=None):
    """The :class:`omnijax.Robot` a (parsed) spec describes.

    Arguments:
        spec: a spec from :func:`parse_spec` (or its ``robot`` section).
        dtype: float dtype of the robot's leaves (default JAX's default float).

    Raises:
        SpecError: the builder rejects the parameters (e.g. a rank-deficient layout).
    """
    robot = spec["robot"] if "robot" in spec else spec
    return robot_from_table(robot, prefix="robot.", defaults=_ROBOT_DEFAULTS, dtype=dtype,
                            extra_keys=_ROBOT_EXTRA_KEYS)


# --------------------------------------------------------------------------- the drive


def _ramp(xp, t, ramp):
    """Quintic fade-in W(t) from 0 to 1 over [0, ramp] with W', W'' = 0 at both ends."""
    u = xp.clip(t / ramp, 0.0, 1.0)
    w = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
    w1 = 30.0 * u**2 * (1.0 - u) ** 2 / ramp
    w2 = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / ramp**2
    return w, w1, w2


def _spin(xp, t, ramp):
    """P(t) = ∫₀ᵗ W: a steady turn at unit rate, faded in with W; returns P, P' = W, P'' = W'."""
    u = xp.clip(t / ramp, 0.0, 1.0)
    inside = ramp * u**4 * (2.5 - 3.0 * u + u**2)
    after = xp.maximum(t - ramp, 0.0)
    w, w1, _ = _ramp(xp, t, ramp)
    return inside + after, w, w1


def _reference(xp, t, amp, freq, phase, centre, ramp, spin=0.0):
    """q_ref, q̇_ref, q̈_ref at times t (...,): each (..., 3). amp/freq/phase: (3, K); spin: rad/s."""
    omega = 2.0 * np.pi * freq
    arg = omega * t[..., None, None] + phase  # (..., 3, K)
    s0 = xp.sum(amp * xp.sin(arg), axis=-1)
    s1 = xp.sum(amp * omega * xp.cos(arg), axis=-1)
    s2 = -xp.sum(amp * omega**2 * xp.sin(arg), axis=-1)
    w, w1, w2 = _ramp(xp, t, ramp)
    w, w1, w2 = w[..., None], w1[..., None], w2[..., None]
    p0, p1, p2 = _spin(xp, t, ramp)
    turn = xp.asarray([0.0, 0.0, 1.0]) * spin
    q = centre + w * s0 + turn * p0[..., None]
    dq = w1 * s0 + w * s1 + turn * p1[..., None]
    ddq = w2 * s0 + 2.0 * w1 * s1 + w * s2 + turn * p2[..., None]
    return q, dq, ddq


def _drive_parameters(spec: dict, seed: int):
    """Amplitudes, frequencies (Hz), phases (each (3, K)) and the bounds' scale factors."""
    drive = spec["drive"]
    rng = np.random.default_rng([drive.get("seed", seed), 1])
    if drive.get("frequencies_hz") is not None:
        freq = np.tile(np.asarray(drive["frequencies_hz"], float), (3, 1))
    else:
        # stratified: one log-uniform frequency in each of n_sines equal bins of log f, so
        # every log has both slow and fast sines (and the axes' frequencies differ)
        n = drive["n_sines"]
        low, high = math.log(drive["min_frequency_hz"]), math.log(drive["max_frequency_hz"])
        edges = low + (high - low) * np.arange(n) / n
        freq = np.exp(edges + rng.uniform(0.0, (high - low) / n, (3, n)))
    phase = rng.uniform(0.0, 2.0 * np.pi, freq.shape)
    amp = freq ** -drive["amplitude_exponent"]
    # the bounds hold on a grid 10x finer than the fastest sine's period / 20
    step = min(0.01, 1.0 / (200.0 * float(freq.max())))
    t = np.arange(0.0, spec["duration_s"] + step, step)
    q, dq, ddq = _reference(np, t, amp, freq, phase, np.zeros(3), drive["ramp_s"])
    scale = np.zeros(3)
    bounds_xy = (
        (np.abs(q[:, :2]).max(), drive["amplitude_m"]),
        (np.hypot(dq[:, 0], dq[:, 1]).max(), drive["max_speed_m_s"]),
        (np.hypot(ddq[:, 0], ddq[:, 1]).max(), drive["max_accel_m_s2"]),
    )
    # the steady turn uses up part of the rate and (while it fades in) acceleration budgets
    spin = drive["spin_rate_rad_s"]
    _, spin_rate, spin_accel = _spin(np, t, drive["ramp_s"])
    bounds_phi = (
        (np.abs(q[:, 2]).max(), drive["amplitude_rad"]),
        (np.abs(dq[:, 2]).max(), drive["max_rate_rad_s"] - abs(spin)),
        (np.abs(ddq[:, 2]).max(), drive["max_angular_accel_rad_s2"] - abs(spin) * np.abs(spin_accel).max()),
    )
    if bounds_phi[2][1] <= 0:
        raise SpecError(
            "drive.spin_rate_rad_s: fading the turn in over drive.ramp_s needs more than "
            "drive.max_angular_accel_rad_s2: lengthen the ramp or slow the turn"
        )
    scale[:2] = min(limit / peak for peak, limit in bounds_xy)
    scale[2] = min(limit / peak for peak, limit in bounds_phi)
    return amp * scale[:, None], freq, phase


# --------------------------------------------------------------------------- the simulation


@dataclasses.dataclass(frozen=True)
class _Layout:
    """The static sample layout: ticks of ``tick_steps`` steps; every pose/joint/imu_every-th tick.

    ``extended``: the rollout also returns the mid-step pose at the joint samples and the
    mid-step state and acceleration at the IMU samples (the truth of the IMU, the wheel
    odometry and the fused pose); False keeps the graph of a log without them as it was.
    """

    n_ticks: int
    tick_steps: int
    pose_every: int
    joint_every: int
    n_pose: int
    n_joint: int
    imu_every: int = 0
    n_imu: int = 0
    extended: bool = False


def _layout(spec: dict) -> _Layout:
    dt = spec["sim_dt_s"]
    joint_steps = _steps(spec["rates"]["joint_hz"], dt, "rates.joint_hz")
    pose_steps = _steps(spec["rates"]["pose_hz"], dt, "rates.pose_hz")
    tick_steps = math.gcd(joint_steps, pose_steps)
    imu_steps = _steps(spec["imu"]["rate_hz"], dt, "imu.rate_hz") if "imu" in spec else 0
    if imu_steps:
        tick_steps = math.gcd(tick_steps, imu_steps)
    # samples at t < duration_s (a little slack for round-off in duration / period)
    n_ticks = int(math.ceil(spec["duration_s"] / (tick_steps * dt) - 1e-9))
    pose_every, joint_every = pose_steps // tick_steps, joint_steps // tick_steps
    imu_every = imu_steps // tick_steps
    return _Layout(
        n_ticks, tick_steps, pose_every, joint_every,
        -(-n_ticks // pose_every), -(-n_ticks // joint_every),
        imu_every, -(-n_ticks // imu_every) if imu_every else 0,
        any(section in spec for section in SENSOR_SECTIONS),
    )


def _null_projector(robot) -> np.ndarray:
    """(N, N) projector onto the torques that produce no body wrench: null(A_b diag(1/ρ))."""
    from omnijax.robot import effective_geometry, wrench_matrix

    _, rho, _ = effective_geometry(robot)
    matrix = np.asarray(wrench_matrix(robot), float) / np.asarray(rho, float)[None, :]
    return np.eye(matrix.shape[1]) - np.linalg.pinv(matrix) @ matrix


def _rollout(robot, params, dt, layout: _Layout):
    """The closed loop of one drive; returns the tick states and the mid-step joint samples.

    The internal torques are not part of it: they lie in the null space of the wheels' wrench
    map, so they change no motion, and :func:`make_logs` adds them to the logged torques
    afterwards (one rollout then serves every seed that shares the drive). The wheel angles
    start at 0 here; the random initial angles are added with them.
    """
    from omnijax.dynamics import body_acceleration, wheel_torques
    from omnijax.frames import world_to_body
    from omnijax.kinematics import wheel_jacobian
    from omnijax.rollout import step

    jacobian = wheel_jacobian(robot)  # (N, 3)
    amp, freq, phase, centre, ramp, spin = (
        params[k] for k in ("amp", "freq", "phase", "centre", "ramp", "spin")
    )
    kp, kd = params["kp"], params["kd"]

    def control(pose, rate, t):
        # the reference (target and feed-forward) at the middle of the step the torque is held
        ref, dref, ddref = _reference(jnp, t + 0.5 * dt, amp, freq, phase, centre, ramp, spin)
        command = ddref + kp * (ref - pose) + kd * (dref - rate)
        return wheel_torques(robot, pose, rate, command)

    def advance(pose, rate, angle, torques, h):
        """One RK4 step of length h, the wheel angles integrated by the trapezoid rule."""
        w0 = jacobian @ world_to_body(pose, rate)
        pose1, rate1 = step(robot, pose, rate, torques, h)
        w1 = jacobian @ world_to_body(pose1, rate1)
        return pose1, rate1, angle + 0.5 * h * (w0 + w1), w1

    def fine_step(carry, j):
        pose, rate, angle, t0 = carry
        t = t0 + j * dt
        pose, rate, angle, _ = advance(pose, rate, angle, control(pose, rate, t), dt)
        return (pose, rate, angle, t0), None

    def tick(carry, k):
        pose, rate, angle = carry
        t0 = k * (layout.tick_steps * dt)
        torques = control(pose, rate, t0)
        # the first step in two halves, to sample the joints at its middle
        pose_m, rate_m, angle_m, speed_m = advance(pose, rate, angle, torques, 0.5 * dt)
        pose1, rate1, angle1, _ = advance(pose_m, rate_m, angle_m, torques, 0.5 * dt)
        if layout.tick_steps > 1:
            (pose1, rate1, angle1, _), _ = jax.lax.scan(
                fine_step, (pose1, rate1, angle1, t0), jnp.arange(1, layout.tick_steps)
            )
        out = (pose, angle_m, speed_m, torques)
        if layout.extended:
            # the mid-step state and its acceleration under the held torque: what an IMU sampled there reads
            out = out + (pose_m, rate_m, body_acceleration(robot, pose_m, rate_m, torques))
        return (pose1, rate1, angle1), out

    pose0 = centre
    rate0 = jnp.zeros(3, centre.dtype)
    angle0 = jnp.zeros(jacobian.shape[0], centre.dtype)
    _, outs = jax.lax.scan(tick, (pose0, rate0, angle0), jnp.arange(layout.n_ticks))
    poses, angles, speeds, torques = outs[:4]
    samples = (
        poses[:: layout.pose_every],
        angles[:: layout.joint_every],
        speeds[:: layout.joint_every],
        torques[:: layout.joint_every],
    )
    if layout.extended:
        pose_m, rate_m, accel_m = outs[4:]
        samples += (pose_m[:: layout.joint_every],)  # the true pose at each joint sample
        if layout.imu_every:
            samples += (pose_m[:: layout.imu_every], rate_m[:: layout.imu_every], accel_m[:: layout.imu_every])
    return samples


@functools.lru_cache(maxsize=16)
def _compiled(layout: _Layout):
    """One jitted, seed-vmapped rollout per sample layout (robot values and dt are traced)."""

    def run(robot, params, dt):
        return jax.vmap(lambda p: _rollout(robot, p, dt, layout))(params)

    return jax.jit(run)


def _drive_inputs(spec: dict, drive_seed: int, sines: dict | None = None) -> dict:
    """The rollout's inputs for one drive (the reference and the controller gains); ``sines``
    ({"amp", "freq", "phase"}, each (3, K)) replaces the spec's random sines."""
    amp, freq, phase = (_drive_parameters(spec, drive_seed) if sines is None
                        else (np.asarray(sines["amp"], float), np.asarray(sines["freq"], float),
                              np.asarray(sines["phase"], float)))
    controller = spec["controller"]
    return {
        "amp": amp,
        "freq": freq,
        "phase": phase,
        "centre": np.asarray(spec["drive"]["start_pose"], float),
        "ramp": np.float64(spec["drive"]["ramp_s"]),
        "spin": np.float64(spec["drive"]["spin_rate_rad_s"]),
        "kp": np.float64(controller["kp"]),
        "kd": np.float64(controller["kd"]),
    }


def _internal_torques(spec: dict, seed: int, projector: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(T, N) N·m internal torques at true times t (T,): smooth random sines, projected."""
    n = projector.shape[0]
    controller = spec["controller"]
    rng = np.random.default_rng([seed, 2])
    k = controller["internal_n_sines"]
    high = max(controller["internal_bandwidth_hz"], 0.05)
    freq = np.exp(rng.uniform(math.log(0.05), math.log(high), (n, k)))
    phase = rng.uniform(0.0, 2.0 * np.pi, (n, k))
    # rms of one wheel's sum of sines is sqrt(k/2)·a; projecting onto the (N-3)-dim null space
    # keeps (N-3)/N of the power on average: scale so the projected rms is internal_torque_nm
    kept = max(n - 3, 0) / n
    if kept == 0 or controller["internal_torque_nm"] == 0:
        return np.zeros((t.shape[0], n))
    a = controller["internal_torque_nm"] / math.sqrt(k / 2.0 * kept)
    raw = a * np.sin(2.0 * np.pi * freq * t[:, None, None] + phase).sum(axis=-1)  # (T, N)
    return raw @ projector.T


# --------------------------------------------------------------------------- sensors


def _round_ns(t: np.ndarray) -> np.ndarray:
    """Times rounded to whole ns, as float64 seconds that survive writing and reading exactly."""
    return np.rint(np.asarray(t, np.float64) * 1e9).astype(np.int64) / 1e9


def _keep(times: np.ndarray, fraction: float, windows, rng) -> np.ndarray:
    draw = rng.uniform(size=times.shape[0])  # drawn whatever the fraction: same noise for any spec
    keep = draw >= fraction
    for start, end in windows:
        keep &= ~((times >= start) & (times < end))
    return keep


def _specific_force(pose, rate, accel, lever_arm, gravity) -> np.ndarray:
    """(T, 3) m/s²: the specific force at the IMU, in body axes, of the body's mid-step states.

    a_imu = a_cm + α × r + ω × (ω × r) with r the lever arm (body frame, fixed): in body axes
    R(φ)ᵀ q̈_xy + α (−r_y, r_x) − ω² (r_x, r_y); gravity along −z only (planar), so +g on z.

    Arguments:
        pose, rate, accel: (T, 3) world-frame q, q̇, q̈ of the centre of mass.
        lever_arm: (2,) m, the IMU's position from the centre of mass in the body frame.
        gravity: m/s².
    """
    phi, omega, alpha = pose[:, 2], rate[:, 2], accel[:, 2]
    c, s = np.cos(phi), np.sin(phi)
    ax = c * accel[:, 0] + s * accel[:, 1]
    ay = -s * accel[:, 0] + c * accel[:, 1]
    rx, ry = lever_arm
    return np.stack([ax - alpha * ry - omega**2 * rx, ay + alpha * rx - omega**2 * ry,
                     np.full_like(ax, gravity)], axis=1)


def _yaw_quaternion(yaw) -> np.ndarray:
    """(T, 4) [x, y, z, w] of rotations by yaw (T,) rad about z."""
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw), np.cos(0.5 * yaw)], axis=1)


def _imu_samples(spec: dict, seed: int, layout: _Layout, states) -> tuple[np.ndarray, ImuTrack]:
    """The IMU: (true sample times (I,) s, its track on its clock). ``states``: the mid-step
    (pose, rate, acceleration) at the IMU samples, each (I, 3), world frame."""
    imu, dt = spec["imu"], spec["sim_dt_s"]
    pose, rate, accel = states
    n = pose.shape[0]
    t = np.arange(n) * (layout.imu_every * layout.tick_steps * dt) + 0.5 * dt
    rng = np.random.default_rng([seed, 6])
    # standard normals in a fixed order, whatever the noise levels
    z_gyro, z_accel, z_yaw = rng.standard_normal((n, 3)), rng.standard_normal((n, 3)), rng.standard_normal(n)
    gyro = np.zeros((n, 3))
    gyro[:, 2] = rate[:, 2] + imu["yaw_rate_bias_rad_s"]
    gyro += z_gyro * imu["gyro_noise_rad_s"]
    force = _specific_force(pose, rate, accel, imu["lever_arm_m"], imu["gravity_m_s2"])
    force[:, :2] += np.asarray(imu["accel_bias_m_s2"])
    force += z_accel * imu["accel_noise_m_s2"]
    orientation = None
    if imu["orientation"]:
        orientation = _yaw_quaternion(pose[:, 2] + imu["orientation_offset_rad"] + z_yaw * imu["orientation_noise_rad"])
    offset = spec["clock"]["offset_s"] if imu["clock"] == "joint" else 0.0
    return t, ImuTrack(_round_ns(t + offset), gyro, force, orientation, imu["topic"], imu["frame_id"])


def controller_robot(spec: dict, robot):
    """The robot a simulated wheel odometry integrates with: the true one, its radii and wheel
    positions scaled by ``wheel_odometry.wheel_radius_factor`` and ``geometry_factor``."""
    table = spec.get("wheel_odometry", {})
    n = robot.n_wheels
    factor = np.broadcast_to(np.asarray(table.get("wheel_radius_factor", 1.0), float).reshape(-1), (n,))
    return dataclasses.replace(robot, wheel_radius=robot.wheel_radius * jnp.asarray(factor, robot.wheel_radius.dtype),
                               wheel_position=robot.wheel_position * table.get("geometry_factor", 1.0))


def _relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(T, 3) the poses (T, 3) in the frame of ``origin`` (3,) (origin⁻¹ ∘ pose), headings unwrapped as given."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[:, 0] - origin[0], poses[:, 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, poses[:, 2] - origin[2]], axis=1)


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 3) a (3,) ∘ b (T, 3)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.stack([a[0] + c * b[:, 0] - s * b[:, 1], a[1] + s * b[:, 0] + c * b[:, 1], a[2] + b[:, 2]], axis=1)


@jax.jit
def _wheel_odometry(robot, angle):
    """(increments (T − 1, 3), poses (T, 3) from the zero pose) of wheel angles (T, N): one compiled program."""
    from omnijax.kinematics import integrate_twist, odometry_increments

    increments = odometry_increments(robot, angle)
    return increments, integrate_twist(jnp.zeros(3, angle.dtype), increments)


@jax.jit
def _integrate(increments):
    """Poses (T + 1, 3) from the zero pose and body-frame increments (T, 3)."""
    from omnijax.kinematics import integrate_twist

    return integrate_twist(jnp.zeros(3, increments.dtype), increments)


def _odometry_streams(spec: dict, seed: int, layout: _Layout, robot, angle, t_joint, true_pose, imu) -> tuple:
    """The wheel odometry and the fused pose, each a (PoseTrack, TwistTrack) pair, and their truth.

    Arguments:
        angle: (T, N) rad, the wheel angles as the encoders give them (noise, quantisation)
            at every joint sample; t_joint: (T,) s, their true times; true_pose: (T, 3) the
            true pose there.
        imu: (true times, ImuTrack) or None.
    """
    dt_joint = layout.joint_every * layout.tick_steps * spec["sim_dt_s"]
    stamps = _round_ns(t_joint + spec["clock"]["offset_s"])  # published by the robot: the joint clock
    child = spec["log"]["child_frame_id"]
    with jax.enable_x64(True):
        ctrl = controller_robot(spec, robot)
        increments, wheel_pose = (np.asarray(a, np.float64) for a in _wheel_odometry(ctrl, jnp.asarray(angle)))
    twist = np.vstack([np.zeros((1, 3)), increments / dt_joint])  # the controller has no speed before its 2nd reading
    origin = true_pose[0]  # the odom frame: where the robot was at the first encoder reading
    extras, truth = [], {}
    if "wheel_odometry" in spec:
        table = spec["wheel_odometry"]
        extras += [PoseTrack(stamps, wheel_pose, table["topic"], table["frame_id"], child),
                   TwistTrack(stamps, twist, table["topic"], child)]
        truth["wheel_odometry"] = {
            **table, "child_frame_id": child, "derived_from": "the wheel encoders (the logged, noisy angles)",
            "wheel_radius": _floats(ctrl.wheel_radius), "wheel_position": _floats(ctrl.wheel_position),
            "odom_origin_in_world": _floats(origin),
            "odom_origin_meaning": "the true pose [x m, y m, φ rad] at the first joint sample: odometry pose p "
            "is the world pose origin ∘ p",
        }
    if "fused_pose" in spec:
        table = spec["fused_pose"]
        weight = table["imu_weight"]
        dphi = increments[:, 2].copy()
        if weight > 0:
            # the filter takes every IMU message: its yaw rate (bias and noise kept) integrated at the IMU's rate
            t_imu, track = imu
            gyro = track.angular_velocity[:, 2]
            turned = np.concatenate([[0.0], np.cumsum(0.5 * (gyro[1:] + gyro[:-1]) * np.diff(t_imu))])
            dphi = weight * np.diff(np.interp(t_joint, t_imu, turned)) + (1.0 - weight) * dphi
        fused_inc = np.column_stack([increments[:, :2], dphi])
        with jax.enable_x64(True):
            fused = np.array(_integrate(jnp.asarray(fused_inc)), np.float64)
        period = table["correction_period_s"]
        corrections = []
        if period > 0:
            k = np.flatnonzero(np.diff(np.floor(t_joint / period)) > 0) + 1
            rng = np.random.default_rng([seed, 7])
            noise = rng.standard_normal((len(k), 3)) * np.array(
                [table["correction_position_m"], table["correction_position_m"], table["correction_angle_rad"]])
            fix = _relative(origin, true_pose[k]) + noise
            for j, row in zip(k, fix):
                # blend toward the absolute fix, then carry the rest of the path along with it
                error = row - fused[j]
                error[2] = (error[2] + np.pi) % (2.0 * np.pi) - np.pi
                corrected = fused[j] + table["correction_gain"] * error
                fused[j:] = _compose(corrected, _relative(fused[j], fused[j:]))
                corrections.append(float(t_joint[j]))
        fused_twist = np.vstack([np.zeros((1, 3)), fused_inc / dt_joint])
        extras += [PoseTrack(stamps, fused, table["topic"], table["frame_id"], child),
                   TwistTrack(stamps, fused_twist, table["topic"], child)]
        truth["fused_pose"] = {
            **table, "child_frame_id": child, "odom_origin_in_world": _floats(origin),
            "derived_from": "the wheel odometry's body velocity (controller geometry), the heading rate "
            f"{weight:g} × the IMU's yaw rate + {1 - weight:g} × the wheels'"
            + (f", pulled toward a noisy true pose every {period:g} s (gain {table['correction_gain']:g})"
               if period > 0 else ", no absolute correction"),
            "correction_times_s": corrections,
        }
    return tuple(extras), truth


def _sensors(spec: dict, seed: int, layout: _Layout, poses, angles, speeds, torques, robot=None,
             extended=None) -> tuple[Log, dict]:
    noise, dt = spec["noise"], spec["sim_dt_s"]
    n = angles.shape[1]
    rng = np.random.default_rng([seed, 3])
    # the standard normals in a fixed order, whatever the noise levels
    z_pose = rng.standard_normal((poses.shape[0], 3))
    z_angle = rng.standard_normal(angles.shape)
    z_speed = rng.standard_normal(speeds.shape)
    z_effort = rng.standard_normal(torques.shape)

    t_pose = np.arange(layout.n_pose) * (layout.pose_every * layout.tick_steps * dt)
    t_joint = np.arange(layout.n_joint) * (layout.joint_every * layout.tick_steps * dt) + 0.5 * dt

    pose = poses + z_pose * np.array([noise["pose_position_m"], noise["pose_position_m"], noise["pose_angle_rad"]])
    pose[:, 2] -= 2.0 * np.pi * np.floor((pose[0, 2] + np.pi) / (2.0 * np.pi))  # first φ in [−π, π)
    if pose[0, 2] == -np.pi:
        pose[:, 2] += 2.0 * np.pi
    angle = angles
    if noise["encoder_counts_per_rev"] > 0:
        quantum = 2.0 * np.pi / noise["encoder_counts_per_rev"]
        angle = quantum * np.round(angle / quantum)
    angle = angle + z_angle * noise["wheel_angle_rad"]
    speed = speeds + z_speed * noise["wheel_speed_rad_s"]
    # the effort noise is drawn in N·m at the wheel, then the effort is what the [effort] table's
    # motor needs for that torque at the true wheel speed (its back-EMF)
    from omnijax.actuators import effort_for_torque

    effort = np.asarray(effort_for_torque(effort_actuator(spec), torques + z_effort * noise["effort_nm"], speeds))

    drops = spec["dropouts"]
    drop_rng = np.random.default_rng([seed, 4])
    keep_pose = _keep(t_pose, drops["pose_fraction"], drops["pose_windows"], drop_rng)
    keep_joint = _keep(t_joint, drops["joint_fraction"], drops["joint_windows"], drop_rng)
    if keep_pose.sum() < 2 or keep_joint.sum() < 2:
        raise SpecError("dropouts: they leave fewer than two samples of a stream")

    log_spec = spec["log"]
    joints = JointStates(
        time=_round_ns(t_joint[keep_joint] + spec["clock"]["offset_s"]),
        position=angle[keep_joint],
        velocity=speed[keep_joint],
        effort=effort[keep_joint],
        names=tuple(spec["robot"]["joint_names"]),
    )
    track = PoseTrack(
        time=_round_ns(t_pose[keep_pose]),
        pose=pose[keep_pose],
        frame_id=log_spec["frame_id"],
        child_frame_id=log_spec["child_frame_id"],
    )
    if not log_spec.get("write_pose", True):
        track = None
    origin = int(round(spec["start_time_s"] * 1e9))
    imu, extras, truth = None, (), {}
    if layout.extended:
        joint_pose, *imu_states = extended
        imu = _imu_samples(spec, seed, layout, imu_states) if "imu" in spec else None
        if "wheel_odometry" in spec or "fused_pose" in spec:
            extras, truth = _odometry_streams(spec, seed, layout, robot, angle, t_joint, joint_pose, imu)
    log = Log(joints=joints, pose=track, source="", notes=(), time_origin_ns=origin,
              imu=None if imu is None else imu[1], extras=extras)
    return log, truth


# --------------------------------------------------------------------------- digests and truth


def _stats(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.mean(values, axis=0)]


def _stamp_ns(log: Log, t: float) -> int:
    return int(log.time_origin_ns) + int(round(float(t) * 1e9))


def signal_digest(log: Log) -> dict:
    """A summary of a log's recorded signals, to check a file read back against its truth.

    Arguments:
        log: a :class:`~omnijax.logs.Log` with joints (and a pose, an IMU where it has them).

    Returns:
        {"joints": {"names", "count", "first_stamp_ns", "last_stamp_ns", "position_mean",
        "velocity_mean", "effort_mean"}, "pose": {"count", "first_stamp_ns",
        "last_stamp_ns", "mean"} (None without a pose)}, and where the log has an IMU
        "imu": {"count", "first_stamp_ns", "last_stamp_ns", "angular_velocity_mean",
        "linear_acceleration_mean"}: stamps as absolute integer ns (independent of the time
        origin a reader picks), means per column.
    """
    joints, pose = log.joints, log.pose
    digest = {
        "joints": {
            "names": list(joints.names),
            "count": int(joints.time.shape[0]),
            "first_stamp_ns": _stamp_ns(log, joints.time[0]),
            "last_stamp_ns": _stamp_ns(log, joints.time[-1]),
            "position_mean": _stats(joints.position),
            "velocity_mean": _stats(joints.velocity),
            "effort_mean": _stats(joints.effort),
        },
        "pose": None if pose is None else {
            "count": int(pose.time.shape[0]),
            "first_stamp_ns": _stamp_ns(log, pose.time[0]),
            "last_stamp_ns": _stamp_ns(log, pose.time[-1]),
            "mean": _stats(pose.pose),
        },
    }
    if log.imu is not None:
        imu = log.imu
        digest["imu"] = {
            "count": int(imu.time.shape[0]),
            "first_stamp_ns": _stamp_ns(log, imu.time[0]),
            "last_stamp_ns": _stamp_ns(log, imu.time[-1]),
            "angular_velocity_mean": _stats(imu.angular_velocity),
            "linear_acceleration_mean": _stats(imu.linear_acceleration),
        }
    return digest


def _floats(value) -> Any:
    array = np.asarray(value, dtype=float)
    return float(array) if array.ndim == 0 else array.tolist()


def _sensor_truth(spec: dict, log: Log, streams: dict) -> dict:
    """The truth of the IMU, the wheel odometry and the fused pose, and what each topic is: only
    for a spec with any of them (or without the tracked pose), so older truths stay as they were."""
    if not any(section in spec for section in SENSOR_SECTIONS) and spec["log"].get("write_pose", True):
        return {}
    from omnijax.logs.writer import DEFAULT_TOPICS

    settings = spec["log"]
    offset = spec["clock"]["offset_s"]
    listing = [{"topic": settings["joint_topic"], "type": "sensor_msgs/msg/JointState",
                "source": "wheel encoders and effort", "clock_offset_s": offset}]
    if settings.get("write_pose", True):
        listing.append({"topic": settings.get("pose_topic") or DEFAULT_TOPICS[settings["pose_type"]],
                        "type": {"pose_stamped": "geometry_msgs/msg/PoseStamped", "odometry": "nav_msgs/msg/Odometry",
                                 "tf": "tf2_msgs/msg/TFMessage"}[settings["pose_type"]],
                        "source": "absolute pose: the simulation's tracked pose (motion capture, or lidar-like at "
                                  "a low rate and a high noise)", "clock_offset_s": 0.0})
    out: dict[str, Any] = {}
    parameters: dict[str, Any] = {}
    if "imu" in spec:
        imu = spec["imu"]
        imu_offset = offset if imu["clock"] == "joint" else 0.0
        out["imu"] = {**imu, "clock_offset_s": imu_offset, "sample_phase_s": 0.5 * spec["sim_dt_s"],
                      "clock_offset_meaning": "IMU stamps minus pose stamps for the same instant"}
        parameters.update({"imu_yaw_rate_bias": imu["yaw_rate_bias_rad_s"], "imu_accel_bias": imu["accel_bias_m_s2"],
                           "imu_lever_arm": imu["lever_arm_m"], "imu_time_offset": imu_offset - offset})
        listing.append({"topic": imu["topic"], "type": "sensor_msgs/msg/Imu", "source": "IMU",
                        "clock_offset_s": imu_offset})
    for section, what in (("wheel_odometry", "derived from the wheels: the controller's wheel odometry"),
                          ("fused_pose", "derived from the wheels: wheel odometry fused with the IMU yaw rate "
                                         "(EKF-like)")):
        if section in spec:
            out[section] = streams[section]
            listing.append({"topic": spec[section]["topic"], "type": "nav_msgs/msg/Odometry", "source": what,
                            "clock_offset_s": offset})
    out["streams"] = listing
    out["sensor_parameters"] = parameters
    out["sensor_parameters_meaning"] = (
        "imu_yaw_rate_bias rad/s (measured minus true yaw rate); imu_accel_bias [x, y] m/s² (body frame, measured "
        "minus true specific force); imu_lever_arm [x, y] m (the IMU from the centre of mass, body frame); "
        "imu_time_offset s (IMU clock minus joint clock, the sign of time_offset)")
    return out


def _truth(spec: dict, seed: int, robot, log: Log, motion: dict, streams: dict | None = None) -> dict:
    from omnijax import __version__

    return {
        "omnijax_version": __version__,
        "made_by": "omnijax.synthetic.make_log",
        "name": spec["name"],
        "seed": int(seed),
        "drive_seed": int(spec["drive"].get("seed", seed)),
        "robot": {
            "layout": spec["robot"]["layout"],
            "n_wheels": robot.n_wheels,
            "joint_names": list(spec["robot"]["joint_names"]),
            "mass": _floats(robot.mass),
            "inertia": _floats(robot.inertia),
            "wheel_radius": _floats(robot.wheel_radius),
            "rolling_friction": _floats(robot.rolling_friction),
            "wheel_inertia": _floats(robot.wheel_inertia),
            "viscous_friction": _floats(robot.viscous_friction),
            "friction_width": _floats(robot.friction_width),
            "wheel_position": _floats(robot.wheel_position),
            "wheel_angle": _floats(robot.wheel_angle),
            "roller_angle": _floats(robot.roller_angle),
            # the standard value is left out, so logs of earlier versions keep their truth files
            **({"gravity": _floats(robot.gravity)} if float(robot.gravity) != STANDARD_GRAVITY else {}),
        },
        "noise": dict(spec["noise"]),
        # what the effort field holds, where it is not the wheel torque (the fit's [torque] table)
        **({"effort": dict(spec["effort"])} if spec.get("effort", {}).get("source", "torque") != "torque" else {}),
        "clock_offset_s": spec["clock"]["offset_s"],
        "clock_offset_meaning": "joint stamps minus pose stamps for the same instant: "
        "omnijax.signals.resample(joints.time, x, pose.time, offset=clock_offset_s) puts joints on the pose clock",
        "joint_sample_phase_s": 0.5 * spec["sim_dt_s"],
        "rates": dict(spec["rates"]),
        "duration_s": spec["duration_s"],
        "sim_dt_s": spec["sim_dt_s"],
        "time_origin_ns": int(log.time_origin_ns),
        "motion": motion,
        "signals": signal_digest(log),
        **_sensor_truth(spec, log, streams or {}),
        "spec": spec,
    }


def _motion_summary(robot, poses, speeds, torques, dt_pose) -> dict:
    rate = np.gradient(poses, dt_pose, axis=0)
    accel = np.gradient(rate, dt_pose, axis=0)
    width = float(np.asarray(robot.friction_width))
    return {
        "max_speed_m_s": float(np.hypot(rate[:, 0], rate[:, 1]).max()),
        "max_rate_rad_s": float(np.abs(rate[:, 2]).max()),
        "rms_accel_m_s2": float(np.sqrt(np.mean(accel[:, 0] ** 2 + accel[:, 1] ** 2))),
        "rms_angular_accel_rad_s2": float(np.sqrt(np.mean(accel[:, 2] ** 2))),
        "max_wheel_speed_rad_s": float(np.abs(speeds).max()),
        "rms_effort_nm": float(np.sqrt(np.mean(torques**2))),
        "fraction_wheel_speed_within_friction_width": float(np.mean(np.abs(speeds) < width)),
    }


# --------------------------------------------------------------------------- entry points


def make_logs(spec: dict | None, seeds, *, drive: dict | None = None) -> list[tuple[Log, dict]]:
    """Simulated logs for several seeds at once: one compilation, the seeds vmapped.

    Arguments:
        spec: a spec dict (checked by :func:`parse_spec`; a parsed one passes unchanged).
        seeds: ints ≥ 0.
        drive: a given reference instead of the spec's random sines: {"amp", "freq" (Hz),
            "phase"} each (3, K), the sums of sines in x, y, φ about the start pose (faded in
            over ramp_s, with the spec's steady turn), e.g. a designed excitation
            (``omnijax.design``). The seeds then differ only in noise and internal torques.

    Returns:
        [(log, truth)] in the order of ``seeds``, each as :func:`make_log` returns it.
    """
    spec = parse_spec(spec)
    seeds = [int(s) for s in seeds]
    for s in seeds:
        if s < 0:
            raise SpecError(f"seed: expected an integer >= 0, got {s}")
    layout = _layout(spec)
    # seeds that share a drive share its rollout: only noise and internal torques differ
    drive_seeds = [spec["drive"].get("seed", s) for s in seeds]
    unique = list(dict.fromkeys(drive_seeds))
    with jax.enable_x64(True):
        robot = build_robot(spec, dtype=jnp.float64)
        projector = _null_projector(robot)
        inputs = [_drive_inputs(spec, d, drive) for d in unique]
        stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs), jnp.float64), *inputs)
        outputs = _compiled(layout)(robot, stacked, jnp.float64(spec["sim_dt_s"]))
        poses, angles, speeds, torques, *extended = (np.asarray(o, np.float64) for o in outputs)
    dt = spec["sim_dt_s"]
    t_joint = np.arange(layout.n_joint) * (layout.joint_every * layout.tick_steps * dt) + 0.5 * dt
    dt_pose = layout.pose_every * layout.tick_steps * dt
    results = []
    for s, d in zip(seeds, drive_seeds):
        i = unique.index(d)
        angle0 = np.random.default_rng([s, 5]).uniform(0.0, 2.0 * np.pi, robot.n_wheels)
        applied = torques[i] + _internal_torques(spec, s, projector, t_joint)
        log, streams = _sensors(spec, s, layout, poses[i], angles[i] + angle0, speeds[i], applied, robot,
                                [e[i] for e in extended])
        motion = _motion_summary(robot, poses[i], speeds[i], applied, dt_pose)
        results.append((log, _truth(spec, s, robot, log, motion, streams)))
    return results


def make_log(spec: dict | None = None, seed: int | None = None) -> tuple[Log, dict]:
    """A simulated robot log and its ground truth (see the module docstring for how).

    Arguments:
        spec: a spec dict as from TOML (keys in the module docstring), or None for defaults.
        seed: int ≥ 0; None: the spec's ``seed``.

    Returns:
        (log, truth): an :class:`omnijax.logs.Log` (float64 numpy arrays, times in s relative
        to ``log.time_origin_ns``) and a JSON-ready dict: the robot's parameters, noise
        levels, clock offset, rates, seed, the full spec, the omnijax version, a summary of
        the motion, and ``signals`` = :func:`signal_digest` of the log.

    Raises:
        SpecError: an unknown key or a bad value, named.

    >>> log, truth = make_log({"duration_s": 1.0, "robot": {"mass": 10.0}})
    >>> log.joints.position.shape, log.pose.pose.shape, truth["robot"]["mass"]
    ((100, 3), (100, 3), 10.0)
    """
    spec = parse_spec(spec)
    return make_logs(spec, [spec["seed"] if seed is None else seed])[0]
