"""Read an MCAP log (ROS 2 or JSON, one file or a rosbag2 bag) into :class:`~omnijax.logs.types.Log` arrays.

:func:`read_log` picks the wheel JointState channel and the pose source (from a
:class:`LogMapping`, or by itself when there is only one of each), and the optional IMU
(``sensor_msgs/msg/Imu``) and body twist (an Odometry's twist or a ``TwistStamped``) the same
way, except that several candidates for these are a note (none read), not an error; decodes them
(columnar where the layout is fixed, see :mod:`omnijax.logs.decode`), puts each stream on
its own clock (header stamps, or log times), and checks what a fit must not get silently
wrong: non-finite values, stamps that go backwards or repeat, gaps, joint names, a stream
that covers much less time than the other. Problems it can work around (a corrupt chunk,
a truncated file, a zero stamp) become ``Log.notes``; the rest raise
:class:`~omnijax.errors.LogError` with one line naming the file, channel and time.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from omnijax.errors import LogError, SpecError
from omnijax.logs import msgdefs
from omnijax.logs.decode import decode_channel
from omnijax.logs.mcapfile import Scan, scan_path
from omnijax.logs.outliers import spikes
from omnijax.logs.types import ImuTrack, JointStates, Log, PoseTrack, TwistTrack

_NS = 1_000_000_000
# Stamps below this are sim time / time since boot (keep time 0 at stamp 0); above it they
# are wall-clock (shift to the whole second before the first stamp to keep ns in float64).
WALL_CLOCK_NS = 10**15
# A pose quaternion whose norm is further than this from 1 is not a rotation (a zeroed
# message, a unit mix-up): mocap and odometry publish norms within 1e-6 of 1.
QUATERNION_NORM_TOL = 1e-2
# Norms off 1 by more than this (float32 rounding is 1e-7) are normalised with a note: the yaw
# formula assumes a unit quaternion, and a norm of 1.004 moved the yaw by up to 8 mrad.
QUATERNION_NOTE_TOL = 1e-6
OUTLIER_MODES = ("drop", "keep", "refuse")
POSE_KINDS = ("pose_stamped", "odometry", "tf")
TWIST_KINDS = ("odometry", "twist_stamped")
# ROS marks a quantity an IMU does not measure with element 0 of its covariance set to -1.
NOT_MEASURED = -1.0
STATIC_TF_TOPICS = ("/tf_static", "tf_static")


@dataclasses.dataclass(frozen=True)
class LogMapping:
    """Which channels and joints of a log are the robot's wheels and pose, and how to read them.

    Attributes:
        joint_topic: the sensor_msgs/JointState channel (None: the only one in the log).
        joint_names: the wheels' joint names, in the model's wheel order (None: the names
            of the channel's messages, in their order).
        pose_topic: the pose channel: geometry_msgs/PoseStamped, nav_msgs/Odometry or
            tf2_msgs/TFMessage (None: the only pose source in the log).
        child_frame: the body frame: selects the transform of a TFMessage channel and the
            child_frame_id of an Odometry channel (None: the only one there is).
        stamp: "header" (header stamps; a stamp of 0 means "not set", as in ROS, and
            falls back to the log time, except for a channel's first message when all later
            stamps are set: sim time that starts at 0) or "log_time" (the recorder's
            receive time).
        max_gap_s: s, the longest gap allowed between two samples of a stream (None: any).
            Gaps where the file lost a corrupt chunk are reported as notes instead.
        min_coverage: each stream must overlap the other for at least this fraction of the
            longer one's time span (None: no check).
        time_origin: "auto" (0, or the whole second before the first stamp for wall-clock
            stamps, see ``Log.time_origin_ns``) or "zero" (times are stamps in s).
        columnar: decode fixed-layout CDR messages column-wise (False: every message
            through mcap-ros2-support; same numbers, slower).
        strict: raise LogError for damage the reader can work around (corrupt chunks, a
            truncated file) instead of keeping the intact data with a note.
        outliers: what to do with isolated samples far outside the rest of their signal
            (:func:`omnijax.logs.outliers.spikes`: a wheel speed of 1e30, a pose that jumps
            for one frame): "drop" (default: the message is left out, with a note), "keep",
            or "refuse" (LogError).
        imu_topic: the sensor_msgs/Imu channel (None: the only one, if there is one; with
            several, none is read, with a note). A named channel that cannot be read is a
            LogError; one picked by itself is left out with a note instead.
        twist_topic: the body twist channel: nav_msgs/Odometry (its twist, in its child
            frame; ``child_frame`` picks one of several) or geometry_msgs/TwistStamped (None:
            the only twist source whose twist is not zero in every message; several: none,
            with a note). It may be the pose's Odometry channel. Errors as for imu_topic.
    """

    joint_topic: str | None = None
    joint_names: tuple[str, ...] | None = None
    pose_topic: str | None = None
    child_frame: str | None = None
    stamp: str = "header"
    max_gap_s: float | None = 0.5
    min_coverage: float | None = 0.5
    time_origin: str = "auto"
    columnar: bool = True
    strict: bool = False
    outliers: str = "drop"
    imu_topic: str | None = None
    twist_topic: str | None = None

    def __post_init__(self):
        for key in ("joint_topic", "pose_topic", "child_frame", "imu_topic", "twist_topic"):
            value = getattr(self, key)
            if value is not None and not isinstance(value, str):
                raise SpecError(f"log mapping: {key} must be a string, got {value!r}")
        if self.joint_names is not None:
            names = self.joint_names
            if isinstance(names, str) or not all(isinstance(n, str) for n in names) or not len(names):
                raise SpecError(f"log mapping: joint_names must be a non-empty list of strings, got {names!r}")
            if len(set(names)) != len(names):
                raise SpecError(f"log mapping: joint_names has duplicates: {list(names)}")
            object.__setattr__(self, "joint_names", tuple(names))
        if self.stamp not in ("header", "log_time"):
            raise SpecError(f"log mapping: stamp must be 'header' or 'log_time', got {self.stamp!r}")
        if self.outliers not in OUTLIER_MODES:
            raise SpecError(f"log mapping: outliers must be one of {', '.join(map(repr, OUTLIER_MODES))}, "
                            f"got {self.outliers!r}")
        if self.time_origin not in ("auto", "zero"):
            raise SpecError(f"log mapping: time_origin must be 'auto' or 'zero', got {self.time_origin!r}")
        for key in ("max_gap_s", "min_coverage"):
            value = getattr(self, key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0):
                raise SpecError(f"log mapping: {key} must be a positive number or None, got {value!r}")

    @classmethod
    def from_dict(cls, table: dict) -> "LogMapping":
        """From a dict such as a fit spec's [log] table; an unknown key raises SpecError naming it."""
        if isinstance(table, LogMapping):
            return table
        if not isinstance(table, dict):
            raise SpecError(f"log mapping: expected a table (dict), got {type(table).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        for key in table:
            if key not in known:
                raise SpecError(f"log mapping: unknown key {key!r} (known: {', '.join(sorted(known))})")
        return cls(**table)


def _mapping(mapping, options) -> LogMapping:
    if mapping is None:
        mapping = LogMapping()
    elif isinstance(mapping, dict):
        mapping = LogMapping.from_dict(mapping)
    elif not isinstance(mapping, LogMapping):
        raise SpecError(f"read_log: mapping must be a LogMapping or a dict, got {type(mapping).__name__}")
    if options:
        known = {f.name for f in dataclasses.fields(LogMapping)}
        for key in options:
            if key not in known:
                raise SpecError(f"read_log: unknown option {key!r} (known: {', '.join(sorted(known))})")
        mapping = dataclasses.replace(mapping, **options)
    return mapping


def _t(ns) -> str:
    return f"{ns / 1e9:.3f} s"


def _at(ns, first_ns) -> str:
    """A time as a person reads a plot of the channel: seconds since its first stamp, then the stamp."""
    return f"{(ns - first_ns) / 1e9:.3f} s (stamp {_t(ns)})"


def _describe(ch) -> str:
    return f"{ch.topic} ({ch.schema_name or 'no schema'}, {ch.message_encoding}, {ch.count} messages)"


@dataclasses.dataclass
class Selection:
    """What a read would use: the joint channel, the pose channel, its kind and child frame, the
    IMU and twist channels (``*_auto``: picked by the reader, not named), and notes."""

    joint: object = None
    pose: object = None
    pose_kind: str | None = None
    child_frame: str | None = None
    notes: list = dataclasses.field(default_factory=list)
    pose_blocks: list | None = None
    imu: object = None
    imu_auto: bool = False
    twist: object = None
    twist_kind: str | None = None
    twist_child: str | None = None
    twist_blocks: list | None = None
    twist_auto: bool = False
    decoded: dict = dataclasses.field(default_factory=dict)

    def blocks(self, scan: Scan, channel, kind: str, columnar: bool) -> list:
        """The channel's decoded blocks, decoded once per read (an Odometry serves pose and twist)."""
        key = id(channel)
        if key not in self.decoded:
            blocks, notes = decode_channel(scan.path, channel, kind, columnar=columnar)
            self.notes.extend(notes)
            self.decoded[key] = blocks
        return self.decoded[key]


def _by_topic(scan: Scan, topic: str, what: str, kinds) -> object:
    found = [ch for ch in scan.channels.values() if ch.topic == topic]
    if not found:
        listing = ", ".join(sorted({ch.topic for ch in scan.channels.values()})) or "none"
        raise LogError(f"{scan.path}: no channel {topic} for the {what} (channels: {listing})")
    usable = [ch for ch in found if msgdefs.kind_of(ch.schema_name) in kinds]
    if not usable:
        ch = found[0]
        wanted = " or ".join(msgdefs.ros2_schema_name(k) for k in kinds)
        raise LogError(f"{scan.path}: channel {topic} has schema {ch.schema_name or '(none)'!r} "
                       f"({ch.schema_encoding or 'no schema encoding'}, {ch.message_encoding}): unknown for the "
                       f"{what}, expected {wanted}")
    if len(usable) > 1:
        raise LogError(f"{scan.path}: channel {topic} appears with several schemas: "
                       + "; ".join(_describe(ch) for ch in usable))
    return usable[0]


def select(scan: Scan, mapping: LogMapping) -> Selection:
    """Choose the joint and pose channels of a scanned log (raises LogError when it cannot)."""
    sel = Selection()
    channels = list(scan.channels.values())
    if mapping.joint_topic is not None:
        sel.joint = _by_topic(scan, mapping.joint_topic, "wheel joint states", ("joint_state",))
    else:
        found = [ch for ch in channels if msgdefs.kind_of(ch.schema_name) == "joint_state"]
        if len(found) > 1:
            raise LogError(f"{scan.path}: several JointState channels: " + "; ".join(_describe(c) for c in found)
                           + ": name one as joint_topic in the log mapping")
        if found:
            sel.joint = found[0]
            sel.notes.append(f"{scan.path}: using joint channel {found[0].topic} (the only sensor_msgs/msg/JointState "
                             "channel)")
        else:
            sel.notes.append(f"{scan.path}: no sensor_msgs/msg/JointState channel: no joint states")

    if mapping.pose_topic is not None:
        ch = _by_topic(scan, mapping.pose_topic, "pose", POSE_KINDS)
        candidates = [(ch, msgdefs.kind_of(ch.schema_name))]
        auto = False
    else:
        candidates = [(ch, msgdefs.kind_of(ch.schema_name)) for ch in channels
                      if msgdefs.kind_of(ch.schema_name) in POSE_KINDS and ch.topic not in STATIC_TF_TOPICS]
        auto = True
    # Expand to (channel, kind, child frame, blocks): TF and Odometry channels by child frame.
    sources = []
    for ch, kind in candidates:
        if kind == "pose_stamped" or ch.count == 0:
            sources.append((ch, kind, None, None))
            continue
        blocks = sel.blocks(scan, ch, kind, mapping.columnar)
        children = sorted({b.child_frame_id for b in blocks})
        for child in children:
            sources.append((ch, kind, child, [b for b in blocks if b.child_frame_id == child]))
    if mapping.child_frame is not None:
        matching = [s for s in sources if s[2] == mapping.child_frame]
        if not matching and not (sources and all(s[1] == "pose_stamped" for s in sources)):
            listing = "; ".join(f"{s[0].topic} child {s[2]}" for s in sources if s[2] is not None) or "none"
            raise LogError(f"{scan.path}: no pose with child frame {mapping.child_frame!r} "
                           f"(child frames: {listing})")
        if matching:
            sources = matching

    def name(s):
        return f"{s[0].topic} ({s[0].schema_name}" + (f", child frame {s[2]})" if s[2] is not None else ")")

    sources.sort(key=lambda s: (s[0].topic, s[2] or ""))
    if len(sources) > 1:
        what = "pose sources" if auto else f"child frames on {mapping.pose_topic}"
        key = "pose_topic and child_frame" if auto else "child_frame"
        raise LogError(f"{scan.path}: several {what}: " + "; ".join(name(s) for s in sources)
                       + f": name the one to use as {key} in the log mapping")
    if sources:
        sel.pose, sel.pose_kind, sel.child_frame, sel.pose_blocks = sources[0]
        if auto:
            sel.notes.append(f"{scan.path}: using pose source {name(sources[0])} (the only one)")
        elif mapping.child_frame is None and sel.child_frame is not None:
            # The topic was named, the child frame was not: only the frame was chosen here.
            sel.notes.append(f"{scan.path}: using child frame {sel.child_frame} of the named pose topic "
                             f"{sel.pose.topic} (the only one on it)")
    elif auto:
        sel.notes.append(f"{scan.path}: no pose channel (PoseStamped, Odometry or TFMessage): no pose")
    _select_imu(scan, mapping, sel)
    _select_twist(scan, mapping, sel)
    return sel


def _select_imu(scan: Scan, mapping: LogMapping, sel: Selection) -> None:
    if mapping.imu_topic is not None:
        sel.imu = _by_topic(scan, mapping.imu_topic, "IMU", ("imu",))
        return
    found = [ch for ch in scan.channels.values() if msgdefs.kind_of(ch.schema_name) == "imu"]
    if len(found) > 1:
        sel.notes.append(f"{scan.path}: several sensor_msgs/msg/Imu channels: " + "; ".join(_describe(c) for c in found)
                         + ": none read; name one as imu_topic in the log mapping")
    elif found:
        sel.imu, sel.imu_auto = found[0], True
        sel.notes.append(f"{scan.path}: using IMU channel {found[0].topic} (the only sensor_msgs/msg/Imu channel)")


def _no_twist(blocks) -> bool:
    """Every message's twist is zero or absent: an Odometry that carries a pose only."""
    return all(b.twist is None or not (np.isfinite(b.twist) & (b.twist != 0)).any() for b in blocks)


def _select_twist(scan: Scan, mapping: LogMapping, sel: Selection) -> None:
    named = mapping.twist_topic is not None
    if named:
        ch = _by_topic(scan, mapping.twist_topic, "twist", TWIST_KINDS)
        candidates = [(ch, msgdefs.kind_of(ch.schema_name))]
    else:
        candidates = [(ch, msgdefs.kind_of(ch.schema_name)) for ch in scan.channels.values()
                      if msgdefs.kind_of(ch.schema_name) in TWIST_KINDS]
    sources = []  # (channel, kind, child frame, blocks)
    for ch, kind in candidates:
        if kind == "twist_stamped" or ch.count == 0:
            sources.append((ch, kind, None, None))
            continue
        try:
            blocks = sel.blocks(scan, ch, kind, mapping.columnar)
        except LogError as error:
            if named:
                raise
            # a channel nothing asked for: a broken one must not stop a read that does not need it
            sel.notes.append(f"{error}: not read as a twist")
            continue
        for child in sorted({b.child_frame_id for b in blocks}):
            mine = [b for b in blocks if b.child_frame_id == child]
            if _no_twist(mine):
                if not named:
                    continue  # an Odometry that carries a pose only (the writer's, a tracker's): no twist, silently
                sel.notes.append(f"{scan.path}: channel {ch.topic} ({ch.schema_name}, child frame {child}): its twist "
                                 "is zero or absent in every message")
            sources.append((ch, kind, child, mine))
    if mapping.child_frame is not None:
        matching = [s for s in sources if s[2] == mapping.child_frame]
        if matching:
            sources = matching

    def name(s):
        return f"{s[0].topic} ({s[0].schema_name}" + (f", child frame {s[2]})" if s[2] is not None else ")")

    if len(sources) > 1:
        if named:
            raise LogError(f"{scan.path}: several child frames on {mapping.twist_topic}: "
                           + "; ".join(name(s) for s in sources) + ": name the one to use as child_frame")
        sel.notes.append(f"{scan.path}: several twist sources: " + "; ".join(name(s) for s in sources)
                         + ": none read; name one as twist_topic in the log mapping")
        return
    if sources:
        sel.twist, sel.twist_kind, sel.twist_child, sel.twist_blocks = sources[0]
        sel.twist_auto = not named
        if not named:
            sel.notes.append(f"{scan.path}: using twist source {name(sources[0])} (the only one)")


def _finish_time(stamp_ns, log_ns, mode, path, topic, notes):
    if mode == "log_time":
        return log_ns.copy()
    zero = stamp_ns == 0
    if zero.size > 1 and zero[0] and not zero[1:].any():
        # Only the first stamp is 0 and the rest are set: sim time starting at t = 0.
        zero = np.zeros_like(zero)
    if (zero & (log_ns != 0)).any():  # a stamp of 0 at log time 0 is simply t = 0
        notes.append(f"{path}: channel {topic}: {int(zero.sum())} of {len(zero)} messages have a zero header "
                     "stamp: used their log time")
        return np.where(zero, log_ns, stamp_ns)
    return stamp_ns


def _drop_duplicates(t_ns, log_ns, arrays, path, topic, notes):
    """Drop messages that repeat the previous one exactly (same stamp, same values: recorded
    twice); a repeated stamp with other values is left for :func:`_check_times` to refuse."""
    if t_ns.size < 2:
        return t_ns, log_ns, arrays
    same = t_ns[1:] == t_ns[:-1]
    for a in arrays:
        flat = a.reshape(len(a), -1)
        same &= ((flat[1:] == flat[:-1]) | (np.isnan(flat[1:]) & np.isnan(flat[:-1]))).all(axis=1)
    if not same.any():
        return t_ns, log_ns, arrays
    keep = np.r_[True, ~same]
    notes.append(f"{path}: channel {topic}: dropped {int(same.sum())} duplicate messages (same stamp and values), "
                 f"the first at {_t(t_ns[1:][same][0])}")
    return t_ns[keep], log_ns[keep], [a[keep] for a in arrays]


def _screen(t_ns, columns, path, topic, mapping, notes):
    """Rows to keep: False where a column has an isolated spike (``mapping.outliers``).

    ``columns``: [(what, unit, (T, C) values, labels of the C columns, kind)]; a column with
    non-finite values (a field the log does not carry) is not screened.
    """
    keep = np.ones(len(t_ns), bool)
    if mapping.outliers == "keep":
        return keep
    t0 = t_ns[0] if len(t_ns) else 0
    for what, unit, values, labels, kind in columns:
        finite = np.isfinite(values).all(axis=0)
        if not finite.any():
            continue
        bad, deviation, threshold = spikes(values[:, finite], kind)
        labels = [label for label, f in zip(labels, finite) if f]
        for c in np.flatnonzero(bad.any(axis=0)):
            rows = np.flatnonzero(bad[:, c])
            r = int(rows[np.argmax(deviation[rows, c])])
            full = np.flatnonzero(finite)[c]
            u = f" {unit}" if unit else ""
            message = (f"{path}: channel {topic}: {len(rows)} {what} value(s) of {labels[c]} far outside the rest "
                       f"of the log, the worst {values[r, full]:.6g}{u} at {_at(t_ns[r], t0)} from the channel's "
                       f"first stamp, {deviation[r, c]:.3g}{u} off its neighbours where the limit is "
                       f"{threshold[c]:.3g}{u}")
            if mapping.outliers == "refuse":
                raise LogError(message + " (outliers = 'refuse')")
            notes.append(message + f": outlier(s), their message(s) left out")
            keep[rows] = False
    return keep


def _check_times(t_ns, log_ns, path, topic, mapping, lost, notes):
    d = np.diff(t_ns)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0])
        what = "repeat" if d[i] == 0 else f"go backwards by {-d[i] / 1e9:.6f} s"
        raise LogError(f"{path}: channel {topic}: stamps {what} at {_at(t_ns[i + 1], t_ns[0])} (after "
                       f"{_t(t_ns[i])}, message {i + 1} of {len(t_ns)} in log-time order)")
    if mapping.max_gap_s is not None and d.size:
        for i in np.flatnonzero(d > mapping.max_gap_s * 1e9):
            a, b = int(log_ns[i]), int(log_ns[i + 1])
            explained = any(lo <= b and hi >= a for lo, hi in lost)
            msg = (f"{path}: channel {topic}: gap of {d[i] / 1e9:.3f} s from {_at(t_ns[i], t_ns[0])} to "
                   f"{_t(t_ns[i + 1])}, counted from the channel's first stamp")
            if not explained:
                raise LogError(msg + f" (longer than max_gap_s = {mapping.max_gap_s} s)")
            notes.append(msg + " where the file lost data")


def _joints(scan, sel, mapping, notes):
    ch = sel.joint
    path = scan.path
    if ch.count == 0:
        raise LogError(f"{path}: channel {ch.topic} has no intact messages" + _damage(scan))
    blocks, dnotes = decode_channel(path, ch, "joint_state", columnar=mapping.columnar)
    notes.extend(dnotes)
    sets = {}
    for b in blocks:
        first = int(b.log_ns.min())
        if b.names not in sets or first < sets[b.names]:
            sets[b.names] = first
    if mapping.joint_names is not None:
        target = mapping.joint_names
    else:
        distinct = sorted(sets, key=sets.get)
        if len({frozenset(s) for s in distinct}) > 1:
            raise LogError(f"{path}: channel {ch.topic} publishes different joint sets "
                           + "; ".join(f"{list(s)} (from {_t(sets[s])})" for s in distinct)
                           + ": name the wheels as joint_names in the log mapping")
        target = distinct[0]
    parts, skipped = [], 0
    for b in blocks:
        present = [n in b.names for n in target]
        if not any(present):
            skipped += len(b.log_ns)
            continue
        if not all(present):
            missing = [n for n, p in zip(target, present) if not p]
            raise LogError(f"{path}: channel {ch.topic} at log time {_t(b.log_ns.min())}: joint names {list(b.names)} "
                           f"do not match the mapping's joint_names {list(target)} (missing {missing})")
        idx = [b.names.index(n) for n in target]
        cols = []
        for name in ("position", "velocity", "effort"):
            a = getattr(b, name)
            if a is None:
                cols.append(np.full((len(b.log_ns), len(target)), np.nan))
                continue
            if a.shape[1] != len(b.names):
                raise LogError(f"{path}: channel {ch.topic} at log time {_t(b.log_ns.min())}: {a.shape[1]} {name} "
                               f"values for {len(b.names)} joint names")
            a = a[:, idx]
            finite = np.isfinite(a)
            if not finite.all():
                r, c = np.argwhere(~finite)[0]
                raise LogError(f"{path}: channel {ch.topic} at stamp {_t(b.stamp_ns[r])}: non-finite {name} "
                               f"{a[r, c]} of joint {target[c]}")
            cols.append(a)
        parts.append((b.stamp_ns, b.log_ns, *cols))
    if not parts:
        seen = "; ".join(str(list(s)) for s in sets)
        raise LogError(f"{path}: channel {ch.topic}: no message has the mapping's joint_names {list(target)} "
                       f"(the channel has {seen})")
    if skipped:
        notes.append(f"{path}: channel {ch.topic}: skipped {skipped} messages about other joints")
    stamp, log_ns, pos, vel, eff = (np.concatenate(x) for x in zip(*parts))
    order = np.argsort(log_ns, kind="stable")
    stamp, log_ns, pos, vel, eff = stamp[order], log_ns[order], pos[order], vel[order], eff[order]
    t_ns = _finish_time(stamp, log_ns, mapping.stamp, path, ch.topic, notes)
    t_ns, log_ns, (pos, vel, eff) = _drop_duplicates(t_ns, log_ns, [pos, vel, eff], path, ch.topic, notes)
    _check_times(t_ns, log_ns, path, ch.topic, mapping, scan.lost, notes)
    labels = [f"joint {name}" for name in target]
    keep = _screen(t_ns, [("position", "rad", pos, labels, "integrating"),
                          ("velocity", "rad/s", vel, labels, "level"),
                          ("effort", "", eff, labels, "level")], path, ch.topic, mapping, notes)
    if not keep.all():
        t_ns, pos, vel, eff = t_ns[keep], pos[keep], vel[keep], eff[keep]
    return t_ns, pos, vel, eff, tuple(target), ch.topic


def _pose(scan, sel, mapping, notes):
    ch = sel.pose
    path = scan.path
    if ch.count == 0:
        raise LogError(f"{path}: channel {ch.topic} has no intact messages" + _damage(scan))
    blocks = sel.pose_blocks
    if blocks is None:
        blocks, dnotes = decode_channel(path, ch, sel.pose_kind, columnar=mapping.columnar)
        notes.extend(dnotes)
    if not blocks:
        raise LogError(f"{path}: channel {ch.topic} has no poses")
    frames = sorted({b.frame_id for b in blocks})
    if len(frames) > 1:
        raise LogError(f"{path}: channel {ch.topic}" + (f" child frame {sel.child_frame}" if sel.child_frame else "")
                       + f" has poses in several parent frames {frames}")
    stamp = np.concatenate([b.stamp_ns for b in blocks])
    log_ns = np.concatenate([b.log_ns for b in blocks])
    xyz = np.concatenate([b.xyz for b in blocks])
    quat = np.concatenate([b.quat for b in blocks])
    order = np.argsort(log_ns, kind="stable")
    stamp, log_ns, xyz, quat = stamp[order], log_ns[order], xyz[order], quat[order]
    for name, a in (("position", xyz), ("orientation", quat)):
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            r = int(np.flatnonzero(~finite)[0])
            raise LogError(f"{path}: channel {ch.topic} at stamp {_t(stamp[r])}: non-finite {name} {a[r].tolist()}")
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOL)
    if bad.size:
        r = int(bad[0])
        raise LogError(f"{path}: channel {ch.topic} at stamp {_t(stamp[r])}: orientation {quat[r].tolist()} is not "
                       f"a unit quaternion (norm {norm[r]:.6g})")
    t_ns = _finish_time(stamp, log_ns, mapping.stamp, path, ch.topic, notes)
    t_ns, log_ns, (xyz, quat) = _drop_duplicates(t_ns, log_ns, [xyz, quat], path, ch.topic, notes)
    _check_times(t_ns, log_ns, path, ch.topic, mapping, scan.lost, notes)
    norm = np.linalg.norm(quat, axis=1)
    off = np.abs(norm - 1.0)
    if off.max(initial=0.0) > QUATERNION_NOTE_TOL:
        r = int(np.argmax(off))
        notes.append(f"{path}: channel {ch.topic}: {int((off > QUATERNION_NOTE_TOL).sum())} of {len(norm)} orientations "
                     f"are not unit quaternions (norm off 1 by up to {off[r]:.2g}, at stamp {_t(t_ns[r])}): normalised")
    quat = quat / norm[:, None]
    qx, qy, qz, qw = quat.T
    yaw = np.unwrap(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
    pose = np.stack([xyz[:, 0], xyz[:, 1], yaw], axis=1)
    keep = _screen(t_ns, [("pose", "", pose, ["x (m)", "y (m)", "yaw (rad)"], "integrating")],
                   path, ch.topic, mapping, notes)
    if not keep.all():
        t_ns, pose = t_ns[keep], pose[keep]
    child = sel.child_frame if sel.child_frame else "base_link"
    return t_ns, pose, ch.topic, frames[0], child


def _concat(blocks, name):
    return np.concatenate([getattr(b, name) for b in blocks])


def _check_finite(path, topic, stamp, what, values, rows=None):
    """LogError at the first row (among ``rows``, default all) with a non-finite value."""
    bad = ~np.isfinite(values).all(axis=1)
    if rows is not None:
        bad &= rows
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise LogError(f"{path}: channel {topic} at stamp {_t(stamp[r])}: non-finite {what} {values[r].tolist()}")


def _imu(scan, sel, mapping, notes):
    ch = sel.imu
    path = scan.path
    if ch.count == 0:
        raise LogError(f"{path}: channel {ch.topic} has no intact messages" + _damage(scan))
    blocks, dnotes = decode_channel(path, ch, "imu", columnar=mapping.columnar)
    notes.extend(dnotes)
    if not blocks:
        raise LogError(f"{path}: channel {ch.topic} has no IMU messages")
    frames = sorted({b.frame_id for b in blocks})
    if len(frames) > 1:
        raise LogError(f"{path}: channel {ch.topic} has IMU messages in several frames {frames}")
    names = ("orientation", "angular_velocity", "linear_acceleration")
    stamp, log_ns = _concat(blocks, "stamp_ns"), _concat(blocks, "log_ns")
    values = [_concat(blocks, n) for n in names]
    known = [_concat(blocks, n + "_cov0") != NOT_MEASURED for n in names]
    order = np.argsort(log_ns, kind="stable")
    stamp, log_ns = stamp[order], log_ns[order]
    values = [v[order] for v in values]
    known = [k[order] for k in known]
    for name, v, k in zip(names, values, known):
        _check_finite(path, ch.topic, stamp, name.replace("_", " "), v, k)
        v[~k] = np.nan
    quat, gyro, accel = values
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(known[0] & (np.abs(norm - 1.0) > QUATERNION_NORM_TOL))
    if bad.size:
        r = int(bad[0])
        raise LogError(f"{path}: channel {ch.topic} at stamp {_t(stamp[r])}: orientation {quat[r].tolist()} is not "
                       f"a unit quaternion (norm {norm[r]:.6g}); an IMU without orientation sets "
                       "orientation_covariance[0] = -1")
    t_ns = _finish_time(stamp, log_ns, mapping.stamp, path, ch.topic, notes)
    t_ns, log_ns, (quat, gyro, accel) = _drop_duplicates(t_ns, log_ns, [quat, gyro, accel], path, ch.topic, notes)
    _check_times(t_ns, log_ns, path, ch.topic, mapping, scan.lost, notes)
    has_orientation = np.isfinite(quat).all(axis=1)
    norm = np.linalg.norm(quat, axis=1)
    off = np.where(has_orientation, np.abs(norm - 1.0), 0.0)
    if off.max(initial=0.0) > QUATERNION_NOTE_TOL:
        notes.append(f"{path}: channel {ch.topic}: {int((off > QUATERNION_NOTE_TOL).sum())} of {len(norm)} orientations "
                     f"are not unit quaternions (norm off 1 by up to {off.max():.2g}): normalised")
    quat = quat / norm[:, None]
    axes = ["x", "y", "z"]
    columns = [("angular velocity", "rad/s", gyro, axes, "level"),
               ("linear acceleration", "m/s²", accel, axes, "level")]
    if has_orientation.any():
        qx, qy, qz, qw = quat.T
        yaw = np.full(len(quat), np.nan)
        yaw[has_orientation] = np.unwrap(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                                         [has_orientation])
        columns.append(("orientation", "rad", yaw[:, None], ["yaw"], "integrating"))
    keep = _screen(t_ns, columns, path, ch.topic, mapping, notes)
    if not keep.all():
        t_ns, gyro, accel, quat, has_orientation = (a[keep] for a in (t_ns, gyro, accel, quat, has_orientation))
    return t_ns, gyro, accel, (quat if has_orientation.any() else None), ch.topic, frames[0]


def _twist(scan, sel, mapping, notes):
    ch = sel.twist
    path = scan.path
    if ch.count == 0:
        raise LogError(f"{path}: channel {ch.topic} has no intact messages" + _damage(scan))
    blocks = sel.twist_blocks
    if blocks is None:
        blocks, dnotes = decode_channel(path, ch, sel.twist_kind, columnar=mapping.columnar)
        notes.extend(dnotes)
    if not blocks:
        raise LogError(f"{path}: channel {ch.topic} has no twists")
    if sel.twist_kind == "odometry":
        frame = sel.twist_child
    else:
        frames = sorted({b.frame_id for b in blocks})
        if len(frames) > 1:
            raise LogError(f"{path}: channel {ch.topic} has twists in several frames {frames}")
        frame = frames[0]
    stamp, log_ns, twist = _concat(blocks, "stamp_ns"), _concat(blocks, "log_ns"), _concat(blocks, "twist")
    order = np.argsort(log_ns, kind="stable")
    stamp, log_ns, twist = stamp[order], log_ns[order], twist[order]
    _check_finite(path, ch.topic, stamp, "twist", twist)
    planar = twist[:, [0, 1, 5]]  # v_x, v_y, ω_z
    t_ns = _finish_time(stamp, log_ns, mapping.stamp, path, ch.topic, notes)
    t_ns, log_ns, (planar,) = _drop_duplicates(t_ns, log_ns, [planar], path, ch.topic, notes)
    _check_times(t_ns, log_ns, path, ch.topic, mapping, scan.lost, notes)
    keep = _screen(t_ns, [("twist", "", planar, ["v_x (m/s)", "v_y (m/s)", "ω (rad/s)"], "level")],
                   path, ch.topic, mapping, notes)
    if not keep.all():
        t_ns, planar = t_ns[keep], planar[keep]
    return t_ns, planar, ch.topic, frame


def _coverage_error(path, a, b, min_coverage) -> str | None:
    """The message when streams a and b, each (times ns, topic), overlap too little; else None."""
    (ta, topic_a), (tb, topic_b) = a, b
    span = max(ta[-1] - ta[0], tb[-1] - tb[0])
    overlap = min(ta[-1], tb[-1]) - max(ta[0], tb[0])
    if span <= 0 or overlap >= min_coverage * span:
        return None
    (short_topic, short), (long_topic, long_) = ((topic_a, ta), (topic_b, tb)) if ta[-1] - ta[0] < tb[-1] - tb[0] \
        else ((topic_b, tb), (topic_a, ta))
    return (f"{path}: channel {short_topic} covers {_t(short[0])} to {_t(short[-1])}, which overlaps "
            f"only {max(overlap, 0) / span:.0%} of channel {long_topic}'s {_t(long_[0])} to "
            f"{_t(long_[-1])} (min_coverage = {min_coverage})")


def _optional(read, channel, auto: bool, what: str, key: str, reference, path, mapping, notes):
    """Read an IMU or twist stream; one the reader picked by itself is left out, with a note,
    where a named one raises (a fit that does not use it must not fail on it)."""
    try:
        got = read()
        if reference is not None and mapping.min_coverage is not None:
            message = _coverage_error(path, (got[0], channel.topic), reference, mapping.min_coverage)
            if message is not None:
                raise LogError(message)
        return got
    except LogError as error:
        if not auto:
            raise
        notes.append(f"{error}: the {what} is not read (name it as {key} to make this an error)")
        return None


def _damage(scan) -> str:
    return (" (" + "; ".join(scan.notes) + ")") if scan.notes else ""


def read_log(path, mapping=None, **options) -> Log:
    """Read a log's wheel joint states and pose track into float64 SI arrays, each on its own clock.

    Arguments:
        path: an MCAP file, or a rosbag2 bag directory (metadata.yaml + split ``_N.mcap``).
        mapping: a :class:`LogMapping`, a dict of its fields (a fit spec's [log] table), or
            None (the only JointState channel and the only pose source, with a note).
        **options: LogMapping fields that override ``mapping`` (``stamp="log_time"``).

    Returns:
        a :class:`~omnijax.logs.types.Log`: ``joints`` (time (T,) s; position, velocity,
        effort (T, N) in rad, rad/s, N·m, columns in ``joint_names`` order, NaN where the
        log has no such field), ``pose`` (time (P,) s; pose (P, 3) [x m, y m, φ rad] with
        φ = yaw of the quaternion, unwrapped), ``imu`` (time (I,) s; angular_velocity (I, 3)
        rad/s, linear_acceleration (I, 3) m/s², orientation (I, 4) or None; NaN where the
        IMU marks a quantity as not measured), ``twist`` (time (W,) s; twist (W, 3) [v_x m/s,
        v_y m/s, ω rad/s] in the body frame), ``notes`` and ``time_origin_ns``.

    Raises:
        LogError: the file cannot give what was asked (one line: file, channel, time).
        SpecError: an unknown or bad mapping key.
    """
    mapping = _mapping(mapping, options)
    named = {mapping.joint_topic, mapping.pose_topic, mapping.imu_topic, mapping.twist_topic} - {None}

    def keep(topic: str, schema_name: str) -> bool:
        # Only channels a fit could use are decoded; images and the like are skipped.
        return topic in named or msgdefs.kind_of(schema_name) is not None

    return read_scan(scan_path(path, keep=keep), mapping)


def read_scan(scan: Scan, mapping: LogMapping) -> Log:
    """:func:`read_log` on an already scanned log (``omnijax inspect`` scans once for both)."""
    path = scan.path
    notes = list(scan.notes) + list(scan.info)  # info: no damage (a compressed file), so strict reads accept it
    if mapping.strict and scan.notes:
        raise LogError(scan.notes[0] + " (strict: damaged files are refused)")
    if scan.notes and not any(ch.count for ch in scan.channels.values()):
        raise LogError(f"{path}: no intact messages in the log" + _damage(scan))
    sel = select(scan, mapping)
    notes.extend(sel.notes)
    if sel.joint is None and sel.pose is None:
        listing = "; ".join(f"{ch.topic} ({ch.schema_name or 'no schema'}, {ch.message_encoding})"
                            for ch in scan.channels.values()) or "none"
        raise LogError(f"{path}: no JointState, PoseStamped, Odometry or TFMessage channel (channels: {listing})")
    joints = _joints(scan, sel, mapping, notes) if sel.joint is not None else None
    pose = _pose(scan, sel, mapping, notes) if sel.pose is not None else None
    if joints is not None and pose is not None and mapping.min_coverage is not None:
        message = _coverage_error(path, (joints[0], joints[5]), (pose[0], pose[2]), mapping.min_coverage)
        if message is not None:
            raise LogError(message)
    # the IMU and the twist must overlap the wheels (or, without wheels, the pose)
    reference = (joints[0], joints[5]) if joints is not None else (pose[0], pose[2]) if pose is not None else None
    imu = twist = None
    if sel.imu is not None:
        imu = _optional(lambda: _imu(scan, sel, mapping, notes), sel.imu, sel.imu_auto, "IMU", "imu_topic",
                        reference, path, mapping, notes)
    if sel.twist is not None:
        twist = _optional(lambda: _twist(scan, sel, mapping, notes), sel.twist, sel.twist_auto, "twist",
                          "twist_topic", reference, path, mapping, notes)
    starts = [x[0][0] for x in (joints, pose) if x is not None]
    origin = 0
    if mapping.time_origin == "auto" and starts and min(starts) >= WALL_CLOCK_NS:
        origin = int(min(starts) // _NS * _NS)

    def seconds(t_ns):
        return (t_ns - origin).astype(np.float64) / 1e9

    j = p = None
    if joints is not None:
        t_ns, pos, vel, eff, names, topic = joints
        j = JointStates(seconds(t_ns), pos, vel, eff, names, topic)
    if pose is not None:
        t_ns, arr, topic, frame, child = pose
        p = PoseTrack(seconds(t_ns), arr, topic, frame, child)
    i = tw = None
    if imu is not None:
        t_ns, gyro, accel, quat, topic, frame = imu
        i = ImuTrack(seconds(t_ns), gyro, accel, quat, topic, frame)
    if twist is not None:
        t_ns, arr, topic, frame = twist
        tw = TwistTrack(seconds(t_ns), arr, topic, frame)
    return Log(j, p, source=str(Path(path)), notes=tuple(notes), time_origin_ns=origin, imu=i, twist=tw)
