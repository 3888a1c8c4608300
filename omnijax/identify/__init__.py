"""Identification: fit specs, residuals, solvers, uncertainty (issue 4).

>>> from omnijax.identify import load_spec, fit   # doctest: +SKIP
>>> result = fit(read_log("data/omni3.mcap", spec.mapping), load_spec("fitting/omni3.toml"))  # doctest: +SKIP

``fit_many(logs, spec)`` fits many logs at once (batched evaluations, the log axis sharded over
``jax.devices()``; on a single CPU device, where the batch is slower, one by one after checking
them all) and returns what ``fit`` returns for each. ``fit`` runs in float64
(``jax.enable_x64`` around the fit only). See ``fitting/README.md`` for
the spec's keys and :mod:`omnijax.identify.residuals` for the residuals.
"""

from omnijax.identify.fitting import Problem, fit
from omnijax.identify.fleet import FleetInfo, fit_many
from omnijax.identify.result import FitResult, Identifiability, ParameterEstimate, StreamResidual
from omnijax.identify.spec import FitSpec, load_spec

__all__ = ["load_spec", "fit", "fit_many", "FleetInfo", "FitSpec", "FitResult", "ParameterEstimate", "StreamResidual",
           "Identifiability", "Problem"]
