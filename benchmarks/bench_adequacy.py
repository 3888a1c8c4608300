"""Model-adequacy checks: their false-alarm rate on logs from the model, their detection rate on
logs the model does not match.

Logs are simulated by ``omnijax.synthetic.make_logs`` from the sample specs of ``data/``
(each log its own trajectory and noise) and fitted by ``omnijax.identify.fit`` with the
matching spec of ``fitting/``, then ``FitResult.adequacy`` is read (``omnijax.identify.adequacy``).

- ``clean``: omni3, omni4 and mecanum4 logs from the model itself, fitted with their own
  spec: a failed check is a false alarm (target: ≤ 5 % of logs, over ≥ 100 logs).
- mismatches (target: detected in ≥ 95 % of logs, by any check or a fit that says it failed):
  - ``no_wheel_inertia``: omni3 logs whose wheels have spin inertia 2e-4 kg·m², fitted with
    it fixed at 0 (it once moved M and J by a few percent with no warning);
  - ``geometry_1cm``: omni3 logs fitted with the wheel distance 1 cm too long;
  - ``roller_signs``: mecanum4 logs fitted with the rollers set the wrong way round;
  - ``slip``: omni3 logs whose logged wheel angles run 0.3 % fast or slow, varying over 20 s
    (slip, a tyre that compresses under load: odometry drift the model does not have);
  - ``payload``: omni3 logs whose torques grow by 30 % halfway (a payload added mid-log).

Prints a JSON document (per case: logs, logs with a failed check, per check) and writes it to
benchmarks/results/bench_adequacy.json.

    python benchmarks/bench_adequacy.py [--clean 34] [--mismatch 20] [--duration 30] [--consistency-blocks 4]
    python benchmarks/bench_adequacy.py --quick     # 6 clean logs per robot, 4 per mismatch (≤ 2 min)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_identification as identification  # noqa: E402  (the sets and specs of the calibration benchmark)

from omnijax import synthetic  # noqa: E402
from omnijax.cpu import cpu_info  # noqa: E402
from omnijax.errors import FitError, InputError  # noqa: E402
from omnijax.identify import fit  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TARGET_FALSE_ALARMS = 0.05
TARGET_DETECTION = 0.95


def _slip(log, seed):
    """Wheel angles that run fast or slow by up to 0.3 %, each wheel on its own 20 s cycle."""
    j = log.joints
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, j.position.shape[1])
    factor = 1.0 + 0.003 * np.sin(2 * np.pi * j.time[:, None] / 20.0 + phase)
    steps = np.diff(j.position, axis=0) * factor[1:]
    position = np.concatenate([j.position[:1], j.position[:1] + np.cumsum(steps, axis=0)])
    return dataclasses.replace(log, joints=dataclasses.replace(j, position=position))


def _payload(log, seed):
    j = log.joints
    later = (j.time > 0.5 * (j.time[0] + j.time[-1]))[:, None]
    return dataclasses.replace(log, joints=dataclasses.replace(j, effort=np.where(later, 1.3 * j.effort, j.effort)))


def cases(duration: float) -> dict:
    """{case: (simulation spec, fit spec name, fit spec overrides, log transform or None, is a mismatch)}."""
    sets = identification.sets(duration)
    out = {f"clean_{name}": (sets[name][0], name, {}, None, False) for name in ("omni3", "omni4", "mecanum4")}
    omni3 = sets["omni3"][0]
    out["no_wheel_inertia"] = (omni3, "omni3", {"robot": {"wheel_inertia": 0.0},
                                                "parameters": {"wheel_inertia": {"free": False}}}, None, True)
    out["geometry_1cm"] = (omni3, "omni3", {"robot": {"wheel_distance": 0.21}}, None, True)
    mecanum = sets["mecanum4"][0]
    flipped = [0.7853981633974483, -0.7853981633974483, -0.7853981633974483, 0.7853981633974483]
    out["roller_signs"] = (mecanum, "mecanum4", {"robot": {"roller_angle": flipped}}, None, True)
    out["slip"] = (omni3, "omni3", {}, _slip, True)
    out["payload"] = (omni3, "omni3", {}, _payload, True)
    return out


def run_case(name, sim, spec_name, overrides, transform, n_logs, first_seed) -> dict:
    spec = identification.fit_spec(spec_name, overrides)
    seeds = list(range(first_seed, first_seed + n_logs))
    flagged, per_check, failed_fits, values = 0, {}, 0, {}
    t0 = time.perf_counter()
    for (log, _), seed in zip(synthetic.make_logs(sim, seeds), seeds):
        if transform is not None:
            log = transform(log, seed)
        try:
            result = fit(log, spec)
        except (FitError, InputError):
            failed_fits += 1
            flagged += 1
            continue
        failed = sorted({a["check"] for a in result.adequacy if not a["passed"]})
        if not result.converged:
            failed.append("not_converged")
        for check in failed:
            per_check[check] = per_check.get(check, 0) + 1
        for a in result.adequacy:
            if a["check"] in ("whiteness", "split_halves", "split_blocks", "fixed_pull", "free_run"):
                key = f"{a['check']}:{a['subject']}"
                values.setdefault(key, []).append(abs(float(a["value"])))
        flagged += bool(failed)
    worst = {k: float(np.max(v)) for k, v in values.items()}
    return {"logs": n_logs, "flagged": flagged, "rate": flagged / n_logs, "per_check": per_check,
            "failed_fits": failed_fits, "largest_statistic": worst, "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clean", type=int, default=None, help="clean logs per sample robot (3 robots; default 34)")
    parser.add_argument("--mismatch", type=int, default=None, help="logs per mismatch case (default 20)")
    parser.add_argument("--quick", action="store_true",
                        help="6 clean logs per robot, 4 per mismatch (a smoke run, ≤ 2 min; to *_quick.json)")
    parser.add_argument("--duration", type=float, default=30.0, help="s per simulated log")
    parser.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    parser.add_argument("--consistency-blocks", type=int, default=None,
                        help="the fit specs' [method] consistency_blocks (default: theirs, 2: the halves)")
    parser.add_argument("--out", default=None, help="the JSON results (default benchmarks/results/bench_adequacy.json)")
    args = parser.parse_args(argv)
    args.clean = args.clean or (6 if args.quick else 34)
    args.mismatch = args.mismatch or (4 if args.quick else 20)
    args.out = args.out or str(ROOT / "benchmarks" / "results" / f"bench_adequacy{'_quick' if args.quick else ''}.json")
    chosen = cases(args.duration)
    if args.cases:
        chosen = {k: v for k, v in chosen.items() if k in args.cases.split(",")}
    results = {
        "benchmark": "bench_adequacy",
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "python": platform.python_version(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                    "cpu_detected": cpu_info().as_dict()},
        "settings": {"clean_logs_per_robot": args.clean, "mismatch_logs": args.mismatch, "duration_s": args.duration,
                     "consistency_blocks": args.consistency_blocks,
                     "targets": {"false_alarms_at_most": TARGET_FALSE_ALARMS, "detection_at_least": TARGET_DETECTION}},
        "cases": {},
    }
    started = time.perf_counter()
    for index, (name, (sim, spec_name, overrides, transform, mismatch)) in enumerate(chosen.items()):
        n = args.mismatch if mismatch else args.clean
        if args.consistency_blocks is not None:
            overrides = copy.deepcopy(overrides)
            overrides.setdefault("method", {})["consistency_blocks"] = args.consistency_blocks
        out = run_case(name, copy.deepcopy(sim), spec_name, overrides, transform, n, 5000 + 1000 * index)
        out["mismatch"] = mismatch
        out["meets_target"] = (out["rate"] >= TARGET_DETECTION) if mismatch else (out["rate"] <= TARGET_FALSE_ALARMS)
        results["cases"][name] = out
        print(f"{name}: {out['flagged']}/{n} flagged ({out['rate']:.0%}) {out['per_check']} "
              f"in {out['seconds']:.0f} s", file=sys.stderr, flush=True)
    clean = [c for c in results["cases"].values() if not c["mismatch"]]
    if clean:
        results["clean_total"] = {"logs": sum(c["logs"] for c in clean), "flagged": sum(c["flagged"] for c in clean)}
    results["total_s"] = time.perf_counter() - started
    text = json.dumps(results, indent=2)
    print(text)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
