"""Throughput of the core model against numpy and the memory-bandwidth roofline, and grad cost.

Measures, in one run on this machine, for 4096 trajectories × 1000 samples in float32:
  * samples/s of ``wheel_speeds_world`` and ``wheel_torques`` (jitted, compile timed apart);
  * samples/s of a vectorised numpy implementation of the same equations;
  * the roofline: (bytes in + bytes out per sample) against a copy bandwidth measured now
    (the faster of a numpy copy and an XLA copy of a 256 MB array);
  * the time of ``jax.grad`` of Σ T² with respect to every robot parameter, over the forward pass.
Targets (issue 2): ≥ 10× numpy, ≥ 40 % of the roofline, gradient ≤ 4× forward.

Two settings change the figures on a CPU and are measured side by side:
  * XLA:CPU's fusion emitters (``compiler_options={"xla_cpu_use_fusion_emitters": False}`` on
    the one jitted call selects the classic emitters, which vectorise these loops better);
  * glibc's allocator: outputs above 32 MB are mmap'ed and returned to the OS on free, so every
    call page-faults its output afresh (measured here: a jitted ``x + 1`` on 192 MB ran at
    4 GB/s against numpy's 25 GB/s ``copyto``). A long-running estimator reuses its buffers;
    ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=<large>`` makes a process do so. The script
    runs itself again in a child process with that environment (``--allocator reuse``) and
    reports both.

Usage: python benchmarks/bench_models.py [--trajectories 4096] [--samples 1000] [--repeats 5] [--quick]
Writes benchmarks/results/bench_models.json and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import omnijax as oj
from omnijax.cpu import cpu_info

GRAVITY = 9.80665
REUSE_ENVIRONMENT = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}
COMPILER_OPTIONS = {"default": None, "classic_emitters": {"xla_cpu_use_fusion_emitters": False}}


def best_time(function, repeats: int) -> float:
    """Best wall time of ``function()`` over ``repeats`` runs (it must block on its outputs).

    Two untimed runs first: the first calls in a process pay for page faults on fresh output
    buffers and the thread pool's start (measured here at 2–10× a steady call).
    """
    function()
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def copy_bandwidth(repeats: int) -> dict:
    """Bytes per second moved (read + written) by copying a 256 MB float32 array."""
    size = 64 * 1024 * 1024
    source = np.random.default_rng(0).random(size, dtype=np.float32)
    target = np.empty_like(source)
    numpy_time = best_time(lambda: np.copyto(target, source), repeats)
    device_source = jnp.asarray(source)
    xla_copy = jax.jit(lambda x: x + 1.0).lower(device_source).compile()
    xla_time = best_time(lambda: xla_copy(device_source).block_until_ready(), repeats)
    moved = 2 * source.nbytes
    return {"numpy_bytes_per_s": moved / numpy_time, "xla_bytes_per_s": moved / xla_time,
            "bytes_per_s": max(moved / numpy_time, moved / xla_time)}


def numpy_model(robot):
    """The same equations with numpy, vectorised over samples (the baseline)."""
    beta = np.asarray(robot.wheel_angle + robot.roller_angle, np.float32)
    rho = np.asarray(robot.wheel_radius * np.cos(robot.roller_angle), np.float32)
    position = np.asarray(robot.wheel_position, np.float32)
    lever = position[:, 0] * np.cos(beta) + position[:, 1] * np.sin(beta)
    matrix = np.stack([-np.sin(beta), np.cos(beta), lever]).astype(np.float32)  # (3, N)
    jacobian = (matrix.T / rho[:, None]).astype(np.float32)  # (N, 3)
    distribution = (matrix.T @ np.linalg.inv(matrix @ matrix.T)).astype(np.float32)  # (N, 3)
    mass, inertia = np.float32(robot.mass), np.float32(robot.inertia)
    n = rho.shape[0]
    rolling = np.float32(float(robot.mass) * GRAVITY / n) * np.asarray(robot.rolling_friction, np.float32)
    width = np.float32(robot.friction_width)
    wheel_inertia = np.asarray(robot.wheel_inertia, np.float32)
    inertia_vector = np.array([mass, mass, inertia], np.float32)

    def to_body(pose, vector):
        cos, sin = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        return np.stack([cos * vector[..., 0] + sin * vector[..., 1],
                         -sin * vector[..., 0] + cos * vector[..., 1], vector[..., 2]], -1)

    def speeds_world(pose, rate):
        return to_body(pose, rate) @ jacobian.T

    def torques(pose, rate, accel):
        twist = to_body(pose, rate)
        inertial = to_body(pose, accel)
        coriolis = np.stack([-twist[..., 2] * twist[..., 1], twist[..., 2] * twist[..., 0],
                             np.zeros_like(twist[..., 0])], -1)
        speeds = twist @ jacobian.T
        wheel_accel = (inertial - coriolis) @ jacobian.T
        forces = (inertial * inertia_vector) @ distribution.T
        return rho * forces + rolling * np.tanh(speeds / width) + wheel_inertia * wheel_accel

    return speeds_world, torques


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trajectories", type=int, default=None, help="(default 4096)")
    parser.add_argument("--quick", action="store_true",
                        help="512 trajectories, 2 repeats, this process only (a smoke run; to bench_models_quick.json)")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--wheels", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=None, help="(default 5)")
    parser.add_argument("--out", default=None,
                        help="where to write the JSON ('-': print it only; default results/bench_models.json)")
    parser.add_argument("--allocator", choices=["both", "default", "reuse"], default="both",
                        help="both: this process, then a child with REUSE_ENVIRONMENT")
    args = parser.parse_args(argv)
    args.trajectories = args.trajectories or (512 if args.quick else 4096)
    args.repeats = args.repeats or (2 if args.quick else 5)
    if args.quick:
        args.allocator = "default"
    args.out = args.out or str(Path(__file__).parent / "results" / f"bench_models{'_quick' if args.quick else ''}.json")

    robot = oj.omni(args.wheels, 0.05, 0.2, 12.0, rolling_friction=1e-3, wheel_inertia=2e-4,
                    dtype=jnp.float32)
    shape = (args.trajectories, args.samples, 3)
    rng = np.random.default_rng(1)
    pose_np, rate_np, accel_np = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    pose, rate, accel = (jnp.asarray(x) for x in (pose_np, rate_np, accel_np))
    samples = args.trajectories * args.samples
    n = args.wheels
    bandwidth = copy_bandwidth(args.repeats)

    results = {}
    speeds_np, torques_np = numpy_model(robot)
    cases = {
        "wheel_speeds_world": (oj.wheel_speeds_world, (pose, rate), speeds_np, (pose_np, rate_np), 6 + n),
        "wheel_torques": (oj.wheel_torques, (pose, rate, accel), torques_np, (pose_np, rate_np, accel_np), 9 + n),
    }
    for name, (function, inputs, reference, reference_inputs, floats_per_sample) in cases.items():
        numpy_s = best_time(lambda: reference(*reference_inputs), max(1, args.repeats // 2))
        expected = reference(*reference_inputs)
        roofline = bandwidth["bytes_per_s"] / (4 * floats_per_sample)
        for option_name, options in COMPILER_OPTIONS.items():
            start = time.perf_counter()
            compiled = jax.jit(function).lower(robot, *inputs).compile(compiler_options=options)
            compile_s = time.perf_counter() - start
            run_s = best_time(lambda: compiled(robot, *inputs).block_until_ready(), args.repeats)
            error = float(np.max(np.abs(np.asarray(compiled(robot, *inputs)) - expected)))
            results[f"{name}/{option_name}"] = {
                "compile_s": compile_s, "run_s": run_s, "samples_per_s": samples / run_s,
                "numpy_samples_per_s": samples / numpy_s, "speedup_vs_numpy": numpy_s / run_s,
                "bytes_per_sample": 4 * floats_per_sample, "roofline_samples_per_s": roofline,
                "fraction_of_roofline": samples / run_s / roofline, "max_abs_difference_vs_numpy": error,
            }

    def loss(robot_):
        return jnp.sum(oj.wheel_torques(robot_, pose, rate, accel) ** 2)

    forward = jax.jit(loss).lower(robot).compile()
    gradient = jax.jit(jax.grad(loss)).lower(robot).compile()
    forward_s = best_time(lambda: forward(robot).block_until_ready(), args.repeats)
    gradient_s = best_time(lambda: jax.block_until_ready(gradient(robot)), args.repeats)
    results["grad_sum_of_squares"] = {"forward_s": forward_s, "gradient_s": gradient_s,
                                      "gradient_over_forward": gradient_s / forward_s}
    best = {name: max((results[f"{name}/{o}"] for o in COMPILER_OPTIONS), key=lambda r: r["samples_per_s"])
            for name in cases}
    report = {
        "benchmark": "bench_models",
        "allocator": args.allocator,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "jax": jax.__version__,
                    "devices": [str(d) for d in jax.devices()], "cpu_detected": cpu_info().as_dict()},
        "config": {"trajectories": args.trajectories, "samples": args.samples, "wheels": n,
                   "dtype": "float32", "repeats": args.repeats},
        "copy_bandwidth": bandwidth,
        "results": results,
        "targets (best compiler option)": {
            "speedup_vs_numpy>=10": {name: best[name]["speedup_vs_numpy"] >= 10 for name in cases},
            "fraction_of_roofline>=0.4": {name: best[name]["fraction_of_roofline"] >= 0.4 for name in cases},
            "gradient_over_forward<=4": results["grad_sum_of_squares"]["gradient_over_forward"] <= 4,
        },
    }
    if args.allocator == "both":
        child = subprocess.run(
            [sys.executable, __file__, "--allocator", "reuse", "--out", "-", "--trajectories",
             str(args.trajectories), "--samples", str(args.samples), "--wheels", str(n),
             "--repeats", str(args.repeats)],
            env={**os.environ, **REUSE_ENVIRONMENT}, capture_output=True, text=True, check=True)
        report = {"default_allocator": report, "reusing_allocator": json.loads(child.stdout),
                  "reusing_environment": REUSE_ENVIRONMENT}
    if args.out == "-":
        print(json.dumps(report))
        return report
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
