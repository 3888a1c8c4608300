"""Benchmark: `omnijax fit` end to end on a 10-minute, 100 Hz log (target < 10 s), with a breakdown.

In one run, on one generated log (a 3-wheel omni robot like the sample ``data/omni3.mcap``,
simulated by :mod:`omnijax.synthetic` and written with :func:`omnijax.logs.write_log`):

1. **end to end**: ``omnijax fit LOG --spec SPEC --out DIR --quiet`` as a subprocess (the
   console script; a fresh interpreter each time, so import, MCAP decoding, JIT compilation,
   fit, covariance, validation, report and plots all count), wall clock and CPU time: first
   with an empty persistent compilation cache (a machine's first run: everything compiles),
   then ``--repeats`` - 1 times with the cache that run filled (every later run);
2. **breakdown**: the same steps in a fresh interpreter, each timed: import, read, fit (with
   the fit's own stage timings: compile, solve, covariance, ...), a second fit on the same log
   (warm: no compilation), report, plots;
3. **baseline**: ``scipy.optimize.least_squares`` on the same residuals written in numpy
   (``omnijax.identify``'s numpy formulation, from the same starting point), timed in the same
   run, so the solver's share can be compared with a conventional numpy/scipy fit.

Prints a table (stderr) and the JSON results (stdout), and writes the JSON to
benchmarks/results/bench_fit_speed.json. The generated log is kept in ``--work`` (default: a
folder in the system temp dir) and reused when it is there.

    /tmp/venv/bin/python benchmarks/bench_fit_speed.py [--minutes 10] [--rate 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "bench_fit_speed.json"
TARGET_S = 10.0  # issue 4: a 10-minute 100 Hz log, end to end, on this machine
SAMPLE_SPEC = ROOT / "fitting" / "omni3.toml"
SAMPLE_TRUTH = ROOT / "data" / "omni3.truth.json"
SEED = 20240611


# ---------------------------------------------------------------------------------------------
# The log
# ---------------------------------------------------------------------------------------------

def make_bench_log(work: Path, minutes: float, rate: float) -> tuple[Path, Path]:
    """The simulated log of ``minutes`` at ``rate`` Hz (made once, then reused) and a fresh spec for it; (log, spec)."""
    tag = f"omni3_{minutes:g}min_{rate:g}hz_seed{SEED}"
    log_path, spec_path, truth_path = work / f"{tag}.mcap", work / f"{tag}.toml", work / f"{tag}.truth.json"
    work.mkdir(parents=True, exist_ok=True)
    if not (log_path.is_file() and truth_path.is_file()):
        from omnijax import synthetic
        from omnijax.logs import write_log

        # The sample's own simulation spec (kept in its truth.json), longer and at ``rate``.
        spec = dict(json.loads(SAMPLE_TRUTH.read_text())["spec"])
        spec["duration_s"] = 60.0 * minutes
        spec["rates"] = {"joint_hz": rate, "pose_hz": rate}
        spec.pop("seed", None)
        log, truth = synthetic.make_log(spec, SEED)
        write_log(log_path, log)
        truth_path.write_text(json.dumps(truth, indent=1) + "\n")
    # The sample's fit spec as it is now (rewritten every run, so the benchmark follows it),
    # pointed at this log's truth (same robot, so the same parameters).
    text = SAMPLE_SPEC.read_text()
    lines = [f'truth = "{truth_path.name}"' if line.strip().startswith("truth") else line for line in text.splitlines()]
    if not any(line.startswith("truth") for line in lines):
        lines.insert(0, f'truth = "{truth_path.name}"')
    spec_path.write_text("\n".join(lines) + "\n")
    return log_path, spec_path


# ---------------------------------------------------------------------------------------------
# 1. End to end
# ---------------------------------------------------------------------------------------------

def omnijax_command() -> list[str]:
    """The console script beside this interpreter, else ``python -m omnijax.cli``."""
    script = Path(sys.executable).with_name("omnijax")
    if script.is_file():
        return [str(script)]
    found = shutil.which("omnijax")
    return [found] if found else [sys.executable, "-m", "omnijax.cli"]


def end_to_end(log: Path, spec: Path, out: Path, repeats: int) -> dict:
    """Wall and CPU time of ``omnijax fit`` as a subprocess: once with an empty compilation cache
    (a machine's first run), then ``repeats`` - 1 times with the cache that run filled."""
    cache = out.parent / (out.name + "-compile-cache")
    shutil.rmtree(cache, ignore_errors=True)
    env = dict(os.environ, OMNIJAX_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = omnijax_command() + ["fit", str(log), "--spec", str(spec), "--out", str(out), "--quiet"]
    runs = []
    for k in range(max(repeats, 2)):
        before = os.times()
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
        after = os.times()
        report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
        runs.append({"cache": "cold" if k == 0 else "warm", "wall_s": wall,
                     "cpu_s": (after.children_user - before.children_user) + (after.children_system - before.children_system),
                     "exit_status": proc.returncode, "timings": report.get("timings", {}),
                     "load_average_1min": os.getloadavg()[0], "stderr_tail": proc.stderr[-600:]})
        if proc.returncode not in (0, 1):
            break
    cold = [r["wall_s"] for r in runs if r["cache"] == "cold"]
    warm = sorted(r["wall_s"] for r in runs if r["cache"] == "warm")
    return {"command": " ".join(cmd), "runs": runs, "cold_s": cold[0] if cold else None,
            "warm_best_s": warm[0] if warm else None, "warm_median_s": warm[len(warm) // 2] if warm else None,
            "best_s": min(cold + warm), "report": str(out / "report.json")}


# ---------------------------------------------------------------------------------------------
# 2. Breakdown (run in a fresh interpreter: `--breakdown LOG SPEC OUT`)
# ---------------------------------------------------------------------------------------------

def breakdown(log_path: str, spec_path: str, out: str) -> dict:
    """Each step of ``omnijax fit`` timed in this (fresh) interpreter."""
    timings: dict = {}
    t = time.perf_counter()
    import jax  # noqa: F401  (timed apart: the largest share of the import)

    timings["import_jax_s"] = time.perf_counter() - t
    t = time.perf_counter()
    from omnijax.identify import fit, load_spec
    from omnijax.identify import report as reporting
    from omnijax.identify.plots import write_plots
    from omnijax.logs import read_log

    timings["import_omnijax_s"] = time.perf_counter() - t
    t = time.perf_counter()
    spec = load_spec(spec_path)
    log = read_log(log_path, spec.mapping)
    timings["read_s"] = time.perf_counter() - t
    t = time.perf_counter()
    result = fit(log, spec)
    timings["fit_s"] = time.perf_counter() - t
    timings["fit_stages_s"] = dict(result.timings)
    t = time.perf_counter()
    again = fit(log, spec)
    timings["fit_warm_s"] = time.perf_counter() - t
    timings["fit_warm_stages_s"] = dict(again.timings)
    t = time.perf_counter()
    written = write_plots(result, out)
    timings["plots_s"] = time.perf_counter() - t
    t = time.perf_counter()
    truth = reporting.load_truth(spec.truth) if spec.truth else None
    body = reporting.build_report(result, spec=spec, log_path=log_path, truth=truth, plots=[p.name for p in written])
    reporting.write_report(body, Path(out) / "report.json")
    text = reporting.format_summary(result, truth)
    timings["report_s"] = time.perf_counter() - t
    samples = int(log.joints.time.size) if log.joints is not None else 0
    return {"timings": timings, "converged": bool(result.converged), "iterations": int(result.iterations),
            "joint_samples": samples, "pose_samples": int(log.pose.time.size) if log.pose is not None else 0,
            "estimates": {p.name: p.value for p in result.parameters if p.free},
            "table": text}


# ---------------------------------------------------------------------------------------------
# 3. scipy.optimize.least_squares on the numpy residuals
# ---------------------------------------------------------------------------------------------
# The residuals of omnijax.identify.residuals.residuals (its module docstring documents the
# formulation: kinematic odometry blocks with the block start eliminated, impulse-form wrench
# balance on host-precomputed moments), written again here in numpy from that description, on
# the same host-prepared arrays (Problem.data.arrays) and with the same whitening
# (Problem.whitened). The benchmark checks the mirror against omnijax's jitted residuals.

def _np_se2_exp(inc):
    dx, dy, dphi = inc[..., 0], inc[..., 1], inc[..., 2]
    small = np.abs(dphi) < 1e-4
    safe = np.where(small, 1.0, dphi)
    sinc = np.where(small, 1.0 - dphi**2 / 6.0, np.sin(safe) / safe)
    cosc = np.where(small, dphi / 2.0 - dphi**3 / 24.0, (1.0 - np.cos(safe)) / safe)
    return np.stack([sinc * dx - cosc * dy, cosc * dx + sinc * dy, dphi], axis=-1)


def _np_integrate(increments):
    """Poses (B, m, 3) from the origin and body increments (B, m-1, 3), exact arcs."""
    dphi = increments[..., 2]
    heading = np.concatenate([np.zeros_like(dphi[..., :1]), np.cumsum(dphi, axis=-1)], axis=-1)
    step = _np_se2_exp(increments)
    c, s_ = np.cos(heading[..., :-1]), np.sin(heading[..., :-1])
    wx, wy = c * step[..., 0] - s_ * step[..., 1], s_ * step[..., 0] + c * step[..., 1]
    zeros = np.zeros_like(wx[..., :1])
    x = np.concatenate([zeros, np.cumsum(wx, axis=-1)], axis=-1)
    y = np.concatenate([zeros, np.cumsum(wy, axis=-1)], axis=-1)
    return np.stack([x, y, heading], axis=-1)


class NumpyResiduals:
    """omnijax's identification residuals in numpy, precomputing what does not depend on θ."""

    def __init__(self, problem):
        a = problem.data.arrays
        self.a = a
        self.layout = problem.layout
        self.problem = problem
        t, x = a["wheel_time"], a["wheel_angle"]
        self.slopes = np.gradient(x, t, axis=0)  # the cubic Hermite tangents (3-point)
        self.n = problem.layout.n_wheels

    def _physical(self, theta):
        out = {}
        for (name, size, kind), sl in zip(self.layout.entries, self.layout.slices().values()):
            v = theta[sl]
            out[name] = np.exp(v) if kind == "log" else v
        return out

    def raw(self, theta):
        a, n = self.a, self.n
        p = self._physical(theta)
        geo = a["geometry"]
        radius = np.broadcast_to(p["wheel_radius"], (n,))
        beta = geo["wheel_angle"] + geo["roller_angle"]
        rho = radius * np.cos(geo["roller_angle"])
        pos = geo["wheel_position"]
        lever = pos[:, 0] * np.cos(beta) + pos[:, 1] * np.sin(beta)
        amat = np.stack([-np.sin(beta), np.cos(beta), lever])
        k = amat.T / rho[:, None]
        k_pinv = np.linalg.solve(k.T @ k, k.T)
        offset = float(p["time_offset"][0])
        # kinematic
        kin_t = a["kin_time"]
        nb, m = kin_t.shape
        ts, xs = a["wheel_time"], a["wheel_angle"]
        tq = kin_t.reshape(-1) + offset
        i = np.clip(np.searchsorted(ts, tq, side="right") - 1, 0, len(ts) - 2)
        h = ts[i + 1] - ts[i]
        s = np.clip((tq - ts[i]) / h, 0.0, 1.0)[:, None]
        s2, s3 = s * s, s * s * s
        ang = ((2 * s3 - 3 * s2 + 1) * xs[i] + (s3 - 2 * s2 + s) * h[:, None] * self.slopes[i]
               + (-2 * s3 + 3 * s2) * xs[i + 1] + (s3 - s2) * h[:, None] * self.slopes[i + 1])
        ang = ang.reshape(nb, m, n)
        path = _np_integrate(np.diff(ang, axis=1) @ k_pinv.T)
        w = a["kin_mask"]
        count = np.maximum(w.sum(axis=1), 1.0)
        q = a["kin_pose"]
        phi0 = np.sum(w * (q[..., 2] - path[..., 2]), axis=1) / count
        c, sn = np.cos(phi0)[:, None], np.sin(phi0)[:, None]
        ex = q[..., 0] - (c * path[..., 0] - sn * path[..., 1])
        ey = q[..., 1] - (sn * path[..., 0] + c * path[..., 1])
        cx, cy = np.sum(w * ex, axis=1) / count, np.sum(w * ey, axis=1) / count
        kin = np.stack([ex - cx[:, None], ey - cy[:, None], q[..., 2] - path[..., 2] - phi0[:, None]], axis=-1)
        kin = kin * w[..., None]
        # dynamic (impulse form on the precomputed moments)
        mass, inertia = float(p["mass"][0]), float(p["inertia"][0])
        rolling = mass * 9.80665 * np.broadcast_to(p["rolling_friction"], (n,)) / n
        ground = (a["dyn_torque"] - rolling * a["dyn_friction"]
                  - np.broadcast_to(p["viscous_friction"], (n,)) * a["dyn_speed"]
                  + np.broadcast_to(p["wheel_inertia"], (n,)) * a["dyn_dspeed"]) / rho
        wrench = ground @ amat.T
        dtwist = a["dyn_dspeed"] @ k_pinv.T
        second = np.einsum("in,wnm,jm->wij", k_pinv, a["dyn_second"], k_pinv)
        coriolis = np.stack([-second[:, 2, 1], second[:, 2, 0], np.zeros(len(second))], axis=-1)
        body = np.array([mass, mass, inertia]) * (-dtwist + coriolis)
        dyn = (wrench - body) * a["dyn_mask"][:, None]
        return kin, dyn

    def whitened(self, x):
        """Whitened residuals (M,) at the free internal parameters x (F,), as Problem.residuals_numpy."""
        pb = self.problem
        theta = pb.fixed_theta.copy()
        theta[pb.free] = x
        kin, dyn = self.raw(theta)
        s = np.array([pb.sigma_xy, pb.sigma_xy, pb.sigma_phi])
        kin_w = kin / s * (pb.row_kin * pb.use["kin"])[:, None, None]
        inv = np.linalg.inv(np.linalg.cholesky(pb.dyn_cov))
        dyn_w = dyn @ inv.T * (pb.row_dyn * pb.use["dyn"])[:, None]
        return np.concatenate([kin_w.reshape(-1), dyn_w.reshape(-1)])


def scipy_baseline(log_path: Path, spec_path: Path, report_path: Path) -> dict:
    """least_squares on numpy residuals (and on omnijax's jitted ones), same data, start and weights.

    Start: omnijax's initial θ (the spec's robot, the clock offset from its cross-correlation).
    Weights: the noise omnijax estimated at its optimum (from report.json's estimates), so both
    solvers minimise the same objective as omnijax's final joint stage.
    """
    import jax
    from scipy.optimize import least_squares

    from omnijax.identify import load_spec, transforms
    from omnijax.identify.fitting import Problem, _offset_guess
    from omnijax.logs import read_log

    out: dict = {}
    with jax.enable_x64(True):
        spec = load_spec(spec_path)
        log = read_log(log_path, spec.mapping)
        t = time.perf_counter()
        ts = spec.parameters["time_offset"]
        guess = _offset_guess(log, spec.robot, spec.method.offset_search) if ts.free else ts.initial
        problem = Problem(log, spec, guess)
        out["prepare_s"] = time.perf_counter() - t
        fitted = {p["name"]: p["value"] for p in json.loads(report_path.read_text())["parameters"]}
        theta_fit = problem.theta0.copy()
        for i, name in enumerate(problem.names):
            if fitted.get(name) is not None:
                theta_fit[i] = float(transforms.to_internal(problem.kinds[i], fitted[name]))
        problem.use = {"kin": problem.has_pose, "dyn": problem.has_torque}
        problem.estimate_noise(theta_fit)
        mirror = NumpyResiduals(problem)
        x0 = problem.x0()
        reference = problem.residuals_numpy(x0)
        t = time.perf_counter()
        mine = mirror.whitened(x0)
        out["numpy_residual_eval_s"] = time.perf_counter() - t
        out["mirror_max_abs_difference"] = float(np.max(np.abs(mine - reference)))
        out["mirror_max_abs_residual"] = float(np.max(np.abs(reference)))
        out["residual_count"], out["parameter_count"] = int(mine.size), int(x0.size)
        names = [n for n, f in zip(problem.names, problem.free) if f]

        def physical(x):
            return {n: float(transforms.to_physical(k, v)) for n, k, v in zip(names, problem.kinds[problem.free], x)}

        runs = {}
        t = time.perf_counter()
        sol = least_squares(mirror.whitened, x0, jac="2-point", method="trf", x_scale="jac")
        runs["numpy residuals, 2-point Jacobian"] = dict(
            solve_s=time.perf_counter() - t, nfev=int(sol.nfev), njev=int(sol.njev or 0), status=int(sol.status),
            cost=float(sol.cost), estimates=physical(sol.x))
        t = time.perf_counter()
        sol = least_squares(problem.residuals_numpy, x0, jac=problem.jacobian_numpy, method="trf", x_scale="jac")
        runs["omnijax jitted residuals + jacfwd Jacobian"] = dict(
            solve_s=time.perf_counter() - t, nfev=int(sol.nfev), njev=int(sol.njev or 0), status=int(sol.status),
            cost=float(sol.cost), estimates=physical(sol.x))
        out["runs"] = runs
        out["omnijax_estimates"] = {n: fitted.get(n) for n in names}
        out["omnijax_cost_at_its_estimate"] = 0.5 * float(np.sum(mirror.whitened(theta_fit[problem.free]) ** 2))
    return out


# ---------------------------------------------------------------------------------------------

def machine() -> dict:
    import jax

    return {"load_average_1_5_15": list(os.getloadavg()),"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_devices": [str(d) for d in jax.devices()]}


def table(result: dict) -> str:
    e2e = result["end_to_end"]
    b = result.get("breakdown", {}).get("timings", {})
    stages = b.get("fit_stages_s", {})
    rows = [("`omnijax fit` end to end, empty compilation cache (first run)", e2e["cold_s"]),
            (f"`omnijax fit` end to end, warm cache, best of {len(e2e['runs']) - 1}", e2e["warm_best_s"]),
            ("  warm cache, median", e2e["warm_median_s"]),
            ("breakdown: import jax", b.get("import_jax_s")),
            ("breakdown: import omnijax.identify, logs", b.get("import_omnijax_s")),
            ("breakdown: read spec + MCAP", b.get("read_s")),
            ("breakdown: fit (first call, compiles)", b.get("fit_s"))]
    rows += [(f"  fit stage: {k}", v) for k, v in stages.items()]
    rows += [("breakdown: fit again (warm, no compile)", b.get("fit_warm_s")),
             ("breakdown: plots", b.get("plots_s")),
             ("breakdown: report", b.get("report_s"))]
    sp = result.get("scipy")
    if isinstance(sp, dict) and "runs" in sp:
        rows.append(("scipy: Problem preparation (host, numpy)", sp["prepare_s"]))
        for name, run in sp["runs"].items():
            rows.append((f"scipy least_squares, {name} ({run['nfev']} evaluations)", run["solve_s"]))
    lines = ["| step | seconds |", "|---|---:|"]
    lines += [f"| {name} | {'' if v is None else f'{v:.2f}'} |" for name, v in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=100.0, help="Hz of the joint and pose streams")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "omnijax-bench-fit-speed")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--log", type=Path, help="fit this log instead of generating one (with --spec)")
    parser.add_argument("--spec", type=Path, help="the fit spec for --log")
    parser.add_argument("--breakdown", nargs=3, metavar=("LOG", "SPEC", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.breakdown:
        print(json.dumps(breakdown(*args.breakdown)))
        return 0

    t = time.perf_counter()
    if args.log is not None:
        if args.spec is None:
            parser.error("--log needs --spec")
        log, spec = args.log, args.spec
    else:
        log, spec = make_bench_log(args.work, args.minutes, args.rate)
    generate_s = time.perf_counter() - t
    print(f"log: {log} ({log.stat().st_size / 1e6:.1f} MB; {generate_s:.1f} s to make or find)", file=sys.stderr)

    result: dict = {"benchmark": "bench_fit_speed", "target_s": TARGET_S, "machine": machine(),
                    "log": {"path": str(log), "minutes": args.minutes, "rate_hz": args.rate,
                            "bytes": log.stat().st_size, "seed": SEED}, "spec": str(spec)}
    print("end to end ...", file=sys.stderr)
    result["end_to_end"] = end_to_end(log, spec, args.work / "out-e2e", args.repeats)
    print("breakdown ...", file=sys.stderr)
    clean = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}  # cold: no cache
    proc = subprocess.run([sys.executable, __file__, "--breakdown", str(log), str(spec), str(args.work / "out-bd")],
                          capture_output=True, text=True, env=clean)
    if proc.returncode == 0:
        result["breakdown"] = json.loads(proc.stdout.strip().splitlines()[-1])
    else:
        result["breakdown"] = {"error": proc.stderr[-2000:]}
    if not args.no_scipy:
        print("scipy baseline ...", file=sys.stderr)
        try:
            result["scipy"] = scipy_baseline(log, spec, args.work / "out-e2e" / "report.json")
        except ImportError as error:  # the numpy formulation is not there (yet)
            result["scipy"] = {"error": f"{type(error).__name__}: {error}"}
    e2e = result["end_to_end"]
    result["target_met"] = {"cold_cache": (e2e["cold_s"] or 1e9) < TARGET_S,
                            "warm_cache": (e2e["warm_best_s"] or 1e9) < TARGET_S}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2, default=str) + "\n")
    # The table for people on stderr, the JSON for machines on stdout.
    print(table(result), file=sys.stderr)
    for k, met in result["target_met"].items():
        print(f"end to end ({k.replace('_', ' ')}) vs target {TARGET_S:.0f} s: {'met' if met else 'MISSED'}",
              file=sys.stderr)
    print(f"results: {RESULTS}", file=sys.stderr)
    print(json.dumps(result, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
