"""The max-speed question: one ``omnijax sweep`` spec against the bisections a user writes.

    python benchmarks/bench_capability.py [--quick] [--spec SPEC] [--out DIR]

"Which layout can drive this duty cycle fastest under a torque limit?" For every layout of
``benchmarks/sweeps/max_speed.toml`` (4 layouts × 32 trajectories × 1001 samples, a 1.2 N·m
torque limit), the largest speed scale s such that every trajectory sped up by s (rates × s,
accelerations × s²) keeps every wheel within the limit. Timed end to end, each in a fresh
Python process (start, imports, trajectories, compilation and all), best of the repeats:

1. ``omnijax sweep SPEC`` (the capability kernel: one compiled call, no search outside it),
   with and without its plots.
2. The bisection a competent user writes: the sweep's own public pieces
   (``trajectory_features``, ``wheel_coefficients``, ``pair_metrics``) in one jitted function
   of (robots, s per robot) vmapped over layouts and trajectories, compiled once, then a host
   bisection on "every trajectory within the limit" for all layouts at once: doubling up from
   s = 1 to an infeasible scale, then :data:`BISECTIONS` halvings.
3. The naive one (full run only): the same bisection with s baked into a fresh ``jax.jit``
   each step, so every step recompiles. Measured over :data:`NAIVE_STEPS` steps in-process and
   extrapolated to the whole bisection (the steps cost the same: one compilation and one call).

Equality: the sweep's speed scale per layout against the competent bisection's, relative
difference ≤ 1e-3 (the acceptance) — the two agree to float32 rounding. Prints and writes JSON
(``results/bench_capability.json``; ``--quick``: ``bench_capability_quick.json``) with the
machine (``omnijax.cpu``), the load before and after, and every timing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SPEC = HERE / "sweeps" / "max_speed.toml"
BISECTIONS = 30  # halvings after the doubling: 2^-30 of the bracket, below float32's resolution of s
NAIVE_STEPS = 4  # naive bisection steps measured (each one compilation + one call)
TOLERANCE = 1e-3  # the acceptance: relative difference of the speed scales
TARGET_S = 5.0  # the acceptance: the sweep answers in under 5 s end to end

WORKER = r'''
import json, sys, time
start = time.perf_counter()
import jax, jax.numpy as jnp, numpy as np
from omnijax.sweep import Trajectories, pad_robots, pair_metrics, trajectory_features, wheel_coefficients
from omnijax.sweep.spec import build_robots, build_trajectories, load_spec

spec = load_spec(sys.argv[1])
_, robots = build_robots(spec)
_, trajectories = build_trajectories(spec, dtype="float32")
robot, mask = pad_robots(robots, dtype=np.float32)
max_torque = np.float32(spec.limits.max_torque)


def peak_torque(robot, mask, trajectories, scale):
    """Max |T| over wheels, samples and trajectories of each robot, its trajectories sped up by scale."""
    def one(r, m, s):
        scaled = Trajectories(trajectories.pose, s * trajectories.rate, s * s * trajectories.accel, trajectories.dt)
        c = wheel_coefficients(r, m)
        return jnp.max(jax.vmap(lambda f: pair_metrics(c, f)[2])(trajectory_features(scaled)))
    return jax.vmap(one)(robot, mask, scale)


def bisect(feasible):
    low = np.zeros(len(robots), np.float32)
    high = np.ones(len(robots), np.float32)
    calls = 0
    while True:  # doubling until every layout is infeasible at its upper end
        ok = feasible(high); calls += 1
        if not ok.any():
            break
        low, high = np.where(ok, high, low), np.where(ok, 2 * high, high)
    for _ in range(BISECTIONS):
        middle = 0.5 * (low + high)
        ok = feasible(middle); calls += 1
        low, high = np.where(ok, middle, low), np.where(ok, high, middle)
    return low, calls


mode = sys.argv[2]
BISECTIONS = int(sys.argv[3])
if mode == "competent":
    kernel = jax.jit(peak_torque)
    scale, calls = bisect(lambda s: np.asarray(kernel(robot, mask, trajectories, jnp.asarray(s))) <= max_torque)
    print(json.dumps({"seconds": time.perf_counter() - start, "calls": calls, "speed_scale": scale.tolist()}))
else:  # naive: a fresh jit with s baked in at every step, timed over a few steps
    steps = int(sys.argv[4])
    setup = time.perf_counter() - start
    times = []
    s = np.ones(len(robots), np.float32)
    for _ in range(steps):
        t = time.perf_counter()
        fresh = jax.jit(lambda r, m, tr, s=s: peak_torque(r, m, tr, jnp.asarray(s)))
        np.asarray(fresh(robot, mask, trajectories))
        times.append(time.perf_counter() - t)
    print(json.dumps({"setup_seconds": setup, "step_seconds": times}))
'''


def machine() -> dict:
    import jax

    from omnijax.cpu import cpu_info

    return {"platform": platform.platform(), "python": platform.python_version(), "jax": jax.__version__,
            "cpu": cpu_info().as_dict(), "cores": os.cpu_count(), "load_average": list(os.getloadavg())}


def timed(command: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the child, stdout) of one fresh process."""
    before = os.times()
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - start
    after = os.times()
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return wall, cpu, done.stdout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat each, no naive bisection")
    parser.add_argument("--spec", default=str(SPEC), help="the sweep spec (default: %(default)s)")
    parser.add_argument("--out", default=str(HERE / "results"), help="results folder")
    parser.add_argument("--repeats", type=int, help="runs of each (default 3, --quick 1)")
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    results = {"quick": args.quick, "spec": str(Path(args.spec).resolve().relative_to(ROOT)
                                               if Path(args.spec).resolve().is_relative_to(ROOT) else args.spec),
               "machine": machine(), "repeats": repeats}
    sweep_runs, plot_runs, competent_runs = [], [], []
    scratch = Path(tempfile.mkdtemp(prefix="bench_capability_"))
    command = [sys.executable, "-m", "omnijax.cli", "sweep", args.spec, "--out", str(scratch / "sweep"), "--json"]
    worker = scratch / "worker.py"
    worker.write_text(WORKER)
    for _ in range(repeats):  # alternating, so each comparison is made under the same load
        wall, cpu, stdout = timed(command + ["--no-plot"])
        document = json.loads(stdout)
        sweep_runs.append({"wall_s": wall, "cpu_s": cpu, "capability_s": document["capability"]["seconds"]})
        wall, cpu, _ = timed(command)
        plot_runs.append({"wall_s": wall, "cpu_s": cpu})
        wall, cpu, stdout = timed([sys.executable, str(worker), args.spec, "competent", str(BISECTIONS)])
        competent = json.loads(stdout)
        competent_runs.append({"wall_s": wall, "cpu_s": cpu, "in_process_s": competent["seconds"],
                               "calls": competent["calls"]})
    sweep_scale = [layout["speed_scale"] for layout in document["layouts"]]
    bisection_scale = competent["speed_scale"]
    difference = max(abs(a - b) / abs(b) for a, b in zip(sweep_scale, bisection_scale))
    best = lambda runs, key="wall_s": min(r[key] for r in runs)
    results["layouts"] = [{k: v for k, v in layout.items() if k in document["swept"] or k == "layout"}
                          for layout in document["layouts"]]
    results["n_layouts"], results["n_trajectories"] = document["n_layouts"], document["n_trajectories"]
    results["samples_per_trajectory"] = document["samples_per_trajectory"]
    results["speed_scale"] = {"sweep": sweep_scale, "bisection": bisection_scale,
                              "max_relative_difference": difference, "tolerance": TOLERANCE,
                              "equal": difference <= TOLERANCE}
    results["sweep"] = {"runs": sweep_runs, "best_wall_s": best(sweep_runs), "best_cpu_s": best(sweep_runs, "cpu_s"),
                        "target_s": TARGET_S, "met": best(sweep_runs) < TARGET_S}
    results["sweep_with_plots"] = {"runs": plot_runs, "best_wall_s": best(plot_runs),
                                   "best_cpu_s": best(plot_runs, "cpu_s")}
    results["bisection_compiled_once"] = {"runs": competent_runs, "best_wall_s": best(competent_runs),
                                          "best_cpu_s": best(competent_runs, "cpu_s"), "bisections": BISECTIONS}
    results["speedup_vs_bisection"] = best(competent_runs) / best(sweep_runs)
    if not args.quick:
        wall, cpu, stdout = timed([sys.executable, str(worker), args.spec, "naive", str(BISECTIONS), str(NAIVE_STEPS)])
        naive = json.loads(stdout)
        per_step = sorted(naive["step_seconds"])[len(naive["step_seconds"]) // 2]
        calls = competent_runs[-1]["calls"]
        results["bisection_recompiling"] = {
            "steps_measured": NAIVE_STEPS, "step_seconds": naive["step_seconds"], "median_step_s": per_step,
            "setup_s": naive["setup_seconds"], "calls": calls,
            "extrapolated_s": naive["setup_seconds"] + per_step * calls,
            "note": "a fresh jax.jit with s baked in every step: each step one compilation and one call"}
        results["speedup_vs_recompiling"] = results["bisection_recompiling"]["extrapolated_s"] / best(sweep_runs)
    results["machine"]["load_average_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("bench_capability_quick.json" if args.quick else "bench_capability.json")
    path.write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))
    return 0 if results["speed_scale"]["equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
