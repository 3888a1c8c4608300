"""PNG plots of a fit: wheel speeds and torques (measured vs model), residual histograms, validation.

The plots draw with matplotlib's Agg canvas on :class:`matplotlib.figure.Figure` objects made
here, never through ``pyplot``: no global backend is selected, no window opens, and importing
this module costs nothing until :func:`write_plots` runs (matplotlib is imported inside it).

Time series longer than :data:`MAX_POINTS` samples are drawn at a stride (every k-th sample):
a 10-minute 100 Hz log has 60 000 samples per wheel, far more than a figure's pixels.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["MAX_POINTS", "write_plots", "plot_series", "plot_residuals", "plot_validation", "plot_correlation",
           "warm_up"]

MAX_POINTS = 2500  # per whole-log curve: its panel is ~900 px wide, so ~3 samples per pixel
DPI = 110
PLOT_FILES = ("wheel_speeds.png", "torques.png", "residuals.png", "validation.png", "correlation.png")
ZOOM_S = 10.0  # s of the log drawn at full rate beside the whole-log panel
HIST_BINS = 60
HIST_RANGE = 5.0  # normalised residuals beyond ±5 σ are counted in the edge bins


def _figure(width: float, height: float, *, top: float = 0.55, bottom: float = 0.55, left: float = 0.85,
            right: float = 0.2, hspace: float = 0.45, wspace: float = 0.3):
    """A Figure on an Agg canvas with margins in inches (fixed margins: a layout engine costs ~0.2 s a figure)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left / width, right=1 - right / width, bottom=bottom / height,
                        top=1 - top / height, hspace=hspace, wspace=wspace)
    return fig


def warm_up() -> None:
    """Draw and encode one tiny figure with the plots' fonts, so that the first real plot starts warm.

    A process's first drawing loads the font list and the font, fills the glyph caches and imports
    the PNG writer: 0.3–0.4 s on an idle 2-core machine (~1 s under load), paid by the first plot
    of every process. ``omnijax fit`` calls this in a thread while the fit runs (its compiled stages
    release the GIL), and the forked plotting child inherits the warm state.
    """
    import io

    fig = _figure(2.0, 1.6, left=0.4, bottom=0.4, top=0.3)
    ax = fig.subplots()
    ax.plot([0.0, 1.0], [0.0, 1.0], lw=0.5, label="model")
    ax.stairs([1.0], [0.0, 1.0], fill=True)
    ax.text(0.5, 0.5, "0.00", fontsize=6)
    ax.set_title("warm-up: rms 0.1 rad/s", fontsize=9, loc="left")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7)
    fig.suptitle("warm-up", fontsize=11)
    fig.savefig(io.BytesIO(), format="png")


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_POINTS))


def plot_series(path, time, measured, model, *, quantity: str, unit: str, names=None) -> Path | None:
    """Measured vs model over time per wheel: the residual over the whole log, both signals over a zoom.

    Returns None (nothing written) if there is no data.

    Arguments:
        path: PNG file to write.
        time: (T,) s.
        measured: (T, N) the measured signal (NaN where missing), in ``unit``.
        model: (T, N) the model's prediction, in ``unit``.
        quantity: what is plotted ("wheel speed", "torque"), for titles.
        unit: its unit ("rad/s", "N·m").
        names: N wheel or joint names for the panel titles (default wheel 0..N-1).
    """
    time = np.asarray(time, float)
    measured = np.asarray(measured, float)
    model = np.asarray(model, float)
    if measured.ndim == 1:
        measured, model = measured[:, None], model[:, None]
    if time.size == 0 or not (np.isfinite(measured).any() or np.isfinite(model).any()):
        return None
    n = measured.shape[1]
    k = _stride(time.size)
    # Right column: a ZOOM_S window in the middle of the log at full rate, where the noise and
    # the model's fit to each sample are visible (the whole log squeezes 100 Hz into pixels).
    middle = 0.5 * (time[0] + time[-1])
    zoom = (time >= middle - ZOOM_S / 2) & (time <= middle + ZOOM_S / 2)
    fig = _figure(13.0, 1.9 * n + 0.9, top=0.75, right=0.25, wspace=0.15)
    axes = fig.subplots(n, 2, sharex="col", squeeze=False, width_ratios=[2.2, 1.0])
    for i in range(n):
        ax, az = axes[i]
        resid = measured[:, i] - model[:, i]
        rms = float(np.sqrt(np.nanmean(resid**2))) if np.isfinite(resid).any() else float("nan")
        ax.plot(time[::k], resid[::k], lw=0.5, color="tab:blue")
        ax.axhline(0.0, color="k", lw=0.6)
        az.plot(time[zoom], measured[zoom, i], lw=0.7, color="0.4", label="measured")
        az.plot(time[zoom], model[zoom, i], lw=1.0, color="tab:orange", label="model")
        for a in (ax, az):
            a.grid(alpha=0.3)
        label = names[i] if names is not None and i < len(names) else f"wheel {i}"
        ax.set_ylabel(f"{unit}")
        ax.set_title(f"{label}: measured − model, rms {rms:.3g} {unit}", fontsize=9, loc="left")
    axes[0, 1].legend(loc="upper right", fontsize=7, ncols=2)
    axes[0, 1].set_title(f"measured and model, {ZOOM_S:g} s, every sample", fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    step = f" (left: one sample in {k})" if k > 1 else ""
    fig.suptitle(f"{quantity}: the fitted model against the log{step}", fontsize=11)
    fig.savefig(path)
    return Path(path)


def _normal_density(x: np.ndarray, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * (x / sigma) ** 2) / (sigma * math.sqrt(2.0 * math.pi))


def plot_residuals(path, residuals: dict, streams=()) -> Path | None:
    """Histograms of each stream's normalised residuals with the normal density of the assumed noise.

    Arguments:
        path: PNG file to write.
        residuals: {stream: (K,) residuals divided by the noise σ the fit weighted them with}
            (dimensionless): the spec's noise where it gives one, else the estimated noise; that
            noise is then the standard normal N(0, 1) drawn over the histogram.
        streams: the result's StreamResidual records; where a stream's noise was assumed and also
            estimated, the density at the estimated noise (σ = estimate / assumed) is drawn too.
    """
    residuals = {name: np.asarray(r, float).ravel() for name, r in residuals.items() if np.size(r)}
    if not residuals:
        return None
    info = {s.name: s for s in streams}
    n = len(residuals)
    cols = 2 if n in (2, 4) else min(n, 3)
    rows = math.ceil(n / cols)
    fig = _figure(4.0 * cols, 3.0 * rows + 0.5, left=0.5, hspace=0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    grid = np.linspace(-HIST_RANGE, HIST_RANGE, 400)
    for ax, (name, r) in zip(axes, residuals.items()):
        r = r[np.isfinite(r)]
        # np.histogram + one stairs artist: ax.hist draws a patch per bin, several times slower.
        counts, edges = np.histogram(np.clip(r, -HIST_RANGE, HIST_RANGE), bins=HIST_BINS,
                                     range=(-HIST_RANGE, HIST_RANGE), density=True)
        ax.stairs(counts, edges, fill=True, color="tab:blue", alpha=0.55, label=f"residuals ({r.size})")
        s = info.get(name)
        how = "estimated" if s is None or s.noise_assumed is None else "assumed"
        ax.plot(grid, _normal_density(grid, 1.0), color="k", lw=1.2, label=f"N(0, 1): the {how} noise")
        if s is not None and s.noise_assumed and s.noise_estimate and math.isfinite(s.noise_estimate):
            ratio = float(s.noise_estimate) / float(s.noise_assumed)
            if abs(ratio - 1.0) > 1e-3:
                ax.plot(grid, _normal_density(grid, ratio), color="tab:red", lw=1.0, ls="--",
                        label=f"estimated noise (×{ratio:.2f})")
        std = float(np.std(r)) if r.size else float("nan")
        ax.set_title(f"{name}: std {std:.2f}", fontsize=9, loc="left")
        ax.set_xlabel("residual / σ of its weight")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle("normalised residuals per stream", fontsize=11)
    fig.savefig(path)
    return Path(path)


def plot_validation(path, validation: dict | None) -> Path | None:
    """Prediction RMS on the held-out span next to each stream's noise floor (as their ratio).

    Arguments:
        path: PNG file to write.
        validation: FitResult.validation: {"fit_span_s": [t0, t1], "predict_span_s": [t2, t3],
            "streams": {stream: {"rms": float, "noise_floor": float, "unit": str}}}; None -> nothing.
    """
    if not validation or not validation.get("streams"):
        return None
    streams = validation["streams"]
    names = list(streams)
    ratios = []
    for name in names:
        floor = streams[name].get("noise_floor")
        ratios.append(streams[name]["rms"] / floor if floor else float("nan"))
    fig = _figure(max(5.0, 1.3 * len(names) + 2.0), 3.8, bottom=1.0, top=0.4)
    ax = fig.subplots()
    x = np.arange(len(names))
    bars = ax.bar(x, ratios, color=["tab:green" if r <= 1.5 else "tab:red" for r in ratios], alpha=0.75)
    ax.axhline(1.0, color="k", lw=1.0, ls="--", label="noise floor")
    for b, name in zip(bars, names):
        s = streams[name]
        floor = s.get("noise_floor")
        unit = s.get("unit", "")
        text = f"{s['rms']:.3g}\n/ {floor:.3g} {unit}" if floor else f"{s['rms']:.3g} {unit}"
        height = b.get_height() if math.isfinite(b.get_height()) else 0.0
        ax.annotate(text, (b.get_x() + b.get_width() / 2, height), ha="center", va="bottom", fontsize=7,
                    xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("prediction rms / noise floor")
    top = np.nanmax(ratios) if np.isfinite(ratios).any() else 1.0
    ax.set_ylim(0, max(1.6, 1.35 * top))
    f0, f1 = validation.get("fit_span_s", [float("nan")] * 2)
    p0, p1 = validation.get("predict_span_s", [float("nan")] * 2)
    ax.set_title(f"validation: fit {f0:.1f}–{f1:.1f} s, predict {p0:.1f}–{p1:.1f} s", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path)
    return Path(path)


def plot_correlation(path, names, correlation) -> Path | None:
    """The correlation matrix of the free parameters' estimates as a heat map (None if < 2 free)."""
    c = np.asarray(correlation, float)
    if c.ndim != 2 or c.shape[0] < 2:
        return None
    n = c.shape[0]
    size = min(12.0, 2.5 + 0.45 * n)
    fig = _figure(size + 1.0, size, left=1.4, bottom=1.4, top=0.4, right=0.3)
    ax = fig.subplots()
    image = ax.imshow(c, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), list(names), rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(n), list(names), fontsize=7)
    if n <= 14:
        for i in range(n):
            for j in range(n):
                if math.isfinite(c[i, j]):
                    ax.text(j, i, f"{c[i, j]:.2f}", ha="center", va="center", fontsize=6,
                            color="w" if abs(c[i, j]) > 0.6 else "k")
    fig.colorbar(image, ax=ax, shrink=0.8, label="correlation")
    ax.set_title("correlation of the estimates (free parameters)", fontsize=10)
    fig.savefig(path)
    return Path(path)


def _jobs(result, out_dir: Path, joint_names) -> list:
    """The plots of a result as (callable, kwargs) pairs, in file order."""
    series = result.series or {}
    jobs = []
    time = series.get("time")
    if time is not None:
        if "wheel_speed_measured" in series and "wheel_speed_model" in series:
            jobs.append((plot_series, dict(path=out_dir / "wheel_speeds.png", time=time,
                                           measured=series["wheel_speed_measured"], model=series["wheel_speed_model"],
                                           quantity="wheel speed", unit="rad/s", names=joint_names)))
        if "torque_measured" in series and "torque_model" in series:
            jobs.append((plot_series, dict(path=out_dir / "torques.png", time=time, measured=series["torque_measured"],
                                           model=series["torque_model"], quantity="wheel torque", unit="N·m",
                                           names=joint_names)))
    residuals = {k.split("/", 1)[1]: v for k, v in series.items() if k.startswith("residual/")}
    jobs.append((plot_residuals, dict(path=out_dir / "residuals.png", residuals=residuals, streams=result.residuals)))
    jobs.append((plot_validation, dict(path=out_dir / "validation.png", validation=result.validation)))
    jobs.append((plot_correlation, dict(path=out_dir / "correlation.png", names=result.free_names,
                                        correlation=result.correlation)))
    return jobs


def _forked(jobs) -> int | None:
    """Run ``jobs`` in a forked child (POSIX); its pid, or None where there is no fork.

    The child draws with matplotlib and numpy only, never with JAX (whose threads a fork does
    not copy), and ends with ``os._exit``. JAX warns about any fork; that warning is silenced
    here for this one.
    """
    import os
    import warnings

    if not hasattr(os, "fork"):
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pid = os.fork()
    if pid == 0:  # the child
        status = 0
        try:
            for function, kwargs in jobs:
                function(**kwargs)
        except BaseException:  # noqa: BLE001 - the parent redraws what the child could not
            status = 1
        os._exit(status)
    return pid


def write_plots(result, out_dir, *, joint_names=None, parallel: bool = False) -> list[Path]:
    """Write the PNG plots of ``result`` into ``out_dir`` and return the files written.

    Files: wheel_speeds.png and torques.png (measured vs model per wheel over time),
    residuals.png (histograms of the normalised residuals of each stream), validation.png
    (held-out prediction error vs noise floor) and correlation.png; a plot whose data the result
    lacks is skipped.

    Arguments:
        result: a FitResult (uses ``series``, ``residuals``, ``validation``, ``free_names``,
            ``correlation``).
        out_dir: folder to write into (created).
        joint_names: N joint names for the panel titles.
        parallel: draw the two time-series plots in a forked process while this one draws the
            others (POSIX; matplotlib is single-threaded, and on two cores this halves the 3–4 s
            the five plots of a 10-minute log take). ``omnijax fit`` sets it.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(result, out_dir, joint_names)
    child = [job for job in jobs if job[0] is plot_series] if parallel else []
    mine = [job for job in jobs if job not in child] if child else jobs
    pid = _forked(child) if child else None
    if pid is None:
        mine = jobs
    written = {id(job): function(**kwargs) for job in mine for function, kwargs in [job]}
    if pid is not None:
        import os

        _, status = os.waitpid(pid, 0)
        for job in child:
            path = Path(job[1]["path"])
            written[id(job)] = path if status == 0 and path.is_file() else job[0](**job[1])
    return [written[id(job)] for job in jobs if written.get(id(job)) is not None]
