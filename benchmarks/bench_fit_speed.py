"""Benchmark: `omnijax fit` end to end on a 10-minute, 100 Hz log (target < 10 s), with a breakdown.

In one run, on one generated log (a 3-wheel omni robot like the sample ``data/omni3.mcap``,
simulated by :mod:`omnijax.synthetic` and written with :func:`omnijax.logs.write_log`):

1. **end to end**: ``omnijax fit LOG --spec SPEC --out DIR --quiet`` as a subprocess (the
   console script; a fresh interpreter each time, so import, MCAP decoding, JIT compilation,
   fit, covariance, validation, report and plots all count), wall clock, ``--repeats`` times;
2. **breakdown**: the same steps in a fresh interpreter, each timed: import, read, fit (with
   the fit's own stage timings: compile, solve, covariance, ...), a second fit on the same log
   (warm: no compilation), report, plots;
3. **baseline**: ``scipy.optimize.least_squares`` on the same residuals written in numpy
   (``omnijax.identify``'s numpy formulation, from the same starting point), timed in the same
   run, so the solver's share can be compared with a conventional numpy/scipy fit.

Prints a table and JSON; writes benchmarks/results/bench_fit_speed.json. The generated log is
kept in ``--work`` (default: a folder in the system temp dir) and reused when it is there.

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
    """Write (once) a simulated log of ``minutes`` at ``rate`` Hz and a spec for it; (log, spec)."""
    from omnijax import synthetic
    from omnijax.logs import write_log

    tag = f"omni3_{minutes:g}min_{rate:g}hz_seed{SEED}"
    log_path, spec_path, truth_path = work / f"{tag}.mcap", work / f"{tag}.toml", work / f"{tag}.truth.json"
    if log_path.is_file() and spec_path.is_file() and truth_path.is_file():
        return log_path, spec_path
    work.mkdir(parents=True, exist_ok=True)
    # The sample's own simulation spec (kept in its truth.json), longer and at ``rate``.
    spec = dict(json.loads(SAMPLE_TRUTH.read_text())["spec"])
    spec["duration_s"] = 60.0 * minutes
    spec["rates"] = {"joint_hz": rate, "pose_hz": rate}
    spec.pop("seed", None)
    log, truth = synthetic.make_log(spec, SEED)
    write_log(log_path, log)
    truth_path.write_text(json.dumps(truth, indent=1) + "\n")
    # The sample's fit spec, pointed at this log's truth (same robot, so the same parameters).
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
    """Wall time of ``omnijax fit`` as a subprocess, ``repeats`` times, and its report's timings."""
    runs = []
    cmd = omnijax_command() + ["fit", str(log), "--spec", str(spec), "--out", str(out), "--quiet"]
    for _ in range(repeats):
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t
        report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
        runs.append({"wall_s": wall, "exit_status": proc.returncode, "timings": report.get("timings", {}),
                     "stderr_tail": proc.stderr[-600:]})
        if proc.returncode not in (0, 1):
            break
    walls = [r["wall_s"] for r in runs]
    return {"command": " ".join(cmd), "runs": runs, "best_s": min(walls), "median_s": sorted(walls)[len(walls) // 2],
            "report": str(out / "report.json")}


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

def scipy_baseline(log_path: Path, spec_path: Path) -> dict:
    """least_squares on the numpy residuals of ``omnijax.identify`` (same data, same start)."""
    from scipy.optimize import least_squares

    from omnijax.identify import load_spec, numpy_problem
    from omnijax.logs import read_log

    spec = load_spec(spec_path)
    log = read_log(log_path, spec.mapping)
    t = time.perf_counter()
    problem = numpy_problem(log, spec)
    prep = time.perf_counter() - t
    t = time.perf_counter()
    sol = least_squares(problem.residuals, problem.x0, method="trf", x_scale="jac")
    solve = time.perf_counter() - t
    estimates = problem.estimates(sol.x)
    return {"prepare_s": prep, "solve_s": solve, "total_s": prep + solve, "nfev": int(sol.nfev),
            "njev": int(sol.njev or 0), "status": int(sol.status), "residual_count": int(sol.fun.size),
            "parameter_count": int(sol.x.size), "cost": float(sol.cost), "estimates": estimates}


# ---------------------------------------------------------------------------------------------

def machine() -> dict:
    import jax

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_devices": [str(d) for d in jax.devices()]}


def table(result: dict) -> str:
    e2e = result["end_to_end"]
    b = result.get("breakdown", {}).get("timings", {})
    stages = b.get("fit_stages_s", {})
    rows = [("`omnijax fit` end to end, best of %d" % len(e2e["runs"]), e2e["best_s"]),
            ("  median", e2e["median_s"]),
            ("breakdown: import jax", b.get("import_jax_s")),
            ("breakdown: import omnijax.identify, logs", b.get("import_omnijax_s")),
            ("breakdown: read spec + MCAP", b.get("read_s")),
            ("breakdown: fit (first call, compiles)", b.get("fit_s"))]
    rows += [(f"  fit stage: {k}", v) for k, v in stages.items()]
    rows += [("breakdown: fit again (warm, no compile)", b.get("fit_warm_s")),
             ("breakdown: plots", b.get("plots_s")),
             ("breakdown: report", b.get("report_s"))]
    sp = result.get("scipy")
    if isinstance(sp, dict) and "solve_s" in sp:
        rows += [("scipy least_squares (numpy residuals): prepare", sp["prepare_s"]),
                 (f"scipy least_squares: solve ({sp['nfev']} evaluations)", sp["solve_s"])]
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
    parser.add_argument("--breakdown", nargs=3, metavar=("LOG", "SPEC", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.breakdown:
        print(json.dumps(breakdown(*args.breakdown)))
        return 0

    t = time.perf_counter()
    log, spec = make_bench_log(args.work, args.minutes, args.rate)
    generate_s = time.perf_counter() - t
    print(f"log: {log} ({log.stat().st_size / 1e6:.1f} MB; {generate_s:.1f} s to make or find)", file=sys.stderr)

    result: dict = {"benchmark": "bench_fit_speed", "target_s": TARGET_S, "machine": machine(),
                    "log": {"path": str(log), "minutes": args.minutes, "rate_hz": args.rate,
                            "bytes": log.stat().st_size, "seed": SEED}, "spec": str(spec)}
    print("end to end ...", file=sys.stderr)
    result["end_to_end"] = end_to_end(log, spec, args.work / "out-e2e", args.repeats)
    print("breakdown ...", file=sys.stderr)
    proc = subprocess.run([sys.executable, __file__, "--breakdown", str(log), str(spec), str(args.work / "out-bd")],
                          capture_output=True, text=True)
    if proc.returncode == 0:
        result["breakdown"] = json.loads(proc.stdout.strip().splitlines()[-1])
    else:
        result["breakdown"] = {"error": proc.stderr[-2000:]}
    if not args.no_scipy:
        print("scipy baseline ...", file=sys.stderr)
        try:
            result["scipy"] = scipy_baseline(log, spec)
        except ImportError as error:  # the numpy formulation is not there (yet)
            result["scipy"] = {"error": f"{type(error).__name__}: {error}"}
    best = result["end_to_end"]["best_s"]
    result["target_met"] = best < TARGET_S
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(table(result))
    print(f"\nend to end best {best:.2f} s vs target {TARGET_S:.0f} s: {'met' if result['target_met'] else 'MISSED'}")
    print(f"results: {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
