"""``omnijax inspect LOG.mcap [LOG2.mcap ...]``: a log's channels, and whether and how a fit could use it.

Lists every channel (topic, schema, encodings, message count, rate, duration, largest gap,
gaps over the limit), what each stream of a kind the reader knows could give a fit (wheel
states, an absolute pose, an IMU, a body twist), then what a fit would use (the joint channel
and its joint names, the pose source, the IMU and twist channels) by reading the log as
:func:`omnijax.logs.read_log` would. Counts come
from the summary section's statistics when the file has them (a scan gives the message
times for rates and gaps either way); the first line says where they came from and what
the summary section lacks (no summary section, one without statistics or without chunk
indexes, a damaged one). Facts that are no damage (a zstd-compressed file) are printed
as ``note:`` lines. The reader's other notes are printed as warnings on stderr. A log
a fit could not use (a missing channel, NaN, stamps going backwards, ...) ends with the
reader's one-line error and exit status 2; so does a damaged file (a truncated file, a
corrupt chunk), after listing what is intact, unless ``--allow-damage`` (what a fit
does: keep the intact data, warn). ``--json`` prints one JSON object instead. Several logs
(as ``omnijax fit A B`` takes them) are inspected one after another, each error its own line;
the exit status is the worst of them, and ``--json`` prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from omnijax.errors import InputError, LogError
from omnijax.logs import msgdefs
from omnijax.logs.mcapfile import ZSTD_MAGIC, scan_path
from omnijax.logs.reader import LogMapping, read_scan


# Logs above this size take a second or more to scan: say so on stderr first.
PROGRESS_BYTES = 30_000_000

# What a stream of each kind can tell a fit, in words (the channel listing's "use").
USES = {
    "joint_state": "wheel angles, speeds and efforts: the wheel side of every fit",
    "pose_stamped": "an absolute pose: wheel radii and clock offset against the wheels; M, J, η with the efforts",
    "tf": "an absolute pose (one child frame): as a PoseStamped",
    "odometry": "a pose and a body twist; the wheels' own odometry, or an EKF fed by it, cannot calibrate the "
                "wheel radii (it is made from them)",
    "imu": "yaw rate (with a bias) and body acceleration (with biases, at a lever arm), the orientation's yaw "
           "where logged: a motion reference without motion capture",
    "twist_stamped": "a body twist (v_x, v_y, ω): a velocity reference, unless it is derived from the wheels",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``inspect`` flags."""
    parser.add_argument("logs", nargs="+", metavar="log", help="MCAP file(s) or rosbag2 bag directories")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--joint-topic", help="the JointState channel a fit would use")
    parser.add_argument("--joint-names", help="comma-separated wheel joint names, in wheel order")
    parser.add_argument("--pose-topic", help="the pose channel (PoseStamped, Odometry or TFMessage)")
    parser.add_argument("--child-frame", help="the body frame in a TFMessage / Odometry channel")
    parser.add_argument("--imu-topic", help="the sensor_msgs/Imu channel (default: the only one)")
    parser.add_argument("--twist-topic", help="the twist channel (Odometry or TwistStamped; default: the only one)")
    parser.add_argument("--stamp", choices=("header", "log_time"), default="header",
                        help="time base: header stamps (default) or log times")
    parser.add_argument("--allow-damage", action="store_true",
                        help="exit 0 for damage the reader works around (corrupt chunks, truncation): warn only")
    parser.add_argument("--max-gap", type=float, default=LogMapping.max_gap_s,
                        help="s, longest gap a fit accepts (default %(default)s)")


def _summary_counts(path: Path, scan):
    """({topic: count}, (start_ns, end_ns)) from the summary section, or None; and what the
    summary section holds, in words ("no summary section", "summary section without statistics", ...)."""
    if path.is_dir():
        return None, f"a bag of {len(scan.files)} file(s)"
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            if f.read(len(ZSTD_MAGIC)) == ZSTD_MAGIC:
                return None, "a zstd-compressed file"
            f.seek(0)
            summary = make_reader(f).get_summary()
    except Exception:  # a damaged file: fall back to the scan
        return None, "no intact summary section"
    if summary is None:
        return None, "no summary section"
    if not scan.summary:
        return None, "summary section damaged"
    # Chunk indexes matter only in a chunked file: without them a damaged chunk loses the rest
    # of the file, and no chunk can be skipped unread.
    missing = [what for what, gone in (("statistics", summary.statistics is None),
                                       ("chunk indexes", scan.chunks > 0 and not summary.chunk_indexes)) if gone]
    described = "summary section" + (f" without {' or '.join(missing)}" if missing else "")
    if summary.statistics is None:
        return None, described
    counts = {}
    for cid, count in summary.statistics.channel_message_counts.items():
        channel = summary.channels.get(cid)
        if channel is not None:
            counts[channel.topic] = counts.get(channel.topic, 0) + count
    return (counts, (summary.statistics.message_start_time, summary.statistics.message_end_time)), described


def _channel_rows(scan, max_gap_s, summary):
    rows = []
    for ch in sorted(scan.channels.values(), key=lambda c: c.topic):
        t = np.sort(ch.log_times())
        n = int(t.size)
        duration = float(t[-1] - t[0]) / 1e9 if n > 1 else 0.0
        gaps = np.diff(t) / 1e9
        row = {
            "topic": ch.topic,
            "schema": ch.schema_name,
            "schema_encoding": ch.schema_encoding,
            "message_encoding": ch.message_encoding,
            "kind": msgdefs.kind_of(ch.schema_name),
            "use": USES.get(msgdefs.kind_of(ch.schema_name)),
            "messages": n,
            "first_log_time_s": float(t[0]) / 1e9 if n else None,
            "duration_s": duration,
            "rate_hz": (n - 1) / duration if duration > 0 else None,
            "max_gap_s": float(gaps.max()) if gaps.size else None,
            "gaps_over_limit": int((gaps > max_gap_s).sum()) if max_gap_s else 0,
        }
        if summary is not None:
            row["summary_messages"] = summary[0].get(ch.topic)
        rows.append(row)
    return rows


def _rate(t) -> float | None:
    """Samples per second over a stream's span (None for one sample)."""
    span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    return (len(t) - 1) / span if span > 0 else None


def _fmt(value, spec):
    return "-" if value is None else format(value, spec)


def run(args: argparse.Namespace) -> int:
    """Print each log's channels and the fit's choice; exit 2 if a fit could not use a log."""
    if len(args.logs) == 1:
        return _inspect(Path(args.logs[0]), args, indent=2)
    status = 0
    for k, name in enumerate(args.logs):
        if k and not args.json:
            print()
        try:
            status = max(status, _inspect(Path(name), args, indent=None))
        except InputError as error:
            print(f"omnijax inspect: error: {' '.join(str(error).split())}", file=sys.stderr)
            status = 2
    return status


def _inspect(path: Path, args: argparse.Namespace, indent) -> int:
    mapping = LogMapping(
        joint_topic=args.joint_topic,
        joint_names=tuple(n.strip() for n in args.joint_names.split(",")) if args.joint_names else None,
        pose_topic=args.pose_topic, child_frame=args.child_frame, stamp=args.stamp,
        max_gap_s=args.max_gap if args.max_gap and args.max_gap > 0 else None,
        imu_topic=getattr(args, "imu_topic", None), twist_topic=getattr(args, "twist_topic", None))
    files = [path] if path.is_file() else [*path.glob("*.mcap"), *path.glob("*.mcap.zstd")] if path.is_dir() else []
    size = sum(f.stat().st_size for f in files)
    if size > PROGRESS_BYTES:
        print(f"omnijax inspect: reading {path} ({size / 1e6:.0f} MB) ...", file=sys.stderr)
    scan = scan_path(path)
    summary, summary_section = _summary_counts(path, scan)
    rows = _channel_rows(scan, mapping.max_gap_s, summary)
    error, fit, notes = None, None, list(scan.notes)
    try:
        log = read_scan(scan, mapping)
    except InputError as exc:
        error = str(exc)
    else:
        notes = list(log.notes)
        fit = {}
        if log.joints is not None:
            j = log.joints
            fit["joints"] = {"topic": j.topic, "names": list(j.names), "samples": int(j.time.size),
                             "start_s": float(j.time[0]), "end_s": float(j.time[-1]),
                             "has_effort": bool(np.isfinite(j.effort).any())}
        if log.pose is not None:
            p = log.pose
            fit["pose"] = {"topic": p.topic, "frame_id": p.frame_id, "child_frame_id": p.child_frame_id,
                           "samples": int(p.time.size), "start_s": float(p.time[0]), "end_s": float(p.time[-1])}
        if log.imu is not None:
            i = log.imu
            fit["imu"] = {"topic": i.topic, "frame_id": i.frame_id, "samples": int(i.time.size),
                          "start_s": float(i.time[0]), "end_s": float(i.time[-1]), "rate_hz": _rate(i.time),
                          "has_angular_velocity": bool(np.isfinite(i.angular_velocity).all(axis=1).any()),
                          "has_linear_acceleration": bool(np.isfinite(i.linear_acceleration).all(axis=1).any()),
                          "has_orientation": i.orientation is not None}
        if log.twist is not None:
            w = log.twist
            fit["twist"] = {"topic": w.topic, "frame_id": w.frame_id, "samples": int(w.time.size),
                            "start_s": float(w.time[0]), "end_s": float(w.time[-1]), "rate_hz": _rate(w.time),
                            "same_channel_as_pose": log.pose is not None and log.pose.topic == w.topic}
        fit["time_origin_ns"] = log.time_origin_ns
    damage = [] if args.allow_damage else list(scan.notes)
    # scan.info is printed as notes of its own (and reaches log.notes too: not a warning twice)
    warnings = [n for n in notes if not n.split(": ", 1)[-1].startswith("using ") and n not in damage
                and n not in scan.info]
    if error is None and damage:
        more = f" (and {len(damage) - 1} more damage notes)" if len(damage) > 1 else ""
        error = f"{damage[0]}{more}; --allow-damage reads the intact part"

    if args.json:
        print(json.dumps({"path": str(path), "files": scan.files, "profiles": scan.profiles,
                          "source": "summary" if summary is not None else "scan", "summary_section": summary_section,
                          "channels": rows, "fit": fit, "notes": notes, "damage": list(scan.notes),
                          "info": list(scan.info), "error": error}, indent=indent))
    else:
        source = f"{summary_section} + scan" if summary is not None else f"from a scan: {summary_section}"
        total = sum(r["messages"] for r in rows)
        print(f"{path}: {len(scan.files)} file(s), profile {scan.profiles[0] or '(none)'}, {len(rows)} channels, "
              f"{total} messages ({source})")
        header = f"{'topic':<24} {'schema':<30} {'enc':<5} {'msgs':>8} {'rate Hz':>9} {'dur s':>9} {'max gap s':>9} gaps"
        for line in scan.info:
            print(f"note: {line}")
        print(header)
        for r in rows:
            print(f"{r['topic']:<24} {r['schema'] or '(none)':<30} {r['message_encoding']:<5} {r['messages']:>8} "
                  f"{_fmt(r['rate_hz'], '9.2f')} {_fmt(r['duration_s'], '9.3f')} {_fmt(r['max_gap_s'], '9.4f')} "
                  f"{r['gaps_over_limit']}")
        usable = [r for r in rows if r["use"]]
        if usable:
            print("what each stream can give a fit:")
            for r in usable:
                print(f"  {r['topic']}: {r['use']}")
        if fit is not None:
            if "joints" in fit:
                j = fit["joints"]
                print(f"fit would use joints: {j['topic']} {j['names']} ({j['samples']} samples, "
                      f"{j['start_s']:.3f} to {j['end_s']:.3f} s, effort {'yes' if j['has_effort'] else 'no'})")
            if "pose" in fit:
                p = fit["pose"]
                print(f"fit would use pose:   {p['topic']} {p['frame_id']} -> {p['child_frame_id']} "
                      f"({p['samples']} samples, {p['start_s']:.3f} to {p['end_s']:.3f} s)")
            if "imu" in fit:
                i = fit["imu"]
                has = [what for what, key in (("yaw rate", "has_angular_velocity"),
                                              ("acceleration", "has_linear_acceleration"),
                                              ("orientation", "has_orientation")) if i[key]]
                print(f"IMU for a fit:        {i['topic']} {i['frame_id']} ({i['samples']} samples at "
                      f"{_fmt(i['rate_hz'], '.1f')} Hz, {i['start_s']:.3f} to {i['end_s']:.3f} s; "
                      f"{', '.join(has) or 'nothing measured'})")
            if "twist" in fit:
                w = fit["twist"]
                same = ", the pose's channel" if w["same_channel_as_pose"] else ""
                print(f"twist for a fit:      {w['topic']} in {w['frame_id']} ({w['samples']} samples at "
                      f"{_fmt(w['rate_hz'], '.1f')} Hz, {w['start_s']:.3f} to {w['end_s']:.3f} s{same})")
    for note in warnings:
        print(f"omnijax inspect: warning: {note}", file=sys.stderr)
    if error is not None:
        raise LogError(error)
    return 0
