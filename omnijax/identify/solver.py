"""Levenberg–Marquardt on whitened residuals, with the Jacobian from ``jax.jacfwd`` (one compiled
function per problem shape), the small normal equations solved on the host.

Least squares: ``cost = ½ Σ ρ(r_i)`` with ρ the square or Huber's function (iteratively
reweighted: each iteration weighs residual i by min(1, c/|r_i|)). Box bounds act on θ by
projection. Priors are extra residual rows added by the caller.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Solution", "huber_weights", "robust_cost", "levenberg_marquardt"]


@dataclasses.dataclass
class Solution:
    """Where a solve stopped: θ (P,), its cost, iterations, convergence flag and why."""

    theta: np.ndarray
    cost: float
    iterations: int
    converged: bool
    message: str


def huber_weights(r: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS weights (M,) of Huber's loss: 1 inside ±threshold, threshold/|r| outside."""
    a = np.abs(r)
    return np.where(a <= threshold, 1.0, threshold / np.maximum(a, 1e-300))


def robust_cost(r: np.ndarray, threshold: float | None) -> float:
    """½ Σ ρ(r): ρ = r² (threshold None) or Huber's 2c|r| − c² outside ±c."""
    if threshold is None:
        return 0.5 * float(r @ r)
    a = np.abs(r)
    return 0.5 * float(np.sum(np.where(a <= threshold, a * a, 2 * threshold * a - threshold**2)))


def levenberg_marquardt(evaluate, theta0, free, lower, upper, *, max_iterations=60, tolerance=1e-10,
                        huber=None, progress=None, stage="fit") -> Solution:
    """Minimise ½ Σ ρ(r(θ)) over the free entries of θ.

    Arguments:
        evaluate: θ (P,) -> (r (M,), J (M, P)) numpy arrays (whitened residuals, Jacobian).
        theta0: (P,) start.
        free: (P,) bool, the entries to move.
        lower, upper: (P,) bounds on θ (±inf for none).
        max_iterations: Jacobian evaluations at most.
        tolerance: stop when the relative decrease of the cost and the step (in θ) fall below it.
        huber: Huber threshold (in whitened units) or None for least squares.
        progress: called as progress(stage, iteration, max_iterations, cost).
    """
    theta = np.clip(np.asarray(theta0, float), lower, upper)
    free = np.asarray(free, bool)
    if not np.any(free):
        r, _ = evaluate(theta)
        return Solution(theta, robust_cost(r, huber), 0, True, "nothing free")
    r, jac = evaluate(theta)
    cost = robust_cost(r, huber)
    lam = 1e-4
    message = "iteration limit reached"
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        w = np.ones_like(r) if huber is None else huber_weights(r, huber)
        jf = jac[:, free] * np.sqrt(w)[:, None]
        rw = r * np.sqrt(w)
        h = jf.T @ jf
        g = jf.T @ rw
        d = np.maximum(np.diag(h), 1e-12 * max(float(np.max(np.diag(h))), 1e-300))
        accepted = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(h + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = theta.copy()
            trial[free] = np.clip(theta[free] + step, lower[free], upper[free])
            r_new, jac_new = evaluate(trial)
            cost_new = robust_cost(r_new, huber)
            if np.isfinite(cost_new) and cost_new <= cost:
                accepted = True
                break
            lam *= 6.0
        if not accepted:
            message = "no step decreases the cost (at a minimum to working precision)"
            converged = True
            break
        decrease = cost - cost_new
        moved = float(np.max(np.abs(trial - theta)))
        theta, r, jac, cost = trial, r_new, jac_new, cost_new
        lam = max(lam / 5.0, 1e-12)
        if progress is not None:
            progress(stage, iteration, max_iterations, cost)
        if decrease <= tolerance * max(cost, 1e-300) and moved < 1e-6:
            message = "converged: cost and step stopped changing"
            converged = True
            break
        gradient = float(np.max(np.abs(g))) if g.size else 0.0
        if gradient < 1e-12 * max(cost, 1.0):
            message = "converged: gradient vanished"
            converged = True
            break
    return Solution(theta, cost, iteration, converged, message)
