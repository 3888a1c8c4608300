"""Small logs and hand-built MCAP files for the logs tests (real files, written by mcap's writers)."""

from __future__ import annotations

import numpy as np
from mcap.writer import CompressionType, Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from omnijax.logs import JointStates, Log, PoseTrack
from omnijax.logs import msgdefs

NAMES = ("front_left", "front_right", "rear_left", "rear_right")
NS = 1_000_000_000


def make_log(joint_n: int = 400, pose_n: int = 80, seed: int = 0, *, joint_dt_ns: int = 5_000_000,
             pose_dt_ns: int = 25_000_000, start_ns: int = 2_000_000, origin_ns: int = 0,
             effort: bool = True, names=NAMES) -> Log:
    """A random log: times on whole-ns grids (exact through ns stamps), φ crossing ±π several times."""
    rng = np.random.default_rng(seed)
    k = len(names)
    tj = (start_ns + joint_dt_ns * np.arange(joint_n)) / 1e9
    tp = (start_ns + 1_000_000 + pose_dt_ns * np.arange(pose_n)) / 1e9
    eff = rng.normal(size=(joint_n, k)) if effort else np.full((joint_n, k), np.nan)
    joints = JointStates(tj, rng.normal(0, 50, (joint_n, k)), rng.normal(0, 5, (joint_n, k)), eff, tuple(names))
    # φ starts inside (-π, π] (a quaternion cannot say which turn it is on), then crosses ±π
    phi = np.cumsum(rng.uniform(0.05, 0.3, pose_n)) - 3.0
    pose = np.stack([rng.normal(0, 3, pose_n), rng.normal(0, 3, pose_n), phi], axis=1)
    return Log(joints, PoseTrack(tp, pose, frame_id="odom", child_frame_id="base_link"), time_origin_ns=origin_ns)


def stamp(ns: int) -> dict:
    return {"sec": int(ns // NS), "nanosec": int(ns % NS)}


def joint_msg(ns: int, names, position, velocity=(), effort=(), frame_id: str = "") -> dict:
    return {"header": {"stamp": stamp(ns), "frame_id": frame_id}, "name": list(names),
            "position": list(map(float, position)), "velocity": list(map(float, velocity)),
            "effort": list(map(float, effort))}


def pose_msg(ns: int, x: float, y: float, yaw: float, frame_id: str = "odom") -> dict:
    return {"header": {"stamp": stamp(ns), "frame_id": frame_id},
            "pose": {"position": {"x": x, "y": y, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}}}


def transform(ns: int, parent: str, child: str, x: float, y: float, yaw: float) -> dict:
    return {"header": {"stamp": stamp(ns), "frame_id": parent}, "child_frame_id": child,
            "transform": {"translation": {"x": x, "y": y, "z": 0.0},
                          "rotation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}}}


class Ros2File:
    """A ROS 2 MCAP written by mcap-ros2-support's own writer (the library encodes the CDR)."""

    def __init__(self, path, chunk_size: int = 1024 * 1024):
        self._f = open(path, "wb")
        self.writer = Ros2Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._schemas = {}

    def schema(self, kind: str, text: str | None = None):
        key = (kind, text)
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_msgdef(
                msgdefs.ros2_schema_name(kind), msgdefs.ros2_schema_text(kind) if text is None else text)
        return self._schemas[key]

    def write(self, topic: str, kind: str, msg: dict, log_ns: int) -> None:
        self.writer.write_message(topic, self.schema(kind), msg, log_time=int(log_ns), publish_time=int(log_ns))

    def close(self) -> None:
        self.writer.finish()
        self._f.close()


def raw_file(path, channels) -> None:
    """An MCAP written with mcap's plain Writer: channels = [(topic, schema_name, schema_encoding,
    schema_data bytes, message_encoding, [(log_ns, payload bytes)])]."""
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2", library="test")
        for topic, name, sch_enc, data, msg_enc, messages in channels:
            sid = w.register_schema(name, sch_enc, data)
            cid = w.register_channel(topic, msg_enc, sid)
            for log_ns, payload in messages:
                w.add_message(cid, int(log_ns), payload, int(log_ns))
        w.finish()
