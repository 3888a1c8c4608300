"""``report.html``: one self-contained page a person reads after a fit (plots embedded).

Built from the report body (``report.build_report``, the same dict as ``report.json``), so the
page and the JSON never disagree. Sections, in the order a person needs them: the verdict and
the warnings, the estimates (with errors, and the truth where known), the model-adequacy
checks, the residuals per stream, the validation, the free run, the correlations of the free parameters,
the plots (PNG, base64-embedded: the file can be mailed or attached to a ticket on its own),
and the log and spec it came from.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path
from typing import Mapping

__all__ = ["render", "write_html", "SECTIONS"]

SECTIONS = ("verdict", "warnings", "estimates", "adequacy", "residuals", "validation", "free_run", "correlation",
            "plots", "source")

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 70em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; } td, th { padding: 0.2em 0.7em; border-bottom: 1px solid #eee; }
th { text-align: left; background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.ok { color: #176117; } .bad { color: #a31515; font-weight: 600; } .warn li { margin: 0.3em 0; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; } code { background: #f4f4f4; padding: 0 0.2em; }
"""


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _num(value, digits: int = 6) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return "—"
        return f"{value:.{digits}g}"
    return _e(value)


def _table(header, rows, numeric=()) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = []
        for k, cell in enumerate(row):
            cls = ' class="num"' if k in numeric else ""
            cells.append(f"<td{cls}>{cell}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _section(name: str, title: str, content: str) -> str:
    return f'<section id="{name}"><h2>{_e(title)}</h2>{content}</section>'


def render(report: Mapping, plots: Mapping[str, Path] | None = None) -> str:
    """The page for one report body; ``plots`` {file name: path} are embedded as PNG data URIs."""
    log_path = (report.get("log") or {}).get("path") or "(in memory)"
    converged = bool(report.get("converged"))
    warnings = list(report.get("warnings") or [])
    verdict = ("converged" if converged else "NOT CONVERGED") + f" after {report.get('iterations')} iterations"
    status_class = "ok" if converged and not warnings else "bad"
    parts = [f"<h1>omnijax fit: {_e(Path(str(log_path)).name)}</h1>",
             _section("verdict", "Verdict",
                      f'<p class="{status_class}">{_e(verdict)}; {len(warnings)} warning(s)</p>'
                      f"<p>{_e(report.get('message', ''))}</p><p>{_e(report.get('method', ''))}</p>")]
    parts.append(_section("warnings", "Warnings",
                          '<ul class="warn">' + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul>"
                          if warnings else '<p class="ok">none</p>'))

    rows = []
    for p in report.get("parameters") or []:
        note = "fixed" if not p.get("free") else ("NOT IDENTIFIABLE" if not p.get("identifiable") else
                                                     (f"at its {p['bound']} bound" if p.get("bound") else ""))
        error = p.get("error_percent")
        z = None
        if p.get("truth") is not None and p.get("value") is not None and p.get("standard_error"):
            z = (p["value"] - p["truth"]) / p["standard_error"]
        interval = p.get("interval_95")
        span = f"{_num(interval[0], 8)} … {_num(interval[1], 8)}" if interval else ""
        rows.append([_e(p.get("name")), _num(p.get("value"), 8), _num(p.get("standard_error"), 3), span,
                     _e(p.get("unit", "")), _num(p.get("truth"), 8), _num(error, 3), _num(z, 3), _e(note)])
    parts.append(_section("estimates", "Estimates", _table(
        ["parameter", "estimate", "± s.e.", "95 % interval", "unit", "truth", "error %", "error / s.e.", "note"], rows,
        numeric={1, 2, 3, 5, 6, 7}) + f"<p>standard errors: {_e(report.get('covariance_method', ''))}; "
        "95 % intervals: ± Student's t at each standard error's degrees of freedom</p>"))

    checks = report.get("adequacy") or []
    rows = [[_e(a.get("check")), _e(a.get("subject")), _num(a.get("value"), 3),
             _e(a.get("limit") if isinstance(a.get("limit"), list) else _num(a.get("limit"), 3)),
             '<span class="ok">pass</span>' if a.get("passed") else '<span class="bad">FAIL</span>'] for a in checks]
    parts.append(_section("adequacy", "Model-adequacy checks",
                          _table(["check", "subject", "value", "limit", "verdict"], rows, numeric={2})
                          if rows else "<p>no checks ran</p>"))

    rows = [[_e(s.get("name")), _e(s.get("unit", "")), _num(s.get("count")), _num(s.get("rms"), 3),
             _num(s.get("noise_estimate"), 3), "estimated" if s.get("noise_assumed") is None else _num(s["noise_assumed"], 3),
             ", ".join(f"{v:+.2f}" for v in s.get("lag1_per_axis") or [])] for s in report.get("residuals") or []]
    parts.append(_section("residuals", "Residuals per stream", _table(
        ["stream", "unit", "count", "rms", "noise est.", "noise assumed", "lag-1 per axis"], rows, numeric={2, 3, 4})))

    validation = report.get("validation")
    if validation:
        f0, f1 = validation.get("fit_span_s", [None, None])
        p0, p1 = validation.get("predict_span_s", [None, None])
        rows = [[_e(name), _e(v.get("unit", "")), _num(v.get("rms"), 3), _num(v.get("noise_floor"), 3),
                 _num(v["rms"] / v["noise_floor"], 3) if v.get("noise_floor") else "—"]
                for name, v in (validation.get("streams") or {}).items()]
        content = (f"<p>fit on {_num(f0, 4)}–{_num(f1, 4)} s, predict {_num(p0, 4)}–{_num(p1, 4)} s</p>"
                   + _table(["stream", "unit", "prediction rms", "noise floor", "ratio"], rows, numeric={2, 3, 4}))
    else:
        content = "<p>no validation (validation_fraction = 0)</p>"
    parts.append(_section("validation", "Validation", content))

    runs = [a for a in checks if a.get("check") == "free_run"]
    rows = [[_e(a.get("subject")), _e(a.get("unit", "")), _num(a.get("rms"), 3), _num(a.get("floor"), 3),
             _num(a.get("value"), 3), '<span class="ok">pass</span>' if a.get("passed") else '<span class="bad">FAIL</span>']
            for a in runs]
    content = ((f"<p>the fitted model run open-loop from measured states under the logged torques, from "
                f"{_num(runs[0].get('starts'))} starts; the noise alone is what the start state's, the torques' and "
                "the measurement's noise would give</p>"
                + _table(["prediction", "unit", "error rms", "noise alone", "ratio", "verdict"], rows, numeric={2, 3, 4}))
               if rows else "<p>no free run (the log has too few stretches without a gap, or no pose)</p>")
    parts.append(_section("free_run", "Free run", content))

    names = report.get("free_names") or []
    matrix = report.get("correlation") or []
    rows = [[_e(names[i])] + [_num(c, 2) for c in row] for i, row in enumerate(matrix) if i < len(names)]
    parts.append(_section("correlation", "Correlation of the free parameters",
                          _table([""] + list(names), rows, numeric=set(range(1, len(names) + 1)))
                          if rows else "<p>no free parameter reported</p>"))

    images = []
    for name, path in (plots or {}).items():
        data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
        images.append(f'<figure><img alt="{_e(name)}" src="data:image/png;base64,{data}">'
                      f"<figcaption>{_e(name)}</figcaption></figure>")
    parts.append(_section("plots", "Plots", "".join(images) if images else "<p>no plots (--no-plots)</p>"))

    spec = report.get("spec") or {}
    notes = (report.get("log") or {}).get("notes") or []
    parts.append(_section("source", "Log and spec",
                          f"<p>log: <code>{_e(log_path)}</code><br>spec: <code>{_e(spec.get('path', ''))}</code><br>"
                          f"omnijax {_e(report.get('omnijax_version', ''))}</p>"
                          + ("<ul>" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>" if notes else "")))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>omnijax fit: {_e(Path(str(log_path)).name)}</title><style>{_STYLE}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")


def write_html(report: Mapping, path, plots: Mapping[str, Path] | None = None) -> Path:
    """Write :func:`render`'s page to ``path`` (UTF-8) and return the path."""
    path = Path(path)
    path.write_text(render(report, plots), encoding="utf-8")
    return path
