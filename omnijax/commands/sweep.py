"""``omnijax sweep SPEC.toml``: evaluate a grid of wheel layouts against a trajectory set.

Prints a table of the best layouts by the spec's metric, writes ``sweep.json`` (every layout,
its parameters and metrics, the ranking) and ``sweep.png`` (the metric over each swept
parameter) into ``--out``. ``--json`` prints the JSON document on stdout instead of the table.
Bad specs exit with status 2 and one line naming the key.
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``omnijax sweep``."""
    parser.add_argument("spec", help="sweep spec (TOML): [robots], [trajectories], [limits], [sweep]")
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


def table(layouts, result, order, metric, swept) -> str:
    """The ranking as a text table."""
    from omnijax.sweep import METRICS

    columns = list(dict.fromkeys([metric, *TABLE_COLUMNS]))
    header = ["rank", *(swept or ["layout"]), *[f"{c} [{METRICS[c][0]}]" for c in columns], "limits"]
    rows = []
    for rank, index in enumerate(order, start=1):
        layout = layouts[index]
        params = [_format(layout.get(k, "-")) for k in swept] if swept else [layout["layout"]]
        values = [_format(float(result.metrics[c][index])) for c in columns]
        rows.append([str(rank), *params, *values, "met" if result.meets_limits[index] else "MISSED"])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def plot(path: Path, layouts, result, metric: str, swept: list[str]) -> None:
    """sweep.png: the metric against each swept parameter, feasible layouts marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from omnijax.sweep import METRICS

    keys = swept or ["layout"]
    values = np.asarray(result.metrics[metric], dtype=float)
    ok = result.meets_limits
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
        pick = np.min if METRICS[metric][1] == "min" else np.max
        # The best layout within the limits at each value (none there: a gap in the line).
        best = [pick(values[(x == level) & ok]) if np.any((x == level) & ok) else np.nan for level in levels]
        axis.plot(levels, best, color="tab:red", marker=".", label="best within limits")
        axis.set_xlabel(key)
        axis.set_ylabel(f"{metric} [{METRICS[metric][0]}]")
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    figure.suptitle(f"{metric} over {result.n_robots} layouts × {result.n_trajectories} trajectories")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run(args: argparse.Namespace) -> int:
    """Run ``omnijax sweep``; returns the exit status."""
    import jax

    from omnijax import sharding

    # Before any JAX work: XLA:CPU runs a device's loop on one core, so the other cores serve
    # only as further host devices (1.35-1.67x on 2 cores, benchmarks/bench_sweep.py).
    sharding.split_cpu(args.cpu_devices)
    from omnijax.sweep import METRICS, evaluate
    from omnijax.sweep.spec import build_robots, build_trajectories, load_spec

    spec = load_spec(args.spec)
    metric = args.metric or spec.metric
    if metric not in METRICS:
        raise InputError(f"--metric: expected one of {', '.join(METRICS)}, got {metric!r}")
    top = spec.top if args.top is None else args.top
    if top < 1:
        raise InputError(f"--top: expected an integer >= 1, got {top}")
    x64 = jax.enable_x64(True) if spec.dtype == "float64" else contextlib.nullcontext()
    with x64:
        layouts, robots = build_robots(spec)
        labels, trajectories = build_trajectories(spec, dtype=spec.dtype)
        print(f"sweep: {len(robots)} layouts × {trajectories.count} trajectories × {trajectories.samples} "
              f"samples on {len(jax.devices())} device(s), {spec.dtype}", file=sys.stderr)
        result = evaluate(robots, trajectories, limits=spec.limits, chunk_robots=spec.chunk_robots,
                          memory_budget=spec.memory_budget, dtype=spec.dtype, progress=True)
    order = result.best(metric, top, feasible_only=spec.feasible_only)
    swept = _swept(layouts)
    samples = len(robots) * trajectories.count * trajectories.samples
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
        "devices": result.devices,
        "seconds": result.seconds,
        "samples_per_second": samples / result.seconds,
        "swept": swept,
        "best": [int(i) for i in order],
        "layouts": [
            {**layout, **{name: float(result.metrics[name][i]) for name in METRICS},
             "meets_limits": bool(result.meets_limits[i])}
            for i, layout in enumerate(layouts)
        ],
    }
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(document, indent=1))
        if not args.no_plot:
            plot(out / "sweep.png", layouts, result, metric, swept)
    except OSError as error:
        raise InputError(f"--out {out}: cannot write results ({error.strerror})") from None
    if args.json:
        print(json.dumps(document, indent=1))
    else:
        print(f"best {len(order)} of {len(robots)} layouts by {metric} "
              f"({trajectories.count} trajectories, {result.seconds:.2f} s):")
        print(table(layouts, result, order, metric, swept))
        print(f"wrote {out / 'sweep.json'}" + ("" if args.no_plot else f" and {out / 'sweep.png'}"))
    return 0
