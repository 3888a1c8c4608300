"""``fit.mcap``: a fit written back as MCAP on the log's own clock, to open beside the raw data.

``omnijax fit --mcap-out`` writes it into the output folder. Channels (JSON messages with a
JSON schema, which Foxglove and the mcap tools read without ROS), each message stamped as
the log is (``Log.time_origin_ns`` + the stream's time):

- ``/omnijax/wheel_speed`` and ``/omnijax/wheel_torque``: per wheel sample, the measured and
  the fitted model's values (rad/s, N·m; ``null`` where the model has no data), on the wheel
  clock;
- ``/omnijax/residual/<channel>`` (``pose_position``, ``pose_heading``, ``impulse_force``,
  ``impulse_moment``, ...): each row's residual in the channel's unit and whitened by the
  noise the fit weighted it with, on the stream's clock (the pose's, or the middle of each
  impulse window on the wheel clock).

Metadata ``omnijax.fit``: every parameter's estimate, standard error and unit, the verdict and
the warnings; the report body itself is attached as ``report.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["write_fit_mcap", "TOPIC_PREFIX"]

TOPIC_PREFIX = "/omnijax"


def _stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _schema(title: str, fields: dict) -> bytes:
    properties = {"timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                                  "nsec": {"type": "integer"}}}}
    properties.update(fields)
    return json.dumps({"title": title, "type": "object", "properties": properties}).encode()


def _floats(row) -> list:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(row, float).ravel()]


def write_fit_mcap(path, result, log, report: Mapping) -> Path:
    """Write ``result`` (a FitResult of ``log``) and its ``report`` body to the MCAP file ``path``.

    Arguments:
        path: the file to write (replaced).
        result: the fit's ``FitResult`` (its ``series`` hold the model and residual rows).
        log: the ``omnijax.logs.Log`` it was fitted on (its clock origin and joint names).
        report: the report body (``report.build_report``, JSON-safe).
    """
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    origin = int(getattr(log, "time_origin_ns", 0) or 0)
    names = list(getattr(log.joints, "names", ()) or ())
    series = result.series
    wheel_fields = {"joint_names": {"type": "array", "items": {"type": "string"}},
                    "measured": {"type": "array", "items": {"type": ["number", "null"]}},
                    "model": {"type": "array", "items": {"type": ["number", "null"]}}}
    residual_fields = {"values": {"type": "array", "items": {"type": ["number", "null"]}},
                       "whitened": {"type": "array", "items": {"type": ["number", "null"]}},
                       "unit": {"type": "string"}}
    messages = []  # (log_time ns, channel key, payload)
    t = np.asarray(series.get("time", []), float)
    for key, measured, model in (("wheel_speed", "wheel_speed_measured", "wheel_speed_model"),
                                 ("wheel_torque", "torque_measured", "torque_model")):
        if measured not in series:
            continue
        for k in range(len(t)):
            ns = origin + int(round(t[k] * 1e9))
            messages.append((ns, key, {"timestamp": _stamp(ns), "joint_names": names,
                                       "measured": _floats(series[measured][k]), "model": _floats(series[model][k])}))
    units = {s.name: (s.unit, s.noise_estimate) for s in result.residuals}
    for name, (unit, sigma) in units.items():
        rows, times = series.get(f"residual_rows/{name}"), series.get(f"residual_time/{name}")
        if rows is None or times is None:
            continue
        for k in range(len(times)):
            ns = origin + int(round(float(times[k]) * 1e9))
            values = np.asarray(rows[k], float)
            messages.append((ns, f"residual/{name}", {"timestamp": _stamp(ns), "values": _floats(values),
                                                      "whitened": _floats(values / sigma if sigma else values),
                                                      "unit": unit}))
    messages.sort(key=lambda m: m[0])
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="omnijax")
        channels = {}
        for key in dict.fromkeys(m[1] for m in messages):
            wheel = key in ("wheel_speed", "wheel_torque")
            schema = writer.register_schema(f"omnijax.{'WheelModel' if wheel else 'Residual'}", "jsonschema",
                                            _schema(key, wheel_fields if wheel else residual_fields))
            channels[key] = writer.register_channel(f"{TOPIC_PREFIX}/{key}", "json", schema)
        for sequence, (ns, key, payload) in enumerate(messages):
            writer.add_message(channels[key], ns, json.dumps(payload, allow_nan=False).encode(), ns, sequence)
        metadata = {"converged": str(bool(result.converged)).lower(), "message": str(result.message),
                    "warnings": json.dumps(list(report.get("warnings", [])), ensure_ascii=False),
                    "log": str(getattr(log, "source", "") or "")}
        for p in result.parameters:
            reported = p.identifiable or not p.free
            value = p.value if reported and math.isfinite(p.value) else None
            error = p.standard_error if reported and p.standard_error is not None and math.isfinite(
                p.standard_error) else None
            metadata[p.name] = json.dumps({"value": value, "standard_error": error, "unit": p.unit, "free": p.free,
                                           "identifiable": p.identifiable}, allow_nan=False)
        writer.add_metadata("omnijax.fit", metadata)
        body = json.dumps(report, ensure_ascii=False, allow_nan=False).encode()
        writer.add_attachment(create_time=0, log_time=messages[0][0] if messages else origin, name="report.json",
                              media_type="application/json", data=body)
        writer.finish()
    return path
