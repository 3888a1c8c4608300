"""Identification: a fit as pure functions of arrays (fit specs, problems, residual streams, one solver).

>>> from omnijax.identify import load_spec, fit   # doctest: +SKIP
>>> result = fit(read_log("data/omni3.mcap", spec.mapping), load_spec("fitting/omni3.toml"))  # doctest: +SKIP

A log and a spec become a :class:`FitProblem` (``build_problem``): a frozen pytree of the log's
streams on their clocks, padded to bucket sizes with masks. Every stage of the fit is a pure,
jitted function of it (``fitting.fit_core``); ``fit_many(logs, spec)`` maps those stages over a
stack of problems (the log axis sharded over ``jax.devices()``) and returns what ``fit``
returns for each. Residual streams are registry entries (``omnijax.identify.streams``): the
kinematic odometry, the dynamic wrench balance and the priors are built in. ``fit`` runs in
float64 (``jax.enable_x64`` around the fit only). See ``fitting/README.md`` for the spec's keys.
"""

from omnijax.identify.fitting import fit
from omnijax.identify.fleet import FleetInfo, fit_many
from omnijax.identify.problem import FitProblem, build_problem
from omnijax.identify.result import FitResult, Identifiability, ParameterEstimate, StreamResidual
from omnijax.identify.spec import FitSpec, load_spec
from omnijax.identify.streams import Stream, register, unregister

__all__ = ["load_spec", "fit", "fit_many", "FleetInfo", "FitSpec", "FitResult", "ParameterEstimate", "StreamResidual",
           "Identifiability", "FitProblem", "build_problem", "Stream", "register", "unregister"]
