"""Benchmark: the fit's speed — `omnijax fit` end to end, its solve stages against scipy, and its growth with log length.

In one run, on logs generated once (a 3-wheel omni robot like ``data/omni3.mcap``, simulated by
:mod:`omnijax.synthetic` and written with :func:`omnijax.logs.write_log`, kept in ``--work``):

1. **end to end**: ``omnijax fit LOG --spec SPEC --out DIR --quiet`` as a subprocess (a fresh
   interpreter each time: import, MCAP decoding, tracing, compilation, fit, covariance,
   validation, report and plots all count), wall clock: first with empty caches (a machine's
   first run), then ``--repeats`` − 1 times with the caches that run filled.
2. **breakdown**: the same steps in a fresh interpreter, each timed (import, read, problem,
   each stage of the fit, assembly, plots).
3. **solvers on the same residuals**, in one process, everything compiled beforehand:
   omnijax's in-graph stages (``fitting.fit_core``: kinematic, dynamic, joint × 2 with the noise
   re-estimated, final linearisation) against ``scipy.optimize.least_squares`` given the same
   information — the same staged procedure from the same start, the same whitened residuals
   and Jacobians (omnijax's own jitted ones, called from numpy), the noise re-estimated between
   stages by the same function: scipy is handed no weight it did not estimate itself. Also
   ``optimistix.LevenbergMarquardt`` on the joint stage (its first solve), when installed: the
   alternative the solver's design was measured against.
4. **growth**: fit_core's run time on logs of 10, 30 and 60 minutes (``--lengths``).

Prints a table (stderr) and the JSON (stdout), and writes benchmarks/results/bench_fit_speed.json.

    python benchmarks/bench_fit_speed.py                  # 10-minute log; growth over 10, 30, 60 min
    python benchmarks/bench_fit_speed.py --quick          # 2-minute log, no breakdown or growth (≤ 2 min idle)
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
TARGET_COLD_S, TARGET_WARM_S = 5.0, 3.0  # `omnijax fit`, 10-minute log, idle 2-core machine
TARGET_SCIPY_RATIO = 2.0  # the solve stages at least this much faster than scipy on the same residuals
SAMPLE_SPEC = ROOT / "fitting" / "omni3.toml"
SAMPLE_TRUTH = ROOT / "data" / "omni3.truth.json"
SEED = 20240611


# ---------------------------------------------------------------------------------------------
# Logs
# ---------------------------------------------------------------------------------------------

def make_bench_log(work: Path, minutes: float, rate: float) -> tuple[Path, Path]:
    """The simulated log of ``minutes`` at ``rate`` Hz (made once, then reused) and a fresh spec for it; (log, spec)."""
    tag = f"omni3_{minutes:g}min_{rate:g}hz_seed{SEED}"
    log_path, spec_path, truth_path = work / f"{tag}.mcap", work / f"{tag}.toml", work / f"{tag}.truth.json"
    work.mkdir(parents=True, exist_ok=True)
    if not (log_path.is_file() and truth_path.is_file()):
        from omnijax import synthetic
        from omnijax.logs import write_log

        spec = dict(json.loads(SAMPLE_TRUTH.read_text())["spec"])  # the sample's simulation, longer
        spec["duration_s"] = 60.0 * minutes
        spec["rates"] = {"joint_hz": rate, "pose_hz": rate}
        spec.pop("seed", None)
        log, truth = synthetic.make_log(spec, SEED)
        write_log(log_path, log)
        truth_path.write_text(json.dumps(truth, indent=1) + "\n")
    # The sample's fit spec as it is now (rewritten every run), pointed at this log's truth.
    lines = [f'truth = "{truth_path.name}"' if line.strip().startswith("truth") else line
             for line in SAMPLE_SPEC.read_text().splitlines()]
    spec_path.write_text("\n".join(lines) + "\n")
    return log_path, spec_path


# ---------------------------------------------------------------------------------------------
# 1. End to end
# ---------------------------------------------------------------------------------------------

def omnijax_command() -> list[str]:
    script = Path(sys.executable).with_name("omnijax")
    if script.is_file():
        return [str(script)]
    found = shutil.which("omnijax")
    return [found] if found else [sys.executable, "-m", "omnijax.cli"]


def end_to_end(log: Path, spec: Path, out: Path, repeats: int) -> dict:
    cache = out.parent / (out.name + "-cache")
    shutil.rmtree(cache, ignore_errors=True)
    env = dict(os.environ, OMNIJAX_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = omnijax_command() + ["fit", str(log), "--spec", str(spec), "--out", str(out), "--quiet"]
    runs = []
    for k in range(max(repeats, 2)):
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
        report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
        runs.append({"cache": "cold" if k == 0 else "warm", "wall_s": wall, "exit_status": proc.returncode,
                     "timings": report.get("timings", {}), "load_average_1min": os.getloadavg()[0],
                     "stderr_tail": proc.stderr[-400:]})
        if proc.returncode not in (0, 1):
            break
    warm = sorted(r["wall_s"] for r in runs if r["cache"] == "warm")
    return {"command": " ".join(cmd), "runs": runs, "cold_s": runs[0]["wall_s"],
            "warm_best_s": warm[0] if warm else None, "warm_median_s": warm[len(warm) // 2] if warm else None}


# ---------------------------------------------------------------------------------------------
# 2. Breakdown (fresh interpreter: `--breakdown LOG SPEC OUT`)
# ---------------------------------------------------------------------------------------------

def breakdown(log_path: str, spec_path: str, out: str) -> dict:
    timings: dict = {}
    t = time.perf_counter()
    import jax

    timings["import_jax_s"] = time.perf_counter() - t
    t = time.perf_counter()
    from omnijax.identify import fitting, load_spec
    from omnijax.identify.assemble import assemble
    from omnijax.identify.plots import write_plots
    from omnijax.identify.problem import build_problem
    from omnijax.logs import read_log

    timings["import_omnijax_s"] = time.perf_counter() - t
    t = time.perf_counter()
    spec = load_spec(spec_path)
    log = read_log(log_path, spec.mapping)
    timings["read_s"] = time.perf_counter() - t
    with jax.enable_x64(True):
        t = time.perf_counter()
        prepared = build_problem(log, spec)
        timings["problem_s"] = time.perf_counter() - t
        problem = jax.device_put(prepared.problem, jax.devices()[0])
        for label in ("first (traces, compiles)", "warm"):
            stages, last = {}, [time.perf_counter()]

            def progress(stage, *_):
                now = time.perf_counter()
                stages[stage] = stages.get(stage, 0.0) + now - last[0]
                last[0] = now

            t = time.perf_counter()
            outputs = jax.tree.map(np.asarray, fitting.fit_core(problem, progress))
            stages["covariance + validation"] = time.perf_counter() - last[0]
            timings[f"fit_core {label}_s"] = time.perf_counter() - t
            timings[f"stages {label}_s"] = stages
        t = time.perf_counter()
        result = assemble(prepared, outputs, log, spec, {}, None)
        timings["assemble_s"] = time.perf_counter() - t
    t = time.perf_counter()
    write_plots(result, out, parallel=True)
    timings["plots_s"] = time.perf_counter() - t
    return {"timings": timings, "converged": bool(result.converged),
            "estimates": {p.name: p.value for p in result.parameters if p.free}}


# ---------------------------------------------------------------------------------------------
# 3. Solvers on the same residuals
# ---------------------------------------------------------------------------------------------

def solvers(log_path: Path, spec_path: Path) -> dict:
    """omnijax's stages against scipy's least_squares (and optimistix) on the same residuals."""
    import jax
    import jax.numpy as jnp
    from scipy.optimize import least_squares

    from omnijax.identify import fitting, load_spec, objective
    from omnijax.identify.problem import build_problem
    from omnijax.identify.streams import REGISTRY
    from omnijax.logs import read_log

    out: dict = {}
    spec = load_spec(spec_path)
    log = read_log(log_path, spec.mapping)
    with jax.enable_x64(True):
        problem = jax.device_put(build_problem(log, spec).problem, jax.devices()[0])
        config, layout = problem.config, problem.config.layout
        names = layout.scalar_names()

        # omnijax: the stages, compiled by a first call, then timed.
        jax.block_until_ready(fitting.fit_core(problem))
        best, best_solve = np.inf, np.inf
        for _ in range(3):
            marks = {}
            t = time.perf_counter()
            result = jax.tree.map(np.asarray, fitting.fit_core(
                problem, lambda stage, *_: marks.setdefault(stage, time.perf_counter())))
            best = min(best, time.perf_counter() - t)
            best_solve = min(best_solve, marks["covariance"] - t)
        out["omnijax_stages_s"] = best  # every stage: the solves, covariance and validation
        out["omnijax_solve_stages_s"] = best_solve  # the solves alone, as scipy's part below
        out["omnijax_estimate"] = dict(zip(names, layout.to_physical(result["x"]).tolist()))

        # The same residuals for scipy: omnijax's whitened residual vector and its Jacobian.
        def vector(problem, x, use):
            return jnp.concatenate([jnp.where(use[n], objective.whitened(problem, n, x, transform=False), 0.0).reshape(-1)
                                    for n in config.streams])

        vector_jit = jax.jit(vector)
        jacobian_jit = jax.jit(jax.jacfwd(vector, argnums=1))

        @jax.jit
        def noise_at(problem, x, use):
            return {n: jax.tree.map(lambda new, old: jnp.where(use[n], new, old),
                                    REGISTRY[n].estimate_noise(objective.raw_residuals(problem, n, x),
                                                               problem.streams[n], problem.noise[n]),
                                    problem.noise[n]) for n in config.streams}

        free = np.asarray(problem.free)
        kinds = layout.transforms()
        lower, upper = np.asarray(problem.lower), np.asarray(problem.upper)

        def staged(problem, count):
            x = np.array(problem.x0, float)
            evaluations = 0
            plan = [({n}, free & layout.mask(REGISTRY[n].owns)) for n in config.streams if REGISTRY[n].owns]
            plan += [(set(config.streams), free & fitting.joint_mask(problem))] * 2
            for streams, mask in plan:
                use = {n: np.bool_(n in streams) for n in config.streams}
                idx = np.nonzero(mask)[0]

                def fun(sub, use=use, idx=idx):
                    y = x.copy()
                    y[idx] = sub
                    return np.asarray(vector_jit(problem, y, use))

                def jac(sub, use=use, idx=idx):
                    y = x.copy()
                    y[idx] = sub
                    return np.asarray(jacobian_jit(problem, y, use))[:, idx]

                solution = least_squares(fun, x[idx], jac=jac, method="trf", x_scale="jac",
                                         bounds=(lower[idx], upper[idx]))
                evaluations += solution.nfev
                x[idx] = solution.x
                problem = problem.replace(noise=noise_at(problem, x, use))
            count.append(evaluations)
            return x

        staged(problem, [])  # compiles the residual and Jacobian functions
        count: list = []
        t = time.perf_counter()
        x_scipy = staged(problem, count)
        out["scipy_staged_s"] = time.perf_counter() - t
        out["scipy_evaluations"] = count[0]
        out["scipy_estimate"] = dict(zip(names, np.where(kinds == "log", np.exp(x_scipy), x_scipy).tolist()))
        out["omnijax_over_scipy_speedup"] = out["scipy_staged_s"] / out["omnijax_solve_stages_s"]

        try:
            import optimistix as optx
        except ImportError:
            out["optimistix"] = "not installed"
        else:
            use = {n: np.bool_(True) for n in config.streams}
            idx = np.nonzero(free & fitting.joint_mask(problem))[0]
            x_start = np.array(problem.x0, float)

            def residual(sub, args):
                return vector(problem, jnp.asarray(x_start).at[idx].set(sub), use)

            solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
            def solve(y0):
                sol = optx.least_squares(residual, solver, y0, max_steps=200, throw=False)
                return sol.value, sol.stats["num_steps"]

            run = jax.jit(solve)
            jax.block_until_ready(run(jnp.asarray(x_start[idx])))
            t = time.perf_counter()
            value, steps = jax.block_until_ready(run(jnp.asarray(x_start[idx])))
            out["optimistix_joint_from_start_s"] = time.perf_counter() - t
            out["optimistix_steps"] = int(steps)
    return out


# ---------------------------------------------------------------------------------------------
# 4. Growth with log length
# ---------------------------------------------------------------------------------------------

def growth(work: Path, lengths, rate: float) -> list[dict]:
    import jax

    from omnijax.identify import fitting, load_spec
    from omnijax.identify.problem import build_problem
    from omnijax.logs import read_log

    rows = []
    for minutes in lengths:
        log_path, spec_path = make_bench_log(work, minutes, rate)
        spec = load_spec(spec_path)
        log = read_log(log_path, spec.mapping)
        with jax.enable_x64(True):
            t = time.perf_counter()
            problem = jax.device_put(build_problem(log, spec).problem, jax.devices()[0])
            prepare = time.perf_counter() - t
            jax.block_until_ready(fitting.fit_core(problem))
            t = time.perf_counter()
            out = jax.block_until_ready(fitting.fit_core(problem))
            run = time.perf_counter() - t
            parts = _unit_costs(fitting, problem, out)
        iterations = {stage: int(np.max(v[0])) for stage, v in out["stages"].items() if stage != fitting.JOINT}
        iterations["joint"] = [int(np.max(i)) for i in out["joint_iterations"]]
        iterations["validation"] = int(np.max(out["validation"]["iterations"])) if out["validation"] else 0
        rows.append({"minutes": minutes, "samples": int(log.joints.time.size), "problem_s": prepare,
                     "fit_core_s": run, "fit_core_s_per_minute": run / minutes, "iterations": iterations,
                     **{f"{k}_s": v for k, v in parts.items()},
                     **{f"{k}_s_per_minute": v / minutes for k, v in parts.items()}})
        print(f"  {minutes:g} min: problem {prepare:.2f} s, fit_core {run:.2f} s, one joint iteration "
              f"{parts['one_joint_iteration']:.2f} s, finish {parts['finish']:.2f} s, iterations {iterations}",
              file=sys.stderr)
    return rows


def _unit_costs(fitting, problem, out) -> dict:
    """Seconds (best of 2) of the fit's units of work at its optimum: a joint stage call of one
    iteration, the covariance pass (blocks), and the finish program; they scale with the log
    at a fixed iteration count."""
    import jax

    problem = problem.replace(noise=out["noise"])
    use = fitting._use(problem, problem.config.streams)
    free = np.asarray(out["joint_free"])
    nowhere = np.zeros_like(free)

    def best(function, *args):
        times = []
        for _ in range(2):
            t = time.perf_counter()
            result = jax.block_until_ready(function(*args))
            times.append(time.perf_counter() - t)
        return result, min(times)

    (final, _), blocks = best(fitting.stage_program, problem, out["x"], use, free, nowhere, np.int32(0), np.bool_(True))
    _, one = best(fitting.stage_program, problem, out["x"], use, free, nowhere, np.int32(1), np.bool_(False))
    _, finish = best(fitting.finish_program, problem, out["x"], free, fitting.scale_mask(problem), final.aux)
    return {"one_joint_iteration": one, "covariance_pass": blocks, "finish": finish}


# ---------------------------------------------------------------------------------------------

def machine() -> dict:
    import jax

    from omnijax.cpu import cpu_info

    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "load_average_1_5_15": list(os.getloadavg()), "python": platform.python_version(),
            "jax": jax.__version__, "jax_devices": [str(d) for d in jax.devices()],
            "cpu_detected": cpu_info().as_dict()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=None, help="length of the end-to-end log (default 10)")
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lengths", default="10,30,60", help="minutes of the growth series ('' to skip)")
    parser.add_argument("--quick", action="store_true",
                        help="a 2-minute log, 2 end-to-end runs, no breakdown, no growth series")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "omnijax-bench-fit-speed")
    parser.add_argument("--out", default=None,
                        help="where to write the JSON ('-': nowhere; default results/bench_fit_speed.json, "
                             "--quick: results/bench_fit_speed_quick.json)")
    parser.add_argument("--breakdown", nargs=3, metavar=("LOG", "SPEC", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    # A smoke run writes beside the full results, never over them.
    args.out = args.out or str(RESULTS.with_name("bench_fit_speed_quick.json") if args.quick else RESULTS)
    if args.breakdown:
        print(json.dumps(breakdown(*args.breakdown)))
        return 0
    minutes = args.minutes or (2.0 if args.quick else 10.0)
    repeats = 2 if args.quick else args.repeats
    lengths = [] if args.quick or not args.lengths else [float(m) for m in args.lengths.split(",")]
    log, spec = make_bench_log(args.work, minutes, args.rate)
    result: dict = {"benchmark": "bench_fit_speed", "machine": machine(),
                    "targets": {"cold_s": TARGET_COLD_S, "warm_s": TARGET_WARM_S, "scipy_ratio": TARGET_SCIPY_RATIO},
                    "log": {"path": str(log), "minutes": minutes, "rate_hz": args.rate, "bytes": log.stat().st_size}}
    print("end to end ...", file=sys.stderr)
    result["end_to_end"] = end_to_end(log, spec, args.work / "out-e2e", repeats)
    if args.quick:
        # The breakdown is a second cold run in a fresh interpreter (it compiles everything again):
        # left out of the smoke run to keep it within its 2 minutes.
        result["breakdown"] = {"skipped": "--quick"}
    else:
        print("breakdown ...", file=sys.stderr)
        proc = subprocess.run([sys.executable, __file__, "--breakdown", str(log), str(spec), str(args.work / "out-bd")],
                              capture_output=True, text=True)
        result["breakdown"] = (json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0
                               else {"error": proc.stderr[-2000:]})
    print("solvers ...", file=sys.stderr)
    result["solvers"] = solvers(log, spec)
    if lengths:
        print("growth ...", file=sys.stderr)
        result["growth"] = growth(args.work, lengths, args.rate)
    e2e, sol = result["end_to_end"], result["solvers"]
    result["met"] = {"cold": e2e["cold_s"] < TARGET_COLD_S, "warm": (e2e["warm_best_s"] or 1e9) < TARGET_WARM_S,
                     "scipy_ratio": sol["omnijax_over_scipy_speedup"] >= TARGET_SCIPY_RATIO}
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"end to end: cold {e2e['cold_s']:.2f} s, warm best {e2e['warm_best_s']:.2f} s "
          f"(targets {TARGET_COLD_S:g} / {TARGET_WARM_S:g} s)", file=sys.stderr)
    print(f"solve stages: omnijax {sol['omnijax_solve_stages_s']:.2f} s (all stages {sol['omnijax_stages_s']:.2f} s), "
          f"scipy staged {sol['scipy_staged_s']:.2f} s "
          f"({sol['omnijax_over_scipy_speedup']:.2f}x; target {TARGET_SCIPY_RATIO:g}x)", file=sys.stderr)
    print(json.dumps(result, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
