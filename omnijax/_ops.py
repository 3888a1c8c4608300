"""Small elementwise kernels that XLA fuses well on every backend.

XLA's CPU backend lowers ``sin``/``cos`` to scalar library calls (≈ 0.1 G/s on this machine's
cores, 14× slower than its fused polynomial code), and a ``dot`` with a contraction of 3 is a
separate, unfused library call. The model's per-sample work is a rotation by φ and products
with (N, 3) matrices, so these helpers write both as plain multiply–adds: one fused loop per
model call, reading each input once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Cody–Waite split of π/2 into three float32 parts (Cephes sinf/cosf): k · part is exact for
# |k| < 2¹², so the reduction keeps full float32 accuracy for |x| up to ≈ 6000 rad.
_HALF_PI_PARTS = (np.float32(1.5703125), np.float32(4.837512969970703125e-4), np.float32(7.54978995489188216e-8))
_SIN_COEFFICIENTS = (np.float32(-1.6666654611e-1), np.float32(8.3321608736e-3), np.float32(-1.9515295891e-4))
_COS_COEFFICIENTS = (np.float32(4.166664568298827e-2), np.float32(-1.388731625493765e-3), np.float32(2.443315711809948e-5))


def _sincos_float32(x):
    k = jnp.round(x * np.float32(2.0 / np.pi))
    r = x - k * _HALF_PI_PARTS[0] - k * _HALF_PI_PARTS[1] - k * _HALF_PI_PARTS[2]
    r2 = r * r
    a, b, c = _SIN_COEFFICIENTS
    sin_r = r + r * r2 * (a + r2 * (b + r2 * c))
    a, b, c = _COS_COEFFICIENTS
    cos_r = np.float32(1.0) - np.float32(0.5) * r2 + r2 * r2 * (a + r2 * (b + r2 * c))
    quadrant = k - np.float32(4.0) * jnp.floor(k * np.float32(0.25))  # k mod 4, as a float
    swap = (quadrant == 1) | (quadrant == 3)
    sin = jnp.where(swap, cos_r, sin_r)
    cos = jnp.where(swap, sin_r, cos_r)
    sin = jnp.where(quadrant >= 2, -sin, sin)
    cos = jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)
    return sin, cos


@jax.custom_jvp
def _fast_sincos(x):
    return _sincos_float32(x)


@_fast_sincos.defjvp
def _fast_sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    sin, cos = _fast_sincos(x)
    return (sin, cos), (cos * dx, -sin * dx)


def sincos(x):
    """(sin x, cos x) of an array: a fused polynomial in float32 (error < 1.5e-7 for |x| < 6000),
    ``jnp.sin``/``jnp.cos`` in other dtypes (float64 stays exact to the last digit)."""
    x = jnp.asarray(x)
    if x.dtype == jnp.float32:
        return _fast_sincos(x)
    return jnp.sin(x), jnp.cos(x)


def per_robot(*arrays):
    """Materialise per-robot constants (matrices, effective radii) once, outside the sample loop.

    Without the barrier XLA fuses them into the per-sample loop and recomputes them for every
    sample, a ``cos`` library call each; with it they are computed once per robot. It is the
    identity for values and derivatives.
    """
    return jax.lax.optimization_barrier(arrays)


def components(vector):
    """The three trailing components of (..., 3) vectors as a tuple of (...,) arrays."""
    return vector[..., 0], vector[..., 1], vector[..., 2]


def rows_times(matrix, vector):
    """``vector @ matrix.T`` for a small (N, 3) matrix and vectors → (..., N), fused.

    ``vector`` is a (..., 3) array or a tuple of its three (...,) components: passing
    components keeps XLA from materialising a stacked intermediate.
    """
    x, y, z = components(vector) if not isinstance(vector, tuple) else vector
    return x[..., None] * matrix[:, 0] + y[..., None] * matrix[:, 1] + z[..., None] * matrix[:, 2]


def columns_times(matrix, vector):
    """``vector @ matrix.T`` for a small (3, N) matrix and vectors (..., N) → (..., 3)."""
    return jnp.stack([jnp.sum(vector * matrix[row], axis=-1) for row in range(3)], axis=-1)


def inverse_3x3(m) -> jax.Array:
    """Inverse of a 3×3 matrix by cofactors: a few dozen flops, no LU custom call per robot.

    For the Gram matrices of valid wheel layouts (A Aᵀ, KᵀK: symmetric positive definite and well
    conditioned, since robots of rank < 3 are rejected), cofactors are as accurate as a pivoted
    solve. ``m`` is one (3, 3) matrix (vmap for batches).
    """
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]
    c02 = m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]
    c10 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c11 = m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]
    c12 = m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]
    c20 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    c21 = m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]
    c22 = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    determinant = m[0, 0] * c00 + m[0, 1] * c10 + m[0, 2] * c20
    adjugate = jnp.stack([jnp.stack([c00, c01, c02]), jnp.stack([c10, c11, c12]), jnp.stack([c20, c21, c22])])
    return adjugate / determinant
