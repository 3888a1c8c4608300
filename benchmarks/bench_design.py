"""Benchmark: designed excitation against the shipped random-sines drive, fitted, on the sample robots.

For each sample robot (``data/design_<robot>.toml``: its simulation spec, its fit spec, 60 s,
the limits its shipped random-sines drive keeps):

1. **design**: ``omnijax.design.from_spec`` (the spec's criterion, or ``--criteria``), timed;
   its predicted standard errors (the information of the fit's residual streams).
2. **designed logs**: the reference simulated in closed loop (``omnijax.design.validate``) with
   ``--seeds`` noise seeds, each fitted with the fit spec; per parameter the median fitted
   standard error against the prediction (target: within 25 %), and each limit's largest ratio
   on the noise-free simulated run (target ≤ 1).
3. **baseline**: ``--seeds`` logs of the shipped drive (``data/<robot>.toml``, 60 s), each its
   own random sines and noise (drive seeds from 1000), fitted with the same spec.
4. **acceptance**: the worst relative standard error over {M, J, r_i, η, J_w} per log; the
   baseline's median over the design's median (target ≥ 3).

Prints a table (stderr) and the JSON (stdout); writes benchmarks/results/bench_design.json.

    python benchmarks/bench_design.py                       # 3 robots, 20 seeds each
    python benchmarks/bench_design.py --quick               # omni3, 4 seeds, 60 steps (smoke run)
    python benchmarks/bench_design.py --robots omni3 --criteria a,d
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

from omnijax import synthetic
from omnijax.cpu import cpu_info
from omnijax.design.validate import true_value

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "bench_design.json"
JUDGED = ("mass", "inertia", "wheel_radius", "rolling_friction", "wheel_inertia")
TARGET_PREDICTION = 0.25  # |median fitted s.e. / predicted − 1|
TARGET_IMPROVEMENT = 3.0  # baseline worst relative s.e. / design's (medians)
BASELINE_FIRST_SEED = 1000


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
            "load_average": [round(x, 2) for x in os.getloadavg()], "cpu_detected": cpu_info().as_dict()}


def _judged(name: str) -> bool:
    return name.split("[")[0] in JUDGED


def _worst_relative(errors: dict, nominal: dict) -> float:
    """The largest standard error / |nominal| over the judged parameters of one fit (inf if one is missing)."""
    values = [errors[n] / abs(nominal[n]) if errors[n] is not None else np.inf for n in errors if _judged(n)]
    return float(max(values))


def baseline(sim: dict, fit_spec, seeds, nominal: dict, limits) -> dict:
    """Fits of the shipped random-sines drive, one trajectory and noise per seed, and the limits
    its logs reach (the wheel speeds and the commanded torques as the design's run is judged)."""
    from omnijax.design.validate import commanded_torques
    from omnijax.identify import fit

    spec = copy.deepcopy(sim)
    spec.get("drive", {}).pop("seed", None)  # each log its own trajectory
    t0 = time.perf_counter()
    logs = synthetic.make_logs(spec, seeds)
    robot = synthetic.build_robot(spec)
    worst, fitted, errors_over, converged = [], {n: [] for n in nominal}, {n: [] for n in nominal}, []
    peaks = {"wheel_speed_rad_s": [], "commanded_torque_nm": [], "applied_torque_nm": [], "speed_m_s": [],
             "rate_rad_s": []}
    for log, truth in logs:
        result = fit(log, fit_spec)
        converged.append(bool(result.converged))
        errors = {p.name: p.standard_error for p in result.parameters if p.name in nominal}
        for p in result.parameters:
            if p.name in nominal and p.standard_error is not None:
                errors_over[p.name].append((p.value - true_value(truth, p.name)) / p.standard_error)
        for name in nominal:
            fitted[name].append(np.nan if errors.get(name) is None else errors[name])
        worst.append(_worst_relative(errors, nominal))
        effort = np.asarray(log.joints.effort, float)  # effort sources are wheel torques on the samples
        peaks["wheel_speed_rad_s"].append(truth["motion"]["max_wheel_speed_rad_s"])
        peaks["commanded_torque_nm"].append(float(np.abs(commanded_torques(robot, effort)).max()))
        peaks["applied_torque_nm"].append(float(np.abs(effort).max()))
        peaks["speed_m_s"].append(truth["motion"]["max_speed_m_s"])
        peaks["rate_rad_s"].append(truth["motion"]["max_rate_rad_s"])
    ratios = {"wheel_speed": max(peaks["wheel_speed_rad_s"]) / limits.max_wheel_speed,
              "wheel_torque": max(peaks["commanded_torque_nm"]) / limits.max_wheel_torque,
              "wheel_torque_applied": max(peaks["applied_torque_nm"]) / limits.max_wheel_torque}
    return {"seeds": list(seeds), "worst_relative": worst, "median_worst_relative": float(np.median(worst)),
            "median_fitted": {n: float(np.nanmedian(v)) for n, v in fitted.items()}, "converged": converged,
            "rms_error_over_fitted": {n: float(np.sqrt(np.mean(np.square(v)))) for n, v in errors_over.items() if v},
            "peaks": {k: float(np.max(v)) for k, v in peaks.items()}, "limit_ratios": ratios,
            "seconds": time.perf_counter() - t0}


def run_robot(name: str, criterion: str | None, seeds, iterations: int | None) -> dict:
    from omnijax.design import from_spec, load_spec
    from omnijax.design.validate import validate

    spec = load_spec(ROOT / "data" / f"design_{name}.toml")
    if criterion is not None:
        spec = dataclasses.replace(spec, criterion=criterion)
    problem = spec.problem
    names = problem.layout.scalar_names()
    nominal = {names[i]: float(problem.nominal[i]) for i in problem.free_indices}
    t0 = time.perf_counter()
    steps = []
    design = from_spec(spec, iterations=iterations,
                       progress=lambda i, n, loss, value: steps.append(time.perf_counter()))
    design_s = time.perf_counter() - t0
    step_s = float(np.median(np.diff(steps))) if len(steps) > 2 else None
    print(f"{name}/{spec.criterion}: designed in {design_s:.0f} s (first step {steps[0] - t0:.0f} s with compilation, "
          f"then {step_s:.3f} s a step); predicted worst relative s.e. "
          f"{max(v for k, v in design.relative_errors.items() if _judged(k)):.4f}", file=sys.stderr)
    validation = validate(spec.simulation, spec.fit, design.trajectory, design.standard_errors, spec.limits, seeds=seeds)
    worst = []
    for k in range(len(seeds)):
        errors = {n: (None if np.isnan(validation.fitted[n][k]) else float(validation.fitted[n][k])) for n in nominal}
        worst.append(_worst_relative(errors, nominal))
    ratio = validation.ratio()
    base = baseline(spec.simulation, spec.fit, list(range(BASELINE_FIRST_SEED, BASELINE_FIRST_SEED + len(seeds))),
                    nominal, spec.limits)
    improvement = base["median_worst_relative"] / float(np.median(worst))
    prediction_ok = all(abs(r - 1.0) <= TARGET_PREDICTION for r in ratio.values())
    limits_ok = all(v <= 1.0 for v in validation.limits.values())
    entry = {
        "criterion": spec.criterion, "parameters": list(spec.parameters), "iterations": len(design.history),
        "design_seconds": design_s, "first_step_seconds": steps[0] - t0, "step_seconds": step_s,
        "scaled": design.scaled, "design_limits": design.worst, "simulated_limits": validation.limits,
        "predicted": design.standard_errors, "predicted_relative": design.relative_errors,
        "predicted_noise_only": design.noise_standard_errors, "predicted_bias": design.bias,
        "mean_error": {n: float(np.nanmean(validation.errors[n])) for n in nominal},
        "fitted_over_noise_only": {n: float(np.nanmedian(validation.fitted[n]) / design.noise_standard_errors[n])
                                   for n in nominal},
        "fitted_median": {n: float(np.nanmedian(v)) for n, v in validation.fitted.items()},
        "fitted_over_predicted": ratio,
        "rms_error_over_predicted": {n: float(np.sqrt(np.nanmean(validation.errors[n] ** 2)) / design.standard_errors[n])
                                     for n in nominal},
        "rms_error_over_fitted": {n: float(np.sqrt(np.nanmean((validation.errors[n] / validation.fitted[n]) ** 2)))
                                  for n in nominal},
        "mean_error_over_predicted": {n: float(np.nanmean(validation.errors[n]) / design.standard_errors[n])
                                      for n in nominal},
        "internal_torque": validation.internal,
        "design_worst_relative": worst, "design_median_worst_relative": float(np.median(worst)),
        "design_converged": validation.converged.tolist(), "validation_seconds": validation.seconds,
        "baseline": base, "improvement": improvement,
        "acceptance": {"prediction_within_25_percent": prediction_ok, "improvement_at_least_3": improvement >= 3.0,
                       "limits_hold_on_simulated_run": limits_ok},
    }
    print(f"  {'parameter':18s} {'predicted':>10s} {'fitted':>10s} {'ratio':>6s} {'noise only':>10s} {'bias':>9s} "
          f"{'mean err':>9s} {'baseline':>10s}", file=sys.stderr)
    for n in nominal:
        print(f"  {n:18s} {design.standard_errors[n]:10.3g} {entry['fitted_median'][n]:10.3g} {ratio.get(n, np.nan):6.2f} "
              f"{design.noise_standard_errors[n]:10.3g} {design.bias[n]:+9.2g} {entry['mean_error'][n]:+9.2g} "
              f"{base['median_fitted'][n]:10.3g}", file=sys.stderr)
    print(f"  worst relative s.e. (median): design {entry['design_median_worst_relative']:.4f}, baseline "
          f"{base['median_worst_relative']:.4f}: {improvement:.2f}x; limits on the run "
          f"{max(validation.limits.values()):.3f} of the limit at most; acceptance {entry['acceptance']}", file=sys.stderr)
    return entry


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="omni3,omni4,mecanum4")
    parser.add_argument("--criteria", default=None, help="comma-separated criteria ('a', 'd'); default: each spec's")
    parser.add_argument("--seeds", type=int, default=20, help="noise seeds of the design, and baseline drives")
    parser.add_argument("--iterations", type=int, default=None, help="Adam steps (default: the spec's)")
    parser.add_argument("--quick", action="store_true", help="omni3, 4 seeds, 60 steps")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    robots = ["omni3"] if args.quick else args.robots.split(",")
    seeds = list(range(1, (4 if args.quick else args.seeds) + 1))
    iterations = 60 if args.quick else args.iterations
    criteria = args.criteria.split(",") if args.criteria else [None]
    started = time.perf_counter()
    results = {"benchmark": "bench_design", "machine": _machine(),
               "settings": {"robots": robots, "seeds": len(seeds), "criteria": criteria, "iterations": iterations,
                            "targets": {"prediction_within": TARGET_PREDICTION, "improvement_at_least": TARGET_IMPROVEMENT,
                                        "judged": JUDGED}},
               "robots": {}}
    for robot in robots:
        for criterion in criteria:
            entry = run_robot(robot, criterion, seeds, iterations)
            results["robots"][f"{robot}/{entry['criterion']}"] = entry
    results["total_seconds"] = time.perf_counter() - started
    results["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(results, indent=1, default=float)
    if args.out != "-" and not args.quick:
        Path(args.out).write_text(text + "\n")
    elif args.quick:
        Path(args.out).with_name("bench_design_quick.json").write_text(text + "\n")
    print(json.dumps({k: {"improvement": v["improvement"], **v["acceptance"]} for k, v in results["robots"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
