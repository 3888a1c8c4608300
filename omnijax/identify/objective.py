"""The objective of a fit, assembled from the streams of a problem (traceable, no stream named).

For every stream s present in a problem: its raw residuals at θ, whitened by its noise model
and multiplied by its row weights, r_s (K_s, d_s). With Huber's loss each whitened residual
r of a data stream becomes sign(r) √(2c|r| − c²) beyond ±c, so that the plain sum of squares
is Huber's ½ Σ ρ(r) and one least-squares solver serves both losses (the map is C¹ at ±c).

``use`` is a {stream name: bool} mapping: the stages of a fit switch streams on and off with
it. Each stream is evaluated under ``lax.cond`` on its flag, so a stream that is off costs
nothing — also under ``vmap`` over problems, where the flags are the same for every problem.

Jacobians are forward-mode (``jax.jacfwd``), for the parameters a stream depends on only
(the odometry depends on the radii and the clock offset, not on the masses). One call,
:func:`linearize`, gives everything the fit needs at a point: the Gauss–Newton terms, every
stream's raw residuals (for its noise estimate and statistics) and its per-chunk scores and
information (for the covariance) — so a compiled fit holds one copy of the Jacobian's graph.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.identify.parameters import robot_of
from omnijax.identify.streams import REGISTRY, Point

__all__ = ["point_at", "raw_residuals", "whitened", "stream_columns", "cost", "linearize", "robust", "huber_weights",
           "zeros_like_shapes"]


def point_at(problem, x) -> Point:
    """The evaluation point of internal θ (P,): robot, extras and every physical value by name."""
    layout = problem.config.layout
    robot, extras = robot_of(problem.robot, layout, x)
    return Point(robot=robot, extras=extras, values=layout.unflatten(layout.to_physical(x)))


def raw_residuals(problem, name: str, x):
    """Raw residuals (K, d) of stream ``name`` at θ (P,), in the stream's units."""
    return REGISTRY[name].residuals(problem.streams[name], point_at(problem, x))


def _huber(problem, name: str):
    """Huber's threshold for stream ``name``: the problem's, or inf (least squares) for exact streams."""
    return problem.huber if REGISTRY[name].robust else jnp.inf


def robust(r, threshold):
    """Huber's loss as a residual map: r inside ±c, sign(r) √(2c|r| − c²) outside (C¹ at ±c; c may be inf)."""
    a = jnp.abs(r)
    outside = a > threshold
    c = jnp.where(jnp.isfinite(threshold), threshold, 1.0)  # inf never reaches the root, nor its gradient
    safe = jnp.where(outside, a, c)
    return jnp.where(outside, jnp.sign(r) * jnp.sqrt(2.0 * c * safe - c**2), r)


def huber_weights(r, threshold):
    """Huber's IRLS weights min(1, c/|r|) of whitened residuals r (all 1 for c = inf)."""
    c = jnp.where(jnp.isfinite(threshold), threshold, 1.0)
    return jnp.where(jnp.abs(r) <= threshold, 1.0, c / jnp.maximum(jnp.abs(r), 1e-300))


def whitened(problem, name: str, x, *, transform: bool = True):
    """Whitened, row-weighted residuals (K, d) of stream ``name`` at θ; Huber-mapped if ``transform``."""
    entry = REGISTRY[name]
    data = problem.streams[name]
    r = entry.whiten(raw_residuals(problem, name, x), problem.noise[name], data) * data["weight"][:, None]
    return robust(r, _huber(problem, name)) if transform else r


def stream_columns(problem, name: str) -> np.ndarray:
    """The entries of θ stream ``name`` depends on (static)."""
    return problem.config.layout.indices(REGISTRY[name].depends_on)


def zeros_like_shapes(shapes):
    """Zeros with the structure, shapes and dtypes of ``shapes`` (``ShapeDtypeStruct`` leaves)."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _each(problem, use, compute, *args):
    """{name: compute(problem, name, *args)} over the present streams, each under ``lax.cond`` on
    ``use[name]`` (zeros of the same structure when it is off).

    ``compute`` is a nested ``jax.jit`` with ``name`` static: its trace is cached, so the shapes
    (``eval_shape``) and the branch reuse one trace — tracing is a large share of a fit's start-up.
    """
    out = {}
    for name in problem.config.streams:
        one = functools.partial(compute, name=name)
        shapes = jax.eval_shape(one, problem, *args)
        out[name] = jax.lax.cond(use[name], lambda one=one: one(problem, *args),
                                 lambda shapes=shapes: zeros_like_shapes(shapes))
    return out


@functools.partial(jax.jit, static_argnames="name")
def _stream_cost(problem, x, *, name: str):
    return 0.5 * jnp.sum(whitened(problem, name, x) ** 2)


@jax.jit
def cost(problem, x, use):
    """½ Σ r² over the streams in ``use`` at θ (P,) (Huber's ½ Σ ρ under that loss)."""
    parts = _each(problem, use, _stream_cost, x)
    return sum(parts.values(), jnp.zeros((), x.dtype))


@functools.partial(jax.jit, static_argnames="name")
def _stream_terms(problem, x, blocks, *, name: str):
    """One stream's terms at θ: Gauss–Newton (cost, H, g), raw residuals, chunk scores and information."""
    entry, data = REGISTRY[name], problem.streams[name]
    columns = stream_columns(problem, name)
    p = x.shape[0]

    def f(sub):
        raw = entry.residuals(data, point_at(problem, x.at[columns].set(sub)))
        white = entry.whiten(raw, problem.noise[name], data) * data["weight"][:, None]
        return white, (white, raw)

    jac, (white, raw) = jax.jacfwd(f, has_aux=True)(x[columns])  # (K, d, p_s)
    c = _huber(problem, name)
    mapped = robust(white, c)
    slope = jnp.where(jnp.abs(white) > c, c / jnp.maximum(jnp.abs(mapped), 1e-300), 1.0)
    irls = huber_weights(white, c)
    jac_mapped = (jac * slope[..., None]).reshape(-1, len(columns))
    h = jnp.zeros((p, p), x.dtype).at[np.ix_(columns, columns)].set(jac_mapped.T @ jac_mapped)
    g = jnp.zeros(p, x.dtype).at[columns].set(jac_mapped.T @ mapped.reshape(-1))
    n_chunks = data["chunks"].shape[0]
    # Products spelled out: XLA:CPU runs these small-contraction einsums as slow library calls.
    weighted = irls * white
    row_scores = sum(weighted[:, d, None] * jac[:, d] for d in range(jac.shape[1]))  # (K, p_s)
    sub_scores = jax.ops.segment_sum(row_scores, data["chunk"], num_segments=n_chunks)
    scores = jnp.zeros((n_chunks, p), x.dtype).at[:, columns].set(sub_scores)

    def information():
        rows = sum(jac[:, d, :, None] * (irls[:, d, None] * jac[:, d])[:, None, :] for d in range(jac.shape[1]))
        sub = jax.ops.segment_sum(rows, data["chunk"], num_segments=n_chunks)
        return jnp.zeros((n_chunks, p, p), x.dtype).at[:, columns[:, None], columns[None, :]].set(sub)

    chunk_information = jax.lax.cond(blocks, information, lambda: jnp.zeros((n_chunks, p, p), x.dtype))
    out = {"cost": 0.5 * jnp.sum(mapped**2), "h": h, "g": g, "raw": raw, "scores": scores,
           "information": chunk_information}
    lags = entry.pooled_lags(problem.config)
    if lags:
        def pooled():
            return _pooled_lag_information(weighted, data["weight"], jac, lags, columns, p)

        out["lag_information"] = jax.lax.cond(blocks, pooled, lambda: jnp.zeros((lags + 1, p, p), x.dtype))
    return out


def _pooled_lag_information(white, weight, jac, lags: int, columns, p: int):
    """(L+1, P, P): Σ_k J_kᵀ Γ_l J_{k+l} for l = 0..L, with Γ_l (d, d) the residuals' pooled
    autocovariance at lag l (over rows both used), scaled by K/(K − p_s) for the entries fitted
    to them (p_s: the stream's columns, fixed ones too: an upper bound, ~1 % in a 10 s log's
    standard errors).

    The meat of a sandwich whose residual covariance is stationary and zero beyond lag L,
    estimated from the whole log's autocovariances rather than from each row's own products
    (which scatter with the few rows that carry most of an entry's information)."""
    used = (weight > 0).astype(white.dtype)
    count = jnp.sum(used)
    dof = count / jnp.maximum(count - len(columns), 1.0)
    d, p_s = jac.shape[1], jac.shape[2]
    out = []
    for lag in range(lags + 1):
        k = white.shape[0] - lag
        pair = used[:k] * used[lag:]
        gamma = (white[:k] * pair[:, None]).T @ white[lag:] / jnp.maximum(jnp.sum(pair), 1.0) * dof
        # Σ_ab Γ_ab J_k,aᵀ J_k+l,b as one long contraction: first Γ applied over the short d
        # axis (multiply–adds), then a single (k d, p_s)ᵀ (k d, p_s) product. Written as d²
        # small products it was ~9 % of the stage program's operations (compile time).
        mixed = sum(gamma[:, b, None] * jac[lag:, b, None, :] for b in range(d))  # (k, d, p_s)
        out.append(jac[:k].reshape(k * d, p_s).T @ mixed.reshape(k * d, p_s))
    return jnp.zeros((lags + 1, p, p), white.dtype).at[:, columns[:, None], columns[None, :]].set(jnp.stack(out))


@jax.jit
def linearize(problem, x, use, blocks=False):
    """(cost, H = JᵀJ (P, P), g = Jᵀr (P,), terms) at θ over the streams in ``use``.

    ``terms`` is {stream: {"cost", "h", "g", "raw" (K, d), "scores" (C, P), "information"
    (C, P, P)}}: the per-chunk scores (with Huber's IRLS weights) and, where ``blocks`` is set
    (it may be traced), the per-chunk information, for the sandwich covariance.
    """
    terms = _each(problem, use, _stream_terms, x, jnp.asarray(blocks))
    total = [sum((t[k] for t in terms.values()), jnp.zeros((), x.dtype)) for k in ("cost", "h", "g")]
    return total[0], total[1], total[2], terms
