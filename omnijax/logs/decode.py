"""Decode a channel's messages into column blocks: columnar where the layout is fixed, else per message.

A *block* is a run of messages that share their strings (joint names, frames), held as
numpy columns: :class:`JointBlock`, :class:`PoseBlock` (an Odometry's with its twist),
:class:`ImuBlock`, :class:`TwistBlock`. For ``cdr`` channels each chunk's messages are grouped by length; a group
whose structural bytes match the :class:`~omnijax.logs.cdr.Layout` built from its first
message (decoded by mcap-ros2-support) is read column-wise, the rest one by one through
mcap-ros2-support. ``json`` channels are parsed message by message. Nothing is sorted or
checked here; :mod:`omnijax.logs.reader` does that.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import numpy as np
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from omnijax.errors import LogError
from omnijax.logs import cdr, msgdefs
from omnijax.logs.mcapfile import ChannelData


def _generate(name: str, text: str):
    """mcap-ros2-support's decoder for a schema; its vendored rosidl parser prints to stderr on bad text."""
    with contextlib.redirect_stderr(io.StringIO()):
        return DecoderFactory().decoder_for("cdr", Schema(id=1, name=name, encoding="ros2msg", data=text.encode()))

_NS = 1_000_000_000


@dataclasses.dataclass
class JointBlock:
    """JointState messages with the same names: stamp_ns, log_ns (n,) int64; arrays (n, k) or None if empty."""

    names: tuple
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    position: np.ndarray | None
    velocity: np.ndarray | None
    effort: np.ndarray | None
    columnar: bool = False


@dataclasses.dataclass
class PoseBlock:
    """Poses of one frame pair: stamp_ns, log_ns (n,) int64; xyz (n, 3) m; quat (n, 4) [x, y, z, w];
    twist (n, 6) [linear x, y, z, angular x, y, z] for an Odometry (NaN rows where a JSON
    message has none), else None."""

    frame_id: str
    child_frame_id: str
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray
    columnar: bool = False
    twist: np.ndarray | None = None


@dataclasses.dataclass
class ImuBlock:
    """Imu messages of one frame: stamp_ns, log_ns (n,) int64; orientation (n, 4) [x, y, z, w];
    angular_velocity, linear_acceleration (n, 3); ``*_cov0`` (n,) element 0 of each covariance
    (-1: not measured)."""

    frame_id: str
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    orientation: np.ndarray
    orientation_cov0: np.ndarray
    angular_velocity: np.ndarray
    angular_velocity_cov0: np.ndarray
    linear_acceleration: np.ndarray
    linear_acceleration_cov0: np.ndarray
    columnar: bool = False


@dataclasses.dataclass
class TwistBlock:
    """TwistStamped messages of one frame: stamp_ns, log_ns (n,) int64; twist (n, 6) [linear, angular]."""

    frame_id: str
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    twist: np.ndarray
    columnar: bool = False


def _time_s(ns) -> str:
    return f"{ns / 1e9:.3f} s"


class MessageDecoder:
    """mcap-ros2-support's decoder (or json.loads) for one channel, with omnijax's schema as fallback."""

    def __init__(self, path: str, channel: ChannelData, kind: str):
        self.path, self.channel, self.kind = path, channel, kind
        self.note = None
        self._fn = None

    def _where(self, log_ns=None) -> str:
        where = f"{self.path}: channel {self.channel.topic} ({self.channel.schema_name or 'no schema'})"
        return where + (f" at log time {_time_s(log_ns)}" if log_ns is not None else "")

    def _build(self, payload: bytes, log_ns: int):
        ch = self.channel
        if ch.message_encoding == "json":
            return lambda data: json.loads(bytes(data))
        if ch.message_encoding != "cdr":
            raise LogError(f"{self._where()}: message encoding {ch.message_encoding!r} is not supported "
                           "(expected 'cdr' or 'json')")
        name = ch.schema_name
        errors = []
        if ch.schema_encoding == "ros2msg" and ch.schema_data.strip():
            try:
                fn = _generate(name, ch.schema_data.decode())
                fn(payload)
                return fn
            except Exception as error:  # the rosidl parser and the decoder raise many types
                errors.append(f"its schema fails ({type(error).__name__}: {error})")
        else:
            errors.append("its schema is empty" if ch.schema_encoding in ("ros2msg", "")
                          else f"its schema encoding is {ch.schema_encoding!r}")
        try:
            fn = _generate(msgdefs.ros2_schema_name(self.kind), msgdefs.ros2_schema_text(self.kind))
            fn(payload)
        except Exception as error:
            raise LogError(f"{self._where(log_ns)}: undecodable message ({'; '.join(errors)}; with omnijax's "
                           f"{msgdefs.ros2_schema_name(self.kind)} definition: {type(error).__name__}: {error})") from None
        self.note = (f"{self._where()}: {errors[0]}; decoded with omnijax's own "
                     f"{msgdefs.ros2_schema_name(self.kind)} definition")
        return fn

    def __call__(self, payload, log_ns: int):
        """Decode one payload (a ROS message object or a JSON dict)."""
        payload = bytes(payload)
        if self._fn is None:
            self._fn = self._build(payload, log_ns)
        try:
            return self._fn(payload)
        except Exception as error:
            raise LogError(f"{self._where(log_ns)}: undecodable message ({type(error).__name__}: {error})") from None


def _get(msg, name):
    return msg[name] if isinstance(msg, dict) else getattr(msg, name)


def _stamp_ns(header) -> int:
    stamp = _get(header, "stamp")
    return int(_get(stamp, "sec")) * _NS + int(_get(stamp, "nanosec"))


def _xyz(v):
    return [float(_get(v, "x")), float(_get(v, "y")), float(_get(v, "z"))]


def _quat(q):
    return [float(_get(q, "x")), float(_get(q, "y")), float(_get(q, "z")), float(_get(q, "w"))]


def _floats(values):
    return [float(v) for v in values]


def _twist6(twist):
    """[linear x, y, z, angular x, y, z] of a geometry_msgs/Twist."""
    return _xyz(_get(twist, "linear")) + _xyz(_get(twist, "angular"))


# ---------------------------------------------------------------------------------------
# per-message decoding: lists of rows, grouped into blocks by their strings


def _joint_row(msg):
    names = tuple(str(n) for n in _get(msg, "name"))
    return (names, _stamp_ns(_get(msg, "header")), _floats(_get(msg, "position")),
            _floats(_get(msg, "velocity")), _floats(_get(msg, "effort")))


def _pose_rows(msg, kind):
    """[(frame_id, child, stamp_ns, xyz, quat, twist)] of one message (twist: 6 floats for an Odometry, else None)."""
    if kind == "tf":
        out = []
        for tr in _get(msg, "transforms"):
            header = _get(tr, "header")
            t = _get(tr, "transform")
            out.append((str(_get(header, "frame_id")), str(_get(tr, "child_frame_id")), _stamp_ns(header),
                        _xyz(_get(t, "translation")), _quat(_get(t, "rotation")), None))
        return out
    header = _get(msg, "header")
    twist = None
    if kind == "odometry":
        pose = _get(_get(msg, "pose"), "pose")
        child = str(_get(msg, "child_frame_id"))
        if isinstance(msg, dict) and "twist" not in msg:
            twist = [float("nan")] * 6  # a JSON message without its twist: not logged
        else:
            twist = _twist6(_get(_get(msg, "twist"), "twist"))
    else:
        pose = _get(msg, "pose")
        child = ""
    return [(str(_get(header, "frame_id")), child, _stamp_ns(header), _xyz(_get(pose, "position")),
             _quat(_get(pose, "orientation")), twist)]


def _imu_row(msg):
    """(frame_id, stamp_ns, orientation, its cov[0], angular velocity, cov[0], acceleration, cov[0])."""
    header = _get(msg, "header")
    return (str(_get(header, "frame_id")), _stamp_ns(header),
            _quat(_get(msg, "orientation")), float(_get(msg, "orientation_covariance")[0]),
            _xyz(_get(msg, "angular_velocity")), float(_get(msg, "angular_velocity_covariance")[0]),
            _xyz(_get(msg, "linear_acceleration")), float(_get(msg, "linear_acceleration_covariance")[0]))


def _twist_row(msg):
    header = _get(msg, "header")
    return str(_get(header, "frame_id")), _stamp_ns(header), _twist6(_get(msg, "twist"))


def _joint_blocks_from_rows(rows) -> list[JointBlock]:
    groups: dict = {}
    for names, stamp, log_ns, p, v, e in rows:
        key = (names, len(p), len(v), len(e))
        groups.setdefault(key, []).append((stamp, log_ns, p, v, e))
    blocks = []
    for (names, npos, nvel, neff), items in groups.items():
        def col(k, count):
            if count == 0:
                return None
            return np.array([it[k] for it in items], np.float64).reshape(len(items), count)

        blocks.append(JointBlock(names, np.array([it[0] for it in items], np.int64),
                                 np.array([it[1] for it in items], np.int64),
                                 col(2, npos), col(3, nvel), col(4, neff)))
    return blocks


def _pose_blocks_from_rows(rows) -> list[PoseBlock]:
    groups: dict = {}
    for frame, child, stamp, log_ns, xyz, quat, twist in rows:
        groups.setdefault((frame, child), []).append((stamp, log_ns, xyz, quat, twist))
    return [PoseBlock(frame, child, np.array([i[0] for i in items], np.int64), np.array([i[1] for i in items], np.int64),
                      np.array([i[2] for i in items], np.float64).reshape(-1, 3),
                      np.array([i[3] for i in items], np.float64).reshape(-1, 4),
                      twist=None if items[0][4] is None else np.array([i[4] for i in items], np.float64).reshape(-1, 6))
            for (frame, child), items in groups.items()]


def _imu_blocks_from_rows(rows) -> list[ImuBlock]:
    groups: dict = {}
    for frame, *rest in rows:
        groups.setdefault(frame, []).append(rest)
    blocks = []
    for frame, items in groups.items():
        stamp, log_ns, quat, qc, av, ac, la, lc = (list(x) for x in zip(*items))
        blocks.append(ImuBlock(frame, np.array(stamp, np.int64), np.array(log_ns, np.int64),
                               np.array(quat, np.float64).reshape(-1, 4), np.array(qc, np.float64),
                               np.array(av, np.float64).reshape(-1, 3), np.array(ac, np.float64),
                               np.array(la, np.float64).reshape(-1, 3), np.array(lc, np.float64)))
    return blocks


def _twist_blocks_from_rows(rows) -> list[TwistBlock]:
    groups: dict = {}
    for frame, stamp, log_ns, twist in rows:
        groups.setdefault(frame, []).append((stamp, log_ns, twist))
    return [TwistBlock(frame, np.array([i[0] for i in items], np.int64), np.array([i[1] for i in items], np.int64),
                       np.array([i[2] for i in items], np.float64).reshape(-1, 6))
            for frame, items in groups.items()]


# ---------------------------------------------------------------------------------------
# columnar decoding of one length group


def _stamps(layout, rows, prefix="stamp"):
    sec = cdr.field(layout, rows, prefix + ".sec")[:, 0].astype(np.int64)
    nsec = cdr.field(layout, rows, prefix + ".nanosec")[:, 0].astype(np.int64)
    return sec * _NS + nsec


def _columnar_joint(first_msg, rows):
    names = tuple(str(n) for n in first_msg.name)
    layout = cdr.joint_state_layout(str(first_msg.header.frame_id), names, len(first_msg.position),
                                    len(first_msg.velocity), len(first_msg.effort))
    if layout.size != rows.shape[1]:
        return None, None
    ok = cdr.matches(layout, rows)
    good = rows[ok]

    def col(name):
        return cdr.field(layout, good, name).astype(np.float64) if layout.slots[name][1] else None

    return ok, (names, _stamps(layout, good), col("position"), col("velocity"), col("effort"))


def _columnar_pose(first_msg, rows, kind):
    if kind == "pose_stamped":
        layout = cdr.pose_stamped_layout(str(first_msg.header.frame_id))
        frames = [(str(first_msg.header.frame_id), "")]
        prefixes = [""]
    elif kind == "odometry":
        layout = cdr.odometry_layout(str(first_msg.header.frame_id), str(first_msg.child_frame_id))
        frames = [(str(first_msg.header.frame_id), str(first_msg.child_frame_id))]
        prefixes = [""]
    else:
        frames = [(str(t.header.frame_id), str(t.child_frame_id)) for t in first_msg.transforms]
        layout = cdr.tf_layout(frames)
        prefixes = [f"{k}." for k in range(len(frames))]
    if layout.size != rows.shape[1]:
        return None, None
    ok = cdr.matches(layout, rows)
    good = rows[ok]
    out = []
    for (frame, child), pre in zip(frames, prefixes):
        twist = cdr.field(layout, good, "twist") if kind == "odometry" else None
        out.append((frame, child, _stamps(layout, good, pre + "stamp"), cdr.field(layout, good, pre + "position"),
                    cdr.field(layout, good, pre + "orientation"), twist))
    return ok, out


def _columnar_imu(first_msg, rows):
    layout = cdr.imu_layout(str(first_msg.header.frame_id))
    if layout.size != rows.shape[1]:
        return None, None
    ok = cdr.matches(layout, rows)
    good = rows[ok]
    fields = [cdr.field(layout, good, name) for name in ("orientation", "angular_velocity", "linear_acceleration")]
    cov0 = [cdr.field(layout, good, name + "_covariance")[:, 0]
            for name in ("orientation", "angular_velocity", "linear_acceleration")]
    return ok, (str(first_msg.header.frame_id), _stamps(layout, good), fields[0], cov0[0], fields[1], cov0[1],
                fields[2], cov0[2])


def _columnar_twist(first_msg, rows):
    layout = cdr.twist_stamped_layout(str(first_msg.header.frame_id))
    if layout.size != rows.shape[1]:
        return None, None
    ok = cdr.matches(layout, rows)
    good = rows[ok]
    return ok, (str(first_msg.header.frame_id), _stamps(layout, good), cdr.field(layout, good, "twist"))


def _json_batch(piece, kind: str):
    """All JSON messages of a piece parsed as one JSON array, read as columns; None (use the
    per-message path, which names the bad message) unless every message has the same
    strings and array lengths and the documented fields."""
    view = memoryview(piece.buffer)
    text = b"[" + b",".join(view[int(a):int(a) + int(b)] for a, b in zip(piece.starts, piece.lengths)) + b"]"
    try:
        msgs = json.loads(text)
        stamps = np.array([(m["header"]["stamp"]["sec"], m["header"]["stamp"]["nanosec"]) for m in msgs], np.int64)
        stamp_ns = stamps[:, 0] * _NS + stamps[:, 1]
        first = msgs[0]
        if kind == "joint_state":
            names = first["name"]
            if not all(m["name"] == names for m in msgs):
                return None
            cols = []
            for name in ("position", "velocity", "effort"):
                a = np.array([m[name] for m in msgs], np.float64)
                if a.ndim != 2:
                    return None
                cols.append(a if a.shape[1] else None)
            return JointBlock(tuple(str(x) for x in names), stamp_ns, piece.log_times.copy(), *cols, columnar=True)
        frame = first["header"]["frame_id"]
        if not all(m["header"]["frame_id"] == frame for m in msgs):
            return None
        if kind == "imu":
            cols = []
            for name, keys in (("orientation", "xyzw"), ("angular_velocity", "xyz"), ("linear_acceleration", "xyz")):
                cols.append(np.array([[m[name][k] for k in keys] for m in msgs], np.float64))
                cols.append(np.array([m[name + "_covariance"][0] for m in msgs], np.float64))
            return ImuBlock(str(frame), stamp_ns, piece.log_times.copy(), *cols, columnar=True)
        if kind == "twist_stamped":
            return TwistBlock(str(frame), stamp_ns, piece.log_times.copy(),
                              np.array([_twist6(m["twist"]) for m in msgs], np.float64), columnar=True)
        child = first.get("child_frame_id", "") if kind == "odometry" else ""
        twist = None
        if kind == "odometry":
            if not all(m["child_frame_id"] == child for m in msgs):
                return None
            poses = [m["pose"]["pose"] for m in msgs]
            twist = np.array([_twist6(m["twist"]["twist"]) if "twist" in m else [np.nan] * 6 for m in msgs],
                             np.float64)
        else:
            poses = [m["pose"] for m in msgs]
        xyz = np.array([(p["position"]["x"], p["position"]["y"], p["position"]["z"]) for p in poses], np.float64)
        quat = np.array([(q["x"], q["y"], q["z"], q["w"]) for q in (p["orientation"] for p in poses)], np.float64)
        return PoseBlock(str(frame), str(child), stamp_ns, piece.log_times.copy(), xyz, quat, columnar=True,
                         twist=twist)
    except (ValueError, KeyError, TypeError, AttributeError, IndexError):
        return None


def decode_channel(path: str, channel: ChannelData, kind: str, columnar: bool = True):
    """Blocks of one channel: list[JointBlock] for kind 'joint_state', list[ImuBlock] for 'imu',
    list[TwistBlock] for 'twist_stamped', else list[PoseBlock] (an Odometry's with its twist).

    Arguments:
        path: the log's path, for messages.
        channel: the scanned channel.
        kind: 'joint_state', 'pose_stamped', 'odometry', 'tf', 'imu' or 'twist_stamped'.
        columnar: False decodes every message through mcap-ros2-support (the reference), and
            every JSON message on its own.

    Returns (blocks, notes).
    """
    decoder = MessageDecoder(path, channel, kind)
    rows, blocks = [], []

    def slow(piece, idx):
        for i in idx:
            s, ln, t = int(piece.starts[i]), int(piece.lengths[i]), int(piece.log_times[i])
            msg = decoder(piece.buffer[s:s + ln], t)
            try:
                if kind == "joint_state":
                    names, stamp, p, v, e = _joint_row(msg)
                    rows.append((names, stamp, t, p, v, e))
                elif kind == "imu":
                    frame, stamp, *values = _imu_row(msg)
                    rows.append((frame, stamp, t, *values))
                elif kind == "twist_stamped":
                    frame, stamp, twist = _twist_row(msg)
                    rows.append((frame, stamp, t, twist))
                else:
                    for frame, child, stamp, xyz, quat, twist in _pose_rows(msg, kind):
                        rows.append((frame, child, stamp, t, xyz, quat, twist))
            except (KeyError, AttributeError, TypeError, ValueError, IndexError) as error:
                raise LogError(f"{decoder._where(t)}: message lacks the fields of {msgdefs.ros2_schema_name(kind)} "
                               f"({type(error).__name__}: {error})") from None

    columnar_of = {"joint_state": _columnar_joint, "imu": _columnar_imu, "twist_stamped": _columnar_twist}
    for piece in channel.pieces:
        n = len(piece.starts)
        if n == 0:
            continue
        if columnar and channel.message_encoding == "json" and kind != "tf":
            got = _json_batch(piece, kind)
            if got is not None:
                blocks.append(got)
                continue
        if not columnar or channel.message_encoding != "cdr":
            slow(piece, range(n))
            continue
        for length in np.unique(piece.lengths):
            idx = np.flatnonzero(piece.lengths == length)
            first = int(idx[0])
            s = int(piece.starts[first])
            msg = decoder(piece.buffer[s:s + int(length)], int(piece.log_times[first]))
            rows_bytes = cdr.gather_rows(piece.buffer, piece.starts[idx], int(length))
            try:
                if kind in columnar_of:
                    ok, got = columnar_of[kind](msg, rows_bytes)
                else:
                    ok, got = _columnar_pose(msg, rows_bytes, kind)
            except (AttributeError, TypeError):  # a schema that names its fields otherwise
                ok, got = None, None
            if ok is None:
                slow(piece, idx)
                continue
            log_ns = piece.log_times[idx[ok]]
            if len(log_ns):
                if kind == "joint_state":
                    names, stamp, p, v, e = got
                    blocks.append(JointBlock(names, stamp, log_ns, p, v, e, columnar=True))
                elif kind == "imu":
                    frame, stamp, *values = got
                    blocks.append(ImuBlock(frame, stamp, log_ns, *values, columnar=True))
                elif kind == "twist_stamped":
                    frame, stamp, twist = got
                    blocks.append(TwistBlock(frame, stamp, log_ns, twist, columnar=True))
                else:
                    for frame, child, stamp, xyz, quat, twist in got:
                        blocks.append(PoseBlock(frame, child, stamp, log_ns, xyz, quat, columnar=True, twist=twist))
            if not ok.all():
                slow(piece, idx[~ok])
    if rows:
        from_rows = {"joint_state": _joint_blocks_from_rows, "imu": _imu_blocks_from_rows,
                     "twist_stamped": _twist_blocks_from_rows}.get(kind, _pose_blocks_from_rows)
        blocks += from_rows(rows)
    notes = [decoder.note] if decoder.note else []
    return blocks, notes
