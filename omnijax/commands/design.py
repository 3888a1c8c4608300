"""``omnijax design SPEC.toml --out DIR``: an excitation trajectory, its predicted errors, and their check.

Reads a design spec (:mod:`omnijax.design.spec`; every key in ``docs/design.md``), optimises the
reference (:func:`omnijax.design.excitation`), and writes into ``--out`` (default
``./omnijax-design/<name>/``): ``reference.csv`` and ``reference.mcap`` (the reference pose and
body twist on ``/odom``, the wheels' angles, speed set-points and feed-forward torques on
``/joint_states``), ``design.png`` and ``design.json`` (the trajectory's coefficients, every
free parameter's predicted standard error, the limits, the optimiser's history, the
validation). Then, unless ``--seeds 0``, it simulates the reference with the closed-loop
simulator for each noise seed, fits each log, and prints the predicted standard errors beside
the fitted ones, and each limit's largest ratio on the design and on the simulated run.

Exit status: 0 done; 1 the simulated run broke a limit or a fit did not converge (the files are
written); 2 bad input (one line on stderr naming the file and key).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from omnijax.errors import InputError

OUTPUTS = ("reference.csv", "reference.mcap", "design.png", "design.json")
# A limit counts as broken on the simulated run past this ratio: the closed loop tracks the
# reference to a fraction of a percent, and the design keeps a margin of 0.5 % at least.
RUN_TOLERANCE = 1.0 + 1e-6
INTERNAL_TORQUE_FLOOR_NM = 1e-9  # N·m: internal torques below this are the projection's round-off


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``omnijax design``."""
    parser.add_argument("spec", type=Path, help="design spec (TOML): simulation, fit, [trajectory], [limits], ...")
    parser.add_argument("--out", type=Path, help="output folder (default ./omnijax-design/<name>)")
    parser.add_argument("--iterations", type=int, help="Adam steps (default: the spec's [optimizer] iterations)")
    parser.add_argument("--seeds", type=int, help="simulated logs to fit (default: the spec's [validation] seeds; 0: none)")
    parser.add_argument("--no-plot", action="store_true", help="skip design.png")
    parser.add_argument("--json", action="store_true", help="print design.json on stdout instead of the table")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} is a file, expected a folder")
    if out.is_dir():
        strangers = [p.name for p in out.iterdir() if p.name not in OUTPUTS]
        if strangers:
            raise InputError(f"--out: {out} holds files that are not a design's outputs ({', '.join(sorted(strangers)[:3])}"
                             f"{' ...' if len(strangers) > 3 else ''}): choose another folder")


def _units(problem) -> dict:
    from omnijax.identify.parameters import TABLE

    return {name: TABLE[owner].unit for name, owner in zip(problem.layout.scalar_names(), problem.layout.owners())}


def _body(spec, design, validation, worst_design) -> dict:
    problem = spec.problem
    names = problem.layout.scalar_names()
    units = _units(problem)
    traj = design.trajectory
    predicted = {}
    for i in problem.free_indices:
        name = names[i]
        predicted[name] = {"nominal": float(problem.nominal[i]), "unit": units[name],
                           "standard_error": design.standard_errors[name],
                           "noise_standard_error": design.noise_standard_errors[name], "bias": design.bias[name],
                           "relative": design.relative_errors[name], "relative_to": float(problem.scale[i])}
    limits = {}
    from omnijax.design.limits import NAMES

    for name, (field, unit) in NAMES.items():
        value = getattr(spec.limits, field)
        if value is not None:
            limits[name] = {"limit": list(value) if isinstance(value, tuple) else value, "unit": unit,
                            "design": worst_design.get(name),
                            "simulated": None if validation is None else validation.limits.get(name)}
    body = {
        "name": spec.name, "spec": spec.source, "simulation": spec.simulation_path, "fit": spec.fit_path,
        "criterion": design.criterion, "parameters": list(design.parameters),
        "trajectory": {"duration_s": traj.basis.duration, "ramp_s": traj.basis.ramp,
                       "start_pose": list(traj.basis.centre), "frequencies_hz": list(traj.basis.frequencies),
                       "sine": np.asarray(traj.sine).tolist(), "cosine": np.asarray(traj.cosine).tolist(),
                       "spin_rad_s": float(traj.spin),
                       "form": "q = start_pose + W(t) sum_k (sine_k sin 2 pi f_k t + cosine_k cos 2 pi f_k t) "
                               "+ spin P(t) e_phi; W the quintic fade-in over ramp_s, P its integral"},
        "predicted": predicted, "limits": limits,
        "optimizer": {"iterations": len(design.history), "seconds": design.seconds, "scaled": design.scaled,
                      "loss": design.history.tolist(), "criterion": design.criterion_history.tolist()},
        "validation": None,
    }
    if validation is not None:
        body["validation"] = {
            "seeds": list(validation.seeds), "converged": validation.converged.tolist(), "seconds": validation.seconds,
            "fitted_standard_error": {k: [None if math.isnan(v) else float(v) for v in vals]
                                      for k, vals in validation.fitted.items()},
            "error": {k: [None if math.isnan(v) else float(v) for v in vals] for k, vals in validation.errors.items()},
            "fitted_over_predicted": validation.ratio(),
            "internal_torque": validation.internal,
        }
    return body


def _table(spec, design, validation) -> str:
    problem = spec.problem
    names = problem.layout.scalar_names()
    units = _units(problem)
    header = ["parameter", "nominal", "predicted s.e.", "relative", "bias", "unit"]
    if validation is not None:
        header += ["fitted s.e.", "fitted/predicted"]
    rows = []
    ratio = validation.ratio() if validation is not None else {}
    for i in problem.free_indices:
        name = names[i]
        row = [name, f"{problem.nominal[i]:.6g}", f"{design.standard_errors[name]:.3g}",
               f"{100 * design.relative_errors[name]:.3g} %" + (" *" if name == "time_offset" else ""),
               f"{design.bias[name]:+.2g}", units[name]]
        if validation is not None:
            fitted = np.nanmedian(validation.fitted[name]) if np.isfinite(validation.fitted[name]).any() else math.nan
            row += [f"{fitted:.3g}", f"{ratio.get(name, math.nan):.2f}"]
        rows.append(row)
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) if k == 0 else h.rjust(w) for k, (h, w) in enumerate(zip(header, widths)))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(row, widths))) for row in rows]
    lines.append("* the clock offset's relative error is of 10 ms")
    lines.append("predicted s.e.: what the fit will report (the noise's, with the error its odometry's integration "
                 "leaves on this motion); bias: that error's shift of the estimate")
    return "\n".join(lines)


def _limit_lines(body: dict, reserve: float) -> str:
    lines = ["", "limits (largest value / limit): design" + ("  simulated run" if body["validation"] else "")]
    for name, entry in body["limits"].items():
        limit = entry["limit"]
        text = f"[{limit[0]:g}, {limit[1]:g}]" if isinstance(limit, list) else f"{limit:g}"
        line = f"  {name:14s} {text:>14s} {entry['unit']:7s} {entry['design']:.3f}"
        if entry["simulated"] is not None:
            line += f"  {entry['simulated']:.3f}" + ("  EXCEEDED" if entry["simulated"] > RUN_TOLERANCE else "")
        lines.append(line)
    internal = (body["validation"] or {}).get("internal_torque") or {}
    # a 3-wheel robot's commanded part is its whole torque: what is left is round-off (1e-15 N·m)
    if internal.get("internal_torque_nm", 0.0) > INTERNAL_TORQUE_FLOOR_NM:
        counted = f"torque_reserve_nm = {reserve:g} N·m is" if reserve > 0 else "no torque_reserve_nm is"
        line = (f"  the simulated run's internal torques (they move nothing; above, {counted} counted for them): up to "
                f"{internal['internal_torque_nm']:.3g} N·m on a wheel")
        if internal.get("wheel_torque_applied") is not None:
            line += f"; with them the wheel torque reaches {internal['wheel_torque_applied']:.3f} of its limit"
        lines.append(line)
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Design, write, validate; returns the exit status."""
    from omnijax.design import from_spec, load_spec
    from omnijax.design.limits import ratios
    from omnijax.design.output import plot, reference_table, write_csv, write_mcap
    from omnijax.design.validate import validate

    if args.iterations is not None and args.iterations < 1:
        raise InputError(f"--iterations: expected an integer >= 1, got {args.iterations}")
    if args.seeds is not None and args.seeds < 0:
        raise InputError(f"--seeds: expected an integer >= 0, got {args.seeds}")
    spec = load_spec(args.spec)
    out = args.out if args.out is not None else Path("omnijax-design") / spec.name
    _check_out(out)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    started = time.perf_counter()
    iterations = args.iterations or spec.iterations
    say(f"designing {spec.name}: {spec.basis.duration:g} s, {len(spec.basis.frequencies)} sines per axis, "
        f"criterion {spec.criterion}, {iterations} Adam steps")
    every = max(1, iterations // 10)

    def progress(step, total, loss, value):
        if step == 1 or step % every == 0 or step == total:
            say(f"  step {step}/{total}: loss {loss:.4f}, criterion {value:.4f} ({time.perf_counter() - started:.0f} s)")

    design = from_spec(spec, progress=progress, iterations=iterations)
    robot = spec.problem.robot
    table = reference_table(robot, design.trajectory, spec.problem.rates.pose_hz)
    import jax

    with jax.enable_x64(True):
        on_table = {k: np.asarray(v) for k, v in ratios(spec.limits, robot, design.trajectory, table["time"]).items()}
    seeds = spec.validation_seeds if args.seeds is None else tuple(range(1, args.seeds + 1))
    validation = None
    if seeds:
        say(f"validating: simulating {len(seeds)} log(s) of the reference and fitting them")
        validation = validate(spec.simulation, spec.fit, design.trajectory, design.standard_errors, spec.limits,
                              seeds=seeds, progress=lambda k, n: say(f"  fitted {k}/{n}"))
    body = _body(spec, design, validation, design.worst)
    out.mkdir(parents=True, exist_ok=True)
    joint_names = spec.simulation["robot"]["joint_names"]
    write_csv(out / "reference.csv", table, joint_names)
    write_mcap(out / "reference.mcap", table, joint_names, int(round(spec.simulation["start_time_s"] * 1e9)))
    if not args.no_plot:
        plot(out / "design.png", design, table, on_table, spec.limits)
    (out / "design.json").write_text(json.dumps(body, indent=1, allow_nan=False) + "\n")
    if args.json:
        print(json.dumps(body, allow_nan=False))
    else:
        print(f"design {spec.name}: criterion {spec.criterion}, {len(design.history)} steps in {design.seconds:.0f} s"
              + (f", scaled by {design.scaled:.3f} to keep the limits" if design.scaled < 1.0 else ""))
        print()
        print(_table(spec, design, validation))
        print(_limit_lines(body, spec.limits.torque_reserve))
        print(f"\nwrote {', '.join(n for n in OUTPUTS if (out / n).exists())} into {out}")
    status = 0
    if validation is not None:
        broken = [name for name, value in validation.limits.items() if value > RUN_TOLERANCE]
        if broken:
            print(f"omnijax design: the simulated run exceeds {', '.join(broken)}", file=sys.stderr)
            status = 1
        if not validation.converged.all():
            print(f"omnijax design: {int((~validation.converged).sum())} validation fit(s) did not converge",
                  file=sys.stderr)
            status = 1
    return status
