"""A design's files: the reference as CSV and MCAP, a plot, and the report (JSON).

- ``reference.csv``: one row per sample at the log's pose rate: time (s), the world pose
  x, y, φ and its rate and acceleration, the body twist v_x, v_y, ω, and per wheel the speed
  set-point (rad/s), the angle (rad, its integral from 0) and the feed-forward torque (N·m,
  the nominal robot's inverse dynamics).
- ``reference.mcap`` (ROS 2 CDR): ``/odom`` ``nav_msgs/msg/Odometry`` (the reference pose in
  the world frame, the body twist in ``base_link``) and ``/joint_states``
  ``sensor_msgs/msg/JointState`` (per wheel, named as the simulation spec names them: the angle,
  the speed set-point and the feed-forward torque), stamped from ``start_time_ns``.
- ``design.png``: the path in the arena, the body's speed and turn rate, the largest limit
  ratio over time, and the predicted relative standard errors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["reference_table", "write_csv", "write_mcap", "plot"]


def reference_table(robot, trajectory, rate_hz: float) -> dict:
    """The reference sampled at ``rate_hz``: {column: (T,) or (T, N) numpy float64} (module docstring)."""
    import jax
    import jax.numpy as jnp

    from omnijax.design.information import time_grid
    from omnijax.design.trajectory import states
    from omnijax.dynamics import wheel_torques
    from omnijax.frames import world_to_body
    from omnijax.kinematics import wheel_speeds

    t = time_grid(trajectory.basis.duration, rate_hz)
    with jax.enable_x64(True):
        pose, rate, accel = states(trajectory, jnp.asarray(t))
        twist = world_to_body(pose, rate)
        speed = wheel_speeds(robot, twist)
        torque = wheel_torques(robot, pose, rate, accel)
    speed = np.asarray(speed, float)
    steps = 0.5 * (speed[1:] + speed[:-1]) / rate_hz
    angle = np.concatenate([np.zeros((1, speed.shape[1])), np.cumsum(steps, axis=0)])
    return {"time": t, "pose": np.asarray(pose, float), "rate": np.asarray(rate, float),
            "accel": np.asarray(accel, float), "twist": np.asarray(twist, float), "wheel_speed": speed,
            "wheel_angle": angle, "wheel_torque": np.asarray(torque, float)}


def write_csv(path, table: dict, joint_names) -> Path:
    """``table`` (:func:`reference_table`) as a CSV file with a header row; returns the path."""
    columns = [("time_s", table["time"])]
    for k, (name, unit) in enumerate((("x", "m"), ("y", "m"), ("phi", "rad"))):
        columns.append((f"{name}_{unit}", table["pose"][:, k]))
    for key, suffix in (("rate", "_s"), ("accel", "_s2")):
        for k, (name, unit) in enumerate((("x", "m"), ("y", "m"), ("phi", "rad"))):
            columns.append((f"{name}_{key}_{unit}{suffix}".replace("_s_s", "_s"), table[key][:, k]))
    for k, (name, unit) in enumerate((("vx", "m_s"), ("vy", "m_s"), ("omega", "rad_s"))):
        columns.append((f"{name}_{unit}", table["twist"][:, k]))
    for key, unit in (("wheel_speed", "rad_s"), ("wheel_angle", "rad"), ("wheel_torque", "nm")):
        for i, joint in enumerate(joint_names):
            columns.append((f"{key}_{unit}[{joint}]", table[key][:, i]))
    header = ",".join(name for name, _ in columns)
    data = np.stack([np.asarray(values, float) for _, values in columns], axis=1)
    path = Path(path)
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.9g")
    return path


def write_mcap(path, table: dict, joint_names, start_time_ns: int = 0, frame_id: str = "world",
               child_frame_id: str = "base_link") -> Path:
    """``table`` as an MCAP file (ROS 2 CDR): ``/odom`` (pose and body twist) and ``/joint_states``.

    Arguments:
        path: the file to write (replaced).
        table: :func:`reference_table`'s columns.
        joint_names: the N wheel joints' names.
        start_time_ns: the stamp of t = 0 (ns since the epoch).
        frame_id, child_frame_id: the Odometry's world and body frames.
    """
    from mcap.writer import CompressionType, Writer

    from omnijax.logs import cdr, msgdefs

    stamps = np.rint(np.asarray(table["time"], float) * 1e9).astype(np.int64) + np.int64(start_time_ns)
    sec, nanosec = stamps // 1_000_000_000, stamps % 1_000_000_000
    pose, twist = table["pose"], table["twist"]
    n = len(stamps)
    half = 0.5 * pose[:, 2]
    six = np.zeros((n, 6))
    six[:, [0, 1, 5]] = twist
    odometry = cdr.encode_rows(cdr.odometry_layout(frame_id, child_frame_id), {
        "stamp.sec": sec, "stamp.nanosec": nanosec,
        "position": np.stack([pose[:, 0], pose[:, 1], np.zeros(n)], axis=1),
        "orientation": np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1), "twist": six})
    names = list(joint_names)
    joints = cdr.encode_rows(cdr.joint_state_layout("", names, len(names), len(names), len(names)), {
        "stamp.sec": sec, "stamp.nanosec": nanosec, "position": table["wheel_angle"],
        "velocity": table["wheel_speed"], "effort": table["wheel_torque"]})
    path = Path(path)
    with open(path, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="omnijax")
        channels = {}
        for topic, kind in (("/odom", "odometry"), ("/joint_states", "joint_state")):
            schema = writer.register_schema(msgdefs.ros2_schema_name(kind), "ros2msg",
                                            msgdefs.ros2_schema_text(kind).encode())
            channels[topic] = writer.register_channel(topic, "cdr", schema)
        sequence = 0
        for k in range(n):
            for topic, rows in (("/odom", odometry), ("/joint_states", joints)):
                writer.add_message(channels[topic], int(stamps[k]), rows[k].tobytes(), int(stamps[k]), sequence)
                sequence += 1
        writer.finish()
    return path


def plot(path, design, table: dict, limit_ratios: dict, limits, baseline: dict | None = None) -> Path:
    """``design.png``: path and arena, speed and turn rate, the worst limit ratio, relative errors.

    Arguments:
        path: the PNG to write.
        design: the ``Design``.
        table: :func:`reference_table`'s columns.
        limit_ratios: {limit: (T, ...) ratio} on ``table``'s times.
        limits: the ``Limits`` (for the arena).
        baseline: optional {parameter: relative standard error} drawn beside the design's.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    ax = axes[0, 0]
    ax.plot(table["pose"][:, 0], table["pose"][:, 1], lw=0.6)
    ax.plot(table["pose"][0, 0], table["pose"][0, 1], "o", color="k", label="start")
    if limits.arena_x is not None and limits.arena_y is not None:
        (x0, x1), (y0, y1) = limits.arena_x, limits.arena_y
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "r--", lw=1, label="arena")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("path")
    ax.legend(loc="best", fontsize=8)
    ax = axes[0, 1]
    t = table["time"]
    ax.plot(t, np.hypot(table["rate"][:, 0], table["rate"][:, 1]), lw=0.6, label="speed [m/s]")
    ax.plot(t, table["rate"][:, 2], lw=0.6, label="turn rate [rad/s]")
    ax.set_xlabel("t [s]")
    ax.set_title("body motion")
    ax.legend(loc="best", fontsize=8)
    ax = axes[1, 0]
    for name, ratio in limit_ratios.items():
        ratio = np.asarray(ratio)
        ax.plot(t, ratio.reshape(len(t), -1).max(axis=1), lw=0.6, label=name)
    ax.axhline(1.0, color="r", lw=1)
    ax.set_ylim(0.0, 1.1)
    ax.set_xlabel("t [s]")
    ax.set_title("value / limit (largest over the wheels)")
    ax.legend(loc="lower right", fontsize=7, ncol=3)
    ax = axes[1, 1]
    names = list(design.relative_errors)
    values = [100.0 * design.relative_errors[n] for n in names]
    y = np.arange(len(names))
    ax.barh(y + (0.2 if baseline else 0.0), values, height=0.4 if baseline else 0.8, label="design")
    if baseline:
        ax.barh(y - 0.2, [100.0 * baseline.get(n, math.nan) for n in names], height=0.4, label="baseline")
        ax.legend(loc="best", fontsize=8)
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("predicted standard error [% of the value; the clock offset's of 10 ms]")
    ax.set_title("predicted relative standard errors")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
