"""Sweep throughput, numpy baseline, memory roofline, sharded scaling and chunked peak memory.

    python benchmarks/bench_sweep.py [--quick] [--full-scale]

Writes benchmarks/results/bench_sweep.json and benchmarks/results/sweep_throughput.png (with
``--quick``: bench_sweep_quick.json and sweep_throughput_quick.png) and prints the JSON. Units: "samples" are robot-trajectory-samples (one robot at one time sample
of one trajectory: N wheel speeds and torques evaluated and reduced).

What is measured, all in this run on this machine:

1. Throughput of the jitted sweep kernel (``omnijax.sweep.core._chunk_summary``: per-robot
   coefficients, the fused per-(robot, trajectory) reductions and the per-robot summaries) for
   batch sizes 1 … 1e7 samples, float32 and float64, 4-wheel robots. Compilation is timed
   apart (``lower().compile()``); runs block on the outputs; best of repeats. A batch is
   T = 1000 samples × up to 100 trajectories × the rest in robots (``shape_for``); the batches
   1e4–1e6 are measured again with robots first (up to 100 robots × the rest in trajectories),
   where each trajectory's features serve several robots per call.
2. The same computation in vectorised numpy (written apart from the JAX code: its own
   coefficients, broadcasting over robots × trajectories × wheels × samples, chunked over
   robots), checked against the JAX result, timed the same way.
3. The memory-bandwidth roofline: copy bandwidth (numpy ``copyto`` and a jitted streaming
   multiply on 64 Mi elements, read + write bytes, the faster of the two) divided by the bytes a
   streaming implementation must move per sample: the 9 trajectory features in, the 7
   reductions per (robot, trajectory) out amortised over T samples.
4. Scaling of the sharded sweep over 1, 2 and 4 host devices (subprocesses with
   ``XLA_FLAGS=--xla_force_host_platform_device_count=K``), same sweep each time.
5. Peak resident memory (VmHWM of a fresh subprocess; ``resource.getrusage`` where there is no
   /proc — not tracemalloc, which sees none of XLA's buffers) of chunked
   sweeps of G geometries × 1000 trajectories × 1000 samples for two G, and the extrapolation
   to G = 1e5 (memory and time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from omnijax import sharding  # noqa: E402
from omnijax.cpu import cpu_info  # noqa: E402
from omnijax.robot import STANDARD_GRAVITY, omni  # noqa: E402
from omnijax.sweep import Trajectories, core, stack_robots, trajectory_features  # noqa: E402

N_WHEELS = 4
FEATURES = 9
PAIR_OUTPUTS = 7


PREVIOUS_RUNS = 3  # earlier runs kept in bench_sweep.json
ROBOT_MAJOR_BATCHES = (10**4, 10**5, 10**6)  # 1e7 is 100 x 100 x 1000 either way


def source_revision() -> str | None:
    """``git describe --always --dirty`` of the checkout the benchmark runs from (None outside git)."""
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=HERE, capture_output=True,
                              text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def machine() -> dict:
    return {
        "source": source_revision(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "load_average_start": os.getloadavg(),
        "cpu_detected": cpu_info().as_dict(),
        "xla_cpu_options": core.CPU_COMPILER_OPTIONS,  # what the kernel was compiled with here
    }


def best_time(fn, min_seconds=0.2, repeats=3) -> float:
    """Best per-call time over ``repeats`` rounds, each at least ``min_seconds`` long."""
    best = float("inf")
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        best = min(best, elapsed / calls)
    return best


def copy_bandwidth(dtype) -> dict:
    n = 64 * 2**20
    src = np.ones(n, dtype)
    dst = np.empty_like(src)
    numpy_s = best_time(lambda: np.copyto(dst, src), min_seconds=0.3)
    stream = jax.jit(lambda x: x * 1.5)
    x = jnp.ones(n, dtype)
    stream(x).block_until_ready()
    jax_s = best_time(lambda: stream(x).block_until_ready(), min_seconds=0.3)
    bytes_moved = 2 * n * np.dtype(dtype).itemsize
    return {"numpy_copy_GBps": bytes_moved / numpy_s / 1e9, "jax_stream_GBps": bytes_moved / jax_s / 1e9,
            "GBps": max(bytes_moved / numpy_s, bytes_moved / jax_s) / 1e9}


def make_robots(count: int, dtype):
    robots = [omni(N_WHEELS, 0.04 + 0.03 * i / max(count - 1, 1), 0.2, 10.0, rolling_friction=0.002,
                   wheel_inertia=2e-4, viscous_friction=1e-3) for i in range(count)]
    robot = stack_robots(robots)
    return jax.tree.map(lambda x: np.asarray(x, dtype), robot), np.ones((count, N_WHEELS), bool)


def make_features(n: int, samples: int, dtype, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (n, samples, 3)
    traj = Trajectories(rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape), 0.01)
    traj = jax.tree.map(lambda x: jnp.asarray(x, dtype), traj)
    return np.asarray(trajectory_features(traj))


# ----------------------------------------------------------------------------- numpy baseline


def numpy_coefficients(robot) -> dict:
    """The kernel's per-robot constants in numpy (written apart from omnijax.sweep.core)."""
    alpha, delta = np.asarray(robot.wheel_angle), np.asarray(robot.roller_angle)
    beta = alpha + delta
    rho = np.asarray(robot.wheel_radius) * np.cos(delta)
    pos = np.asarray(robot.wheel_position)
    lever = pos[..., 0] * np.cos(beta) + pos[..., 1] * np.sin(beta)
    a = np.stack([-np.sin(beta), np.cos(beta), lever], axis=-2)  # (R, 3, N)
    pinv = np.swapaxes(np.linalg.solve(a @ np.swapaxes(a, -1, -2), a), -1, -2)  # (R, N, 3)
    k = np.swapaxes(a, -1, -2) / rho[..., None]
    b = np.stack([robot.mass, robot.mass, robot.inertia], axis=-1)[:, None, :]
    jw = np.asarray(robot.wheel_inertia)[..., None]
    g = rho[..., None] * pinv * b + jw * k
    w = np.concatenate([g, -jw * k[..., :2]], axis=-1)
    n = a.shape[-1]
    roll = (np.asarray(robot.mass) * STANDARD_GRAVITY / n)[:, None] * np.broadcast_to(
        np.asarray(robot.rolling_friction)[..., None] if np.ndim(robot.rolling_friction) == 1
        else robot.rolling_friction, k.shape[:2])
    visc = np.broadcast_to(np.asarray(robot.viscous_friction)[..., None] if np.ndim(robot.viscous_friction) == 1
                           else robot.viscous_friction, k.shape[:2])
    return {"k": k, "w": w, "roll": roll, "visc": visc, "inv": 1.0 / np.asarray(robot.friction_width)}


def numpy_sweep(c: dict, features: np.ndarray, chunk_elements=2**22) -> np.ndarray:
    """Per-(robot, trajectory) reductions (R, n, 7) by numpy broadcasting, chunked over robots."""
    n_robots, n_wheels = c["k"].shape[:2]
    n_traj, _, samples = features.shape
    f = features[None, :, None, :, :]  # (1, n, 1, 9, T)
    step = max(1, chunk_elements // (n_traj * n_wheels * samples))
    out = np.empty((n_robots, n_traj, PAIR_OUTPUTS), features.dtype)
    for start in range(0, n_robots, step):
        s = slice(start, start + step)
        k = c["k"][s][:, None, :, :, None]  # (r, 1, N, 3, 1)
        w = c["w"][s][:, None, :, :, None]
        omega = k[:, :, :, 0] * f[:, :, :, 0] + k[:, :, :, 1] * f[:, :, :, 1] + k[:, :, :, 2] * f[:, :, :, 2]
        torque = sum(w[:, :, :, i] * f[:, :, :, 3 + i] for i in range(5))
        torque += c["roll"][s][:, None, :, None] * np.tanh(omega * c["inv"][s][:, None, None, None])
        torque += c["visc"][s][:, None, :, None] * omega
        power = omega * torque  # (r, n, N, T)
        total = power.sum(axis=2)
        weight = features[None, :, 8, :]
        out[s, :, 0] = np.abs(omega).max(axis=(2, 3))
        out[s, :, 1] = (omega**2).sum(axis=(2, 3))
        out[s, :, 2] = np.abs(torque).max(axis=(2, 3))
        out[s, :, 3] = (torque**2).sum(axis=(2, 3))
        out[s, :, 4] = (np.maximum(total, 0.0) * weight).sum(axis=-1)
        out[s, :, 5] = (np.abs(power).sum(axis=2) * weight).sum(axis=-1)
        out[s, :, 6] = total.max(axis=-1)
    return out


# ----------------------------------------------------------------------------- throughput


def shape_for(batch: int, order: str = "trajectories") -> tuple[int, int, int]:
    """(robots, trajectories, samples) of a batch: T = 1000 samples, then up to 100 trajectories
    and the rest robots ("trajectories", the table's shape), or up to 100 robots first ("robots")."""
    samples = min(batch, 1000)
    first = min(batch // samples, 100)
    rest = batch // (samples * first)
    return (rest, first, samples) if order == "trajectories" else (first, rest, samples)


def _pairs_fn(robot, mask, features):
    coefficients = jax.vmap(core.wheel_coefficients)(robot, mask)
    return jax.vmap(lambda c: jax.vmap(lambda f: core.pair_metrics(c, f))(features))(coefficients)


# Compiled as the timed kernel is (the same XLA:CPU options), so the check covers its codegen.
_pairs_jit = jax.jit(_pairs_fn, compiler_options=core.CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None)


def throughput(batch: int, dtype, numpy_limit: int, order: str = "trajectories") -> dict:
    n_robots, n_traj, samples = shape_for(batch, order)
    robot, mask = make_robots(n_robots, dtype)
    features = make_features(n_traj, samples, dtype)
    args = (robot, mask, features, np.asarray(np.inf, dtype), np.asarray(np.inf, dtype))
    device_args = jax.device_put(args)
    start = time.perf_counter()
    compiled = core.chunk_kernel().lower(*device_args).compile()
    compile_s = time.perf_counter() - start
    run_s = best_time(lambda: jax.block_until_ready(compiled(*device_args)))
    row = {"batch": n_robots * n_traj * samples, "robots": n_robots, "trajectories": n_traj,
           "samples": samples, "compile_s": compile_s, "jax_s": run_s,
           "jax_samples_per_s": n_robots * n_traj * samples / run_s}
    if jax.default_backend() == "cpu" and batch >= 10**5:
        # The same kernel with XLA:CPU's default (MLIR) fusion emitters, for the record.
        plain = jax.jit(core._summary_only).lower(*device_args).compile()
        row["jax_default_emitters_samples_per_s"] = row["batch"] / best_time(
            lambda: jax.block_until_ready(plain(*device_args)))
    if batch <= numpy_limit:
        coeffs = numpy_coefficients(robot)
        numpy_s = best_time(lambda: numpy_sweep(coeffs, features), min_seconds=0.05, repeats=2 if batch >= 1e6 else 3)
        row["numpy_s"] = numpy_s
        row["numpy_samples_per_s"] = row["batch"] / numpy_s
        row["speedup_vs_numpy"] = numpy_s / run_s
        # The two implementations agree (float32: single-precision sums over T samples).
        reference = numpy_sweep(coeffs, features)
        pairs = np.asarray(_pairs_jit(robot, mask, features))
        tolerance = 1e-3 if dtype == np.float32 else 1e-9
        scale = np.max(np.abs(reference), axis=(0, 1)) + 1e-30
        row["max_relative_difference_vs_numpy"] = float(np.max(np.abs(pairs - reference) / scale))
        assert row["max_relative_difference_vs_numpy"] < tolerance, row
        summary = compiled(*device_args)
        peak = np.asarray(summary["peak_torque"])
        assert np.allclose(peak, reference[..., 2].max(axis=1), rtol=tolerance), "timed kernel != numpy"
    return row


# ----------------------------------------------------------------------------- subprocesses

SCALING_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np, jax
    sys.path.insert(0, sys.argv[1])
    from omnijax import omni
    from omnijax.sweep import evaluate, stack_robots, Trajectories
    n_robots, n_traj, samples = (int(v) for v in sys.argv[2:5])
    rng = np.random.default_rng(0)
    shape = (n_traj, samples, 3)
    traj = Trajectories(*(np.asarray(rng.normal(size=shape), np.float32) for _ in range(3)), np.float32(0.01))
    robots = stack_robots([omni(4, 0.04 + 1e-4 * i, 0.2, 10.0, rolling_friction=0.002) for i in range(n_robots)])
    evaluate(robots, traj, dtype=np.float32)  # compile
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        result = evaluate(robots, traj, dtype=np.float32)
        best = min(best, time.perf_counter() - start)
    print(json.dumps({"devices": result.devices, "seconds": best,
                      "samples_per_s": n_robots * n_traj * samples / best}))
    """
)

MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys, time
    import numpy as np, jax
    sys.path.insert(0, sys.argv[1])
    from omnijax.robot import Robot
    from omnijax.sweep import evaluate, sines
    n_robots, n_traj, samples, budget = (int(v) for v in sys.argv[2:6])
    def kib():
        # VmHWM: this process's own peak RSS. (ru_maxrss would also count the parent's peak,
        # which Linux carries over fork and exec.)
        try:
            with open("/proc/self/status") as status:
                return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
        except (OSError, StopIteration):
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    traj = sines(n_traj, (samples - 1) * 0.01, 0.01, dtype=np.float32)
    # G geometries built directly as a stacked pytree (4-wheel omni layouts, radius and distance
    # varying), as a large grid would be.
    radius = np.linspace(0.03, 0.08, n_robots, dtype=np.float32)
    theta = np.arange(4) * np.pi / 2
    distance = np.linspace(0.15, 0.25, n_robots, dtype=np.float32)[:, None]
    robot = Robot(
        wheel_position=np.stack([distance * np.cos(theta), distance * np.sin(theta)], -1).astype(np.float32),
        wheel_angle=np.broadcast_to(theta, (n_robots, 4)).astype(np.float32),
        wheel_radius=np.repeat(radius[:, None], 4, 1), roller_angle=np.zeros((n_robots, 4), np.float32),
        mass=np.full(n_robots, 10.0, np.float32), inertia=np.full(n_robots, 0.2, np.float32),
        rolling_friction=np.full(n_robots, 0.002, np.float32), wheel_inertia=np.full((n_robots, 4), 2e-4, np.float32),
        viscous_friction=np.full(n_robots, 1e-3, np.float32), friction_width=np.full(n_robots, 0.05, np.float32))
    before = kib()
    start = time.perf_counter()
    result = evaluate(robot, traj, dtype=np.float32, memory_budget=budget, progress=len(sys.argv) > 6)
    first = seconds = time.perf_counter() - start
    if len(sys.argv) <= 6:  # a second, compiled call gives the steady rate
        start = time.perf_counter()
        result = evaluate(robot, traj, dtype=np.float32, memory_budget=budget)
        seconds = time.perf_counter() - start
    print(json.dumps({"geometries": n_robots, "trajectories": n_traj, "samples": traj.samples,
                      "rss_before_sweep_MiB": before / 1024, "peak_rss_MiB": kib() / 1024,
                      "first_call_s": first, "seconds": seconds,
                      "samples_per_s": n_robots * n_traj * traj.samples / seconds,
                      "chunk_robots": min(n_robots, budget // (16 * n_traj * 4))}))
    """
)


def run_script(script: str, args: list, env_extra: dict | None = None, timeout: float = 900) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **(env_extra or {}))
    done = subprocess.run([sys.executable, "-c", script, str(ROOT), *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- main


def plot(path: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7.5, 4.8))
    colours = {"float32": "tab:blue", "float64": "tab:orange"}
    for dtype, rows in results["throughput"].items():
        batch = [r["batch"] for r in rows]
        axis.loglog(batch, [r["jax_samples_per_s"] for r in rows], "o-", color=colours[dtype], label=f"omnijax {dtype}")
        numpy_rows = [r for r in rows if "numpy_samples_per_s" in r]
        axis.loglog([r["batch"] for r in numpy_rows], [r["numpy_samples_per_s"] for r in numpy_rows], "s--",
                    color=colours[dtype], alpha=0.6, label=f"numpy {dtype}")
        axis.axhline(results["roofline"][dtype]["samples_per_s"], color=colours[dtype], ls=":",
                     label=f"bandwidth roofline {dtype}")
        first = results.get("throughput_robots_first", {}).get(dtype, [])
        if first:
            axis.loglog([r["batch"] for r in first], [r["jax_samples_per_s"] for r in first], "^-.",
                        color=colours[dtype], alpha=0.8, label=f"omnijax {dtype}, robots first")
    axis.set_xlabel("batch (robot-trajectory-samples per call)")
    axis.set_ylabel("robot-trajectory-samples / s")
    axis.set_title(f"sweep throughput, {results['machine']['cpu_count']} CPU cores")
    axis.grid(alpha=0.3, which="both")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def full_scale(out: Path) -> int:
    """Run the 1e5-geometry sweep once in a subprocess (single call, compilation included)."""
    path = out / "bench_sweep.json"
    results = json.loads(path.read_text()) if path.is_file() else {"machine": machine(), "chunked_memory": {}}
    print("full-scale sweep: 100000 geometries x 1000 trajectories x 1000 samples", file=sys.stderr)
    row = run_script(MEMORY_SCRIPT, [100_000, 1000, 1000, 16 * 2**20, "once"], timeout=3600)
    row["load_average_end"] = os.getloadavg()
    row["source"] = source_revision()
    out.mkdir(parents=True, exist_ok=True)
    results["chunked_memory"]["full_scale_run"] = row
    path.write_text(json.dumps(results, indent=1))
    print(json.dumps(row, indent=1))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes (about a minute)")
    parser.add_argument("--out", default=str(HERE / "results"), help="results folder")
    parser.add_argument("--full-scale", action="store_true",
                        help="only run the whole 1e5 × 1000 × 1000 chunked sweep once (about 10 min on 2 "
                             "cores) and add it to the existing bench_sweep.json")
    args = parser.parse_args(argv)
    if args.full_scale:
        return full_scale(Path(args.out))
    quick = args.quick
    results = {"quick": quick, "machine": machine(), "throughput": {}, "roofline": {}, "bandwidth": {}}
    log = lambda *a: print(*a, file=sys.stderr, flush=True)

    batches = [1, 10, 100, 10**3, 10**4, 10**5, 10**6] + ([] if quick else [10**7])
    numpy_limit = 10**6 if quick else 10**7
    for name, dtype in (("float32", np.float32), ("float64", np.float64)):
        with jax.enable_x64(dtype == np.float64):
            bandwidth = copy_bandwidth(dtype)
            results["bandwidth"][name] = bandwidth
            itemsize = np.dtype(dtype).itemsize
            samples = 1000
            bytes_per_sample = itemsize * (FEATURES + PAIR_OUTPUTS / samples)
            results["roofline"][name] = {
                "bytes_per_sample": bytes_per_sample,
                "samples_per_s": bandwidth["GBps"] * 1e9 / bytes_per_sample,
                "model": f"{FEATURES} features in + {PAIR_OUTPUTS} reductions out per (robot, trajectory) "
                         f"over T = {samples} samples",
            }
            roofline = results["roofline"][name]["samples_per_s"]

            def series(sizes, order):
                rows = []
                for batch in sizes:
                    row = throughput(batch, dtype, numpy_limit, order)
                    row["fraction_of_roofline"] = row["jax_samples_per_s"] / roofline
                    rows.append(row)
                    log(f"{name} batch {row['batch']:>9} ({row['robots']} x {row['trajectories']} x "
                        f"{row['samples']}): {row['jax_samples_per_s']:.3g}/s"
                        + (f", numpy {row['numpy_samples_per_s']:.3g}/s ({row['speedup_vs_numpy']:.1f}x)"
                           if "numpy_samples_per_s" in row else ""))
                return rows

            results["throughput"][name] = series(batches, "trajectories")
            # The same batch sizes with robots first: a call then reuses each trajectory's
            # features across its robots (with one robot, the trajectory-major 1e5 streams them).
            results.setdefault("throughput_robots_first", {})[name] = series(ROBOT_MAJOR_BATCHES, "robots")

    scaling_shape = (128, 64, 1000) if quick else (256, 100, 1000)
    results["sharded_scaling"] = {"shape": scaling_shape, "rows": []}
    for count in (1, 2, 4):
        row = run_script(SCALING_SCRIPT, list(scaling_shape),
                         {"XLA_FLAGS": f"--xla_force_host_platform_device_count={count}"})
        results["sharded_scaling"]["rows"].append(row)
        log(f"sharded over {count} host devices: {row['samples_per_s']:.3g} samples/s")
    base = results["sharded_scaling"]["rows"][0]["samples_per_s"]
    for row in results["sharded_scaling"]["rows"]:
        row["speedup"] = row["samples_per_s"] / base

    fractions = (32, 128) if quick else (256, 1024, 8192)
    # 65 (quick) or 262 robots per chunk at 1000 trajectories: the larger runs take 2, 4 or 32 chunks.
    budget = (4 if quick else 16) * 2**20
    memory_rows = []
    for geometries in fractions:
        row = run_script(MEMORY_SCRIPT, [geometries, 1000, 1000, budget])
        memory_rows.append(row)
        log(f"chunked sweep {geometries} x 1000 x 1000: peak RSS {row['peak_rss_MiB']:.0f} MiB, {row['seconds']:.1f} s")
    largest = memory_rows[-1]
    target = 10**5
    per_geometry_bytes = 4 * (2 * 4 + 4 * 6 + 6) + 4 * 9  # host leaves of one 4-wheel robot + its 9 results
    results["chunked_memory"] = {
        "rows": memory_rows,
        "memory_budget_bytes": budget,
        "extrapolation_to_1e5_geometries": {
            "geometries": target,
            "samples": target * 1000 * largest["samples"],
            "peak_rss_MiB": largest["peak_rss_MiB"] + (target - largest["geometries"]) * per_geometry_bytes / 2**20,
            "seconds": target * 1000 * largest["samples"] / largest["samples_per_s"],
            "reasoning": "Per chunk the sweep holds the trajectory features (1000 × 9 × 1000 floats) and "
                         "one chunk's (robot, trajectory) arrays, both independent of G; only the host "
                         "robot leaves and the per-robot results grow with G (≈ 200 bytes per geometry). "
                         "The time is the sample count over the measured throughput of the largest run.",
        },
    }
    results["machine"]["load_average_end"] = os.getloadavg()
    results["per_batch"] = {
        name: [{"batch": r["batch"], "speedup_vs_numpy": r.get("speedup_vs_numpy"),
                "fraction_of_roofline": r["fraction_of_roofline"]} for r in rows if r["batch"] >= 1e5]
        for name, rows in results["throughput"].items()}
    results["targets"] = {
        "speedup_vs_numpy_at_batch_ge_1e5": {
            name: min(r["speedup_vs_numpy"] for r in rows if r["batch"] >= 1e5 and "speedup_vs_numpy" in r)
            for name, rows in results["throughput"].items()},
        "fraction_of_roofline_at_batch_ge_1e5": {
            name: min(r["fraction_of_roofline"] for r in rows if r["batch"] >= 1e5)
            for name, rows in results["throughput"].items()},
        "robots_first_at_batch_ge_1e5": {
            name: {"speedup_vs_numpy": min(r["speedup_vs_numpy"] for r in rows if r["batch"] >= 1e5 and "speedup_vs_numpy" in r),
                   "fraction_of_roofline": min(r["fraction_of_roofline"] for r in rows if r["batch"] >= 1e5)}
            for name, rows in results["throughput_robots_first"].items()},
        "goal": {"speedup_vs_numpy": 10.0, "fraction_of_roofline": 0.4},
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # A --quick run writes beside the full one, never over it.
    stem = "bench_sweep_quick" if quick else "bench_sweep"
    path = out / f"{stem}.json"
    if path.is_file():
        # Keep the history: the last runs' figures, and the (5-minute) --full-scale run.
        earlier = json.loads(path.read_text())
        kept = {k: earlier[k] for k in ("quick", "machine", "bandwidth", "roofline", "throughput",
                                        "throughput_robots_first", "sharded_scaling", "targets", "note")
                if k in earlier}
        results["previous_runs"] = ([kept] + earlier.get("previous_runs", []))[:PREVIOUS_RUNS]
        if "full_scale_run" in earlier.get("chunked_memory", {}):
            results["chunked_memory"]["full_scale_run"] = earlier["chunked_memory"]["full_scale_run"]
    path.write_text(json.dumps(results, indent=1))
    plot(out / ("sweep_throughput_quick.png" if quick else "sweep_throughput.png"), results)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
