"""The result of a fit: estimates, uncertainty, residual statistics, diagnostics (the contract's FitResult)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from omnijax.robot import Robot

__all__ = ["ParameterEstimate", "StreamResidual", "Identifiability", "FitResult"]


@dataclasses.dataclass(frozen=True)
class ParameterEstimate:
    """One scalar parameter: its estimate, standard error (None where not identifiable), start value,
    and its 95 % interval (Student's t with the standard error's degrees of freedom).

    ``name`` is e.g. "mass", "wheel_radius[0]", "rolling_friction" (shared) or
    "rolling_friction[2]" (per wheel), "time_offset"; ``unit`` its SI unit.
    """

    name: str
    value: float
    standard_error: float | None
    initial: float
    free: bool
    identifiable: bool
    unit: str
    truth: float | None = None
    bound: str | None = None  # "lower" or "upper": the estimate sits on that bound of the spec or of its sign
    # The standard error's own degrees of freedom (Satterthwaite, over the independent units its
    # variance was estimated from; inf where it rests on the whole log's autocovariances or on a
    # model; None without a standard error), and the 95 % interval value ± t_0.975(ν) s.e.
    degrees_of_freedom: float | None = None
    interval_95: tuple[float, float] | None = None


@dataclasses.dataclass(frozen=True)
class StreamResidual:
    """Statistics of one residual stream at the optimum (in the stream's unit, before whitening).

    ``noise_estimate`` is the noise standard deviation the residuals imply, ``noise_assumed`` the
    one the spec gave (None: estimated), ``lag1_autocorrelation`` that of consecutive residuals.
    """

    name: str
    unit: str
    count: int
    rms: float
    mean: float
    noise_estimate: float
    noise_assumed: float | None
    lag1_autocorrelation: float
    lag1_per_axis: tuple[float, ...] = ()


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """Rank and conditioning of the (relative-scaled) information matrix, and what it cannot see.

    ``unidentified`` lists directions the data do not pin down, each
    {"eigenvalue": float, "direction": {name: weight}}; ``warnings`` says it in plain words.
    ``dependencies`` lists, for each fixed parameter with a stated uncertainty, how far it moves
    the estimates: {"fixed": name, "uncertainty": value, "shifts": {estimate: shift in its
    standard errors (before widening)}}.
    """

    rank: int
    n_free: int
    condition_number: float
    unidentified: tuple[dict, ...]
    warnings: tuple[str, ...]
    dependencies: tuple[dict, ...] = ()


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    return value


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Everything a fit found; ``to_dict()`` is the body of report.json (all but ``series``)."""

    parameters: tuple[ParameterEstimate, ...]
    robot: Robot
    free_names: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    covariance_method: str
    residuals: tuple[StreamResidual, ...]
    identifiability: Identifiability
    converged: bool
    iterations: int
    cost: float
    message: str
    method: str
    validation: dict | None
    timings: dict
    series: dict = dataclasses.field(repr=False, default_factory=dict)
    # The model-adequacy checks (``omnijax.identify.adequacy``): {check, subject, value, limit, passed}.
    adequacy: tuple = ()
    # SysId feedforward gains (``omnijax.export.formats.feedforward_gains``) where the effort is a
    # voltage or duty or a motor constant was fitted: what such a log fixes even where the
    # torque's scale, and with it M, J and J_w, is not in the data. None otherwise.
    feedforward: dict | None = None

    def estimate(self, name: str) -> float:
        """The estimate of the scalar parameter ``name`` (e.g. "mass", "wheel_radius[1]")."""
        for p in self.parameters:
            if p.name == name:
                return p.value
        raise KeyError(f"no parameter {name!r}; have {', '.join(p.name for p in self.parameters)}")

    def parameter(self, name: str) -> ParameterEstimate:
        """The :class:`ParameterEstimate` called ``name``."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"no parameter {name!r}; have {', '.join(p.name for p in self.parameters)}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every field but ``series`` (arrays as lists, the robot's leaves as lists)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "series":
                continue
            value = getattr(self, f.name)
            if f.name == "robot":
                value = {g.name: np.asarray(getattr(value, g.name)).tolist() for g in dataclasses.fields(value)}
            out[f.name] = _jsonable(value)
        return out
