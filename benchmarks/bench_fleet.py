"""Benchmark: the batched fleet fit of K logs against K sequential ``fit()`` calls (target ≥ 20×).

In one run, on the same K simulated logs and the same spec:

1. **baseline**: ``omnijax.identify.fit(log, spec)`` on every log in turn. The first call
   compiles the residual function (its compile time is measured apart: the first call minus a
   second call on the same log); the steady-state total is the sum of K warm calls.
2. **fleet**: ``omnijax.identify.fleet.fit_many(logs, spec, batched=True)`` cold (in this process its
   batched evaluation has not been compiled yet: compile time reported apart, from the fit's
   own timings) and then warm.
3. **check**: the estimates of both agree (the largest relative difference is recorded).
4. **floor**: the single fit's own residual+Jacobian call timed alone; times the fleet's number
   of log evaluations, divided by the devices, it is what a fleet fit would take with no host
   work at all, so sequential / floor bounds any fleet speedup on this machine.

The fleet shards its logs over ``--cpu-devices`` host devices (default: one per usable core,
what ``omnijax fit LOG1 LOG2 …`` does: XLA:CPU runs one device's loops on one core); the
sequential fits run on one device either way.

Speedups are reported steady state (compilation excluded from both) and end to end
(each side's compilation included once). Where the fleet's time goes: its stage timings,
the time spent in the batched evaluations, the number of log evaluations they computed, and
the same numbers for the sequential fits (the single fit's own stage timings, summed).

Logs: ``data/omni3_short.toml``'s simulated robot, ``--seconds`` long at 100 Hz, with
``--drives`` distinct trajectories (each shared by K / drives noise seeds: one rollout per
drive), fitted with ``fitting/omni3_short.toml``.

Prints a table (stderr) and the JSON (stdout); writes benchmarks/results/bench_fleet.json.

    python benchmarks/bench_fleet.py [--logs 100] [--seconds 25] [--drives 10] [--cpu-devices N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from omnijax.commands import positive_int

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "bench_fleet.json"
TARGET = 20.0  # issue 5: batched fit of 100 logs vs 100 sequential fits


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return []


def make_logs(n: int, seconds: float, drives: int):
    from omnijax import synthetic

    sim = tomllib.loads((ROOT / "data" / "omni3_short.toml").read_text())
    sim["duration_s"] = seconds
    logs = []
    per = int(np.ceil(n / drives))
    for d in range(drives):
        sim["drive"]["seed"] = 1000 + d  # one rollout per drive, `per` noise seeds on it
        seeds = [1 + d * per + j for j in range(per)]
        logs.extend(log for log, _ in synthetic.make_logs(sim, seeds))
    return logs[:n]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=100, help="K, the number of logs (default 100)")
    parser.add_argument("--seconds", type=float, default=25.0, help="length of each log in s (default 25)")
    parser.add_argument("--drives", type=int, default=10, help="distinct trajectories among the logs (default 10)")
    parser.add_argument("--cpu-devices", type=positive_int, default=None,
                        help="host devices the fleet shards its logs over (default: one per usable core, as "
                             "`omnijax fit LOG1 LOG2 ...` does; the sequential fits use one)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    t_import = time.perf_counter()
    import jax

    from omnijax import sharding

    cpu_devices = sharding.split_cpu(args.cpu_devices)

    from omnijax.identify import fit, load_spec
    from omnijax.identify.fleet import FleetInfo, fit_many

    t_import = time.perf_counter() - t_import
    load_start = load_average()
    spec = load_spec(ROOT / "fitting" / "omni3_short.toml")
    t0 = time.perf_counter()
    logs = make_logs(args.logs, args.seconds, args.drives)
    t_make = time.perf_counter() - t0
    print(f"made {len(logs)} logs of {args.seconds:g} s in {t_make:.1f} s", file=sys.stderr)

    # --- baseline: sequential fit() calls
    t0 = time.perf_counter()
    first = fit(logs[0], spec)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit(logs[0], spec)
    t_again = time.perf_counter() - t0
    compile_single = max(t_first - t_again, 0.0)
    singles, times = [], []
    for i, log in enumerate(logs):
        t0 = time.perf_counter()
        singles.append(fit(log, spec))
        times.append(time.perf_counter() - t0)
        if (i + 1) % 10 == 0:
            print(f"  sequential fit {i + 1}/{len(logs)}: {np.sum(times):.1f} s", file=sys.stderr)
    seq_total = float(np.sum(times))
    seq_stage = {}
    for r in singles:
        for key, value in r.timings.items():
            seq_stage[key] = seq_stage.get(key, 0.0) + value

    # --- attribution: fitting._excitation jits a new lambda on every call (so it compiles on every
    # fit); time that call alone, and the same numbers in numpy (the fleet's _yaw_rate)
    import jax as _jax

    from omnijax.identify import fitting
    from omnijax.identify.fleet import _yaw_rate

    with _jax.enable_x64(True):
        problem = fitting.Problem(logs[0], spec, 0.0)
        robot = problem.robot(problem.theta0)[0]
        t0 = time.perf_counter()
        for _ in range(3):
            fitting._excitation(problem, robot)
        excitation = (time.perf_counter() - t0) / 3
        t0 = time.perf_counter()
        for _ in range(3):
            _yaw_rate(problem, robot)
        excitation_numpy = (time.perf_counter() - t0) / 3
    seq_fair = seq_total - len(logs) * max(excitation - excitation_numpy, 0.0)

    # --- the floor under any fleet fit on this machine: the single fit's own residual+Jacobian
    # call (its compute only, no host work), as many times as the fleet evaluates, spread
    # perfectly over the devices
    from omnijax.identify.residuals import residuals_and_jacobian

    with _jax.enable_x64(True):
        data = _jax.tree.map(_jax.numpy.asarray, problem.data.arrays)
        theta = _jax.numpy.asarray(problem.theta0)
        _jax.block_until_ready(residuals_and_jacobian(theta, data, problem.layout))
        calls = 50
        t0 = time.perf_counter()
        for _ in range(calls):
            _jax.block_until_ready(residuals_and_jacobian(theta, data, problem.layout))
        single_evaluation = (time.perf_counter() - t0) / calls

    # --- fleet: cold (compiles), then warm
    cold_info, warm_info = FleetInfo(), FleetInfo()
    t0 = time.perf_counter()
    fit_many(logs, spec, info=cold_info, batched=True)
    fleet_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    many = fit_many(logs, spec, info=warm_info, batched=True)
    fleet_warm = time.perf_counter() - t0
    compile_fleet = cold_info.timings.get("compile", 0.0) - warm_info.timings.get("compile", 0.0)

    # --- agreement
    worst, worst_se, worst_name, ties = 0.0, 0.0, "", 0
    for a, b in zip(singles, many):
        ties += (a.message, a.iterations) != (b.message, b.iterations)
        for pa, pb in zip(a.parameters, b.parameters):
            if pa.free and pa.standard_error:
                rel = abs(pa.value - pb.value) / max(abs(pa.value), 1e-300)
                if rel > worst:
                    worst, worst_name = rel, pa.name
                worst_se = max(worst_se, abs(pa.value - pb.value) / pa.standard_error)

    steady = seq_total / fleet_warm
    floor = warm_info.evaluations * single_evaluation / warm_info.devices
    end_to_end = (compile_single + seq_total) / fleet_cold
    out = {
        "benchmark": "bench_fleet",
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__,
                    "devices": [str(d) for d in jax.devices()], "cpu_devices": cpu_devices,
                    "load_average_start": load_start, "load_average_end": load_average()},
        "logs": {"count": len(logs), "seconds": args.seconds, "rate_hz": 100.0, "drives": args.drives,
                 "spec": "fitting/omni3_short.toml", "free_parameters": len(first.free_names)},
        "sequential": {"compile_s": compile_single, "first_call_s": t_first, "total_s": seq_total,
                       "per_fit_median_s": float(np.median(times)), "per_fit_min_s": float(np.min(times)),
                       "end_to_end_s": compile_single + seq_total,
                       "excitation_call_s": excitation, "excitation_numpy_s": excitation_numpy,
                       "total_without_excitation_compile_s": seq_fair,
                       "stage_totals_s": {k: round(v, 4) for k, v in seq_stage.items()}},
        "fleet": {"cold_s": fleet_cold, "warm_s": fleet_warm, "compile_s": compile_fleet,
                  "per_log_warm_s": fleet_warm / len(logs),
                  "stage_s_warm": {k: round(v, 4) for k, v in warm_info.timings.items()},
                  "evaluation_s_warm": warm_info.evaluation_s, "rounds": warm_info.rounds,
                  "log_evaluations": warm_info.evaluations, "batched": len(warm_info.batched),
                  "fitted_alone": len(warm_info.single), "unserved": warm_info.unserved,
                  "devices": warm_info.devices,
                  "default_mode": ("batched" if warm_info.devices > 1 or jax.devices()[0].platform != "cpu"
                                   else "one by one (a single CPU device)")},
        "floor": {"single_evaluation_s": single_evaluation, "log_evaluations": warm_info.evaluations,
                  "devices": warm_info.devices, "seconds": floor, "ceiling_speedup": seq_total / floor,
                  "model": "fleet time with no host work at all: the fleet's log evaluations at the single "
                           "fit's own cost per evaluation, divided evenly over the devices"},
        "speedup": {"steady_state": steady, "end_to_end": end_to_end, "target": TARGET,
                    "steady_state_vs_fit_without_excitation_compile": seq_fair / fleet_warm,
                    "met": bool(min(steady, end_to_end) >= TARGET)},
        "agreement": {"max_relative_difference_free_estimates": worst, "worst_parameter": worst_name,
                      "max_difference_in_standard_errors": worst_se,
                      "logs_stopping_one_iteration_apart": int(ties)},
        "import_s": t_import, "make_logs_s": t_make,
    }
    rows = [
        ("sequential fit(): compile (first call − second call)", f"{compile_single:.2f} s"),
        (f"sequential fit(): {len(logs)} warm calls (median per fit)", f"{seq_total:.1f} s ({np.median(times):.3f} s)"),
        ("fit_many cold (compiles its batched evaluation)", f"{fleet_cold:.1f} s (compile {compile_fleet:.1f} s)"),
        ("fit_many warm", f"{fleet_warm:.1f} s ({fleet_warm / len(logs):.3f} s per log)"),
        ("  of which batched evaluations", f"{warm_info.evaluation_s:.1f} s ({warm_info.rounds} rounds, "
                                           f"{warm_info.evaluations} log evaluations)"),
        ("speedup steady state / end to end", f"{steady:.1f}x / {end_to_end:.1f}x (target {TARGET:g}x)"),
        (f"floor: {warm_info.evaluations} evaluations x {1e3 * single_evaluation:.2f} ms / {warm_info.devices} device(s)",
         f"{floor:.1f} s (ceiling {seq_total / floor:.1f}x)"),
        ("fit()'s _excitation per call (it compiles every time) / numpy", f"{excitation:.3f} s / {excitation_numpy:.4f} s"),
        ("speedup steady state if fit() did not recompile _excitation", f"{seq_fair / fleet_warm:.1f}x"),
        ("largest difference of an estimate: relative / in standard errors", f"{worst:.1e} ({worst_name}) / {worst_se:.1e}"),
        ("logs whose last stopping test went the other way", f"{ties}"),
    ]
    for name, value in rows:
        print(f"{name:<62} {value}", file=sys.stderr)
    text = json.dumps(out, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
