"""Benchmark: ``fit_many`` on K logs against K sequential ``fit`` calls (targets: ≥ 2× on a 2-core CPU, ≥ 20× on a GPU).

In one run, on the same K simulated logs and the same spec:

1. **sequential**: ``omnijax.identify.fit(log, spec)`` on every log in turn, after one call that
   compiles (timed apart): the steady-state total is the sum of K warm calls.
2. **fleet**: ``omnijax.identify.fit_many(logs, spec)`` — the fit's stages vmapped over the log
   axis and shard_mapped over the devices, on a CPU in chunks that stay in cache — cold (its
   batched programs compile) and warm.

The warm passes of both alternate ``--repeats`` times, and the steady-state speedup is the best
sequential pass over the best fleet pass: on a shared machine the load moves by more than the
difference measured, and alternating exposes both to the same stretches of it.
3. **agreement**: the largest difference of an estimate between the two, relative and in
   standard errors.
4. **device parallelism**: one fixed kernel per device, on one device and on all at once: the
   most sharding can gain on this machine (``device_parallelism``).

The fleet shards its logs over ``--cpu-devices`` host devices on a CPU (default: one per usable
core, what ``omnijax fit LOG1 LOG2 …`` does; XLA:CPU runs one device's loops on one core), over
every device on an accelerator; the sequential fits run on one device.

Logs: ``data/omni3_short.toml``'s robot, ``--seconds`` long at 100 Hz, each its own trajectory
(``--drives`` distinct ones) and noise, fitted with ``fitting/omni3_short.toml``.

Prints a table (stderr) and the JSON (stdout); writes benchmarks/results/bench_fleet.json.

    python benchmarks/bench_fleet.py [--logs 100] [--seconds 25] [--cpu-devices N]
    python benchmarks/bench_fleet.py --quick     # 16 logs of 10 s (≤ 2 min)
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
from omnijax.cpu import cpu_info

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "bench_fleet.json"
TARGET_CPU, TARGET_ACCELERATOR = 2.0, 20.0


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
        logs.extend(log for log, _ in synthetic.make_logs(sim, [1 + d * per + j for j in range(per)]))
    return logs[:n]


def device_parallelism(jax, sharding) -> dict:
    """How much of the devices' work runs at once: one fixed kernel (a loop of 2000 elementwise
    steps on 2 × 20 000 values) per device, on one device and then on every device at once.

    The ratio (work of all devices / time) / (work of one / its time) is the most a fleet can
    gain from sharding on this machine: ~ the device count where they run in parallel, 1 where
    the runtime serialises them.
    """
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec

    def work(x):
        return jax.lax.fori_loop(0, 2000, lambda i, x: jnp.sin(x) * 1.0001 + 0.1, x)

    seconds = {}
    for count in sorted({1, len(jax.devices())}):
        mesh = sharding.batch_mesh(jax.devices()[:count])
        axis = PartitionSpec(sharding.BATCH_AXIS)
        run = jax.jit(jax.shard_map(jax.vmap(work), mesh=mesh, in_specs=axis, out_specs=axis))
        x = sharding.shard_batch(np.ones((2 * count, 20_000)), mesh)
        jax.block_until_ready(run(x))
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run(x))
            best = min(best, time.perf_counter() - t0)
        seconds[count] = best
    devices = max(seconds)
    return {"devices": devices, "one_device_s": seconds[1], "all_devices_s": seconds[devices],
            "parallel_speedup": devices * seconds[1] / seconds[devices]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=None, help="K, the number of logs (default 100)")
    parser.add_argument("--seconds", type=float, default=None, help="length of each log in s (default 25)")
    parser.add_argument("--drives", type=int, default=None, help="distinct trajectories (default: one per log, ≤ 25)")
    parser.add_argument("--cpu-devices", type=positive_int, default=None,
                        help="host devices the fleet shards its logs over (default: one per usable core)")
    parser.add_argument("--repeats", type=positive_int, default=2,
                        help="warm sequential and fleet passes, alternated (default 2)")
    parser.add_argument("--quick", action="store_true", help="16 logs of 10 s")
    parser.add_argument("--out", default=None,
                        help="where to write the JSON ('-': nowhere; default results/bench_fleet.json, "
                             "--quick: results/bench_fleet_quick.json)")
    args = parser.parse_args(argv)
    # A smoke run writes beside the full results, never over them.
    args.out = args.out or str(RESULTS.with_name("bench_fleet_quick.json") if args.quick else RESULTS)
    n_logs = args.logs or (16 if args.quick else 100)
    seconds = args.seconds or (10.0 if args.quick else 25.0)
    drives = args.drives or min(n_logs, 25)

    import jax

    from omnijax import sharding

    cpu_devices = sharding.split_cpu(args.cpu_devices)
    from omnijax.identify import FleetInfo, fit, fit_many, load_spec

    load_start = load_average()
    parallel = device_parallelism(jax, sharding)
    print(f"devices: the same kernel on each of {parallel['devices']} device(s) at once runs "
          f"{parallel['parallel_speedup']:.2f}x the work of one device per second", file=sys.stderr)
    spec = load_spec(ROOT / "fitting" / "omni3_short.toml")
    t0 = time.perf_counter()
    logs = make_logs(n_logs, seconds, drives)
    print(f"made {len(logs)} logs of {seconds:g} s in {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    t0 = time.perf_counter()
    fit(logs[0], spec)
    first = time.perf_counter() - t0
    cold_info = FleetInfo()
    passes = {"sequential": [], "fleet": []}
    per_fit = []
    for repeat in range(args.repeats):
        times, singles = [], []
        for log in logs:
            t0 = time.perf_counter()
            singles.append(fit(log, spec))
            times.append(time.perf_counter() - t0)
        passes["sequential"].append(float(np.sum(times)))
        per_fit.append(float(np.median(times)))
        print(f"sequential: {passes['sequential'][-1]:.1f} s ({per_fit[-1]:.3f} s per fit)", file=sys.stderr)
        if repeat == 0:
            first_times = times
            t0 = time.perf_counter()
            fit_many(logs, spec, info=cold_info)
            cold = time.perf_counter() - t0
        warm_info = FleetInfo()
        t0 = time.perf_counter()
        many = fit_many(logs, spec, info=warm_info)
        passes["fleet"].append(time.perf_counter() - t0)
        print(f"fit_many: {'cold %.1f s, ' % cold if repeat == 0 else ''}warm {passes['fleet'][-1]:.1f} s on "
              f"{warm_info.devices} device(s), chunks of {warm_info.chunks} logs", file=sys.stderr)
    sequential, warm = min(passes["sequential"]), min(passes["fleet"])
    worst, worst_se, worst_name = 0.0, 0.0, ""
    for a, b in zip(singles, many):
        for pa, pb in zip(a.parameters, b.parameters):
            if pa.free and pa.standard_error:
                rel = abs(pa.value - pb.value) / max(abs(pa.value), 1e-300)
                if rel > worst:
                    worst, worst_name = rel, pa.name
                worst_se = max(worst_se, abs(pa.value - pb.value) / pa.standard_error)
    accelerator = jax.devices()[0].platform != "cpu"
    target = TARGET_ACCELERATOR if accelerator else TARGET_CPU
    steady = sequential / warm
    end_to_end = (first + passes["sequential"][0] - first_times[0]) / cold
    out = {
        "benchmark": "bench_fleet",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
                    "cpu_devices": cpu_devices, "load_average_start": load_start, "load_average_end": load_average(),
                    "cpu_detected": cpu_info().as_dict()},
        "logs": {"count": len(logs), "seconds": seconds, "rate_hz": 100.0, "drives": drives,
                 "spec": "fitting/omni3_short.toml"},
        "sequential": {"first_call_s": first, "total_s": sequential, "per_fit_median_s": min(per_fit),
                       "passes_s": passes["sequential"]},
        "fleet": {"cold_s": cold, "warm_s": warm, "per_log_warm_s": warm / len(logs), "devices": warm_info.devices,
                  "groups": len(warm_info.groups), "chunk_logs": warm_info.chunks, "passes_s": passes["fleet"],
                  "timings_warm": warm_info.timings},
        "device_parallelism": parallel,
        "speedup": {"steady_state": steady, "end_to_end": end_to_end, "target": target,
                    "measured_on": "accelerator" if accelerator else "CPU", "met": bool(steady >= target)},
        "agreement": {"max_relative_difference": worst, "worst_parameter": worst_name,
                      "max_difference_in_standard_errors": worst_se},
    }
    print(f"speedup steady state {steady:.2f}x, end to end {end_to_end:.2f}x (target {target:g}x on "
          f"{out['speedup']['measured_on']}); agreement {worst:.1e} relative ({worst_name}), {worst_se:.1e} s.e.",
          file=sys.stderr)
    text = json.dumps(out, indent=2)
    print(text)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
