"""The human and machine reports of a fit: the printed table, plain-words warnings, report.json.

Everything here reads a :class:`omnijax.identify.FitResult` (the fields of the identification
contract) and touches neither JAX nor matplotlib, so it is cheap to import.

The table prints one row per scalar parameter: the estimate ± its standard error, rounded to the
standard error's second significant digit, with its unit; fixed parameters say "fixed", and
parameters the data cannot identify say "not identifiable" instead of a number. Where a truth is
known (``truth.json`` named by the spec, or ``ParameterEstimate.truth``) the truth, the error in %
and the error in standard errors are printed beside each estimate.
"""

from __future__ import annotations

import json
import math
import platform
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from omnijax.errors import InputError

__all__ = [
    "REPORT_SCHEMA",
    "load_truth",
    "truth_parameters",
    "flatten_parameters",
    "truth_values",
    "format_value",
    "format_table",
    "format_residuals",
    "format_summary",
    "format_warnings",
    "build_report",
    "write_report",
    "to_json_safe",
]

# Version of the report.json layout (bumped when keys move), so downstream scripts can check it.
REPORT_SCHEMA = 1
# Digits of the standard error kept in the table: two significant digits is the usual rule
# (one hides a factor ~2 of rounding in the uncertainty, three pretend a precision it lacks).
SE_DIGITS = 2
# Estimates with |value| outside [1e-3, 1e5) print as (m ± s)e±k so columns stay narrow.
SCI_LOW, SCI_HIGH = 1e-3, 1e5


# ---------------------------------------------------------------------------------------------
# truth.json
# ---------------------------------------------------------------------------------------------

def flatten_parameters(parameters: Mapping[str, Any]) -> dict[str, float]:
    """A flat {scalar name: value} from a {name: scalar or list} mapping ("wheel_radius" -> "wheel_radius[0]", ...).

    Arguments:
        parameters: mapping of parameter names to floats, or to 1-D lists of floats (per wheel).
            Nested mappings and non-numbers are skipped (a truth file may carry extra context).
    """
    flat: dict[str, float] = {}
    for name, value in parameters.items():
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)):
            flat[str(name)] = float(value)
        elif isinstance(value, (list, tuple)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            for i, v in enumerate(value):
                flat[f"{name}[{i}]"] = float(v)
    return flat


def load_truth(path) -> dict[str, float]:
    """The true parameters of a simulated log from its truth.json, flattened to scalar names.

    Arguments:
        path: a JSON file with a "parameters" object ({"mass": 12.0, "wheel_radius": [0.05, ...]}),
            or, as :func:`omnijax.synthetic.make_log` writes it, a "robot" object of the same
            form (its geometry lists are skipped where no parameter has their name).

    Raises:
        InputError: the file is missing, is not JSON, or has neither object.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise InputError(f"truth file {path}: cannot read it ({error.strerror or error})") from None
    try:
        body = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f"truth file {path}: not JSON (line {error.lineno}: {error.msg})") from None
    return truth_parameters(body, f"truth file {path}")


def truth_parameters(body, source: str = "truth") -> dict[str, float]:
    """:func:`load_truth` of an already parsed truth object (``synthetic.make_log``'s truth dict).

    Arguments:
        body: the parsed JSON object.
        source: how an error names it.

    Raises:
        InputError: ``body`` has neither a "parameters" nor a "robot" object.
    """
    table = None
    if isinstance(body, dict):
        table = body.get("parameters") if isinstance(body.get("parameters"), dict) else body.get("robot")
    if not isinstance(table, dict):
        got = type(body).__name__ if not isinstance(body, dict) else "keys " + ", ".join(sorted(body)[:8])
        raise InputError(f"{source}: expected an object with a \"parameters\" (or \"robot\") "
                         f"object, got {got}")
    flat = flatten_parameters(table)
    import types

    from omnijax.identify.parameters import geometry_values

    position = table.get("wheel_position")
    try:  # the layout lengths of the true wheel positions, for a fit that frees them
        lengths = geometry_values(types.SimpleNamespace(wheel_position=np.asarray(position, float)))
    except (TypeError, ValueError, IndexError):
        lengths = {}
    for name, value in lengths.items():
        if name not in table and np.ndim(position) == 2 and np.shape(position)[1] == 2:
            flat.update(flatten_parameters({name: np.asarray(value).tolist()}))
    # synthetic's truth.json keeps the clock offset apart: joint clock minus pose clock, the
    # sign of the fit's time_offset (omnijax.identify.kinematic, omnijax.signals.resample).
    offset = body.get("clock_offset_s")
    if "time_offset" not in flat and isinstance(offset, (int, float)) and not isinstance(offset, bool):
        flat["time_offset"] = float(offset)
    # ... and the sensors' and motors' truth in their own tables, under the fit's names
    sensors = body.get("sensor_parameters")
    lever = sensors.get("imu_lever_arm") if isinstance(sensors, dict) else None
    if isinstance(lever, list) and len(lever) == 2:
        flat.setdefault("imu_lever_x", float(lever[0]))
        flat.setdefault("imu_lever_y", float(lever[1]))
    effort = body.get("effort")
    if isinstance(effort, dict):
        for key, name in (("torque_constant", "torque_constant"), ("resistance", "resistance"),
                          ("back_emf", "back_emf"), ("offset", "effort_offset")):
            if key in effort and name not in flat:
                flat.update(flatten_parameters({name: effort[key]}))
    return flat


def _lookup(truth: Mapping[str, float], name: str) -> float | None:
    """``truth[name]``; else a shared truth for a per-wheel name, or a per-wheel truth that is one value for a shared name."""
    if name in truth:
        return truth[name]
    base, _, index = name.partition("[")
    if index:
        return truth.get(base)
    per_wheel = [v for k, v in truth.items() if k.startswith(base + "[")]
    if per_wheel and max(per_wheel) == min(per_wheel):
        return per_wheel[0]
    return None


def truth_values(result, truth: Mapping[str, float] | None = None) -> dict[str, float]:
    """{parameter name: true value} for the parameters of ``result`` that have one.

    ``ParameterEstimate.truth`` wins where set; otherwise ``truth`` (a flat mapping, e.g. from
    :func:`load_truth`) by the parameter's name.
    """
    values: dict[str, float] = {}
    for p in result.parameters:
        t = getattr(p, "truth", None)
        if t is None and truth is not None:
            t = _lookup(truth, p.name)
        if t is not None and math.isfinite(float(t)):
            values[p.name] = float(t)
    return values


# ---------------------------------------------------------------------------------------------
# Text
# ---------------------------------------------------------------------------------------------

def _exponent(x: float) -> int:
    return int(math.floor(math.log10(abs(x)))) if x != 0 and math.isfinite(x) else 0


def format_value(value: float, standard_error: float | None = None) -> tuple[str, str]:
    """The estimate and its standard error as two strings, rounded to the error's 2nd digit.

    Arguments:
        value: the estimate (any unit).
        standard_error: its standard error (same unit), or None / non-finite when there is none.

    >>> format_value(12.03456, 0.02134)
    ('12.035', '0.021')
    >>> format_value(0.0012346, 0.0000321)
    ('1.235e-03', '0.032e-03')
    >>> format_value(3.0, None)
    ('3', '')
    """
    value = float(value)
    has_se = standard_error is not None and math.isfinite(float(standard_error)) and standard_error > 0
    if not math.isfinite(value):
        return (str(value), "")
    scale = _exponent(value)
    sci = value != 0 and not (SCI_LOW <= abs(value) < SCI_HIGH)
    if not has_se:
        return (f"{value:.6g}", "")
    se = float(standard_error)
    # Decimal place of the error's last kept digit, relative to the value's scale when scientific.
    last = _exponent(se) - (SE_DIGITS - 1)
    if sci:
        decimals = max(0, scale - last)
        m, s = value / 10.0**scale, se / 10.0**scale
        # The error shares the estimate's exponent so both read in the same unit.
        return (f"{m:.{decimals}f}e{scale:+03d}", f"{s:.{decimals}f}e{scale:+03d}")
    decimals = max(0, -last)
    return (f"{value:.{decimals}f}", f"{se:.{decimals}f}")


def _plain(value: float, like: float) -> str:
    """``value`` without an error, in scientific form where ``like`` (the estimate) prints that way."""
    sci = like != 0 and not (SCI_LOW <= abs(like) < SCI_HIGH)
    return f"{value:.4e}" if sci else f"{value:.6g}"


def _status(p) -> str:
    if not p.free:
        return "fixed"
    if not p.identifiable:
        return "NOT IDENTIFIABLE"
    return ""


def _table(rows: list[list[str]], right: set[int]) -> str:
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = []
    for k, row in enumerate(rows):
        cells = [cell.rjust(widths[c]) if c in right else cell.ljust(widths[c]) for c, cell in enumerate(row)]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_table(result, truth: Mapping[str, float] | None = None) -> str:
    """The table of estimates ± standard error with units (and truth, error % and error / s.e.).

    Arguments:
        result: a FitResult.
        truth: flat {parameter name: true value} (see :func:`load_truth`); None for no truth
            columns unless the result's parameters carry their own ``truth``.
    """
    truths = truth_values(result, truth)
    with_truth = bool(truths)
    header = ["parameter", "estimate", "± s.e.", "unit"]
    if with_truth:
        header += ["truth", "error %", "error/s.e."]
    header += ["note"]
    rows = [header]
    for p in result.parameters:
        identified = p.free and p.identifiable
        se = p.standard_error if identified else None
        if p.free and not p.identifiable:
            # No number: the data do not pin it down, and printing one would invite its use.
            value_text, se_text = "—", ""
        else:
            value_text, se_text = format_value(p.value, se)
            se_text = f"± {se_text}" if se_text else ""
        row = [p.name, value_text, se_text, p.unit or "-"]
        if with_truth:
            t = truths.get(p.name)
            if t is None:
                row += ["", "", ""]
            else:
                # The truth rounded like the estimate, so the two columns read alike.
                row.append(format_value(t, se if se else None)[0] if se else _plain(t, p.value))
                if p.free and not p.identifiable:
                    row += ["", ""]
                else:
                    row.append(f"{100.0 * (p.value - t) / t:+.2f}" if t != 0 else "")
                    row.append(f"{(p.value - t) / se:+.1f}" if se else "")
        note = _status(p)
        if p.free and p.identifiable and se is None:
            note = "no standard error"
        row.append(note)
        rows.append(row)
    right = {1, 2} | ({4, 5, 6} if with_truth else set())
    return _table(rows, right)


def format_residuals(result) -> str:
    """A table of residual statistics per stream: count, RMS, mean, noise estimated vs assumed, lag-1 autocorrelation."""
    rows = [["stream", "unit", "count", "rms", "mean", "noise est.", "noise assumed", "lag-1 corr."]]
    for s in result.residuals:
        assumed = "estimated" if s.noise_assumed is None else f"{s.noise_assumed:.3g}"
        rows.append([
            s.name, s.unit or "-", str(int(s.count)), f"{s.rms:.3g}", f"{s.mean:+.2g}",
            f"{s.noise_estimate:.3g}", assumed, f"{s.lag1_autocorrelation:+.2f}",
        ])
    return _table(rows, {2, 3, 4, 5, 6, 7})


def format_warnings(result) -> list[str]:
    """Plain-words warnings: the identifiability warnings, then a line per unidentified direction not already named."""
    ident = result.identifiability
    lines = [str(w) for w in ident.warnings]
    named = " ".join(lines)
    for direction in ident.unidentified:
        weights = direction.get("direction", {})
        top = sorted(weights.items(), key=lambda kv: -abs(kv[1]))[:3]
        # A direction dominated by a parameter a warning already names is that warning's subject
        # (a whole-word match: "wheel_inertia" does not name "inertia").
        if not top or re.search(rf"(?<![\w\[]){re.escape(top[0][0])}(?![\w\[])", named):
            continue
        combo = " ".join(f"{w:+.2f}·{name}" for name, w in top)
        lines.append(
            f"the data do not constrain the combination {combo} (information eigenvalue "
            f"{direction.get('eigenvalue', float('nan')):.2g}); those of them marked NOT IDENTIFIABLE are "
            f"estimated within their bounds but not reported, and the others' errors include this direction"
        )
    if ident.rank < ident.n_free and not lines:
        lines.append(
            f"the information matrix has rank {ident.rank} of {ident.n_free} free parameters: "
            f"{ident.n_free - ident.rank} direction(s) cannot be identified from this log"
        )
    return lines


def format_feedforward(result) -> str:
    """A table of the SysId feedforward gains per body axis and wheel (kS, kV, kA ± s.e.), or ""."""
    gains = getattr(result, "feedforward", None)
    if not gains:
        return ""
    rows = [["axis", "wheel", "kS", "kV", "kA"]]
    for axis, entry in gains["axes"].items():
        for i, wheel in enumerate(gains["wheels"]):
            cells = []
            for key in ("kS", "kV", "kA"):
                value = entry[key]["value"][i]
                errors = entry[key]["standard_error"]
                text, se = format_value(value, errors[i] if errors is not None and errors[i] else None)
                cells.append(f"{text} ± {se}" if se else text)
            rows.append([axis, wheel, *cells])
    first = gains["axes"][next(iter(gains["axes"]))]
    units = ", ".join(f"{key} {first[key]['unit']}" for key in ("kS", "kV", "kA"))
    return f"feedforward gains ({gains['model'].split(':')[0]}; {units}; yaw in rad):\n" + _table(rows, {2, 3, 4})


FEW_UNITS_DOF = 100  # below this, t_0.975 exceeds the normal quantile by over 1 %: the report says so


def format_few_units(result) -> str:
    """A line naming the standard errors estimated from few independent units, with their degrees
    of freedom and the t factor of their 95 % interval ("" when there are none)."""
    few = [p for p in result.parameters  # an interval: a reported estimate with a standard error
           if p.interval_95 is not None and p.standard_error and p.degrees_of_freedom < FEW_UNITS_DOF]
    if not few:
        return ""
    items = ", ".join(f"{p.name} ν = {p.degrees_of_freedom:.1f} (±{(p.interval_95[1] - p.value) / p.standard_error:.2f} s.e.)"
                      for p in few)
    return ("95 % intervals: Student's t where a standard error rests on few independent units (the odometry's "
            f"windows, a short log's chunks): {items}")


def format_summary(result, truth: Mapping[str, float] | None = None) -> str:
    """The full text report: convergence line, the estimates table, residuals, validation, free run."""
    ident = result.identifiability
    head = (
        f"{'converged' if result.converged else 'NOT CONVERGED'} after {result.iterations} iterations "
        f"({result.method}); cost {result.cost:.6g}; {result.message}"
    ).rstrip("; ")
    parts = [head, "", format_table(result, truth), ""]
    parts.append(
        f"standard errors: {result.covariance_method}; information rank {ident.rank}/{ident.n_free}, "
        f"condition number {ident.condition_number:.3g}"
    )
    few = format_few_units(result)
    if few:
        parts.append(few)
    feedforward = format_feedforward(result)
    if feedforward:
        parts += ["", feedforward]
    if result.residuals:
        parts += ["", "residuals per stream:", format_residuals(result)]
    val = result.validation
    if val:
        f0, f1 = val.get("fit_span_s", [float("nan")] * 2)
        p0, p1 = val.get("predict_span_s", [float("nan")] * 2)
        parts += ["", f"validation: fit on {f0:.1f}–{f1:.1f} s, predict {p0:.1f}–{p1:.1f} s"]
        rows = [["stream", "unit", "prediction rms", "noise floor", "ratio"]]
        for name, s in val.get("streams", {}).items():
            floor = s.get("noise_floor")
            ratio = f"{s['rms'] / floor:.2f}" if floor else ""
            rows.append([name, s.get("unit", "") or "-", f"{s['rms']:.3g}",
                         "" if floor is None else f"{floor:.3g}", ratio])
        if len(rows) > 1:
            parts.append(_table(rows, {2, 3, 4}))
    runs = [a for a in result.adequacy if a.get("check") == "free_run"]
    if runs:
        parts += ["", f"free run: the model open-loop from measured states under the logged torques "
                      f"({runs[0]['starts']} starts)"]
        rows = [["prediction", "unit", "error rms", "noise alone", "ratio"]]
        rows += [[a["subject"], a["unit"], f"{a['rms']:.3g}", f"{a['floor']:.3g}",
                  f"{a['value']:.2f}" + ("" if a["passed"] else " !")] for a in runs]
        parts.append(_table(rows, {2, 3, 4}))
    return "\n".join(parts)


# ---------------------------------------------------------------------------------------------
# report.json
# ---------------------------------------------------------------------------------------------

def to_json_safe(value):
    """``value`` with numpy arrays/scalars as lists/floats and NaN/±Inf as None (strict JSON)."""
    if isinstance(value, Mapping):
        return {str(k): to_json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json_safe(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, str):
        return value
    if hasattr(value, "tolist"):  # jax arrays
        return to_json_safe(np.asarray(value).tolist())
    return str(value)


def _spec_body(spec) -> dict:
    """What report.json records of the spec: its path, and its TOML text parsed, or its to_dict()."""
    source = getattr(spec, "source", None)
    body: dict[str, Any] = {"path": None if source is None else str(source)}
    to_dict = getattr(spec, "to_dict", None)
    if callable(to_dict):
        body["settings"] = to_dict()
    elif source is not None and Path(source).is_file():
        import tomllib

        with open(source, "rb") as f:
            body["settings"] = tomllib.load(f)
    return body


def _machine() -> dict:
    import os

    return {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count()}


def build_report(
    result,
    *,
    spec=None,
    log_path=None,
    log_notes: Iterable[str] = (),
    truth: Mapping[str, float] | None = None,
    timings: Mapping[str, float] | None = None,
    version: str | None = None,
    plots: Iterable[str] = (),
) -> dict:
    """The report.json body: ``result.to_dict()`` plus the spec, the log, the version, timings.

    Arguments:
        result: a FitResult.
        spec: the FitSpec that produced it (its ``source`` path and settings are recorded).
        log_path: the log file fitted.
        log_notes: the reader's notes about the log (``Log.notes``).
        truth: flat {parameter: true value}; adds "truth" and "error_percent" per parameter.
        timings: {stage: seconds} measured outside the fit (startup, read, report, plots, total);
            merged with ``result.timings`` under "timings".
        version: the omnijax version (default ``omnijax.__version__``).
        plots: file names of the plots written beside the report.
    """
    if version is None:
        from omnijax import __version__ as version
    body = to_json_safe(result.to_dict())
    truths = truth_values(result, truth)
    for entry, p in zip(body.get("parameters", []), result.parameters):
        if isinstance(entry, dict) and p.free and not p.identifiable:
            # The data do not pin it down: no number, so that none gets used (issue 4).
            entry["value"] = None
            entry["standard_error"] = None
        if isinstance(entry, dict) and p.name in truths:
            t = truths[p.name]
            entry["truth"] = t
            entry["error_percent"] = (
                to_json_safe(100.0 * (p.value - t) / t) if (t != 0 and p.identifiable) else None
            )
    all_timings = dict(to_json_safe(dict(result.timings)))
    all_timings.update(to_json_safe(dict(timings or {})))
    report = {
        "schema": REPORT_SCHEMA,
        "omnijax_version": version,
        "log": {"path": None if log_path is None else str(log_path), "notes": list(log_notes)},
        "spec": to_json_safe(_spec_body(spec)) if spec is not None else None,
        "warnings": format_warnings(result),
        "machine": _machine(),
        "plots": list(plots),
    }
    report.update({k: v for k, v in body.items() if k not in report})
    report["timings"] = all_timings
    return report


def write_report(report: Mapping, path) -> Path:
    """Write ``report`` as strict JSON (NaN -> null) to ``path`` and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_json_safe(report), indent=2, ensure_ascii=False, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")
    return path
