"""Uncertainty at the optimum, in the graph: sandwich (Newey–West), bootstrap or Gauss–Newton
covariance, and the information matrix's unexcited directions.

With whitened residuals r (each stream divided by its estimated noise) and Jacobian J, the
Gauss–Newton information is H = JᵀJ. It is the covariance's inverse only when the residuals
are independent; filtered signals, overlapping windows and model error correlate them in time,
and then s²H⁻¹ is far too optimistic (on a mecanum robot by 25 %, measured). The sandwich
H⁻¹ S H⁻¹ uses the scores s_k = J_kᵀ r_k of each chunk k of a stream (rows summed together:
a few seconds of pose samples, or one dynamic window), in time order, with the Newey–West
estimate S = Γ₀ + Σ_{l=1}^{L} w_l (Γ_l + Γ_lᵀ), Γ_l = Σ_k s_k s_{k+l}ᵀ, per stream (w_l = 1 up to
the lag at which a stream's rows are known to overlap, then Bartlett's taper). Each chunk's
score is taken as if the chunk had been left out of the fit, (I − A_k H⁻¹)⁻¹ s_k with A_k its
information (the cluster jackknife, CR3): at the optimum the scores sum to zero, and their
spread understates the noise by the share of the information each chunk carries.

A stream whose residuals are stationary in time with a known reach (``Stream.pooled_lags``:
the dynamic stream's overlapping windows) also gets a *pooled* meat, Σ_{|l|≤L} Σ_k J_kᵀ Γ_l J_{k+l}
with Γ_l its residuals' autocovariance at lag l over the whole log: the same sandwich with each
row's own products r_k r_{k+l}ᵀ replaced by their average. The scores' meat leans on the few
rows that carry most of an entry's information (an accelerating stretch for the mass) and its
standard errors scattered with a coefficient of variation of 0.15–0.20 from one noise draw of a
trajectory to the next, 5 % small on average; the pooled one scatters 0.05–0.07 (measured on
the omni3 sample's trajectories, 40 draws each). It assumes the noise does not change with the
motion, which a current-proportional torque noise breaks, so each entry's variance is the wider
of the two (:func:`wider_of`), with the pooled correlations.

**The standard errors' own uncertainty.** A sandwich estimates each variance from a finite
number of independent units, so the standard error is itself uncertain, and an interval of
±1.96 of it covers less than 95 %. With the odometry of a 10-minute log in ten windows (ten
clusters) the radii's standard errors scattered by 33–43 % from one noise draw of a trajectory
to the next while their mean was right (the estimates' spread over 40 draws 0.90–1.06 of it),
and ±1.96 s.e. covered the truth in 86–95 % of 100 logs (three sets of them). Each entry gets the
Satterthwaite degrees of freedom of its variance, ν = V² / Σ_s (V_s² / ν_s) over the streams'
contributions V_s, with ν_s = units − 1 for a stream's clusters or chunks (divided by the
Newey–West kernel's 1 + 2 Σ w_l² where it counts lags), unlimited for a prior's information and
for the pooled meat (the whole log's autocovariances); the report's 95 % interval is ±t_ν s.e.
(Student's t, as cluster-robust inference with few clusters is done). Over the same logs
(ν 9.6–9.9 for the radii) ±t_ν s.e. covered 91–98 % (``benchmarks/bench_identification.py``).

Everything works on the full θ (P entries) with a free mask: fixed entries get no covariance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.identify import linalg
from omnijax.identify.streams import REGISTRY

__all__ = ["masked_inverse", "newey_west", "covariance", "pooled_meat", "wider_of", "cluster_scores", "identifiability",
           "score_test", "kernel_dof", "satterthwaite", "t_quantile"]

# Independent clusters needed before their spread replaces the chunks' (the cluster estimate's
# variance is about 2/G for G clusters: 10 give ±45 % in the variance at 95 %, and its bias
# after the jackknife is small; fewer would trade a known optimism for noise).
MIN_CLUSTERS = 10



def masked_inverse(h, free):
    """H⁻¹ (P, P) on the free entries (Jacobi-scaled pseudo-inverse), zeros elsewhere."""
    both = free[:, None] & free[None, :]
    scale = jnp.where(free, 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(h), 1e-300)), 0.0)
    scaled = jnp.where(both, h, 0.0) * jnp.outer(scale, scale) + jnp.diag(jnp.where(free, 0.0, 1.0))
    inverse = linalg.pinv_hermitian(scaled, rtol=1e-13) * jnp.outer(scale, scale)
    return jnp.where(both, inverse, 0.0)


def newey_west(scores, lag, flat: int, max_lag: int):
    """S (P, P) from time-ordered scores (C, P): Γ₀ + Σ_l w_l (Γ_l + Γ_lᵀ).

    Weights w_l = 1 up to ``flat`` (lags at which the rows overlap: their correlation, positive
    or negative, is all counted), then Bartlett's 1 − (l − flat)/(top − flat + 1) up to
    top = max(lag, flat); ``lag`` may be traced, ``max_lag`` bounds it statically. With a flat
    part the result is projected onto the positive semi-definite matrices.
    """
    out = scores.T @ scores
    for l in range(1, min(max(max_lag, flat), scores.shape[0] - 1) + 1):
        gamma = scores[l:].T @ scores[:-l]
        out = out + _kernel_weight(l, lag, flat) * (gamma + gamma.T)
    return _nearest_psd(out) if flat else out


def _kernel_weight(l: int, lag, flat: int):
    """:func:`newey_west`'s weight of lag l: 1 up to ``flat``, Bartlett's taper up to max(lag, flat), 0 beyond."""
    top = jnp.maximum(lag, flat)
    return jnp.where(l <= flat, 1.0, jnp.where(l <= top, 1.0 - (l - flat) / (top - flat + 1.0), 0.0))


def kernel_dof(units, lag, flat: int, max_lag: int):
    """Degrees of freedom of a Newey–West meat over ``units`` independent-at-lag-0 units: the
    units less one, divided by the kernel's 1 + 2 Σ_l w_l² (its variance inflation; weights as in
    :func:`newey_west`; ``lag`` may be traced)."""
    inflation = 1.0 + sum(2.0 * _kernel_weight(l, lag, flat) ** 2 for l in range(1, max(max_lag, flat) + 1))
    return jnp.maximum(units - 1.0, 1.0) / inflation


def satterthwaite(parts):
    """(P,) the degrees of freedom of a variance that is the sum of independent estimates: ``parts``
    a list of (variance (P,), its degrees of freedom () or (P,), inf for a known one)."""
    total = sum(v for v, _ in parts)
    spread = sum(jnp.where(jnp.isfinite(nu), v**2 / jnp.maximum(nu, 1e-300), 0.0) for v, nu in parts)
    return jnp.where(spread > 0, total**2 / jnp.maximum(spread, 1e-300), jnp.inf)


def t_quantile(probability, dof) -> np.ndarray:
    """Student's t quantile t_p(ν) on the host (any shape; ν > 0, inf: the normal quantile), by
    ``scipy.special.stdtrit`` (scipy comes with jax; imported here on first use, 0.2 s, which
    ``omnijax fit`` spends in a thread beside the fit)."""
    from scipy import special

    return np.asarray(special.stdtrit(np.asarray(dof, float), np.asarray(probability, float)))


def _nearest_psd(a):
    """Symmetric a (P, P) with its negative eigenvalues set to 0: a lag-weighted sum of
    autocovariance estimates need not be a valid covariance itself."""
    values, vectors = linalg.eigh(0.5 * (a + a.T))
    return (vectors * jnp.maximum(values, 0.0)) @ vectors.T


def _leave_one_out(scores, blocks, h, free):
    """Scores (C, P) of each chunk as if it had been left out: (I − A_k H⁻¹)⁻¹ s_k = H (H − A_k)⁻¹ s_k
    on the free entries (H − A_k, the information of the other chunks, is symmetric positive
    definite, so each is one Cholesky solve)."""
    both = free[:, None] & free[None, :]
    h_free = jnp.where(both, h, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    others = h_free[None] - jnp.where(both, blocks, 0.0)
    solved = linalg.cholesky_solve(others, jnp.where(free, scores, 0.0))
    return jnp.where(free, solved @ h_free.T, scores)


def _bootstrap(h_inverse, streams, samples: int, seed: int):
    """Covariance of one-step estimates H⁻¹ Σ s* over moving-block resamples of each stream's scores."""
    key = jax.random.PRNGKey(seed)
    p = h_inverse.shape[0]
    draws = jnp.zeros((samples, p), h_inverse.dtype)
    for index, (scores, lag, count) in enumerate(streams):
        c = scores.shape[0]
        block = jnp.clip(2 * lag + 1, 1, jnp.maximum(count, 1)).astype(int)
        n_blocks_max = c  # static bound on the blocks one resample needs
        n_blocks = jnp.ceil(count / block).astype(int)
        csum = jnp.concatenate([jnp.zeros((1, p), scores.dtype), jnp.cumsum(scores, axis=0)])
        u = jax.random.uniform(jax.random.fold_in(key, index), (samples, n_blocks_max))
        starts = jnp.floor(u * jnp.maximum(count - block + 1, 1)).astype(int)
        used = jnp.arange(n_blocks_max) < n_blocks
        sums = jnp.sum(jnp.where(used[None, :, None], csum[starts + block] - csum[starts], 0.0), axis=1)
        all_blocks = csum[jnp.arange(c) + jnp.minimum(block, c - jnp.arange(c))] - csum[jnp.arange(c)]
        inside = jnp.arange(c) <= count - block
        mean_block = jnp.sum(jnp.where(inside[:, None], all_blocks, 0.0), axis=0) / jnp.maximum(jnp.sum(inside), 1)
        draws = draws + (sums - mean_block * n_blocks) * (count / jnp.maximum(n_blocks * block, 1))
    steps = draws @ h_inverse.T
    centred = steps - steps.mean(axis=0)
    return centred.T @ centred / (samples - 1)


def covariance(problem, terms, free):
    """Covariance of θ (P, P) at the optimum on the free entries, the information H (P, P), and
    each entry's degrees of freedom (P,) (module docstring; inf: its variance is known or rests on
    the whole log's autocovariances).

    Computed in Jacobi-scaled coordinates (each free entry divided by √H_ii, so the information
    has a unit diagonal): entries whose information differs by tens of orders of magnitude — a
    parameter the log barely sees next to one it pins — then share one well-conditioned
    algebra, and each entry's variance is its marginal one, with every direction's uncertainty
    in it (nothing is conditioned on a value the data do not fix).

    Arguments:
        problem: the ``FitProblem``.
        terms: ``objective.linearize``'s per-stream terms at the optimum, with chunk information.
        free: (P,) bool.
    """
    config = problem.config
    streams = [name for name in config.streams if name in terms]
    h = sum((terms[name]["information"].sum(axis=0) for name in streams), 0.0)
    both = free[:, None] & free[None, :]
    d = jnp.where(free, 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(h), 1e-300)), 0.0)
    scaled_h = jnp.where(both, h * jnp.outer(d, d), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    inverse = jnp.where(both, linalg.pinv_hermitian(scaled_h, rtol=1e-13), 0.0)
    unlimited = jnp.full(h.shape[0], jnp.inf, h.dtype)
    if config.covariance == "gauss_newton":
        return inverse * jnp.outer(d, d), h, unlimited
    p = h.shape[0]
    meat = jnp.zeros((p, p), h.dtype)
    meat_pooled = jnp.zeros((p, p), h.dtype)
    boot = []
    parts, parts_pooled = [], []  # (each entry's variance from one stream's meat, its dof)

    def variance(m):
        return jnp.diag(inverse @ m @ inverse)

    for name in streams:
        entry, data = REGISTRY[name], problem.streams[name]
        scores = terms[name]["scores"] * d
        blocks = terms[name]["information"] * jnp.outer(d, d)
        if entry.meat == "information":
            meat = meat + blocks.sum(axis=0)
            meat_pooled = meat_pooled + blocks.sum(axis=0)
            parts.append((variance(blocks.sum(axis=0)), jnp.inf))
            parts_pooled.append(parts[-1])
            continue
        pooled_part = pooled_meat(terms[name]["lag_information"] * jnp.outer(d, d)) \
            if "lag_information" in terms[name] else None
        lag, flat = entry.lags(config, data)
        scores, blocks, clustered = cluster_scores(data, scores, blocks)
        # Clusters are independent: their scores are uncorrelated at every lag.
        lag = jnp.where(clustered, 0, lag)
        adjusted = _leave_one_out(scores, blocks, scaled_h, free)
        used = _used_units(blocks)
        if config.covariance == "bootstrap":
            boot.append((adjusted, lag, used))
            continue
        max_lag = config.hac_lag if config.hac_lag is not None else _static_lag_bound(data)
        hac = newey_west(adjusted, lag, flat, max_lag)
        units = jnp.sum(jnp.trace(blocks, axis1=1, axis2=2) > 0)
        nu = kernel_dof(units, lag, flat, max_lag)
        if flat and "cluster" in data:  # the flat part of the kernel would correlate clusters
            hac = jnp.where(clustered, adjusted.T @ adjusted, hac)
            nu = jnp.where(clustered, jnp.maximum(units - 1.0, 1.0), nu)
        meat = meat + hac
        meat_pooled = meat_pooled + (hac if pooled_part is None else pooled_part)
        parts.append((variance(hac), nu))
        parts_pooled.append(parts[-1] if pooled_part is None else (variance(pooled_part), jnp.inf))
    if config.covariance == "bootstrap":
        cov = _bootstrap(inverse, boot, config.bootstrap_samples, config.seed) + inverse @ meat @ inverse
        dof = unlimited
    else:
        pooled, by_scores = inverse @ meat_pooled @ inverse, inverse @ meat @ inverse
        cov = wider_of(pooled, by_scores)
        # each entry's variance is the pooled one or the scores' one, whichever is wider
        dof = jnp.where(jnp.diag(by_scores) > jnp.diag(pooled), satterthwaite(parts), satterthwaite(parts_pooled))
    cov = 0.5 * (cov + cov.T)
    return jnp.where(both, cov, 0.0) * jnp.outer(d, d), h, jnp.where(free, dof, jnp.inf)


def pooled_meat(lagged):
    """The meat Γ-sandwich Σ_{|l|≤L} Σ_k J_kᵀ Γ_l J_{k+l} (P, P) from ``objective``'s per-lag terms
    M_l = Σ_k J_kᵀ Γ_l J_{k+l} (L+1, P, P): M_0 + Σ_{l≥1} (M_l + M_lᵀ), projected onto the positive
    semi-definite matrices."""
    return _nearest_psd(lagged[0] + sum(lagged[l] + lagged[l].T for l in range(1, lagged.shape[0])))


def wider_of(pooled, scores):
    """The pooled covariance (P, P) with each entry's variance raised to the scores' sandwich's
    where that is larger: C_p,ij · w_i w_j, w_i = √max(1, S_ii / C_p,ii) (positive semi-definite,
    the pooled correlations kept). Equal to ``pooled`` when no stream pools."""
    widen = jnp.sqrt(jnp.maximum(jnp.diag(scores) / jnp.maximum(jnp.diag(pooled), 1e-300), 1.0))
    return pooled * jnp.outer(widen, widen)


def cluster_scores(data, scores, blocks):
    """The units a stream's sandwich sums: its chunk scores (C, P) and information (C, P, P), or
    their sums per cluster where it has enough clusters; and whether it does.

    A stream whose data hold ``cluster`` (C,) int — the independent unit each chunk belongs to
    (the odometry's windows, each with its own start pose, so that errors drifting inside a
    window never reach the next) — is clustered when it has at least ``MIN_CLUSTERS`` units that
    hold data. Then the spread of whole windows' scores measures what correlates the chunks of
    one window (a dead-reckoned path's drift), which the chunks' own spread misses.

    Returns:
        (scores (C, P), information (C, P, P), clustered): the per-cluster sums padded with
        zeros to C rows where ``clustered`` (a traced bool), else the chunks' own; a stream
        without clusters gets its chunks and False.
    """
    if "cluster" not in data:
        return scores, blocks, False
    c = scores.shape[0]
    units = jax.ops.segment_sum(scores, data["cluster"], num_segments=c)
    unit_blocks = jax.ops.segment_sum(blocks, data["cluster"], num_segments=c)
    clustered = jnp.sum(jnp.trace(unit_blocks, axis1=1, axis2=2) > 0) >= MIN_CLUSTERS
    return jnp.where(clustered, units, scores), jnp.where(clustered, unit_blocks, blocks), clustered


def _used_units(blocks):
    """How many leading rows of time-ordered units (C, P, P) reach the last one with data."""
    holds = jnp.trace(blocks, axis1=1, axis2=2) > 0
    return jnp.max(jnp.where(holds, jnp.arange(blocks.shape[0]), -1)) + 1


def _static_lag_bound(data) -> int:
    """The largest Newey–West lag a stream of this many chunks can get (its rule at the bucket size)."""
    import math

    n = data["chunks"].shape[0]
    return max(1, int(math.floor(4.0 * (max(n, 1) / 100.0) ** (2.0 / 9.0))))


def identifiability(h, free, scale, threshold):
    """The scaled information's eigen-directions and which free entries they leave unpinned.

    The information is scaled by each entry's ``scale`` (1 for log entries: relative; a typical
    magnitude for linear ones), so an eigenvalue λ says the direction's standard error is
    1/√λ in those units. A direction with 1/√λ > ``threshold`` is unexcited; an entry of it
    with v_i² / λ > threshold² (its variance along the direction, in scale units) is
    unidentified.

    Returns:
        dict: ``eigenvalues`` (P,), ``eigenvectors`` (P, P) columns, ``free_direction`` (P,)
        bool (the direction lies in the free subspace), ``unexcited`` (P,) bool,
        ``unidentified`` (P,) bool per entry, ``condition`` () and ``rank`` () of the free part.
    """
    both = free[:, None] & free[None, :]
    scaled = jnp.where(both, h * jnp.outer(scale, scale), 0.0)
    # Fixed entries get an eigenvalue above every free one (not a huge number, which would ruin
    # the precision of the small eigenvalues): they are told apart by where their vectors live.
    above = 2.0 * jnp.trace(scaled) + 1.0
    scaled = 0.5 * (scaled + scaled.T) + jnp.diag(jnp.where(free, 0.0, above))
    values, vectors = linalg.eigh(scaled)
    values = jnp.maximum(values, 0.0)
    in_free = jnp.sum(jnp.where(free[:, None], 0.0, vectors**2), axis=0) < 0.5
    unexcited = in_free & (values < 1.0 / threshold**2)
    spread = vectors**2 / jnp.maximum(values, 1e-300)[None, :]
    involved = (jnp.abs(vectors) > 1e-6) & (spread > threshold**2) & unexcited[None, :] & free[:, None]
    top = jnp.max(jnp.where(in_free, values, 0.0))
    bottom = jnp.min(jnp.where(in_free, values, jnp.inf))
    rank = jnp.sum(in_free & (values > 1e-12 * jnp.maximum(top, 1e-300)))
    return {"eigenvalues": values, "eigenvectors": vectors, "free_direction": in_free, "unexcited": unexcited,
            "unidentified": jnp.any(involved, axis=1), "condition": jnp.where(bottom > 0, top / bottom, jnp.inf),
            "rank": rank}


def score_test(h, g, stream_scores, identified):
    """The score (Lagrange-multiplier) test of every entry the fit did not move: does the data
    pull it away from its value?

    At the optimum the free entries' gradient vanishes; a fixed entry's gradient, projected
    off what the identified entries absorb (g̃ = g − H M g, M = H_II⁻¹), is zero in mean when
    its value is right, with variance H_jj − (H M H)_jj (Gauss–Newton) or Σ_c s̃_cj² over the
    chunk scores s̃ = s − s M H (the sandwich's meat at lag 0).

    Arguments:
        h (P, P), g (P,): the information and gradient at the optimum (whitened units).
        stream_scores: a list of (C_s, P) chunk scores, one per stream.
        identified (P,) bool: the entries the fit reports.

    Returns:
        {"score": g̃ (P,), "variance_gn" (P,), "variance_scores" (P,)} (meaningful on the
        entries not identified).
    """
    inverse = masked_inverse(h, identified)
    projector = inverse @ h  # (P, P): what the identified entries take of a unit pull on each entry
    score = g - h @ (inverse @ g)
    variance_gn = jnp.diag(h) - jnp.diag(h @ projector)
    variance_scores = sum((jnp.sum((s - s @ projector) ** 2, axis=0) for s in stream_scores), jnp.zeros_like(g))
    return {"score": score, "variance_gn": variance_gn, "variance_scores": variance_scores}
