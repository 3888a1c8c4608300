"""Small dense linear algebra in plain XLA operations: Cholesky solves and symmetric eigen-decompositions.

The fit solves P×P systems (P ≤ ~30 parameters) and decomposes P×P information matrices,
batched over chunks and, in a fleet fit, over logs. On XLA:CPU, ``jnp.linalg`` runs these as
LAPACK custom calls that split a batch over the shared intra-op thread pool; two host devices
doing so at once deadlock (measured with jaxlib 0.10.2 on 2 host devices: both pool threads
wait inside ``LuDecomposition``'s ``ParallelBatchMap`` for work neither can run). Written as
loops of array operations, the same algebra batches with ``vmap``, shards over devices and
compiles to a few small loops; at these sizes it costs microseconds.

- :func:`cholesky` / :func:`cholesky_solve`: for symmetric positive definite matrices (the
  damped normal equations, the information without one chunk, a noise covariance).
- :func:`eigh`: cyclic Jacobi rotations, accurate in every eigenvalue (also the small ones
  the identifiability test reads), ascending like ``jnp.linalg.eigh``.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["cholesky", "triangular_solve", "cholesky_solve", "eigh", "pinv_hermitian", "rows_times", "JACOBI_SWEEPS"]

JACOBI_SWEEPS = 12  # cyclic sweeps: the off-diagonal mass falls quadratically, to rounding in ~6 for P ≤ 30
TINY = 1e-300


def cholesky(a):
    """Lower Cholesky factor L (..., P, P) of symmetric positive definite a (..., P, P): a = L Lᵀ.

    A pivot that rounding makes ≤ 0 (a semi-definite direction) is floored at 1e-300, which
    keeps the factor finite; a solve along that direction then returns a very large value.
    """
    p = a.shape[-1]
    rows = jnp.arange(p)

    def column(j, factor):
        row = jnp.take(factor, j, axis=-2)  # (..., P): row j, entries k < j set so far
        col = jnp.take(a, j, axis=-1) - jnp.einsum("...ik,...k->...i", factor, row)
        pivot = jnp.sqrt(jnp.maximum(jnp.take(col, j, axis=-1), TINY))
        return factor.at[..., :, j].set(jnp.where(rows >= j, col / pivot[..., None], 0.0))

    return jax.lax.fori_loop(0, p, column, jnp.zeros_like(a))


def triangular_solve(factor, b, *, transpose: bool = False):
    """x solving L x = b (or Lᵀ x = b with ``transpose``), L (..., P, P) lower triangular, b (..., P)."""
    p = factor.shape[-1]
    order = np.arange(p)[::-1] if transpose else np.arange(p)
    matrix = jnp.swapaxes(factor, -1, -2) if transpose else factor

    def step(k, x):
        i = jnp.asarray(order)[k]
        row = jnp.take(matrix, i, axis=-2)
        value = (jnp.take(b, i, axis=-1) - jnp.sum(row * x, axis=-1)) / jnp.take(row, i, axis=-1)
        return x.at[..., i].set(value)

    return jax.lax.fori_loop(0, p, step, jnp.zeros_like(b))


def cholesky_solve(a, b):
    """x solving a x = b for symmetric positive definite a (..., P, P) and b (..., P)."""
    factor = cholesky(a)
    return triangular_solve(factor, triangular_solve(factor, b), transpose=True)


def eigh(a, sweeps: int = JACOBI_SWEEPS):
    """(eigenvalues (..., P) ascending, eigenvectors (..., P, P) as columns) of symmetric a (..., P, P).

    Cyclic Jacobi: each rotation zeroes one off-diagonal pair (p, q); ``sweeps`` passes over all
    pairs. Rotations are applied as P×P matrix products, which batch over leading axes.
    """
    p = a.shape[-1]
    if p == 1:
        return a[..., 0], jnp.ones_like(a)
    pairs = np.array(list(itertools.combinations(range(p), 2)))
    eye = jnp.eye(p, dtype=a.dtype)

    def rotate(k, state):
        matrix, vectors = state
        i, j = jnp.asarray(pairs[:, 0])[k % len(pairs)], jnp.asarray(pairs[:, 1])[k % len(pairs)]
        aii = matrix[..., i, i]
        ajj = matrix[..., j, j]
        aij = matrix[..., i, j]
        off = jnp.abs(aij) > TINY
        theta = (ajj - aii) / (2.0 * jnp.where(off, aij, 1.0))
        t = jnp.where(off, jnp.sign(theta + (theta == 0)) / (jnp.abs(theta) + jnp.sqrt(theta**2 + 1.0)), 0.0)
        c = 1.0 / jnp.sqrt(t**2 + 1.0)
        s = t * c
        rotation = jnp.broadcast_to(eye, matrix.shape)
        rotation = rotation.at[..., i, i].set(c).at[..., j, j].set(c).at[..., i, j].set(s).at[..., j, i].set(-s)
        matrix = jnp.swapaxes(rotation, -1, -2) @ matrix @ rotation
        return matrix, vectors @ rotation

    start = (0.5 * (a + jnp.swapaxes(a, -1, -2)), jnp.broadcast_to(eye, a.shape))
    matrix, vectors = jax.lax.fori_loop(0, sweeps * len(pairs), rotate, start)
    values = jnp.diagonal(matrix, axis1=-2, axis2=-1)
    order = jnp.argsort(values, axis=-1)
    return jnp.take_along_axis(values, order, axis=-1), jnp.take_along_axis(vectors, order[..., None, :], axis=-1)


def pinv_hermitian(a, rtol: float = 1e-13):
    """Pseudo-inverse (..., P, P) of symmetric a: eigenvalues below ``rtol`` of the largest are dropped."""
    values, vectors = eigh(a)
    top = jnp.max(jnp.abs(values), axis=-1, keepdims=True)
    keep = jnp.abs(values) > rtol * jnp.maximum(top, TINY)
    inverse = jnp.where(keep, 1.0 / jnp.where(keep, values, 1.0), 0.0)
    return (vectors * inverse[..., None, :]) @ jnp.swapaxes(vectors, -1, -2)


def rows_times(values, matrix):
    """``values @ matrix.T`` (..., M) for values (..., N) and a small matrix (M, N), as multiply–adds.

    XLA:CPU runs a dot whose contraction is a handful of wheels as a library call per row block
    (measured 16 ms for 6.5e4 × 3 × 4 against under 1 ms written out); spelled as broadcasts and a
    sum over the short axis it fuses with its neighbours.
    """
    total = values[..., 0, None] * matrix[:, 0]
    for n in range(1, values.shape[-1]):  # unrolled: a reduce over a short minor axis is slow too
        total = total + values[..., n, None] * matrix[:, n]
    return total
