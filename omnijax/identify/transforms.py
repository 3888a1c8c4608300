"""Positivity by reparametrisation: the optimiser works on unconstrained numbers θ.

A positive physical parameter p (mass, inertia, radii, friction, wheel inertia) is p = exp(θ):
log-space steps are relative steps, so one Levenberg–Marquardt damping suits parameters that
differ by orders of magnitude, and a standard error of θ is a relative standard error of p.
A signed parameter (the time offset) is p = θ.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["LOG", "IDENTITY", "to_internal", "to_physical", "physical_derivative"]

LOG = "log"
IDENTITY = "identity"


def to_internal(kind: str, value):
    """θ (...) from the physical value (...): log for ``LOG``, as is for ``IDENTITY``."""
    return np.log(value) if kind == LOG else np.asarray(value, dtype=float)


def to_physical(kind: str, theta):
    """The physical value (...) of θ (...), traceable (jnp)."""
    return jnp.exp(theta) if kind == LOG else theta


def physical_derivative(kind: str, theta) -> np.ndarray:
    """dp/dθ (...) on the host: p for ``LOG`` (so σ_p = p σ_θ), 1 for ``IDENTITY``."""
    theta = np.asarray(theta, dtype=float)
    return np.exp(theta) if kind == LOG else np.ones_like(theta)
