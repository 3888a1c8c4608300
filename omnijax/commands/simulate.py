"""``omnijax simulate --spec SPEC.toml --out LOG.mcap``: a simulated log and its truth.json.

The spec's keys are documented in :mod:`omnijax.synthetic` (and in ``data/README.md``); with
no ``--spec`` the defaults make a 60 s log of a 3-wheel omni robot. The truth goes to
``LOG.truth.json`` beside the log unless ``--truth`` names another file. ``--encoding``
and ``--seed`` override the spec's ``log.encoding`` and ``seed``.

Exit status: 0 written, 2 bad spec or arguments (one line on stderr naming the key).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from omnijax.errors import InputError, SpecError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``omnijax simulate``."""
    parser.epilog = (
        "Spec keys: [robot], [drive], [controller], [rates], [noise], [effort], [clock], [dropouts], [log], "
        "and the optional streams [imu], [wheel_odometry], [fused_pose]; each is documented in data/README.md "
        "and in the omnijax.synthetic module docstring."
    )
    parser.add_argument("--spec", type=Path, help="simulation spec (TOML); default: all defaults")
    parser.add_argument("--out", type=Path, required=True, help="the MCAP log to write")
    parser.add_argument("--encoding", choices=("ros2", "json"), help="override the spec's log.encoding")
    parser.add_argument("--seed", type=int, help="override the spec's seed (an integer >= 0)")
    parser.add_argument("--truth", type=Path, help="where to write the truth (default: OUT with .truth.json)")


def truth_path(out: Path) -> Path:
    """``run.mcap`` -> ``run.truth.json`` (beside the log)."""
    out = Path(out)
    stem = out.name[: -len(".mcap")] if out.name.endswith(".mcap") else out.name
    return out.with_name(stem + ".truth.json")


def run(args: argparse.Namespace) -> int:
    """Simulate, write the log and the truth; returns the exit status."""
    from omnijax import synthetic
    from omnijax.logs.types import PoseTrack
    from omnijax.logs.writer import DEFAULT_TOPICS, write_log

    started = time.perf_counter()
    spec = synthetic.load_spec(args.spec) if args.spec is not None else synthetic.parse_spec({})
    if args.encoding is not None:
        spec["log"]["encoding"] = args.encoding
    if args.seed is not None:
        if args.seed < 0:
            raise SpecError(f"--seed: expected an integer >= 0, got {args.seed}")
        spec["seed"] = args.seed
    out = Path(args.out)
    if not out.parent.exists():
        raise InputError(f"--out: the folder {out.parent} does not exist")
    print(
        f"simulating {spec['name']}: {spec['robot']['layout']} robot, {spec['duration_s']:g} s, seed {spec['seed']}",
        file=sys.stderr,
    )
    log, truth = synthetic.make_log(spec)
    settings = spec["log"]
    write_log(
        out, log, encoding=settings["encoding"], pose_type=settings["pose_type"],
        joint_topic=settings["joint_topic"], pose_topic=settings.get("pose_topic"),
        imu_topic=spec["imu"]["topic"] if "imu" in spec else None,
    )
    truth["file"] = {
        "name": out.name,
        "encoding": settings["encoding"],
        "pose_type": settings["pose_type"],
        "joint_topic": settings["joint_topic"],
        "pose_topic": (settings.get("pose_topic") or DEFAULT_TOPICS[settings["pose_type"]]) if log.pose is not None
        else None,
    }
    if log.imu is not None:
        truth["file"]["imu_topic"] = spec["imu"]["topic"]
    if log.extras:
        truth["file"]["odometry_topics"] = list(dict.fromkeys(track.topic for track in log.extras))
    destination = args.truth if args.truth is not None else truth_path(out)
    destination.write_text(json.dumps(truth, indent=2) + "\n")
    size = out.stat().st_size
    counts = [f"{log.joints.time.size} joint states"]
    if log.pose is not None:
        counts.append(f"{log.pose.time.size} poses")
    if log.imu is not None:
        counts.append(f"{log.imu.time.size} IMU samples")
    counts += [f"{track.time.size} odometry messages on {track.topic}" for track in log.extras
               if isinstance(track, PoseTrack)]
    print(
        f"wrote {out} ({size / 1e6:.2f} MB, {', '.join(counts)}) and {destination} in "
        f"{time.perf_counter() - started:.1f} s",
        file=sys.stderr,
    )
    return 0
