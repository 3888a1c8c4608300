"""The prior stream: a Gaussian prior on a parameter is one more residual, (p − mean) / sd.

A ``[parameters.NAME]`` table with ``prior_mean`` and ``prior_sd`` adds one row per scalar of
NAME, in the parameter's physical unit. Its rows are exact statements (unit noise by
definition): no noise is estimated, Huber's loss does not apply, and in the sandwich
covariance they add their information JᵀJ, not the spread of their scores.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from omnijax.identify.parameters import TABLE
from omnijax.identify.streams import PrepareContext, Stream, register

__all__ = ["PRIOR"]


def _prepare(context: PrepareContext):
    spec, layout = context.spec, context.layout
    sizes = dict(layout.entries)
    means, sds = {}, {}
    for name, p in spec.parameters.items():
        if p.prior_mean is None or name not in context.free_names or name not in sizes:
            continue
        means[name] = np.full(sizes[name], float(p.prior_mean))
        sds[name] = np.full(sizes[name], float(p.prior_sd))
    if not means:
        return None
    rows = sum(len(v) for v in means.values())
    return {"mean": means, "sd": sds, "time": np.zeros(rows), "valid": np.ones(rows), "weight": np.ones(rows),
            "chunk": np.arange(rows, dtype=np.int32), "chunks": np.zeros(rows)}


def _residuals(data, point):
    rows = [(point.values[name] - data["mean"][name]) / data["sd"][name] for name in sorted(data["mean"])]
    return jnp.concatenate(rows)[:, None]


PRIOR = register(Stream(
    name="prior",
    title="priors of the spec",
    needs="prior",
    channels=(),
    owns=(),
    depends_on=tuple(TABLE),
    order=100,
    prepare=_prepare,
    residuals=_residuals,
    whiten=lambda raw, noise, data=None: raw,
    estimate_noise=lambda raw, data, noise: noise,
    initial_noise=lambda context, data: {"estimate": np.array(False)},
    lags=lambda config, data: (0, 0),
    robust=False,
    meat="information",
    validates=False,
))
