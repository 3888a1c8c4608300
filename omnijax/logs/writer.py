"""Write a :class:`~omnijax.logs.types.Log` as an MCAP file (ROS 2 CDR or JSON) or a rosbag2 bag.

The files are what a ROS 2 robot records: a ``sensor_msgs/msg/JointState`` channel,
one pose channel (``geometry_msgs/msg/PoseStamped``, ``nav_msgs/msg/Odometry`` or
``tf2_msgs/msg/TFMessage``), a ``sensor_msgs/msg/Imu`` channel, a
``geometry_msgs/msg/TwistStamped`` channel and the log's ``extras`` (each where the log has
it), messages in log-time order, chunked and compressed, with the summary section
(statistics, chunk and message indexes). ROS 2 files carry the full
rosbag2-style ``ros2msg`` schema text and CDR payloads encoded by :mod:`omnijax.logs.cdr`
(byte-identical to mcap-ros2-support's encoder; tests check it); JSON files carry the
schemas and fields documented in :mod:`omnijax.logs.msgdefs`.
"""

from __future__ import annotations

import json

from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from omnijax.errors import InputError
from omnijax.logs import cdr, msgdefs
from omnijax.logs.types import ImuTrack, Log, PoseTrack, TwistTrack

DEFAULT_TOPICS = {"joint_state": "/joint_states", "pose_stamped": "/pose", "odometry": "/odom", "tf": "/tf",
                  "imu": "/imu/data", "twist_stamped": "/twist"}
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_QOS = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 2147483647\n"
        "    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n"
        "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  avoid_ros_namespace_conventions: false")
_NS = 1_000_000_000


def _stamps_ns(time: np.ndarray, origin_ns: int) -> np.ndarray:
    """(T,) int64 ns from (T,) s since origin; exact for times that are whole ns."""
    return np.rint(np.asarray(time, np.float64) * 1e9).astype(np.int64) + np.int64(origin_ns)


def _check(log: Log) -> None:
    if not isinstance(log, Log):
        raise InputError(f"write_log: log must be an omnijax.logs.Log, got {type(log).__name__}")
    j = log.joints
    if j is not None:
        t = np.asarray(j.time)
        n = len(j.names)
        for name in ("position", "velocity", "effort"):
            shape = np.shape(getattr(j, name))
            if shape != (t.shape[0], n):
                raise InputError(f"write_log: joints.{name} must have shape (T, N) = {(t.shape[0], n)}, got {shape}")
    p = log.pose
    if p is not None and np.shape(p.pose) != (np.shape(p.time)[0], 3):
        raise InputError(f"write_log: pose.pose must have shape (T, 3) = {(np.shape(p.time)[0], 3)}, got {np.shape(p.pose)}")
    tracks = [("imu", log.imu), ("twist", log.twist)] + [(f"extras[{k}]", t) for k, t in enumerate(log.extras)]
    for what, track in tracks:
        if track is None:
            continue
        n = np.shape(track.time)[0]
        if isinstance(track, ImuTrack):
            fields = [("angular_velocity", 3), ("linear_acceleration", 3)]
            if track.orientation is not None:
                fields.append(("orientation", 4))
        elif isinstance(track, TwistTrack):
            fields = [("twist", 3)]
        elif isinstance(track, PoseTrack):
            fields = [("pose", 3)]
        else:
            raise InputError(f"write_log: {what} must be a PoseTrack, TwistTrack or ImuTrack, got {type(track).__name__}")
        for name, width in fields:
            if np.shape(getattr(track, name)) != (n, width):
                raise InputError(f"write_log: {what}.{name} must have shape (T, {width}) = {(n, width)}, "
                                 f"got {np.shape(getattr(track, name))}")
        if what.startswith("extras") and not track.topic:
            raise InputError(f"write_log: {what} has no topic (each extra track is written on its own topic)")


def _header_json(ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": int(ns // _NS), "nanosec": int(ns % _NS)}, "frame_id": frame_id}


def _xyz(v) -> dict:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _quat(q) -> dict:
    return {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}


def _joint_payloads(log: Log, encoding: str, stamps: np.ndarray) -> list[bytes]:
    j = log.joints
    position = np.asarray(j.position, np.float64)
    velocity = np.asarray(j.velocity, np.float64)
    effort = np.asarray(j.effort, np.float64)
    # An all-NaN effort means "not logged": ROS sends an empty array then.
    if effort.size and np.isnan(effort).all():
        effort = effort[:, :0]
    if encoding == "json":
        names = list(j.names)
        return [json.dumps({"header": _header_json(s, ""), "name": names, "position": p, "velocity": v,
                            "effort": e}, separators=(",", ":")).encode()
                for s, p, v, e in zip(stamps.tolist(), position.tolist(), velocity.tolist(), effort.tolist())]
    layout = cdr.joint_state_layout("", j.names, position.shape[1], velocity.shape[1], effort.shape[1])
    rows = cdr.encode_rows(layout, {"stamp.sec": stamps // _NS, "stamp.nanosec": stamps % _NS,
                                    "position": position, "velocity": velocity, "effort": effort})
    return _split_rows(rows)


def _split_rows(rows: np.ndarray) -> list[bytes]:
    blob = rows.tobytes()
    size = rows.shape[1]
    return [blob[k:k + size] for k in range(0, len(blob), size)]


def _twist6(twist, n: int) -> np.ndarray:
    """(n, 6) [linear x, y, z, angular x, y, z] of a planar (n, 3) twist, or zeros for None."""
    out = np.zeros((n, 6))
    if twist is not None:
        out[:, [0, 1, 5]] = np.asarray(twist.twist, np.float64)
    return out


def _twist_json(row) -> dict:
    return {"linear": _xyz(row[:3]), "angular": _xyz(row[3:])}


def _pose_payloads(p: PoseTrack, encoding: str, pose_type: str, stamps: np.ndarray,
                   twist: TwistTrack | None = None) -> list[bytes]:
    """The pose messages; an Odometry carries ``twist`` (zero where None)."""
    pose = np.asarray(p.pose, np.float64)
    n = pose.shape[0]
    position = np.stack([pose[:, 0], pose[:, 1], np.zeros(n)], axis=1)
    half = 0.5 * pose[:, 2]
    orientation = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)
    if encoding == "json":
        out = []
        zeros36 = [0.0] * cdr.COVARIANCE_LEN
        twists = _twist6(twist, n).tolist() if twist is not None else None
        for k, (s, xyz, q) in enumerate(zip(stamps.tolist(), position.tolist(), orientation.tolist())):
            body = {"position": _xyz(xyz), "orientation": _quat(q)}
            if pose_type == "pose_stamped":
                msg = {"header": _header_json(s, p.frame_id), "pose": body}
            elif pose_type == "odometry":
                moving = _twist_json(twists[k]) if twists is not None else \
                    {"linear": _xyz([0.0] * 3), "angular": _xyz([0.0] * 3)}
                msg = {"header": _header_json(s, p.frame_id), "child_frame_id": p.child_frame_id,
                       "pose": {"pose": body, "covariance": zeros36},
                       "twist": {"twist": moving, "covariance": zeros36}}
            else:
                msg = {"transforms": [{"header": _header_json(s, p.frame_id), "child_frame_id": p.child_frame_id,
                                       "transform": {"translation": _xyz(xyz), "rotation": _quat(q)}}]}
            out.append(json.dumps(msg, separators=(",", ":")).encode())
        return out
    sec, nanosec = stamps // _NS, stamps % _NS
    if pose_type == "pose_stamped":
        layout = cdr.pose_stamped_layout(p.frame_id)
        fields = {"stamp.sec": sec, "stamp.nanosec": nanosec, "position": position, "orientation": orientation}
    elif pose_type == "odometry":
        layout = cdr.odometry_layout(p.frame_id, p.child_frame_id)
        fields = {"stamp.sec": sec, "stamp.nanosec": nanosec, "position": position, "orientation": orientation}
        if twist is not None:
            fields["twist"] = _twist6(twist, n)
    else:
        layout = cdr.tf_layout([(p.frame_id, p.child_frame_id)])
        fields = {"0.stamp.sec": sec, "0.stamp.nanosec": nanosec, "0.position": position,
                  "0.orientation": orientation}
    return _split_rows(cdr.encode_rows(layout, fields))


def _imu_payloads(track: ImuTrack, encoding: str, stamps: np.ndarray) -> list[bytes]:
    """Imu messages; a quantity that is None or NaN in a row is written as zeros with covariance[0] = -1 (ROS's
    "not measured"), the other covariances as zeros ("unknown")."""
    n = len(stamps)
    values, cov = {}, {}
    for name, width in (("orientation", 4), ("angular_velocity", 3), ("linear_acceleration", 3)):
        a = getattr(track, name)
        a = np.full((n, width), np.nan) if a is None else np.asarray(a, np.float64)
        known = np.isfinite(a).all(axis=1)
        values[name] = np.where(known[:, None], a, 0.0)
        c = np.zeros((n, cdr.IMU_COVARIANCE_LEN))
        c[~known, 0] = -1.0
        cov[name] = c
    if encoding == "json":
        out = []
        for k, s in enumerate(stamps.tolist()):
            msg = {"header": _header_json(s, track.frame_id)}
            for name, to_json in (("orientation", _quat), ("angular_velocity", _xyz), ("linear_acceleration", _xyz)):
                msg[name] = to_json(values[name][k].tolist())
                msg[name + "_covariance"] = cov[name][k].tolist()
            out.append(json.dumps(msg, separators=(",", ":")).encode())
        return out
    fields = {"stamp.sec": stamps // _NS, "stamp.nanosec": stamps % _NS}
    for name in values:
        fields[name] = values[name]
        fields[name + "_covariance"] = cov[name]
    return _split_rows(cdr.encode_rows(cdr.imu_layout(track.frame_id), fields))


def _twist_payloads(track: TwistTrack, encoding: str, stamps: np.ndarray) -> list[bytes]:
    """TwistStamped messages in the track's frame."""
    six = _twist6(track, len(stamps))
    if encoding == "json":
        return [json.dumps({"header": _header_json(s, track.frame_id), "twist": _twist_json(row)},
                           separators=(",", ":")).encode() for s, row in zip(stamps.tolist(), six.tolist())]
    layout = cdr.twist_stamped_layout(track.frame_id)
    return _split_rows(cdr.encode_rows(layout, {"stamp.sec": stamps // _NS, "stamp.nanosec": stamps % _NS,
                                                "twist": six}))


def _extra_streams(log: Log) -> list[tuple[str, str, object, object]]:
    """[(topic, kind, track, twist)] of ``log.extras``: a PoseTrack and a TwistTrack on one topic
    make one Odometry (kind "odometry", the twist beside the pose); alone, PoseStamped or TwistStamped."""
    by_topic: dict = {}
    for track in log.extras:
        slot = by_topic.setdefault(track.topic, {})
        key = type(track).__name__
        if key in slot:
            raise InputError(f"write_log: two {key}s on topic {track.topic} in extras")
        slot[key] = track
    out = []
    for topic, slot in by_topic.items():
        pose, twist, imu = slot.get("PoseTrack"), slot.get("TwistTrack"), slot.get("ImuTrack")
        if imu is not None and (pose is not None or twist is not None):
            raise InputError(f"write_log: extras put an ImuTrack and a pose or twist on one topic {topic}")
        if imu is not None:
            out.append((topic, "imu", imu, None))
        elif pose is not None and twist is not None:
            same = np.shape(pose.time) == np.shape(twist.time) and np.array_equal(pose.time, twist.time)
            if not same:
                raise InputError(f"write_log: the PoseTrack and TwistTrack on {topic} (one Odometry channel) "
                                 "must have the same times")
            if twist.frame_id != pose.child_frame_id:
                raise InputError(f"write_log: the TwistTrack on {topic} is in frame {twist.frame_id!r}, an Odometry's "
                                 f"twist is in its child frame {pose.child_frame_id!r}")
            out.append((topic, "odometry", pose, twist))
        elif pose is not None:
            out.append((topic, "pose_stamped", pose, None))
        else:
            out.append((topic, "twist_stamped", twist, None))
    return out


def _messages(log: Log, encoding: str, pose_type: str, joint_topic, pose_topic, log_time_offset: float,
              header_stamps: bool, imu_topic=None, twist_topic=None):
    """[(topic, kind)], and the messages [(log_time_ns, stream index, payload)] in log-time order."""
    if encoding not in ("ros2", "json"):
        raise InputError(f"write_log: encoding must be 'ros2' or 'json', got {encoding!r}")
    if pose_type not in ("pose_stamped", "odometry", "tf"):
        raise InputError(f"write_log: pose_type must be 'pose_stamped', 'odometry' or 'tf', got {pose_type!r}")
    _check(log)
    offset_ns = int(round(float(log_time_offset) * 1e9))
    parts = [("joint_state", log.joints, joint_topic, None), (pose_type, log.pose, pose_topic, None),
             ("imu", log.imu, imu_topic, None), ("twist_stamped", log.twist, twist_topic, None)]
    parts += [(kind, track, topic, twist) for topic, kind, track, twist in _extra_streams(log)]
    streams, times, payloads = [], [], []
    for kind, part, topic, twist in parts:
        if part is None:
            continue
        stamps = _stamps_ns(part.time, log.time_origin_ns)
        written = stamps if header_stamps else np.zeros_like(stamps)
        if kind == "joint_state":
            data = _joint_payloads(log, encoding, written)
        elif kind == "imu":
            data = _imu_payloads(part, encoding, written)
        elif kind == "twist_stamped":
            data = _twist_payloads(part, encoding, written)
        else:
            data = _pose_payloads(part, encoding, kind, written, twist)
        topic = topic or DEFAULT_TOPICS[kind]
        if any(topic == t for t, _ in streams):
            raise InputError(f"write_log: two streams on topic {topic}")
        streams.append((topic, kind))
        times.append(stamps + offset_ns)
        payloads.append(data)
    if not streams:
        raise InputError("write_log: the log has neither joints nor pose")
    all_times = np.concatenate(times)
    index = np.concatenate([np.full(len(t), k) for k, t in enumerate(times)])
    order = np.argsort(all_times, kind="stable")
    flat = [d for data in payloads for d in data]
    return streams, [(int(all_times[i]), int(index[i]), flat[i]) for i in order]


def _write_mcap(path, streams, messages, encoding: str, compression: str, chunk_size: int) -> dict:
    if compression not in _COMPRESSION:
        raise InputError(f"write_log: compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
    counts = [0] * len(streams)
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=int(chunk_size), compression=_COMPRESSION[compression])
        writer.start(profile="ros2" if encoding == "ros2" else "", library="omnijax")
        channel_ids = []
        for topic, kind in streams:
            if encoding == "ros2":
                schema = writer.register_schema(msgdefs.ros2_schema_name(kind), "ros2msg",
                                                msgdefs.ros2_schema_text(kind).encode())
                channel_ids.append(writer.register_channel(topic, "cdr", schema, {"offered_qos_profiles": _QOS}))
            else:
                schema = writer.register_schema(msgdefs.ros2_schema_name(kind), "jsonschema",
                                                msgdefs.json_schema_text(kind).encode())
                channel_ids.append(writer.register_channel(topic, "json", schema))
        for sequence, (log_time, k, data) in enumerate(messages):
            writer.add_message(channel_ids[k], log_time, data, log_time, sequence)
            counts[k] += 1
        writer.finish()
    return {streams[k][0]: (streams[k][1], counts[k]) for k in range(len(streams))}


def write_log(path, log: Log, *, encoding: str = "ros2", pose_type: str = "pose_stamped",
              joint_topic: str | None = None, pose_topic: str | None = None, compression: str = "zstd",
              chunk_size: int = 1024 * 1024, log_time_offset: float = 0.0, header_stamps: bool = True,
              imu_topic: str | None = None, twist_topic: str | None = None) -> Path:
    """Write ``log`` as one MCAP file and return its path.

    Arguments:
        path: the file to write (overwritten).
        log: joints (JointState messages, one per sample; an all-NaN effort is written as an
            empty effort array) and/or pose (x, y, φ -> position (x, y, 0) and the yaw
            quaternion (0, 0, sin φ/2, cos φ/2)); times are ``log.time_origin_ns`` + time.
        encoding: "ros2" (cdr + ros2msg, profile ros2) or "json" (json + jsonschema).
        pose_type: "pose_stamped", "odometry" (twist and covariances zero) or "tf" (one
            transform frame_id -> child_frame_id per message).
        joint_topic, pose_topic: channel topics (default /joint_states and /pose, /odom or /tf).
        imu_topic, twist_topic: topics of ``log.imu`` (sensor_msgs/Imu, default /imu/data; a
            quantity None or NaN is written with covariance[0] = -1, "not measured") and
            ``log.twist`` (geometry_msgs/TwistStamped in ``twist.frame_id``, default /twist).
            ``log.extras`` go on their own topics (a PoseTrack and a TwistTrack on one topic,
            with equal times: one nav_msgs/Odometry with both; alone: PoseStamped, TwistStamped).
        compression: "zstd", "lz4" or "none".
        chunk_size: bytes of messages per chunk before it is compressed and written.
        log_time_offset: s added to each message's log time (the header stamp stays): a
            recorder that receives messages late.
        header_stamps: False writes header stamps of 0 (the reader then uses the log time).

    >>> import numpy as np, tempfile, os
    >>> from omnijax.logs import JointStates, Log, read_log
    >>> t = np.arange(3) / 10
    >>> log = Log(JointStates(t, np.ones((3, 1)), np.zeros((3, 1)), np.zeros((3, 1)), ("w0",)), None)
    >>> path = write_log(os.path.join(tempfile.mkdtemp(), "x.mcap"), log)
    >>> read_log(path).joints.position[:, 0].tolist()
    [1.0, 1.0, 1.0]
    """
    streams, messages = _messages(log, encoding, pose_type, joint_topic, pose_topic, log_time_offset, header_stamps,
                                  imu_topic, twist_topic)
    _write_mcap(path, streams, messages, encoding, compression, chunk_size)
    return Path(path)


def write_bag(directory, log: Log, *, splits: int = 2, encoding: str = "ros2", pose_type: str = "pose_stamped",
              joint_topic: str | None = None, pose_topic: str | None = None, compression: str = "zstd",
              chunk_size: int = 1024 * 1024, log_time_offset: float = 0.0, header_stamps: bool = True,
              imu_topic: str | None = None, twist_topic: str | None = None) -> Path:
    """Write ``log`` as a rosbag2 bag directory: ``metadata.yaml`` + ``NAME_0.mcap`` ... ``NAME_{splits-1}.mcap``.

    The messages, in log-time order, are split into ``splits`` consecutive files of about
    equal count (as rosbag2's ``--max-bag-size`` would). Other arguments as :func:`write_log`.
    """
    if int(splits) < 1:
        raise InputError(f"write_bag: splits must be >= 1, got {splits}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    streams, messages = _messages(log, encoding, pose_type, joint_topic, pose_topic, log_time_offset, header_stamps,
                                  imu_topic, twist_topic)
    bounds = np.linspace(0, len(messages), int(splits) + 1).round().astype(int)
    files, totals = [], {}
    for k in range(int(splits)):
        name = f"{directory.name}_{k}.mcap"
        part = messages[bounds[k]:bounds[k + 1]]
        counts = _write_mcap(directory / name, streams, part, encoding, compression, chunk_size)
        times = [m[0] for m in part] or [0]
        files.append((name, min(times), max(times) - min(times), len(part)))
        for topic, (kind, count) in counts.items():
            totals[topic] = (kind, totals.get(topic, (kind, 0))[1] + count)
    start = min(f[1] for f in files)
    end = max(f[1] + f[2] for f in files)
    encoding_name = "cdr" if encoding == "ros2" else "json"
    lines = ["rosbag2_bagfile_information:", "  version: 8", "  storage_identifier: mcap",
             "  duration:", f"    nanoseconds: {end - start}", "  starting_time:",
             f"    nanoseconds_since_epoch: {start}", f"  message_count: {len(messages)}",
             "  topics_with_message_count:"]
    for topic, (kind, count) in totals.items():
        lines += ["    - topic_metadata:", f"        name: {topic}", f"        type: {msgdefs.ros2_schema_name(kind)}",
                  f"        serialization_format: {encoding_name}", '        offered_qos_profiles: ""',
                  f"      message_count: {count}"]
    lines += ["  compression_format: \"\"", "  compression_mode: \"\"", "  relative_file_paths:"]
    lines += [f"    - {f[0]}" for f in files]
    lines += ["  files:"]
    for name, first, duration, count in files:
        lines += [f"    - path: {name}", "      starting_time:", f"        nanoseconds_since_epoch: {first}",
                  "      duration:", f"        nanoseconds: {duration}", f"      message_count: {count}"]
    (directory / "metadata.yaml").write_text("\n".join(lines) + "\n")
    return directory


__all__ = ["write_log", "write_bag", "DEFAULT_TOPICS"]
