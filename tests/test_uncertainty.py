"""The sandwich covariance against a numpy reference written from its formula: chunk scores,
the cluster jackknife (CR3), clusters of chunks, and the bootstrap's agreement with it."""

from types import SimpleNamespace

import jax
import numpy as np
import pytest
from omnijax.identify import uncertainty

# Float64 linear algebra on a well-conditioned 4 × 4 information: agreement to rounding.
ALGEBRA_RTOL = 1e-10
# The bootstrap's variance estimate from B draws has a relative spread of about √(2/B): 3 % at
# B = 4000, so 12 % is four of those.
BOOTSTRAP_RTOL = 0.12

P, CHUNKS = 4, 24


def _terms(seed=0):
    rng = np.random.default_rng(seed)
    root = rng.standard_normal((CHUNKS, 6, P))
    blocks = np.einsum("cki,ckj->cij", root, root)  # each chunk's information, positive definite
    scores = np.einsum("cki,ck->ci", root, rng.standard_normal((CHUNKS, 6)))
    return scores, blocks


def _problem(cluster=None, covariance="sandwich", samples=0):
    data = {"valid": np.ones(CHUNKS), "chunks": np.zeros(CHUNKS)}
    if cluster is not None:
        data["cluster"] = np.asarray(cluster, np.int32)
    config = SimpleNamespace(streams=("kinematic",), covariance=covariance, hac_lag=None,
                             bootstrap_samples=samples, seed=3)
    return SimpleNamespace(config=config, streams={"kinematic": data})


def _reference(scores, blocks, cluster=None):
    """H⁻¹ (Σ_k u_k u_kᵀ) H⁻¹ with u_k = H (H − A_k)⁻¹ s_k over chunks, or clusters of them."""
    if cluster is not None:
        groups = np.unique(cluster)
        scores = np.stack([scores[cluster == g].sum(axis=0) for g in groups])
        blocks = np.stack([blocks[cluster == g].sum(axis=0) for g in groups])
    h = blocks.sum(axis=0)
    adjusted = np.stack([h @ np.linalg.solve(h - a, s) for s, a in zip(scores, blocks)])
    inverse = np.linalg.inv(h)
    return inverse @ adjusted.T @ adjusted @ inverse


def _covariance(problem, scores, blocks):
    terms = {"kinematic": {"scores": scores, "information": blocks}}
    # The problem's arrays ride in the closure, as constants: the branch-free selection must hold there too.
    cov, _, _ = jax.jit(lambda t: uncertainty.covariance(problem, t, np.ones(P, bool)))(terms)
    return np.asarray(cov)


def test_the_sandwich_over_chunks_matches_its_formula():
    scores, blocks = _terms()
    np.testing.assert_allclose(_covariance(_problem(), scores, blocks), _reference(scores, blocks),
                               rtol=ALGEBRA_RTOL)


def test_enough_clusters_replace_the_chunks_and_too_few_do_not():
    scores, blocks = _terms(1)
    many = np.repeat(np.arange(uncertainty.MIN_CLUSTERS + 2), 2)  # 12 windows of 2 chunks
    few = np.repeat(np.arange(uncertainty.MIN_CLUSTERS - 2), 3)  # 8 windows of 3 chunks
    np.testing.assert_allclose(_covariance(_problem(many), scores, blocks),
                               _reference(scores, blocks, many), rtol=ALGEBRA_RTOL)
    np.testing.assert_allclose(_covariance(_problem(few), scores, blocks),
                               _reference(scores, blocks), rtol=ALGEBRA_RTOL)


def test_correlated_chunks_are_caught_by_their_clusters():
    """Scores that drift inside windows: the clustered covariance sees the spread of whole windows."""
    rng = np.random.default_rng(2)
    _, blocks = _terms(2)
    window = np.repeat(np.arange(12), 2)
    shared = rng.standard_normal((12, P))[window]  # both chunks of a window share most of their score
    scores = 3.0 * shared + 0.3 * rng.standard_normal((CHUNKS, P))
    clustered = _covariance(_problem(window), scores, blocks)
    chunks = _covariance(_problem(), scores, blocks)
    assert np.all(np.diag(clustered) > 1.3 * np.diag(chunks))


def test_the_bootstrap_agrees_with_the_sandwich():
    scores, blocks = _terms(4)
    sandwich = _covariance(_problem(), scores, blocks)
    boot = _covariance(_problem(covariance="bootstrap", samples=4000), scores, blocks)
    np.testing.assert_allclose(np.diag(boot), np.diag(sandwich), rtol=BOOTSTRAP_RTOL)


# ------------------------------------------------------------------ pooled autocovariance meat

# Rows, residual columns and entries of the small linear models below.
ROWS, COLUMNS, ENTRIES = 400, 2, 3
# The pooled meat's mean over DRAWS noise draws against Xᵀ Σ X: its own sampling error is about
# √(2/DRAWS) × a few ≈ 2-4 %, so 8 % is two to four of those.
POOLED_MEAN_RTOL = 0.08
DRAWS = 300


def _pooled_reference(white, weight, jac, lags):
    """Σ_k J_kᵀ Γ_l J_{k+l} per lag, Γ_l the used rows' mean of r_k r_{k+l}ᵀ, written as loops."""
    used = weight > 0
    count = used.sum()
    out = []
    for lag in range(lags + 1):
        pairs = [k for k in range(len(white) - lag) if used[k] and used[k + lag]]
        gamma = sum(np.outer(white[k], white[k + lag]) for k in pairs) / len(pairs)
        gamma = gamma * count / (count - jac.shape[2])
        out.append(sum(jac[k].T @ gamma @ jac[k + lag] for k in range(len(white) - lag)))
    return np.stack(out)


def test_the_pooled_lag_information_matches_its_formula():
    from omnijax.identify.objective import _pooled_lag_information

    rng = np.random.default_rng(4)
    white = rng.standard_normal((60, COLUMNS))
    weight = (rng.uniform(size=60) > 0.2).astype(float)
    white = white * weight[:, None]
    jac = rng.standard_normal((60, COLUMNS, ENTRIES))
    columns = np.array([0, 2, 3])  # the stream's entries among P = 5
    got = np.asarray(_pooled_lag_information(white, weight, jac, 3, columns, 5))
    want = _pooled_reference(white, weight, jac, 3)
    np.testing.assert_allclose(got[:, columns[:, None], columns[None, :]], want, rtol=ALGEBRA_RTOL)
    assert not got[:, 1].any() and not got[:, :, 4].any()  # entries the stream does not depend on


def _ma2_draws(seed):
    """A regression with MA(2) noise: X (K, d, p) and residuals (DRAWS, K, d), and Σ's Xᵀ Σ X."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((ROWS, COLUMNS, ENTRIES)) * (1.0 + 3.0 * (np.arange(ROWS) < 40))[:, None, None]
    taps = np.array([1.0, 0.6, 0.25])
    e = rng.standard_normal((DRAWS, ROWS + 2, COLUMNS))
    noise = taps[0] * e[:, 2:] + taps[1] * e[:, 1:-1] + taps[2] * e[:, :-2]
    acov = [np.sum(taps[: 3 - l] * taps[l:]) for l in range(3)]
    flat = x.reshape(ROWS * COLUMNS, ENTRIES)
    sigma = np.zeros((ROWS * COLUMNS, ROWS * COLUMNS))
    for lag, value in enumerate(acov):
        block = np.eye(ROWS, k=lag) * value
        sigma += np.kron(block + (block.T if lag else 0), np.eye(COLUMNS))
    return x, noise, flat.T @ sigma @ flat


def test_the_pooled_meat_is_unbiased_and_steadier_than_the_scores_for_stationary_noise():
    """For stationary MA(2) noise (first 40 rows carrying most of the information, as an
    accelerating stretch carries the mass's) the pooled meat averages to Xᵀ Σ X, and its
    estimate of the first entry's variance scatters less than the flat Newey–West one."""
    from omnijax.identify.objective import _pooled_lag_information

    x, noise, truth = _ma2_draws(7)
    columns = np.arange(ENTRIES)
    weight = np.ones(ROWS)

    def both(r):
        lagged = _pooled_lag_information(r, weight, x, 3, columns, ENTRIES)
        scores = jax.numpy.einsum("kdp,kd->kp", x, r)
        return uncertainty.pooled_meat(lagged), uncertainty.newey_west(scores, 2, 2, 2)

    pooled, scored = (np.asarray(m) for m in jax.jit(jax.vmap(both))(noise))
    np.testing.assert_allclose(pooled.mean(axis=0), truth, rtol=POOLED_MEAN_RTOL, atol=POOLED_MEAN_RTOL * truth[0, 0])
    inverse = np.linalg.inv(np.einsum("kdp,kdq->pq", x, x))
    variance = lambda m: np.einsum("i,nij,j->n", inverse[0], m, inverse[0])  # noqa: E731
    spread = lambda v: v.std() / v.mean()  # noqa: E731
    assert spread(variance(pooled)) < 0.5 * spread(variance(scored))


def test_the_wider_of_keeps_the_pooled_correlations_and_raises_short_variances():
    rng = np.random.default_rng(2)
    root = rng.standard_normal((6, P))
    pooled = root.T @ root
    scores = pooled * np.outer([1.0, 2.0, 1.0, 0.5], [1.0, 2.0, 1.0, 0.5])  # entry 1 wider, entry 3 narrower
    got = np.asarray(uncertainty.wider_of(pooled, scores))
    np.testing.assert_allclose(np.diag(got), np.maximum(np.diag(pooled), np.diag(scores)), rtol=ALGEBRA_RTOL)
    d, d_pooled = np.sqrt(np.diag(got)), np.sqrt(np.diag(pooled))
    np.testing.assert_allclose(got / np.outer(d, d), pooled / np.outer(d_pooled, d_pooled), rtol=ALGEBRA_RTOL)
    assert np.linalg.eigvalsh(got).min() > 0
    np.testing.assert_allclose(np.asarray(uncertainty.wider_of(pooled, pooled)), pooled, rtol=ALGEBRA_RTOL)


def test_the_t_quantile_is_students_and_the_normal_at_unlimited_freedom():
    # closed forms: ν = 1 is Cauchy's tan(π(p − ½)), ν = 2 is (2p − 1) √(2 / (4p(1 − p)))
    p = 0.975
    got = uncertainty.t_quantile(p, np.array([1.0, 2.0, np.inf]))
    np.testing.assert_allclose(got, [np.tan(np.pi * (p - 0.5)), (2 * p - 1) * np.sqrt(2 / (4 * p * (1 - p))), 1.959963984540054],
                               rtol=1e-10)
    assert uncertainty.t_quantile(p, 9.0) == pytest.approx(2.2621571627, rel=1e-9)  # the tables' t_9


def _dof(problem, scores, blocks):
    terms = {"kinematic": {"scores": scores, "information": blocks}}
    return np.asarray(jax.jit(lambda t: uncertainty.covariance(problem, t, np.ones(P, bool))[2])(terms))


def test_the_degrees_of_freedom_are_the_units_behind_the_variance():
    scores, blocks = _terms(2)
    # one stream, lag 0: its chunks less one; in clusters: the clusters less one
    np.testing.assert_allclose(_dof(_problem(), scores, blocks), CHUNKS - 1.0, rtol=1e-12)
    many = np.repeat(np.arange(uncertainty.MIN_CLUSTERS + 2), 2)
    np.testing.assert_allclose(_dof(_problem(many), scores, blocks), uncertainty.MIN_CLUSTERS + 1.0, rtol=1e-12)
    # Gauss–Newton: a model variance, no estimation noise
    assert np.all(np.isinf(_dof(_problem(covariance="gauss_newton"), scores, blocks)))
    # a sum of independent estimates: Satterthwaite's (ΣV)² / Σ V²/ν, between its parts' and their sum
    v1, v2 = np.array([1.0, 3.0]), np.array([2.0, 1e-9])
    got = np.asarray(uncertainty.satterthwaite([(v1, 9.0), (v2, 99.0)]))
    np.testing.assert_allclose(got, (v1 + v2) ** 2 / (v1**2 / 9.0 + v2**2 / 99.0), rtol=1e-12)
    assert 9.0 < got[0] < 108.0 and abs(got[1] - 9.0) < 1e-6
    assert np.isinf(uncertainty.satterthwaite([(v1, np.inf)])).all()  # known: unlimited
    # the Newey–West kernel's weights spread a variance over fewer effective units
    flat, tapered = uncertainty.kernel_dof(101.0, 0, 0, 4), uncertainty.kernel_dof(101.0, 2, 1, 4)
    np.testing.assert_allclose([flat, tapered], [100.0, 100.0 / (1 + 2 * (1 + 0.5**2))], rtol=1e-12)
