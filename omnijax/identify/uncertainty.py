"""Uncertainty and identifiability at the optimum: sandwich (Newey–West HAC) or Gauss–Newton
covariance, a block bootstrap of the scores, and the information matrix's unexcited directions.

With whitened residuals r (each stream divided by its estimated noise) and Jacobian J, the
Gauss–Newton information is H = JᵀJ. It is the covariance's inverse only when the residuals are
independent; filtered signals, overlapping windows and model error correlate them in time, and
then (measured in DESIGN.md) s²H⁻¹ is far too optimistic. The sandwich H⁻¹ S H⁻¹ uses the
scores s_k = J_kᵀ r_k of each block or window k, in time order, with the Newey–West estimate
S = Γ₀ + Σ_{l=1}^{L} (1 − l/(L+1)) (Γ_l + Γ_lᵀ), Γ_l = Σ_k s_k s_{k+l}ᵀ, per stream.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["newey_west", "auto_lag", "sandwich", "block_bootstrap", "unexcited_directions"]


def auto_lag(n: int) -> int:
    """Newey–West's bandwidth rule ⌊4 (n/100)^(2/9)⌋ for n scores (at least 1)."""
    return max(1, int(math.floor(4.0 * (max(n, 1) / 100.0) ** (2.0 / 9.0))))


def newey_west(scores: np.ndarray, lag: int, flat: int = 0) -> np.ndarray:
    """S (P, P) from time-ordered scores (K, P): Γ₀ + Σ_l w_l (Γ_l + Γ_lᵀ).

    Weights w_l = 1 up to lag ``flat`` (the lags at which the residual windows are known to
    overlap: their correlation, positive or negative, is all counted), then Bartlett's
    1 − (l − flat)/(lag − flat + 1) up to ``lag``. A Bartlett taper over lags whose correlation
    is negative (derivative filters of a noisy signal) overstates S. The result is projected
    onto the positive semi-definite matrices.
    """
    s = np.asarray(scores, float)
    out = s.T @ s
    top = max(lag, flat)
    for l in range(1, min(top, len(s) - 1) + 1):
        gamma = s[l:].T @ s[:-l]
        weight = 1.0 if l <= flat else 1.0 - (l - flat) / (top - flat + 1.0)
        out += weight * (gamma + gamma.T)
    if flat:
        values, vectors = np.linalg.eigh(0.5 * (out + out.T))
        out = (vectors * np.maximum(values, 0.0)) @ vectors.T
    return out


def _inverse(h: np.ndarray) -> np.ndarray:
    scale = np.sqrt(np.maximum(np.diag(h), 1e-300))
    return np.linalg.pinv(h / np.outer(scale, scale), rcond=1e-13) / np.outer(scale, scale)


def sandwich(information: np.ndarray, score_streams, lags, extra_information=None, flats=None) -> np.ndarray:
    """H⁻¹ S H⁻¹ (P, P), S the sum of the streams' Newey–West estimates (+ prior information)."""
    flats = flats or [0] * len(score_streams)
    meat = sum(newey_west(s, lag, flat) for s, lag, flat in zip(score_streams, lags, flats) if len(s))
    if extra_information is not None:
        meat = meat + extra_information
    bread = _inverse(information)
    return bread @ meat @ bread


def block_bootstrap(information: np.ndarray, score_streams, block: int, samples: int, seed: int) -> np.ndarray:
    """Covariance (P, P) of one-step Gauss–Newton estimates H⁻¹ Σ s* over moving-block resamples.

    Each stream's time-ordered scores are resampled in blocks of ``block`` consecutive scores
    (with replacement), which keeps their correlation within a block.
    """
    rng = np.random.default_rng(seed)
    bread = _inverse(information)
    p = information.shape[0]
    draws = np.zeros((samples, p))
    for s in score_streams:
        k = len(s)
        if k == 0:
            continue
        b = max(1, min(block, k))
        n_blocks = int(math.ceil(k / b))
        csum = np.concatenate([np.zeros((1, p)), np.cumsum(s, axis=0)])
        starts = rng.integers(0, k - b + 1, size=(samples, n_blocks))
        sums = (csum[starts + b] - csum[starts]).sum(axis=1)  # (samples, P)
        # Centre: the bootstrap distribution of the sum around its mean over all blocks.
        mean_block = (csum[b:] - csum[:-b]).mean(axis=0) * n_blocks
        draws += (sums - mean_block) * (k / (n_blocks * b))
    steps = draws @ bread.T
    return np.cov(steps, rowvar=False).reshape(p, p)


def unexcited_directions(information: np.ndarray, scale: np.ndarray, threshold: float):
    """Directions of the scaled information S H S the data pin down worse than ``threshold``.

    Arguments:
        information: H (P, P) in θ units.
        scale: (P,) the size of one unit of each θ entry that counts as "large" (1 for log-space
            parameters, so a direction's standard error is relative).
        threshold: a direction whose standard error 1/√λ exceeds it counts as unexcited.

    Returns:
        (eigenvalues (P,), eigenvectors (P, P) columns, unexcited mask (P,), condition number,
        per-parameter variance from unexcited directions (P,)).
    """
    scaled = information * np.outer(scale, scale)
    scaled = 0.5 * (scaled + scaled.T)
    values, vectors = np.linalg.eigh(scaled)
    values = np.maximum(values, 0.0)
    unexcited = values < 1.0 / threshold**2
    top = float(np.max(values)) if values.size else 0.0
    bottom = float(np.min(values)) if values.size else 0.0
    condition = top / bottom if bottom > 0 else math.inf
    with np.errstate(divide="ignore"):
        inv = np.where(unexcited, 1.0 / np.maximum(values, 1e-300), 0.0)
    spread = (vectors**2) @ inv
    return values, vectors, unexcited, condition, spread
