"""Benchmark: read a 10-minute ROS 2 log (joint states 1 kHz x 4 wheels, poses 200 Hz) into arrays.

Writes the log with :func:`omnijax.logs.write_log` (zstd, 1 MiB chunks), then times, in
the same run and on the same file:

- ``read_log``: omnijax's reader (scan, columnar CDR decode, checks, yaw unwrap);
- ``read_log_reference``: the same reader with ``columnar=False`` (every message through
  mcap-ros2-support);
- ``mcap_ros2_loop``: the plain loop ``for schema, channel, message, ros_msg in
  reader.iter_decoded_messages()`` collecting the same fields into lists, then arrays.

Best of ``--repeats`` for read_log; the slow baselines run once. Prints JSON and writes it
to benchmarks/results/bench_logs.json. ``--quick`` uses a 1-minute log.

    /tmp/venv/bin/python benchmarks/bench_logs.py [--quick] [--minutes M] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from omnijax.cpu import cpu_info
from omnijax.logs import JointStates, Log, PoseTrack, read_log, write_log

JOINT_HZ, POSE_HZ, WHEELS = 1000, 200, 4
TARGET_S = 5.0


def make_log(minutes: float) -> Log:
    """A smooth random drive: wheel angles, speeds, torques at 1 kHz; pose at 200 Hz."""
    rng = np.random.default_rng(0)
    n_j, n_p = int(minutes * 60 * JOINT_HZ), int(minutes * 60 * POSE_HZ)
    tj = (np.arange(n_j) * (1_000_000_000 // JOINT_HZ) + 1_000_000) / 1e9
    tp = (np.arange(n_p) * (1_000_000_000 // POSE_HZ) + 1_500_000) / 1e9
    speed = np.sin(tj[:, None] * (0.3 + 0.1 * np.arange(WHEELS))) * 10 + rng.normal(0, 0.01, (n_j, WHEELS))
    angle = np.cumsum(speed, axis=0) / JOINT_HZ
    effort = 0.2 * np.cos(tj[:, None] * 0.7 + np.arange(WHEELS))
    joints = JointStates(tj, angle, speed, effort, tuple(f"wheel_{i}_joint" for i in range(WHEELS)))
    pose = np.stack([np.sin(0.1 * tp), np.cos(0.13 * tp), 0.5 * tp], axis=1)
    return Log(joints, PoseTrack(tp, pose, frame_id="map", child_frame_id="base_link"))


def mcap_ros2_loop(path: Path) -> dict:
    """The plain mcap-ros2-support loop, collecting what read_log returns."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    jt, jp, jv, je, pt, pp, pq = [], [], [], [], [], [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, ros_msg in reader.iter_decoded_messages():
            stamp = ros_msg.header.stamp
            if schema.name == "sensor_msgs/msg/JointState":
                jt.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
                jp.append(ros_msg.position)
                jv.append(ros_msg.velocity)
                je.append(ros_msg.effort)
            else:
                pt.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
                p, q = ros_msg.pose.position, ros_msg.pose.orientation
                pp.append((p.x, p.y, p.z))
                pq.append((q.x, q.y, q.z, q.w))
    quat = np.array(pq)
    yaw = np.unwrap(np.arctan2(2 * (quat[:, 3] * quat[:, 2] + quat[:, 0] * quat[:, 1]),
                               1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)))
    return {"joint_time": np.array(jt) / 1e9, "position": np.array(jp), "velocity": np.array(jv),
            "effort": np.array(je), "pose_time": np.array(pt) / 1e9, "xy": np.array(pp)[:, :2], "yaw": yaw}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 1-minute log")
    parser.add_argument("--minutes", type=float, default=None, help="log length (default 10, quick 1)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-baseline", action="store_true", help="skip the two mcap-ros2-support baselines")
    parser.add_argument("--with-json", action="store_true", help="also time read_log on the same log in JSON")
    parser.add_argument("--out", default=None,
                        help="where to write the JSON (default results/bench_logs.json, --quick: "
                             "results/bench_logs_quick.json)")
    args = parser.parse_args(argv)
    # A smoke run writes beside the full results, never over them.
    args.out = args.out or str(Path(__file__).parent / "results" / f"bench_logs{'_quick' if args.quick else ''}.json")
    minutes = args.minutes if args.minutes is not None else (1.0 if args.quick else 10.0)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        log = make_log(minutes)
        print(f"writing {minutes:g} min log ({len(log.joints.time) + len(log.pose.time)} messages) ...",
              file=sys.stderr)
        t0 = time.perf_counter()
        write_log(path, log, compression="zstd")
        write_s = time.perf_counter() - t0
        size = path.stat().st_size
        print(f"  wrote {size / 1e6:.1f} MB in {write_s:.1f} s", file=sys.stderr)

        times = []
        for k in range(args.repeats):
            t0 = time.perf_counter()
            got = read_log(path)
            times.append(time.perf_counter() - t0)
            print(f"read_log run {k + 1}: {times[-1]:.2f} s", file=sys.stderr)
        exact = bool(np.array_equal(got.joints.position, log.joints.position)
                     and np.array_equal(got.joints.time, log.joints.time)
                     and np.array_equal(got.pose.pose[:, :2], log.pose.pose[:, :2]))
        results = {"read_log_s": min(times), "read_log_runs_s": times}
        if not args.skip_baseline:
            print("read_log(columnar=False) ...", file=sys.stderr)
            t0 = time.perf_counter()
            ref = read_log(path, columnar=False)
            results["read_log_reference_s"] = time.perf_counter() - t0
            same = np.array_equal(ref.joints.position, got.joints.position) and np.array_equal(ref.pose.pose, got.pose.pose)
            print("mcap-ros2-support iter_decoded_messages loop ...", file=sys.stderr)
            t0 = time.perf_counter()
            loop = mcap_ros2_loop(path)
            results["mcap_ros2_loop_s"] = time.perf_counter() - t0
            same = same and np.array_equal(loop["position"], got.joints.position) and np.array_equal(
                loop["xy"], got.pose.pose[:, :2]) and np.array_equal(loop["yaw"], got.pose.pose[:, 2])
            results["speedup_vs_mcap_ros2_loop"] = results["mcap_ros2_loop_s"] / results["read_log_s"]
            results["same_arrays_as_baselines"] = bool(same)
        if args.with_json:
            json_path = Path(tmp) / "bench_json.mcap"
            write_log(json_path, log, encoding="json")
            t0 = time.perf_counter()
            got_json = read_log(json_path)
            results["read_log_json_s"] = time.perf_counter() - t0
            results["json_same_arrays"] = bool(np.array_equal(got_json.joints.position, got.joints.position))

    import jax

    report = {
        "benchmark": "bench_logs",
        "log": {"minutes": minutes, "joint_hz": JOINT_HZ, "pose_hz": POSE_HZ, "wheels": WHEELS,
                "messages": int(len(log.joints.time) + len(log.pose.time)), "compression": "zstd",
                "file_mb": round(size / 1e6, 2), "write_s": round(write_s, 2)},
        "results": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in results.items()},
        "round_trip_exact": exact,
        "target_read_log_s": TARGET_S,
        "meets_target": results["read_log_s"] < TARGET_S,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax_devices": [str(d) for d in jax.devices()],
                    # other jobs share this machine: the 1-minute load average at the end of the run
                    "load_average_1min": round(os.getloadavg()[0], 2), "cpu_detected": cpu_info().as_dict()},
    }
    text = json.dumps(report, indent=2)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
