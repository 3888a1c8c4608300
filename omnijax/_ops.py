"""Small elementwise kernels that XLA fuses well on every backend.

XLA's CPU backend lowers ``sin``/``cos`` to scalar library calls (≈ 0.1 G/s on this machine's
cores, 14× slower than its fused polynomial code), in the sweep kernel its ``tanh`` costs 1.3–1.4×
the same rational function written as multiply–adds (``benchmarks/bench_sweep.py``), and a ``dot``
with a contraction of 3 is a separate, unfused library call. The model's per-sample work is a rotation by φ and products
with (N, 3) matrices, so these helpers write both as plain multiply–adds: one fused loop per
model call, reading each input once.

The polynomials are for XLA:CPU only: :func:`sincos` and :func:`tanh` choose their branch with
``jax.lax.platform_dependent`` when the computation is lowered, so code lowered for a GPU or TPU
(where the built-in ``sin``/``cos``/``tanh`` are fast and exact to the backend's own ulp) gets
``jnp.sin``/``jnp.cos``/``jnp.tanh``, whatever the default backend of the tracing process.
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


def _builtin_sincos(x):
    return jnp.sin(x), jnp.cos(x)


def sincos(x):
    """(sin x, cos x) of an array: on XLA:CPU a fused polynomial in float32 (error < 1.5e-7 for
    |x| < 6000); ``jnp.sin``/``jnp.cos`` on other backends and in other dtypes (float64 stays
    exact to the last digit). The backend is the one the computation is lowered for.

    >>> s, c = sincos(jnp.float32(0.5))
    >>> print(f"{float(s):.6f} {float(c):.6f}")
    0.479426 0.877583
    """
    x = jnp.asarray(x)
    if x.dtype == jnp.float32:
        return jax.lax.platform_dependent(x, cpu=_fast_sincos, default=_builtin_sincos)
    return _builtin_sincos(x)


# tanh(x) ≈ x P(x²) / Q(x²) on |x| ≤ 7.905 (Eigen's ``generic_fast_tanh_float``, the rational
# function XLA itself uses for float32): within 4.4 ulp of the exact value on XLA:CPU, as XLA's
# own tanh (5.5 where a backend fuses no multiply–adds).
# Beyond the clamp tanh rounds to ±1 in float32 (to within 4 ulp), returned exactly.
_TANH_NUMERATOR = tuple(np.float32(c) for c in (
    4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
    -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16))
_TANH_DENOMINATOR = tuple(np.float32(c) for c in (
    4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06))
_TANH_CLAMP = np.float32(7.90531110763549805)


def _tanh_float32(x):
    clamped = jnp.clip(x, -_TANH_CLAMP, _TANH_CLAMP)
    x2 = clamped * clamped
    numerator = _TANH_NUMERATOR[-1]
    for coefficient in _TANH_NUMERATOR[-2::-1]:
        numerator = numerator * x2 + coefficient
    denominator = _TANH_DENOMINATOR[-1]
    for coefficient in _TANH_DENOMINATOR[-2::-1]:
        denominator = denominator * x2 + coefficient
    return jnp.where(jnp.abs(x) < _TANH_CLAMP, clamped * numerator / denominator, jnp.sign(x))


# float64: the rational function XLA:CPU itself emits for a float64 tanh (read from its LLVM IR:
# x P(x²) / Q(x²), both of degree 9 in x², on |x| ≤ 17.71, ±1 from |x| ≥ 20), within 6 ulp on
# XLA:CPU (8 where a backend fuses no multiply–adds).
# Written as multiply–adds it gives XLA's values (the tests compare with numpy's tanh) and fuses
# into the sweep's sample loop 1.27× faster than the tanh op.
_TANH64_NUMERATOR = tuple(np.frombuffer(bytes.fromhex(word)[::-1], np.float64)[0] for word in (
    "3B3F9F82E5D782DF", "3C2C3C836C04B4C8", "3CEC3379F905E662", "3D929AFF6C8EDD96", "3E2525A389DCE7C2",
    "3EA708819BE51CD9", "3F18996F4026A7FA", "3F787F80B957ED00", "3FC36FBA9B450E5A")) + (np.float64(1.0),)
_TANH64_DENOMINATOR = tuple(np.frombuffer(bytes.fromhex(word)[::-1], np.float64)[0] for word in (
    "3BBE8630CF903250", "3C90AABCA9A5FEA0", "3D4232981AA2BBA8", "3DDEE2F015EA8065", "3E681F1947C52304",
    "3EE26C82AB46D140", "3F4B2E7C4D488C04", "3FA1998830265B50", "3FDF0D32A2F7DC79")) + (np.float64(1.0),)
_TANH64_CLAMP = np.frombuffer(bytes.fromhex("4031B6D58F246197")[::-1], np.float64)[0]
_TANH64_SATURATED = np.float64(20.0)


def _tanh_float64(x):
    clamped = jnp.clip(x, -_TANH64_CLAMP, _TANH64_CLAMP)
    x2 = clamped * clamped
    numerator = _TANH64_NUMERATOR[0]
    for coefficient in _TANH64_NUMERATOR[1:]:
        numerator = numerator * x2 + coefficient
    denominator = _TANH64_DENOMINATOR[0]
    for coefficient in _TANH64_DENOMINATOR[1:]:
        denominator = denominator * x2 + coefficient
    return jnp.where(jnp.abs(x) >= _TANH64_SATURATED, jnp.sign(x), clamped * numerator / denominator)


@jax.custom_jvp
def _fast_tanh(x):
    return _tanh_float32(x) if x.dtype == jnp.float32 else _tanh_float64(x)


@_fast_tanh.defjvp
def _fast_tanh_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = _fast_tanh(x)
    return y, (1 - y * y) * dx


def tanh(x):
    """tanh x of an array: on XLA:CPU, XLA's own rational functions written as multiply–adds in
    float32 (within 4.4 ulp) and float64 (within 6 ulp); ``jnp.tanh`` on other backends and in
    other dtypes. The backend is the one the computation is lowered for.

    Use it where it was measured faster: in the sweep kernel it is 1.4× (float32) and 1.27×
    (float64) ``jnp.tanh``; in ``dynamics.wheel_torques`` it broke XLA's fusion (42 against
    145 M samples/s in float32), so the core model keeps ``jnp.tanh``. Public as
    ``omnijax.dynamics.fast_tanh``.

    >>> print(f"{float(tanh(jnp.float32(0.5))):.6f}")
    0.462117
    """
    x = jnp.asarray(x)
    if x.dtype in (jnp.float32, jnp.float64):
        return jax.lax.platform_dependent(x, cpu=_fast_tanh, default=jnp.tanh)
    return jnp.tanh(x)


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
