"""``omnijax sweep SPEC.toml``: evaluate a grid of wheel layouts against a trajectory set.

Prints a table of the best layouts by the spec's metric, writes ``sweep.json`` (every layout,
its parameters and metrics, the ranking) and ``sweep.png`` (the metric over each swept
parameter) into ``--out``. ``--json`` prints the JSON document on stdout instead of the table.
Bad specs exit with status 2 and one line naming the key.

With a ``[capability]`` table it also finds each layout's largest feasible speed and
acceleration scales (:func:`omnijax.sweep.capability.capability`: every layout × trajectory in
one compiled call) and its envelopes per direction of travel
(:func:`~omnijax.sweep.capability.envelopes`): ``sweep.json`` gets a ``capability`` section,
``capability.csv`` one row per layout and trajectory, and ``envelope.png`` polar plots of the
best layouts' top speed and acceleration, with their acceleration and braking against speed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path

import numpy as np

from omnijax.commands import add_cpu_devices
from omnijax.errors import InputError

TABLE_COLUMNS = ("peak_wheel_speed", "peak_torque", "rms_torque", "energy", "feasible_fraction")
CAPABILITY_COLUMNS = ("speed_scale", "speed_scale_median", "top_speed", "accel_scale",
                      "speed_all_directions", "yaw_rate", "accel_all_directions")
ENVELOPE_LAYOUTS = 6  # layouts drawn in envelope.png: the best ones by the ranking


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``omnijax sweep``."""
    parser.add_argument("spec", help="sweep spec (TOML): [robots], [trajectories], [limits], [sweep]; "
                        "[capability] and [actuator] for capability sweeps")
    parser.add_argument("--out", default="sweep_results", help="folder for sweep.json and sweep.png (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON on stdout instead of a table")
    parser.add_argument("--metric", help="rank by this metric instead of the spec's [sweep] metric")
    parser.add_argument("--top", type=int, help="rows of the table (default: the spec's [sweep] top)")
    parser.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    add_cpu_devices(parser, "the layouts are")


def _swept(layouts: list[dict]) -> list[str]:
    keys = []
    for layout in layouts:
        for key in layout:
            if key not in keys:
                keys.append(key)
    return [k for k in keys if len({repr(layout.get(k)) for layout in layouts}) > 1]


def _format(value) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return f"{value:.4g}"


def _units() -> dict[str, str]:
    from omnijax.sweep import METRICS
    from omnijax.sweep.capability import CAPABILITY_METRICS, ENVELOPE_METRICS

    return {name: unit for table in (METRICS, CAPABILITY_METRICS, ENVELOPE_METRICS) for name, (unit, _, _) in table.items()}


def table(layouts, result, order, metric, swept, metrics=None, meets=None) -> str:
    """The ranking as a text table (``metrics``: name -> (R,) values, default the result's)."""
    metrics = result.metrics if metrics is None else metrics
    meets = result.meets_limits if meets is None else meets
    units = _units()
    defaults = TABLE_COLUMNS if result is not None else CAPABILITY_COLUMNS
    columns = [c for c in dict.fromkeys([metric, *defaults, *CAPABILITY_COLUMNS]) if c in metrics][:8]
    header = ["rank", *(swept or ["layout"]), *[f"{c} [{units[c]}]" for c in columns], "limits"]
    rows = []
    for rank, index in enumerate(order, start=1):
        layout = layouts[index]
        params = [_format(layout.get(k, "-")) for k in swept] if swept else [layout["layout"]]
        values = [_format(float(metrics[c][index])) for c in columns]
        rows.append([str(rank), *params, *values, "met" if meets[index] else "MISSED"])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def plot(path: Path, layouts, result, metric: str, swept: list[str], metrics=None, meets=None) -> None:
    """sweep.png: the metric against each swept parameter, feasible layouts marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from omnijax.sweep import METRICS
    from omnijax.sweep.capability import CAPABILITY_METRICS, ENVELOPE_METRICS

    keys = swept or ["layout"]
    metrics = result.metrics if metrics is None else metrics
    values = np.asarray(metrics[metric], dtype=float)
    ok = result.meets_limits if meets is None else np.asarray(meets)
    definitions = {**METRICS, **CAPABILITY_METRICS, **ENVELOPE_METRICS}
    ncols = min(3, len(keys))
    nrows = -(-len(keys) // ncols)
    figure, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.4 * nrows), squeeze=False)
    for axis in axes.flat[len(keys):]:
        axis.set_visible(False)
    for axis, key in zip(axes.flat, keys):
        raw = [layout.get(key) for layout in layouts]
        categorical = any(isinstance(v, str) or v is None for v in raw)
        if categorical:
            label = lambda v: "n/a" if v is None else str(v)  # None: the builder takes no such key
            names = list(dict.fromkeys(label(v) for v in raw))
            x = np.array([names.index(label(v)) for v in raw], dtype=float)
            axis.set_xticks(range(len(names)), names)
        else:
            x = np.asarray(raw, dtype=float)
        axis.scatter(x[ok], values[ok], s=12, label="meets limits", color="tab:blue")
        axis.scatter(x[~ok], values[~ok], s=12, marker="x", label="misses limits", color="tab:gray")
        levels = np.unique(x)
        pick = np.min if definitions[metric][1] == "min" else np.max
        # The best layout within the limits at each value (none there: a gap in the line).
        best = [pick(values[(x == level) & ok]) if np.any((x == level) & ok) else np.nan for level in levels]
        axis.plot(levels, best, color="tab:red", marker=".", label="best within limits")
        axis.set_xlabel(key)
        axis.set_ylabel(f"{metric} [{definitions[metric][0]}]")
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    figure.suptitle(f"{metric} over {len(layouts)} layouts")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_envelopes(path: Path, layouts, envelope, order, swept: list[str]) -> None:
    """envelope.png: top speed and acceleration from rest per direction (polar), and acceleration
    and braking against speed along the first direction, for the layouts ``order``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = plt.figure(figsize=(13.5, 4.4))
    speed_axis = figure.add_subplot(1, 3, 1, projection="polar")
    accel_axis = figure.add_subplot(1, 3, 2, projection="polar")
    curve_axis = figure.add_subplot(1, 3, 3)
    closed = np.append(envelope.directions, envelope.directions[:1])  # close the polar curves
    for index in order:
        layout = layouts[index]
        label = ", ".join(f"{k}={_format(layout.get(k, '-'))}" for k in (swept or ["layout"]))
        speed = np.append(envelope.speed[index], envelope.speed[index][:1])
        accel = np.append(envelope.accel[index], envelope.accel[index][:1])
        line, = speed_axis.plot(closed, speed, label=label)
        accel_axis.plot(closed, accel, color=line.get_color())
        speeds = envelope.speeds[index, 0]
        curve_axis.plot(speeds, envelope.accel_at[index, 0], color=line.get_color())
        curve_axis.plot(speeds, -envelope.brake_at[index, 0], color=line.get_color(), linestyle="--")
    speed_axis.set_title("top speed [m/s] per direction of travel", fontsize=9)
    accel_axis.set_title("acceleration from rest [m/s²] per direction", fontsize=9)
    curve_axis.set_title(f"along θ = {np.degrees(envelope.directions[0]):.0f}°: acceleration (—), braking (--)",
                         fontsize=9)
    curve_axis.set_xlabel("speed [m/s]")
    curve_axis.set_ylabel("m/s²")
    curve_axis.axhline(0.0, color="black", linewidth=0.5)
    curve_axis.grid(alpha=0.3)
    speed_axis.legend(fontsize=6, loc="lower left", bbox_to_anchor=(-0.25, -0.3))
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _ranking(metrics: dict, meets, metric: str, top: int, feasible_only: bool) -> np.ndarray:
    """Indices of the best ``top`` layouts by ``metric`` (any table's), meeting the limits first."""
    from omnijax.sweep import METRICS
    from omnijax.sweep.capability import CAPABILITY_METRICS, ENVELOPE_METRICS

    better = {**METRICS, **CAPABILITY_METRICS, **ENVELOPE_METRICS}[metric][1]
    values = np.asarray(metrics[metric], dtype=float)
    key = values if better == "min" else -values
    order = np.lexsort((key, ~np.asarray(meets, bool))) if feasible_only else np.argsort(key, kind="stable")
    return order[: int(top)]


def _finite(value):
    value = float(value)
    return value if math.isfinite(value) else None


def _capability_document(spec, cap, envelope, labels) -> dict:
    """sweep.json's ``capability`` section (inf, where no limit is ever reached, as null)."""
    from omnijax.sweep.capability import CAPABILITY_METRICS, ENVELOPE_METRICS

    definitions = {**CAPABILITY_METRICS, **ENVELOPE_METRICS}
    out = {"metrics": list(spec.capability.metrics), "limits": spec.capability.limits.to_dict(),
           "actuator": spec.capability.actuator,
           "units": {k: v[0] for k, v in definitions.items()}, "definitions": {k: v[2] for k, v in definitions.items()}}
    if cap is not None:
        out.update({
            "seconds": cap.seconds,
            "limit_names": list(cap.limit_names),
            "trajectory_kinds": labels,
            "peak_speed": [float(v) for v in cap.peak_speed],
            "speed_scale": [[_finite(v) for v in row] for row in cap.speed_scale],
            "binding": [[cap.limit_names[k] if k >= 0 else None for k in row] for row in cap.binding],
            "accel_scale": [[_finite(v) for v in row] for row in cap.accel_scale],
            "binding_counts": cap.binding_counts(),
        })
    if envelope is not None:
        out["envelope"] = {
            "seconds": envelope.seconds,
            "directions": [float(v) for v in envelope.directions],
            "fractions": [float(v) for v in envelope.fractions],
            "speed": [[_finite(v) for v in row] for row in envelope.speed],
            "accel": [[_finite(v) for v in row] for row in envelope.accel],
            "yaw_rate": [_finite(v) for v in envelope.yaw_rate],
            "yaw_accel": [_finite(v) for v in envelope.yaw_accel],
            "speeds": [[[_finite(v) for v in row] for row in block] for block in envelope.speeds],
            "accel_at": [[[_finite(v) for v in row] for row in block] for block in envelope.accel_at],
            "brake_at": [[[_finite(v) for v in row] for row in block] for block in envelope.brake_at],
        }
    return out


def _write_capability_csv(path: Path, layouts, cap, labels, swept) -> None:
    """capability.csv: one row per layout and trajectory."""
    import csv

    keys = swept or ["layout"]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["layout_index", *keys, "trajectory", "kind", "speed_scale", "binding", "accel_scale",
                         "top_speed", "peak_speed"])
        for i, layout in enumerate(layouts):
            for j, kind in enumerate(labels):
                writer.writerow([i, *[layout.get(k, "") for k in keys], j, kind, repr(float(cap.speed_scale[i, j])),
                                 cap.limit_names[cap.binding[i, j]] if cap.binding[i, j] >= 0 else "none",
                                 repr(float(cap.accel_scale[i, j])),
                                 repr(float(cap.top_speed[i, j])), repr(float(cap.peak_speed[j]))])


def run(args: argparse.Namespace) -> int:
    """Run ``omnijax sweep``; returns the exit status."""
    import jax

    from omnijax import sharding

    # Before any JAX work: XLA:CPU runs a device's loop on one core, so the other cores serve
    # only as further host devices (1.35-1.67x on 2 cores, benchmarks/bench_sweep.py).
    sharding.split_cpu(args.cpu_devices)
    from omnijax.sweep import METRICS, evaluate
    from omnijax.sweep.capability import capability, envelopes
    from omnijax.sweep.spec import build_robots, build_trajectories, load_spec, ranking_metrics

    spec = load_spec(args.spec)
    metric = args.metric or spec.metric
    known = ranking_metrics(spec.capability)
    if metric not in known:
        raise InputError(f"--metric: expected one of {', '.join(known)}, got {metric!r}")
    top = spec.top if args.top is None else args.top
    if top < 1:
        raise InputError(f"--top: expected an integer >= 1, got {top}")
    settings = spec.capability
    design = settings is None or settings.design_metrics
    x64 = jax.enable_x64(True) if spec.dtype == "float64" else contextlib.nullcontext()
    result = cap = envelope = None
    with x64:
        layouts, robots = build_robots(spec)
        labels, trajectories = build_trajectories(spec, dtype=spec.dtype)
        print(f"sweep: {len(robots)} layouts × {trajectories.count} trajectories × {trajectories.samples} "
              f"samples on {len(jax.devices())} device(s), {spec.dtype}", file=sys.stderr)
        if design:
            result = evaluate(robots, trajectories, limits=spec.limits, chunk_robots=spec.chunk_robots,
                              memory_budget=spec.memory_budget, dtype=spec.dtype, progress=True)
        if settings is not None and {"speed_scale", "accel_scale"} & set(settings.metrics):
            cap = capability(robots, trajectories, limits=settings.limits, chunk_robots=spec.chunk_robots,
                             memory_budget=spec.memory_budget, dtype=spec.dtype)
            print(f"capability: largest feasible scales of {len(robots)} × {trajectories.count} pairs in "
                  f"{cap.seconds:.2f} s", file=sys.stderr)
        if settings is not None and "envelope" in settings.metrics:
            envelope = envelopes(robots, limits=settings.limits, directions=settings.directions,
                                 speeds=settings.speeds, dtype=spec.dtype)
    metrics = dict(result.metrics) if result is not None else {}
    for part in (cap, envelope):
        if part is not None:
            metrics.update(part.metrics)
    # Meeting the limits: the design sweep's check where it ran, else every trajectory as given
    # within every limit and line (speed scale ≥ 1).
    if result is not None:
        meets = result.meets_limits
    elif cap is not None:
        meets = cap.metrics["speed_scale"] >= 1.0
    else:
        meets = np.ones(len(robots), dtype=bool)
    order = _ranking(metrics, meets, metric, top, spec.feasible_only)
    swept = _swept(layouts)
    samples = len(robots) * trajectories.count * trajectories.samples
    seconds = sum(part.seconds for part in (result, cap, envelope) if part is not None)
    document = {
        "spec": spec.source,
        "metric": metric,
        "units": {name: unit for name, (unit, _, _) in METRICS.items()},
        "definitions": {name: text for name, (_, _, text) in METRICS.items()},
        "limits": {k: (None if math.isinf(v) else v) for k, v in vars(spec.limits).items()},
        "n_layouts": len(robots),
        "n_trajectories": trajectories.count,
        "trajectory_kinds": {kind: labels.count(kind) for kind in dict.fromkeys(labels)},
        "samples_per_trajectory": trajectories.samples,
        "dt": float(trajectories.dt),
        "dtype": spec.dtype,
        "devices": (result or cap).devices if (result or cap) is not None else len(jax.devices()),
        "seconds": seconds,
        "samples_per_second": samples / seconds if seconds > 0 else None,
        "swept": swept,
        "best": [int(i) for i in order],
        "layouts": [
            {**layout, **{name: _finite(values[i]) for name, values in metrics.items()},
             "meets_limits": bool(meets[i])}
            for i, layout in enumerate(layouts)
        ],
    }
    if settings is not None:
        document["capability"] = _capability_document(spec, cap, envelope, labels)
    out = Path(args.out)
    written = [out / "sweep.json"]
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(document, indent=1))
        if cap is not None:
            _write_capability_csv(out / "capability.csv", layouts, cap, labels, swept)
            written.append(out / "capability.csv")
        if not args.no_plot:
            plot(out / "sweep.png", layouts, result, metric, swept, metrics, meets)
            written.append(out / "sweep.png")
            if envelope is not None:
                plot_envelopes(out / "envelope.png", layouts, envelope, order[:ENVELOPE_LAYOUTS], swept)
                written.append(out / "envelope.png")
    except OSError as error:
        raise InputError(f"--out {out}: cannot write results ({error.strerror})") from None
    if args.json:
        print(json.dumps(document, indent=1))
    else:
        print(f"best {len(order)} of {len(robots)} layouts by {metric} "
              f"({trajectories.count} trajectories, {seconds:.2f} s):")
        print(table(layouts, result, order, metric, swept, metrics, meets))
        names = [str(p) for p in written]
        print("wrote " + (", ".join(names[:-1]) + " and " if len(names) > 1 else "") + names[-1])
    return 0
