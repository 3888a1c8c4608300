"""The fused float32 kernels against numpy."""

import jax
import jax.test_util
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax._ops import columns_times, inverse_3x3, rows_times, sincos, tanh
from omnijax.dynamics import fast_tanh
from omnijax.kinematics import inverse_3x3 as public_inverse_3x3

# float32 has a spacing of 6e-8 near 1; the polynomial and the three-part reduction add about
# one more unit: 1.5e-7 absolute over |x| < 6000 rad.
SINCOS_FLOAT32 = 1.5e-7


def test_float32_sincos_matches_numpy_over_a_wide_range():
    x = np.concatenate([np.linspace(-6000, 6000, 200_001), np.linspace(-4, 4, 10_001),
                        np.arange(-8, 9) * np.pi / 4]).astype(np.float32)
    sin, cos = jax.jit(sincos)(jnp.asarray(x))
    assert sin.dtype == jnp.float32
    exact = x.astype(np.float64)
    np.testing.assert_allclose(sin, np.sin(exact), atol=SINCOS_FLOAT32, rtol=0)
    np.testing.assert_allclose(cos, np.cos(exact), atol=SINCOS_FLOAT32, rtol=0)


def test_sincos_derivatives_and_float64_passthrough():
    x = jnp.linspace(-7.0, 7.0, 15, dtype=jnp.float32)
    d_sin = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    np.testing.assert_allclose(d_sin, np.cos(np.asarray(x, np.float64)), atol=SINCOS_FLOAT32)
    x64 = jnp.linspace(-7.0, 7.0, 15, dtype=jnp.float64)
    sin, cos = sincos(x64)
    np.testing.assert_array_equal(sin, jnp.sin(x64))
    np.testing.assert_array_equal(cos, jnp.cos(x64))


# XLA's own float32 tanh is the same rational function; both measured at 4.37 ulp at worst over
# |x| ≤ 12 on XLA:CPU (numpy's float32 tanh: 1.37). Evaluated without fused multiply–adds (a
# backend may not contract them) the same function reaches 5.47 ulp: 6 bounds both.
TANH_FLOAT32_ULP = 6.0


def test_float32_tanh_within_a_few_ulp_and_saturates_exactly():
    x = np.concatenate([np.linspace(-12, 12, 400_001), np.geomspace(1e-30, 7.9, 20_001),
                        -np.geomspace(1e-30, 7.9, 2_001), [0.0, 7.9053111, 7.905312, 9.0, 1e30]]).astype(np.float32)
    y = jax.jit(tanh)(jnp.asarray(x))
    assert y.dtype == jnp.float32
    exact = np.tanh(x.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(np.asarray(y, np.float64) - exact) / ulp) <= TANH_FLOAT32_ULP
    assert np.all(np.abs(np.asarray(y)) <= 1.0)
    saturated = np.abs(x) >= 7.9053111
    np.testing.assert_array_equal(np.asarray(y)[saturated], np.sign(x[saturated]))
    assert np.isnan(tanh(jnp.float32(np.nan)))
    assert tanh(jnp.float32(-np.inf)) == -1.0


# XLA:CPU's own float64 tanh (the same rational function) measured 6.0 ulp at worst, near
# |x| = 19 where tanh is within 1e-16 of 1; without fused multiply–adds it reaches 8: 9 bounds both.
TANH_FLOAT64_ULP = 9.0


def test_float64_tanh_within_a_few_ulp_and_saturates_exactly():
    x = np.concatenate([np.linspace(-25, 25, 1_000_001), np.geomspace(1e-300, 1, 50_001),
                        -np.geomspace(1e-8, 20, 50_001), [0.0, 17.7, 19.99, 20.0, 1e300]])
    y = np.asarray(jax.jit(tanh)(jnp.asarray(x)))
    assert y.dtype == np.float64
    exact = np.tanh(x)
    nonzero = exact != 0
    assert np.max(np.abs(y - exact)[nonzero] / np.spacing(np.abs(exact[nonzero]))) <= TANH_FLOAT64_ULP
    assert np.all(np.abs(y) <= 1.0) and np.all(y[x == 0.0] == 0.0)
    np.testing.assert_array_equal(y[np.abs(x) >= 20], np.sign(x[np.abs(x) >= 20]))
    assert np.isnan(tanh(jnp.float64(np.nan)))


def test_tanh_derivatives():
    x = jnp.linspace(-9.0, 9.0, 37, dtype=jnp.float32)
    derivative = jax.vmap(jax.grad(tanh))(x)
    # 1 − y² with y within TANH_FLOAT32_ULP (6 × 6e-8 near 1) of tanh x: 2 × 3.6e-7.
    np.testing.assert_allclose(derivative, 1 - np.tanh(np.asarray(x, np.float64)) ** 2, atol=7.2e-7)
    x64 = jnp.linspace(-9.0, 9.0, 37, dtype=jnp.float64)
    jax.test_util.check_grads(tanh, (x64,), order=2, modes=("fwd", "rev"))
    # 1 − y² with y within TANH_FLOAT64_ULP (9 × 1.1e-16 near 1) of tanh x: 2 × 1e-15.
    np.testing.assert_allclose(jax.vmap(jax.grad(tanh))(x64), 1 - np.tanh(np.asarray(x64)) ** 2, rtol=0, atol=2e-15)


def test_small_matrix_products_match_matmul():
    rng = np.random.default_rng(0)
    rows, columns = rng.normal(size=(5, 3)), rng.normal(size=(3, 5))
    vectors3, vectors5 = rng.normal(size=(2, 4, 3)), rng.normal(size=(2, 4, 5))
    np.testing.assert_allclose(rows_times(rows, vectors3), vectors3 @ rows.T, atol=1e-14)
    np.testing.assert_allclose(rows_times(rows, tuple(np.moveaxis(vectors3, -1, 0))), vectors3 @ rows.T, atol=1e-14)
    np.testing.assert_allclose(columns_times(columns, vectors5), vectors5 @ columns.T, atol=1e-14)


def lowered_text(function, x, platform):
    """StableHLO text of ``function`` jitted and lowered for ``platform`` (no device of it needed)."""
    return jax.jit(function).trace(x).lower(lowering_platforms=(platform,)).as_text()


def cuda_lowering_or_skip():
    try:
        lowered_text(jnp.sin, jnp.zeros(2, jnp.float32), "cuda")
    except Exception as error:  # noqa: BLE001 - any failure means this jax cannot lower for cuda
        pytest.skip(f"this jax cannot lower for cuda without its plugin: {type(error).__name__}: {error}")


BUILTINS = ("stablehlo.sine", "stablehlo.cosine", "stablehlo.tanh")


# A constant of each polynomial as StableHLO prints it: the first part of the π/2 split (sincos),
# the clamp of the float32 and float64 rational tanh.
SINCOS_MARK, TANH32_MARK, TANH64_MARK = "1.5703125", "7.90531111", "17.714196"


@pytest.mark.parametrize("name, function, dtype, builtins, mark", [
    ("sincos", sincos, jnp.float32, ("stablehlo.sine", "stablehlo.cosine"), SINCOS_MARK),
    ("jvp sincos", lambda x: jax.jvp(sincos, (x,), (jnp.ones_like(x),)), jnp.float32,
     ("stablehlo.sine", "stablehlo.cosine"), SINCOS_MARK),
    ("tanh", tanh, jnp.float32, ("stablehlo.tanh",), TANH32_MARK),
    ("tanh", tanh, jnp.float64, ("stablehlo.tanh",), TANH64_MARK),
    ("grad tanh", jax.vmap(jax.grad(tanh)), jnp.float32, ("stablehlo.tanh",), TANH32_MARK),
    ("fast_tanh", fast_tanh, jnp.float32, ("stablehlo.tanh",), TANH32_MARK),
])
def test_polynomials_on_cpu_only_builtins_elsewhere(name, function, dtype, builtins, mark):
    """Lowered for cpu: the polynomial and no transcendental op; lowered for cuda (from this CPU
    process, no GPU needed): the built-ins and no polynomial, derivatives included."""
    cuda_lowering_or_skip()
    x = jnp.linspace(-3.0, 3.0, 8, dtype=dtype)
    cpu = lowered_text(function, x, "cpu")
    assert mark in cpu and not [op for op in BUILTINS if op in cpu], name
    cuda = lowered_text(function, x, "cuda")
    assert all(op in cuda for op in builtins) and mark not in cuda, name


def test_float64_sincos_is_builtin_on_every_platform():
    cuda_lowering_or_skip()
    x = jnp.linspace(-3.0, 3.0, 8, dtype=jnp.float64)
    for platform in ("cpu", "cuda"):
        text = lowered_text(sincos, x, platform)
        assert "stablehlo.sine" in text and "stablehlo.cosine" in text, platform


def test_public_names_are_the_kernels():
    x = jnp.linspace(-9.0, 9.0, 37, dtype=jnp.float32)
    np.testing.assert_array_equal(jax.jit(fast_tanh)(x), jax.jit(tanh)(x))
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 5))
    gram = jnp.asarray(a @ a.T)
    np.testing.assert_array_equal(public_inverse_3x3(gram), inverse_3x3(gram))
    np.testing.assert_allclose(public_inverse_3x3(gram) @ gram, np.eye(3), atol=1e-12)
