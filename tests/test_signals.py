"""omnijax.signals against closed forms, numpy and scipy (scipy is the oracle, tests only)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate
import scipy.signal

from omnijax import signals
from omnijax.errors import InputError

# float64 round-off on O(1) signals after a few hundred multiply-adds
ROUNDOFF = 1e-12
# relative error of an estimated standard deviation from n independent samples is ~1/sqrt(2n);
# filtered noise is correlated over the filter length, so allow several times that
STD_RTOL = 0.05


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(1234)


def _nonuniform_times(rng, n=60):
    return np.cumsum(rng.uniform(0.005, 0.015, n))


# ---------------------------------------------------------------- resample


def test_resample_linear_matches_numpy_interp_with_trailing_dims(rng):
    t = _nonuniform_times(rng)
    x = rng.normal(size=(t.size, 2, 3))
    tq = rng.uniform(t[0] - 0.05, t[-1] + 0.05, 40)  # some outside: ends held
    got = np.asarray(signals.resample(t, x, tq))
    want = np.empty((tq.size, 2, 3))
    for i in range(2):
        for j in range(3):
            want[:, i, j] = np.interp(tq, t, x[:, i, j])
    np.testing.assert_allclose(got, want, atol=ROUNDOFF)


def test_resample_cubic_matches_scipy_hermite(rng):
    t = _nonuniform_times(rng)
    x = rng.normal(size=(t.size, 2))
    tq = rng.uniform(t[0], t[-1], 50)
    spline = scipy.interpolate.CubicHermiteSpline(t, x, np.gradient(x, t, axis=0), axis=0)
    np.testing.assert_allclose(np.asarray(signals.resample(t, x, tq, method="cubic")), spline(tq), atol=1e-10)


def test_offset_means_source_clock_minus_destination_clock():
    # the source clock reads t + c when the destination reads t
    c = 0.0123
    t_true = np.linspace(0.0, 2.0, 401)
    x = np.sin(3.0 * t_true)
    t_src = t_true + c  # source stamps
    t_dst = t_true[20:-20]
    got = np.asarray(signals.resample(t_src, x, t_dst, offset=c, method="cubic"))
    # cubic Hermite error ~ h^3 |x'''| with h = 5 ms: well under 1e-6
    np.testing.assert_allclose(got, np.sin(3.0 * t_dst), atol=1e-6)


def test_offset_gradient_closed_form_and_finite_differences():
    f = 0.7
    t = np.arange(0.0, 3.0, 0.01)
    x = np.sin(2 * np.pi * f * t)
    tq = np.array([0.5031, 1.2207, 2.4443])  # away from sample times (no kinks nearby)
    w = 2 * np.pi * f
    h = 0.01
    # interpolation error of the slope: linear ≤ max|x''| h/2 = w² h/2; cubic Hermite with
    # 3-point slopes is O(h²): bound it by w³ h²
    for method, bound in (("linear", w**2 * h / 2), ("cubic", w**3 * h**2)):

        def value(c, method=method):
            return signals.resample(t, x, tq, offset=c, method=method)

        slope = jax.jacfwd(value)(0.0)
        assert np.all(np.abs(slope - w * np.cos(w * tq)) < bound)
        eps = 1e-6
        fd = (value(eps) - value(-eps)) / (2 * eps)
        np.testing.assert_allclose(slope, fd, rtol=1e-7)
    # linear: exactly the slope of each segment
    slopes = []
    for q in tq:
        i = np.searchsorted(t, q) - 1
        slopes.append((x[i + 1] - x[i]) / (t[i + 1] - t[i]))
    per_point = jax.jacfwd(lambda c: signals.resample(t, x, tq, offset=c))(0.0)
    np.testing.assert_allclose(per_point, slopes, rtol=1e-9)


def test_resample_vmaps_over_offsets_like_a_loop():
    t = np.arange(50) * 0.02
    x = np.stack([np.sin(t), np.cos(2 * t)], axis=-1)
    offsets = np.array([-0.013, 0.0, 0.007, 0.031])
    batched = jax.vmap(lambda c: signals.resample(t, x, t[5:-5], offset=c, method="cubic"))(offsets)
    for k, c in enumerate(offsets):
        np.testing.assert_allclose(batched[k], signals.resample(t, x, t[5:-5], offset=c, method="cubic"), atol=ROUNDOFF)


def test_resample_jits_with_traced_offset_and_keeps_float32():
    t = np.arange(100, dtype=np.float32) * 0.01
    x = np.cos(t).astype(np.float32)
    out = jax.jit(lambda c: signals.resample(t, x, t[10:20], offset=c, method="cubic"))(jnp.float32(0.003))
    assert out.dtype == jnp.float32


def test_resample_rejects_bad_input():
    t = np.arange(5.0)
    with pytest.raises(InputError, match="method"):
        signals.resample(t, t, t, method="quadratic")
    with pytest.raises(InputError, match="x_src"):
        signals.resample(t, np.zeros(4), t)
    with pytest.raises(InputError, match="offset"):
        signals.resample(t, t, t, offset=np.zeros(2))


def test_interval_lookup_finds_the_same_intervals_as_a_binary_search(rng):
    # bursts and gaps: cells must be refined until none holds more than LOOKUP_PROBES samples
    t = np.concatenate([_nonuniform_times(rng, 80), 2.0 + np.cumsum(rng.uniform(1e-4, 2e-4, 30)),
                        3.0 + _nonuniform_times(rng, 40)])
    lookup = signals.interval_lookup(t)
    per_cell = np.bincount(np.floor((t - t[0]) * lookup["inverse_cell"]).astype(int))
    assert per_cell.max() <= signals.LOOKUP_PROBES
    tq = np.concatenate([rng.uniform(t[0] - 0.5, t[-1] + 0.5, 400), t, t[:-1] + 1e-9])  # on and beside samples
    x = rng.normal(size=(t.size, 2))
    for method in ("linear", "cubic"):
        plain = np.asarray(signals.resample(t, x, tq, method=method))
        fast = np.asarray(signals.resample(t, x, tq, method=method, lookup=lookup))
        np.testing.assert_array_equal(fast, plain)
    i_want = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    np.testing.assert_array_equal(np.asarray(signals._interval(jnp.asarray(t), jnp.asarray(tq), lookup)), i_want)


def test_given_tangents_equal_the_computed_ones(rng):
    t = _nonuniform_times(rng)
    x = rng.normal(size=(t.size, 3))
    tq = rng.uniform(t[0], t[-1], 30)
    tangents = signals.hermite_tangents(t, x)
    np.testing.assert_allclose(tangents, np.gradient(x, t, axis=0), atol=ROUNDOFF)
    # computed apart or inside the resampling kernel: the same formula, fused differently
    np.testing.assert_allclose(np.asarray(signals.resample(t, x, tq, method="cubic", tangents=tangents)),
                               np.asarray(signals.resample(t, x, tq, method="cubic")), rtol=0, atol=ROUNDOFF)


def test_interval_lookup_rejects_bad_times():
    with pytest.raises(InputError, match="t_src.*T >= 2"):
        signals.interval_lookup(np.array([1.0]))
    with pytest.raises(InputError, match="strictly increasing"):
        signals.interval_lookup(np.array([0.0, 1.0, 1.0, 2.0]))


# ---------------------------------------------------------------- Savitzky-Golay


@pytest.mark.parametrize("window,order,deriv", [(5, 2, 0), (11, 3, 1), (21, 2, 1), (15, 4, 2), (7, 1, 0)])
def test_savgol_matches_scipy(rng, window, order, deriv):
    delta = 0.01
    x = rng.normal(size=(80, 3)).cumsum(axis=0)
    got = np.asarray(signals.savgol(x, window, order, deriv=deriv, delta=delta))
    want = scipy.signal.savgol_filter(x, window, order, deriv=deriv, delta=delta, axis=0, mode="interp")
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(got, want, atol=1e-10 * scale)
    for pos in (0, window // 2, window - 1):
        np.testing.assert_allclose(
            signals.savgol_coeffs(window, order, deriv, delta, pos=pos),
            scipy.signal.savgol_coeffs(window, order, deriv, delta, pos=pos, use="dot"),
            atol=1e-9 / delta**deriv,
        )


def test_savgol_derivative_noise_gain_closed_form_and_empirical(rng):
    delta = 0.01
    for half in (3, 10, 25):
        c = signals.savgol_coeffs(2 * half + 1, 2, deriv=1, delta=delta)
        closed = 1.0 / (delta * np.sqrt(half * (half + 1) * (2 * half + 1) / 3.0))
        assert signals.noise_gain(c) == pytest.approx(closed, rel=1e-10)
    sigma = 1e-3
    noise = rng.normal(scale=sigma, size=20000)
    out = np.asarray(signals.savgol(noise, 21, 2, deriv=1, delta=delta))[50:-50]
    gain = signals.noise_gain(signals.savgol_coeffs(21, 2, 1, delta))
    assert np.std(out) == pytest.approx(gain * sigma, rel=STD_RTOL)


def test_savgol_derivative_response_is_ideal_at_low_frequency():
    rate = 100.0
    c = signals.savgol_coeffs(21, 3, deriv=1, delta=1 / rate)
    f = np.array([0.1, 0.5])
    h = signals.fir_response(c, f, rate)
    np.testing.assert_allclose(h.real, 0.0, atol=1e-9)  # antisymmetric: pure imaginary
    np.testing.assert_allclose(h.imag, 2 * np.pi * f, rtol=1e-4)


def test_savgol_rejects_bad_settings():
    with pytest.raises(InputError, match="window"):
        signals.savgol(np.zeros(30), 6, 2)
    with pytest.raises(InputError, match="order"):
        signals.savgol(np.zeros(30), 5, 5)
    with pytest.raises(InputError, match="deriv"):
        signals.savgol(np.zeros(30), 5, 2, deriv=3)
    with pytest.raises(InputError, match="x"):
        signals.savgol(np.zeros(4), 5, 2)


# ---------------------------------------------------------------- central differences


def test_central_difference_matches_numpy_gradient_nonuniform(rng):
    t = _nonuniform_times(rng)
    x = rng.normal(size=(t.size, 2))
    np.testing.assert_allclose(np.asarray(signals.central_difference(x, t)), np.gradient(x, t, axis=0), atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(signals.central_difference(x, 0.01)), np.gradient(x, 0.01, axis=0), atol=1e-9
    )


def test_central_second_difference_exact_on_quadratics(rng):
    t = _nonuniform_times(rng)
    x = 3.0 + 2.0 * t - 4.5 * t**2  # x'' = -9 everywhere, and the 3-point formula is exact
    np.testing.assert_allclose(np.asarray(signals.central_difference(x, t, deriv=2)), -9.0, atol=1e-6)


def test_central_difference_noise_gains(rng):
    delta, sigma = 0.01, 1e-3
    noise = rng.normal(scale=sigma, size=20000)
    d1 = np.asarray(signals.central_difference(noise, delta))[1:-1]
    d2 = np.asarray(signals.central_difference(noise, delta, deriv=2))[1:-1]
    assert np.std(d1) == pytest.approx(sigma / (np.sqrt(2) * delta), rel=STD_RTOL)
    assert np.std(d2) == pytest.approx(np.sqrt(6) * sigma / delta**2, rel=STD_RTOL)


# ---------------------------------------------------------------- low-pass


@pytest.mark.parametrize("window", ["blackman", "hamming", "hann"])
def test_lowpass_coeffs_match_scipy_firwin(window):
    got = signals.lowpass_coeffs(5.0, 100.0, numtaps=41, window=window)
    want = scipy.signal.firwin(41, 5.0, window=window, fs=100.0)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_lowpass_response_cutoff_and_stopband():
    rate, cutoff = 100.0, 5.0
    h = signals.lowpass_coeffs(cutoff, rate)  # default length: transition ≈ cutoff wide
    response = signals.fir_response(h, np.array([0.0, cutoff, 2.0 * cutoff, 3.0 * cutoff, 40.0]), rate)
    np.testing.assert_allclose(response.imag, 0.0, atol=1e-12)  # zero phase
    assert response.real[0] == pytest.approx(1.0, abs=1e-12)
    assert response.real[1] == pytest.approx(0.5, abs=0.01)  # -6 dB at the cut-off
    assert np.all(np.abs(response.real[3:]) < 10 ** (-70 / 20))  # Blackman stop band
    assert signals.noise_gain(h) == pytest.approx(np.sqrt(2 * cutoff / rate), rel=0.15)


def test_lowpass_is_the_causal_fir_without_its_delay(rng):
    h = signals.lowpass_coeffs(8.0, 100.0, numtaps=31)
    half = 15
    x = rng.normal(size=(300, 2))
    got = np.asarray(signals.lowpass(x, 8.0, 100.0, numtaps=31))
    causal = scipy.signal.lfilter(h, 1.0, x, axis=0)  # delayed by (numtaps - 1)/2 samples
    np.testing.assert_allclose(got[half:-half], causal[2 * half :], atol=1e-12)


def test_lowpass_passes_a_slow_sine_without_phase_shift():
    t = np.arange(1000) / 100.0
    x = np.sin(2 * np.pi * 0.5 * t)
    got = np.asarray(signals.lowpass(x, 5.0, 100.0))
    gain = signals.fir_response(signals.lowpass_coeffs(5.0, 100.0), np.array([0.5]), 100.0).real[0]
    np.testing.assert_allclose(got[100:-100], gain * x[100:-100], atol=1e-9)


def test_lowpass_rejects_bad_settings():
    with pytest.raises(InputError, match="cutoff_hz"):
        signals.lowpass(np.zeros(100), 60.0, 100.0)
    with pytest.raises(InputError, match="numtaps"):
        signals.lowpass(np.zeros(100), 5.0, 100.0, numtaps=10)
    with pytest.raises(InputError, match="window"):
        signals.lowpass(np.zeros(100), 5.0, 100.0, window="kaiser")


# ---------------------------------------------------------------- time stamps


def test_find_gaps_and_uniformity():
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(1.5, 2, 0.01)])
    gaps = signals.find_gaps(t, 0.05)
    np.testing.assert_allclose(gaps, [[0.99, 1.5]], atol=1e-12)
    assert signals.find_gaps(t, 1.0).shape == (0, 2)
    assert not signals.is_uniform(t)
    assert signals.is_uniform(np.arange(0, 1, 0.01))
    assert signals.median_interval(t) == pytest.approx(0.01)
    with pytest.raises(InputError, match=r"stamps: expected uniform.*t=0\.99"):
        signals.check_uniform(t, name="stamps")
    assert signals.check_uniform(np.arange(0, 1, 0.01)) == pytest.approx(0.01)
    with pytest.raises(InputError, match="max_gap"):
        signals.find_gaps(t, 0.0)


def test_overlap():
    assert signals.overlap(np.array([0.0, 5.0]), np.array([1.0, 9.0]), offset=-1.0) == (2.0, 5.0)
    start, end = signals.overlap(np.array([0.0, 1.0]), np.array([5.0, 6.0]))
    assert start > end
