"""Calibration of identification: coverage, bias and efficiency over many simulated logs.

For each robot (a 3-wheel omni, a 4-wheel omni and a 4-wheel mecanum, both with null-space torques, the sample specs
of data/), ``omnijax.synthetic.make_logs`` simulates one trajectory (one drive seed) recorded
with independent noise many times (one noise seed per log: the logs share one rollout, so the
design is fixed and the spread of the estimates is the noise's alone). Each log is fitted with
the matching spec of fitting/, and for every free parameter the benchmark reports

- coverage: the fraction of logs whose 95 % interval (± 1.96 standard errors) holds the truth
  (target 90–99 %);
- bias: |mean error| / mean standard error (target < 1/3);
- calibration: the standard deviation of the estimates over the logs / the mean standard error
  (1 when the standard errors are true);
- efficiency: the mean standard error / the Cramér–Rao bound (target ≤ 1.2). The bound is
  computed from the same simulation's noise model at the true parameters and the noise-free
  signals of the same trajectory: white Gaussian pose noise (σ_xy, σ_φ) on the pose samples,
  whose path is the odometry of the (exact) wheel angles with one unknown start pose for the
  whole log, and white torque noise σ_T on every wheel torque sample, whose mean is the
  model's inverse dynamics plus unknown internal (null-space) torques, projected out. Noise on
  the wheel angles and speeds is left out of the bound (it is small next to these), which
  makes it slightly optimistic — a lower bound still.

Alternatives are measured on the same logs (``--alternatives``): the "savgol" dynamic residuals
and plain Gauss–Newton covariance. Results go to benchmarks/results/bench_identification.json.

    python benchmarks/bench_identification.py            # 100 logs per robot
    python benchmarks/bench_identification.py --quick    # 12 per robot, a smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from omnijax import synthetic
from omnijax.dynamics import wheel_torques_body
from omnijax.identify import fit, load_spec
from omnijax.identify import residuals as R
from omnijax.identify.fitting import Problem
from omnijax.robot import wrench_matrix

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ("omni3", "omni4", "mecanum4")
TARGET_COVERAGE = (0.90, 0.99)
TARGET_BIAS = 1.0 / 3.0
TARGET_EFFICIENCY = 1.2
REPORTED = ("mass", "inertia", "wheel_radius", "rolling_friction", "wheel_inertia", "time_offset")


def sim_spec(name: str, duration: float) -> dict:
    with open(ROOT / "data" / f"{name}.toml", "rb") as handle:
        spec = tomllib.load(handle)
    spec["duration_s"] = duration
    spec.setdefault("drive", {})["seed"] = int(spec.get("seed", 0))  # one rollout for all noise seeds
    spec.pop("log", None)
    return spec


def true_value(truth: dict, name: str) -> float:
    base = name.split("[")[0]
    if base == "time_offset":
        return truth["clock_offset_s"]
    value = truth["robot"][base]
    if isinstance(value, list):
        return value[int(name.split("[")[1].rstrip("]"))] if "[" in name else float(np.mean(value))
    return value


def cramer_rao(name: str, duration: float, spec) -> dict:
    """Cramér–Rao standard errors {parameter: σ} for the free parameters of ``spec`` (see the module doc)."""
    sim = sim_spec(name, duration)
    noise = dict(sim["noise"])
    clean_spec = dict(sim, noise={k: (0 if k == "encoder_counts_per_rev" else 1e-12) for k in noise})
    (log, truth), = synthetic.make_logs(clean_spec, [0])
    tr = truth["robot"]
    with jax.enable_x64(True):
        # Pose part: one block over the whole log (one unknown start pose), at the true parameters.
        whole = dataclasses.replace(spec, method=dataclasses.replace(spec.method, kinematic_window=2 * duration))
        problem = Problem(log, whole, truth["clock_offset_s"])
        theta = problem.theta0.copy()
        for i, pname in enumerate(problem.names):
            value = true_value(truth, pname)
            theta[i] = math.log(value) if problem.kinds[i] == "log" else value
        kin, _, jk, _ = problem.raw(theta)
        sigma = np.array([noise["pose_position_m"], noise["pose_position_m"], noise["pose_angle_rad"]])
        jk = (jk / sigma[:, None]).reshape(-1, len(theta))
        info = jk.T @ jk
        # Torque part: per sample, the wrench-space projection (internal torques are unknown).
        t = np.asarray(log.joints.time)
        speed = np.asarray(log.joints.velocity)
        accel = np.gradient(speed, t, axis=0)

        def torques(th):
            robot, _ = R.unpack(th, problem.layout, jax.tree.map(jnp.asarray, problem.data.arrays["geometry"]))
            k = jnp.swapaxes(wrench_matrix(robot), 0, 1) / (robot.wheel_radius * jnp.cos(robot.roller_angle))[:, None]
            kp = jnp.linalg.pinv(k)
            return wheel_torques_body(robot, jnp.asarray(speed) @ kp.T, jnp.asarray(accel) @ kp.T)

        jt = np.asarray(jax.jacfwd(torques)(jnp.asarray(theta)))  # (T, N, P)
        robot, _ = problem.robot(theta)
        a = np.asarray(wrench_matrix(robot))
        rho = np.asarray(robot.wheel_radius) * np.cos(np.asarray(robot.roller_angle))
        null = np.linalg.svd(a)[2][3:].T  # (N, N-3) ground forces that move nothing
        if null.size:
            basis = np.diag(rho) @ null
            q, _ = np.linalg.qr(basis)
            proj = np.eye(len(rho)) - q @ q.T
        else:
            proj = np.eye(len(rho))
        info += np.einsum("tnp,nm,tmq->pq", jt, proj, jt) / noise["effort_nm"] ** 2
    idx = np.nonzero(problem.free)[0]
    cov = np.linalg.inv(info[np.ix_(idx, idx)])
    deriv = np.array([np.exp(theta[i]) if problem.kinds[i] == "log" else 1.0 for i in idx])
    return {problem.names[i]: float(math.sqrt(cov[j, j]) * deriv[j]) for j, i in enumerate(idx)}


def run_config(name: str, n_logs: int, duration: float, overrides: dict, first_seed: int, crb=None):
    raw = tomllib.load(open(ROOT / "fitting" / f"{name}.toml", "rb"))
    raw["truth"] = None
    for table, values in overrides.items():
        raw.setdefault(table, {}).update(values)
    spec = load_spec(raw)
    t0 = time.perf_counter()
    logs = synthetic.make_logs(sim_spec(name, duration), range(first_seed, first_seed + n_logs))
    t_sim = time.perf_counter() - t0
    rows, times = {}, []
    for log, truth in logs:
        t1 = time.perf_counter()
        result = fit(log, spec)
        times.append(time.perf_counter() - t1)
        for p in result.parameters:
            if not p.free:
                continue
            rows.setdefault(p.name, []).append((p.value, p.standard_error, true_value(truth, p.name)))
    table = {}
    for pname, values in rows.items():
        arr = np.array([(v, np.nan if s is None else s, t) for v, s, t in values], float)
        err, se = arr[:, 0] - arr[:, 2], arr[:, 1]
        ok = np.isfinite(se)
        entry = {
            "logs": int(len(arr)), "identified": int(ok.sum()),
            "truth": float(arr[0, 2]),
            "coverage_95": float(np.mean(np.abs(err[ok]) < 1.96 * se[ok])) if ok.any() else None,
            "mean_error": float(np.mean(err)),
            "bias_over_se": float(abs(np.mean(err)) / np.mean(se[ok])) if ok.any() else None,
            "sd_estimate": float(np.std(err, ddof=1)),
            "mean_se": float(np.mean(se[ok])) if ok.any() else None,
            "sd_over_se": float(np.std(err, ddof=1) / np.mean(se[ok])) if ok.any() else None,
            "max_relative_error": float(np.max(np.abs(err / arr[:, 2]))) if arr[0, 2] else None,
        }
        if crb is not None and pname in crb:
            entry["cramer_rao_se"] = crb[pname]
            entry["se_over_crb"] = float(np.mean(se[ok]) / crb[pname]) if ok.any() else None
        table[pname] = entry
    return table, {"simulate_s": t_sim, "fit_s_mean": float(np.mean(times)), "fit_s_first": float(times[0])}


def verdict(entry: dict, name: str) -> list[str]:
    base = name.split("[")[0]
    problems = []
    if base in ("mass", "inertia", "wheel_radius", "rolling_friction"):
        cov = entry["coverage_95"]
        if cov is None or not TARGET_COVERAGE[0] <= cov <= TARGET_COVERAGE[1]:
            problems.append(f"coverage {cov}")
        if entry["bias_over_se"] is None or entry["bias_over_se"] >= TARGET_BIAS:
            problems.append(f"bias {entry['bias_over_se']:.2f} SE")
        if entry.get("se_over_crb") is not None and entry["se_over_crb"] > TARGET_EFFICIENCY:
            problems.append(f"SE {entry['se_over_crb']:.2f}x CRB")
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12 logs per robot (smoke run)")
    parser.add_argument("--logs", type=int, default=None, help="logs per robot (default 100)")
    parser.add_argument("--duration", type=float, default=30.0, help="s per simulated log")
    parser.add_argument("--alternatives", action="store_true", help="also the savgol residuals and Gauss–Newton covariance")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_identification.json"))
    args = parser.parse_args(argv)
    n_logs = args.logs or (12 if args.quick else 100)
    started = time.perf_counter()
    results = {
        "benchmark": "bench_identification",
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__,
                    "devices": [str(d) for d in jax.devices()]},
        "settings": {"logs_per_robot": n_logs, "duration_s": args.duration, "robots": list(ROBOTS),
                     "targets": {"coverage_95": TARGET_COVERAGE, "bias_over_se_below": TARGET_BIAS,
                                 "se_over_crb_at_most": TARGET_EFFICIENCY}},
        "configs": {},
    }
    failures = []
    variants = [("default", {})]
    if args.alternatives:
        variants += [("savgol", {"method": {"dynamic": "savgol"}}),
                     ("gauss_newton_covariance", {"method": {"covariance": "gauss_newton"}})]
    for robot in ROBOTS:
        spec = load_spec(dict(tomllib.load(open(ROOT / "fitting" / f"{robot}.toml", "rb")), truth=None))
        t0 = time.perf_counter()
        crb = cramer_rao(robot, args.duration, spec)
        print(f"{robot}: Cramér–Rao bound in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for label, overrides in variants:
            t0 = time.perf_counter()
            table, timing = run_config(robot, n_logs, args.duration, overrides, 1000, crb)
            key = f"{robot}/{label}"
            results["configs"][key] = {"parameters": table, "timing": timing}
            print(f"{key}: {n_logs} logs in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            print(f"  {'parameter':18s} {'cover95':>7s} {'bias/SE':>7s} {'sd/SE':>6s} {'SE/CRB':>6s} {'max rel err':>11s}", file=sys.stderr)
            for pname, e in table.items():
                bad = verdict(e, pname) if label == "default" else []
                if bad:
                    failures.append(f"{key} {pname}: " + ", ".join(bad))
                print(f"  {pname:18s} {e['coverage_95'] if e['coverage_95'] is not None else float('nan'):7.2f} "
                      f"{e['bias_over_se'] or float('nan'):7.2f} {e['sd_over_se'] or float('nan'):6.2f} "
                      f"{e.get('se_over_crb') or float('nan'):6.2f} {e['max_relative_error'] or float('nan'):11.2e}"
                      f"{'  <- ' + ', '.join(bad) if bad else ''}", file=sys.stderr)
    results["failures"] = failures
    results["total_s"] = time.perf_counter() - started
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(json.dumps({"failures": failures, "total_s": results["total_s"], "out": args.out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
