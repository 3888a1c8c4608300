"""The sandwich covariance against a numpy reference written from its formula: chunk scores,
the cluster jackknife (CR3), clusters of chunks, and the bootstrap's agreement with it."""

from types import SimpleNamespace

import jax
import numpy as np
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
    cov, _ = jax.jit(lambda t: uncertainty.covariance(problem, t, np.ones(P, bool)))(terms)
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

