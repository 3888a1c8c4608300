"""Sampled signals: resampling onto one clock, derivatives with documented filters, gaps.

Arrays in, arrays out: nothing here knows of robots. The time axis is the leading one;
a signal is ``x: (T, ...)`` with any trailing dimensions, sampled at times ``t: (T,)`` in s.

What each filter does to white measurement noise matters to identification (it weights the
residuals by it), so every filter states its *noise gain*: for input noise of standard
deviation σ, independent from sample to sample, the output noise has standard deviation
``gain · σ`` (for a FIR filter with coefficients c, ``gain = ‖c‖₂``), and is no longer
white: neighbouring outputs are correlated over the filter's length.
:func:`noise_gain` and :func:`fir_response` compute both properties for any coefficients.

- :func:`resample` — linear or cubic-Hermite interpolation onto another clock, with a time
  offset between the clocks that gradients flow through (``jax.grad`` w.r.t. ``offset``).
- :func:`savgol_coeffs` / :func:`savgol` — Savitzky–Golay smoothing and derivatives on
  uniform samples (least-squares polynomial fits over a sliding window).
- :func:`central_difference` — first and second derivatives by central differences on
  uniform or non-uniform samples.
- :func:`lowpass_coeffs` / :func:`lowpass` — zero-phase windowed-sinc FIR low-pass.
- :func:`find_gaps`, :func:`median_interval`, :func:`is_uniform`, :func:`check_uniform`,
  :func:`overlap` — host-side (numpy) checks of time stamps.

The filters are linear in the signal and written in ``jax.numpy``, so they jit, vmap and
differentiate; their coefficients are computed once in numpy from their static settings.
Time stamps near 1.7e9 s (ROS epoch times) lose precision in float32: subtract a common
start time before working in float32.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import InputError

__all__ = [
    "resample",
    "interval_lookup",
    "hermite_tangents",
    "savgol_coeffs",
    "savgol",
    "central_difference",
    "lowpass_coeffs",
    "lowpass",
    "noise_gain",
    "fir_response",
    "find_gaps",
    "median_interval",
    "is_uniform",
    "check_uniform",
    "overlap",
]


# --------------------------------------------------------------------------- resampling


def _check_stream(t, x, t_name: str, x_name: str) -> None:
    if t.ndim != 1:
        raise InputError(f"{t_name}: expected shape (T,), got {tuple(t.shape)}")
    if t.shape[0] < 2:
        raise InputError(f"{t_name}: expected at least 2 samples, got {t.shape[0]}")
    if x.ndim < 1 or x.shape[0] != t.shape[0]:
        raise InputError(
            f"{x_name}: expected shape ({t.shape[0]}, ...) to match {t_name}, got {tuple(x.shape)}"
        )


def _hermite_tangents(t, x):
    """(T, ...) slopes dx/dt at the samples: 2nd-order 3-point formula, 1st order at the ends.

    The same slopes as ``numpy.gradient(x, t, axis=0)`` (``edge_order=1``).
    """
    h = jnp.diff(t)  # (T-1,)
    expand = (slice(None),) + (None,) * (x.ndim - 1)
    h1 = h[:-1][expand]  # t_k - t_{k-1}
    h2 = h[1:][expand]  # t_{k+1} - t_k
    xm, x0, xp = x[:-2], x[1:-1], x[2:]
    interior = (
        -h2 / (h1 * (h1 + h2)) * xm + (h2 - h1) / (h1 * h2) * x0 + h1 / (h2 * (h1 + h2)) * xp
    )
    first = (x[1] - x[0]) / h[0]
    last = (x[-1] - x[-2]) / h[-1]
    return jnp.concatenate([first[None], interior, last[None]], axis=0)


LOOKUP_PROBES = 4  # source samples a lookup cell may hold: each query compares against this many


def interval_lookup(t_src) -> dict:
    """A table that finds the interval of any time in ``t_src`` without a binary search (host, numpy).

    The time axis is cut into cells of equal length h (half the median sample interval, halved
    again until no cell holds more than :data:`LOOKUP_PROBES` samples); ``index[k]`` is the
    interval that holds the start of cell k. A query in cell k is then ``index[k]`` plus the
    number of the next few samples at or before it: a gather and four comparisons, where
    ``jnp.searchsorted`` runs a loop of log₂ T steps (measured 4 ms against 0.2 ms for 6.5e4
    queries on this project's 2-core machine). Pass it to :func:`resample` as ``lookup``.

    Arguments:
        t_src: (T,) s, strictly increasing.

    Returns:
        {"index": (L,) int32, "origin": () s, "inverse_cell": () 1/s}.
    """
    t = np.asarray(t_src, np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"t_src: expected shape (T,) with T >= 2, got {t.shape}")
    if not np.all(np.diff(t) > 0):
        raise InputError("t_src: expected strictly increasing times")
    h = 0.5 * float(np.median(np.diff(t)))
    while True:
        cells = int(np.ceil((t[-1] - t[0]) / h)) + 2
        per_cell = np.bincount(np.floor((t - t[0]) / h).astype(np.int64), minlength=cells)
        if per_cell.max() <= LOOKUP_PROBES or cells > 64 * t.shape[0]:
            break
        h *= 0.5
    starts = t[0] + h * np.arange(cells)
    index = np.clip(np.searchsorted(t, starts, side="right") - 1, 0, t.shape[0] - 2).astype(np.int32)
    return {"index": index, "origin": np.float64(t[0]), "inverse_cell": np.float64(1.0 / h)}


def resample(t_src, x_src, t_dst, offset=0.0, method: str = "linear", *, tangents=None, lookup=None):
    """Resample a stream onto another clock: ``x_src`` evaluated at ``t_dst + offset``.

    ``offset`` is the source clock minus the destination clock: when the destination clock
    reads t, the source clock reads t + offset. It may be a traced scalar: the result is
    differentiable in it (and in ``x_src``), which is how a fit estimates the time offset
    between two streams. Outside ``[t_src[0], t_src[-1]]`` the end values are held (and
    the gradient with respect to ``offset`` is 0 there): use :func:`overlap` to keep to the
    common time range.

    Methods:
        ``"linear"``: piecewise linear; d/d(offset) is the slope of the segment (piecewise
        constant; at a sample time exactly, the slope of the segment to its right).
        Interpolation error ≤ h² max|x''| / 8 for sample spacing h.
        ``"cubic"``: cubic Hermite with slopes from 3-point differences (the slopes of
        ``numpy.gradient``); C¹, so d/d(offset) is continuous. Error O(h³).
        Interpolation is linear in the samples: at a sample time it returns the sample,
        mid-way between samples white noise σ becomes σ/√2 (linear) or ≈0.74σ (cubic).

    Arguments:
        t_src: (T,) s, strictly increasing sample times of the source stream (not checked
            under jit).
        x_src: (T, ...) the source samples, any trailing dimensions (angles must be
            unwrapped: interpolation across a ±π wrap is wrong).
        t_dst: (K,) s, the destination times (any order).
        offset: () s, source clock minus destination clock.
        method: "linear" or "cubic".
        tangents: optional (T, ...) the cubic's slopes at the samples, when they were computed
            once for many calls (default: the 3-point slopes, computed here).
        lookup: optional :func:`interval_lookup` of ``t_src``, which finds each query's
            interval with a gather instead of a binary search (the same intervals).

    Returns:
        (K, ...) the resampled values, the dtype of ``x_src`` (promoted with ``t``).

    >>> import numpy as np
    >>> t = np.array([0.0, 1.0, 2.0]); x = np.array([0.0, 10.0, 30.0])
    >>> np.asarray(resample(t, x, np.array([0.5, 1.5]))).tolist()
    [5.0, 20.0]
    >>> np.asarray(resample(t, x, np.array([0.5]), offset=1.0)).tolist()
    [20.0]
    """
    if method not in ("linear", "cubic"):
        raise InputError(f"method: expected 'linear' or 'cubic', got {method!r}")
    t_src = jnp.asarray(t_src)
    x_src = jnp.asarray(x_src)
    t_dst = jnp.asarray(t_dst)
    _check_stream(t_src, x_src, "t_src", "x_src")
    if t_dst.ndim != 1:
        raise InputError(f"t_dst: expected shape (K,), got {tuple(t_dst.shape)}")
    offset = jnp.asarray(offset)
    if offset.ndim != 0:
        raise InputError(f"offset: expected a scalar, got shape {tuple(offset.shape)}")

    return _resample(t_src, x_src, t_dst, offset, method, tangents, lookup)


def hermite_tangents(t, x):
    """(T, ...) the slopes :func:`resample`'s cubic uses at the samples (``numpy.gradient``'s), for ``tangents``."""
    return _hermite_tangents(jnp.asarray(t), jnp.asarray(x))


def _interval(t_src, tq, lookup):
    """Index (K,) of the segment [t_i, t_{i+1}] holding each tq (clipped to the ends)."""
    n = t_src.shape[0]
    if lookup is None:
        return jnp.clip(jnp.searchsorted(t_src, tq, side="right") - 1, 0, n - 2)
    table = lookup["index"]
    cell = jnp.clip(jnp.floor((tq - lookup["origin"]) * lookup["inverse_cell"]), 0, table.shape[0] - 1)
    i = table[cell.astype(jnp.int32)]
    for _ in range(LOOKUP_PROBES):  # a cell holds at most this many samples: step past each one ≤ tq
        i = i + (t_src[jnp.minimum(i + 1, n - 1)] <= tq).astype(i.dtype)
    return jnp.clip(i, 0, n - 2)


@functools.partial(jax.jit, static_argnames="method")
def _resample(t_src, x_src, t_dst, offset, method: str, tangents=None, lookup=None):
    # jitted so that an eager call compiles one kernel, not one per operation (inlined under jit)
    tq = t_dst + offset
    # index of the segment [t_i, t_{i+1}] holding tq; integer, so no gradient flows here
    i = _interval(t_src, tq, lookup)
    t0 = t_src[i]
    h = t_src[i + 1] - t0
    s = jnp.clip((tq - t0) / h, 0.0, 1.0)  # clip: hold the end values outside the range
    expand = (slice(None),) + (None,) * (x_src.ndim - 1)
    s = s[expand]
    x0 = x_src[i]
    x1 = x_src[i + 1]
    if method == "linear":
        return x0 + s * (x1 - x0)
    m = _hermite_tangents(t_src, x_src) if tangents is None else tangents
    hh = h[expand]
    s2 = s * s
    s3 = s2 * s
    h00 = 2 * s3 - 3 * s2 + 1
    h10 = s3 - 2 * s2 + s
    h01 = -2 * s3 + 3 * s2
    h11 = s3 - s2
    return h00 * x0 + h10 * hh * m[i] + h01 * x1 + h11 * hh * m[i + 1]


# --------------------------------------------------------------------------- FIR helpers


def noise_gain(coeffs) -> float:
    """Standard deviation of a FIR filter's output per unit standard deviation of white input.

    Arguments:
        coeffs: (L,) the filter coefficients (already divided by dt^deriv for derivatives).

    Returns:
        ‖coeffs‖₂, a float.

    >>> round(noise_gain(np.full(4, 0.25)), 6)  # a 4-point mean halves the noise
    0.5
    """
    return float(np.sqrt(np.sum(np.square(np.asarray(coeffs, dtype=np.float64)))))


def fir_response(coeffs, freq_hz, rate_hz: float):
    """Frequency response of a centred FIR filter ``y[k] = Σ_j c[j] x[k - h + j]``.

    Arguments:
        coeffs: (L,) coefficients, L odd, h = (L-1)/2 (the centre tap at index h).
        freq_hz: (F,) frequencies in Hz.
        rate_hz: the sample rate in Hz.

    Returns:
        (F,) complex numpy array H(f): the output for input e^{i 2π f t} is H(f) e^{i 2π f t}.
        A symmetric (smoothing) filter has a real H (zero phase); an antisymmetric
        derivative filter has H ≈ i 2π f at low frequency.

    >>> float(abs(fir_response(np.array([0.25, 0.5, 0.25]), np.array([0.0]), 100.0)[0]))
    1.0
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim != 1 or c.shape[0] % 2 != 1:
        raise InputError(f"coeffs: expected an odd-length (L,) array, got shape {c.shape}")
    half = (c.shape[0] - 1) // 2
    lags = np.arange(c.shape[0]) - half  # y[k] uses x[k + lag]
    f = np.asarray(freq_hz, dtype=np.float64)
    return np.exp(2j * np.pi * np.multiply.outer(f, lags) / rate_hz) @ c


def _correlate_valid(x, coeffs: np.ndarray):
    """(T - L + 1, ...) Σ_j c[j] x[k + j] for every full window (x: (T, ...), c: (L,))."""
    x = jnp.asarray(x)
    # the coefficients take x's dtype: float32 signals stay float32
    return _correlate(x, jnp.asarray(np.asarray(coeffs, np.float64), dtype=x.dtype))


@jax.jit
def _correlate(x, coeffs):
    length = coeffs.shape[0]
    n_out = x.shape[0] - length + 1
    out = coeffs[0] * x[0:n_out]
    for j in range(1, length):  # L shifted slices: cheap, and traced once
        out = out + coeffs[j] * x[j : j + n_out]
    return out


# --------------------------------------------------------------------------- Savitzky-Golay


def _check_savgol(window: int, order: int, deriv: int, delta: float) -> None:
    if not isinstance(window, (int, np.integer)) or window < 3 or window % 2 != 1:
        raise InputError(f"window: expected an odd integer >= 3, got {window!r}")
    if not isinstance(order, (int, np.integer)) or not 0 <= order < window:
        raise InputError(f"order: expected an integer in [0, window={window}), got {order!r}")
    if not isinstance(deriv, (int, np.integer)) or not 0 <= deriv <= order:
        raise InputError(f"deriv: expected an integer in [0, order={order}], got {deriv!r}")
    if not (isinstance(delta, (int, float, np.floating)) and delta > 0 and math.isfinite(delta)):
        raise InputError(f"delta: expected a positive sample spacing in s, got {delta!r}")


def savgol_coeffs(window: int, order: int, deriv: int = 0, delta: float = 1.0, pos=None):
    """Savitzky–Golay coefficients: the ``deriv``-th derivative of a least-squares polynomial.

    The polynomial of degree ``order`` fitted (least squares, numpy) to ``window`` uniform
    samples, differentiated ``deriv`` times and evaluated at sample ``pos`` of the window.

    Arguments:
        window: odd number of samples in the window (≥ 3).
        order: polynomial degree, < window.
        deriv: derivative order, ≤ order.
        delta: s, the sample spacing (the result is divided by delta**deriv).
        pos: index in the window where the fit is evaluated; None: the centre.

    Returns:
        (window,) float64 numpy array c, in time order: ``y[k] = Σ_j c[j] x[k - pos + j]``
        (scipy's ``savgol_coeffs(..., use="dot")``).

    Noise: the output noise is σ·‖c‖₂ (:func:`noise_gain`). At the centre, for smoothing
    with order 0–1 it is σ/√window; for the first derivative with order 1 or 2 (window
    2h+1) c_j = j/(Σ j² δ), so ‖c‖₂ = 1/(δ √(h(h+1)(2h+1)/3)) — compare the central
    difference's 1/(√2 δ). The −3 dB bandwidth of the smoother shrinks as window grows and
    widens with order: check it with :func:`fir_response`.

    >>> np.round(savgol_coeffs(5, 2, deriv=1), 6).tolist()
    [-0.2, -0.1, 0.0, 0.1, 0.2]
    """
    _check_savgol(window, order, deriv, delta)
    half = (window - 1) // 2
    pos = half if pos is None else int(pos)
    if not 0 <= pos < window:
        raise InputError(f"pos: expected an index in [0, {window}), got {pos}")
    z = np.arange(window, dtype=np.float64) - pos
    vander = z[:, None] ** np.arange(order + 1)[None, :]  # (window, order+1)
    # row `deriv` of the pseudo-inverse maps samples to the deriv-th polynomial coefficient
    pinv = np.linalg.lstsq(vander, np.eye(window), rcond=None)[0]  # (order+1, window)
    return pinv[deriv] * math.factorial(deriv) / delta**deriv


def savgol(x, window: int, order: int, deriv: int = 0, delta: float = 1.0):
    """Savitzky–Golay smoothing or differentiation of a uniformly sampled signal.

    Each output is the ``deriv``-th derivative, at its own sample, of the polynomial of
    degree ``order`` fitted to the ``window`` samples centred on it. The first and last
    (window-1)/2 outputs come from the polynomial fitted to the first / last full window
    (scipy's ``mode="interp"``), so the output has the input's length and no padding
    artefacts, but noisier edges. Zero phase (no delay) in the interior.

    Arguments:
        x: (T, ...) samples at uniform spacing ``delta`` (T ≥ window).
        window, order, deriv, delta: as in :func:`savgol_coeffs`.

    Returns:
        (T, ...) the filtered signal (units of x per s**deriv).

    Noise: see :func:`savgol_coeffs` (interior gain ‖c‖₂).

    >>> t = np.arange(20) * 0.1
    >>> np.allclose(savgol(3 * t**2, 7, 2, deriv=1, delta=0.1), 6 * t, atol=1e-4)
    True
    """
    _check_savgol(window, order, deriv, delta)
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[0] < window:
        raise InputError(f"x: expected shape (T, ...) with T >= window={window}, got {tuple(x.shape)}")
    half = (window - 1) // 2
    centre = savgol_coeffs(window, order, deriv, delta)
    interior = _correlate_valid(x, centre)
    head_c = np.stack([savgol_coeffs(window, order, deriv, delta, pos=p) for p in range(half)])
    tail_c = np.stack(
        [savgol_coeffs(window, order, deriv, delta, pos=p) for p in range(half + 1, window)]
    )
    head = jnp.tensordot(jnp.asarray(head_c, dtype=interior.dtype), x[:window], axes=1)
    tail = jnp.tensordot(jnp.asarray(tail_c, dtype=interior.dtype), x[-window:], axes=1)
    return jnp.concatenate([head, interior, tail], axis=0)


# --------------------------------------------------------------------------- differences


def central_difference(x, t, deriv: int = 1):
    """First or second derivative by central differences (uniform or non-uniform samples).

    ``deriv=1``: interior d_k = the 3-point second-order formula (for uniform spacing δ,
    (x[k+1] - x[k-1]) / 2δ), one-sided first-order differences at the two ends — the same
    as ``numpy.gradient(x, t, axis=0)``. ``deriv=2``: interior
    2[(x[k+1]-x[k])/h₊ - (x[k]-x[k-1])/h₋]/(h₊+h₋) (uniform: (x[k+1] - 2x[k] + x[k-1])/δ²),
    the ends copy their neighbour. No smoothing: the frequency response is
    i·sin(2πfδ)/δ (deriv=1, uniform), which is the ideal i2πf below ~0.1 of the sample rate.

    Noise (uniform spacing δ, interior): gain 1/(√2 δ) for deriv=1 and √6/δ² for deriv=2 —
    large: at 100 Hz, 1 mm of pose noise becomes 71 mm/s of velocity noise and 2.4 m/s² of
    acceleration noise. Smooth first (:func:`lowpass`) or use :func:`savgol`.

    Arguments:
        x: (T, ...) samples, T ≥ 3.
        t: () s, a uniform spacing, or (T,) s, strictly increasing sample times.
        deriv: 1 or 2.

    Returns:
        (T, ...) the derivative estimate (units of x per s**deriv).

    >>> np.asarray(central_difference(np.array([0.0, 1.0, 4.0, 9.0]), 1.0)).tolist()
    [1.0, 2.0, 4.0, 5.0]
    """
    if deriv not in (1, 2):
        raise InputError(f"deriv: expected 1 or 2, got {deriv!r}")
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[0] < 3:
        raise InputError(f"x: expected shape (T, ...) with T >= 3, got {tuple(x.shape)}")
    t = jnp.asarray(t)
    if t.ndim == 0:
        t = jnp.arange(x.shape[0], dtype=jnp.result_type(t, x)) * t
    elif t.shape != (x.shape[0],):
        raise InputError(f"t: expected a scalar spacing or shape ({x.shape[0]},), got {tuple(t.shape)}")
    if deriv == 1:
        return _hermite_tangents(t, x)
    h = jnp.diff(t)
    expand = (slice(None),) + (None,) * (x.ndim - 1)
    hm = h[:-1][expand]
    hp = h[1:][expand]
    interior = 2.0 * ((x[2:] - x[1:-1]) / hp - (x[1:-1] - x[:-2]) / hm) / (hp + hm)
    return jnp.concatenate([interior[:1], interior, interior[-1:]], axis=0)


# --------------------------------------------------------------------------- low-pass


_WINDOWS = {"blackman": np.blackman, "hamming": np.hamming, "hann": np.hanning}
# main-lobe transition width of each window, in units of rate/numtaps (for the default length)
_TRANSITION = {"blackman": 5.5, "hamming": 3.3, "hann": 3.1}


def lowpass_coeffs(cutoff_hz: float, rate_hz: float, numtaps: int | None = None, window: str = "blackman"):
    """Windowed-sinc FIR low-pass coefficients, normalised to unit gain at 0 Hz.

    h[j] = w[j] · sinc(2 f_c (j - h)/f_s), divided by its sum (scipy's ``firwin`` with
    ``scale=True``). The gain is 1/2 (−6 dB) at ``cutoff_hz``; the transition band is about
    ``k · rate_hz / numtaps`` wide, centred on the cut-off (k = 5.5 Blackman, 3.3 Hamming,
    3.1 Hann), and the stop band is below −74 dB (Blackman), −53 dB (Hamming), −44 dB (Hann).

    Arguments:
        cutoff_hz: Hz, 0 < cutoff_hz < rate_hz / 2.
        rate_hz: Hz, the sample rate.
        numtaps: odd filter length; None: the odd length whose transition band is as wide as
            the cut-off, ceil(k · rate / cutoff) rounded up to odd.
        window: "blackman", "hamming" or "hann".

    Returns:
        (numtaps,) float64 numpy array, symmetric.

    Noise: gain ‖h‖₂ ≈ √(2 f_c / f_s) (the fraction of the noise bandwidth it passes).

    >>> h = lowpass_coeffs(5.0, 100.0, numtaps=31)
    >>> h.shape, round(float(h.sum()), 12)
    ((31,), 1.0)
    """
    if window not in _WINDOWS:
        raise InputError(f"window: expected one of {sorted(_WINDOWS)}, got {window!r}")
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise InputError(f"rate_hz: expected a positive sample rate in Hz, got {rate_hz!r}")
    if not 0 < cutoff_hz < rate_hz / 2:
        raise InputError(f"cutoff_hz: expected 0 < cutoff_hz < rate_hz/2 = {rate_hz / 2}, got {cutoff_hz!r}")
    if numtaps is None:
        numtaps = int(math.ceil(_TRANSITION[window] * rate_hz / cutoff_hz))
        numtaps += 1 - numtaps % 2
    if not isinstance(numtaps, (int, np.integer)) or numtaps < 3 or numtaps % 2 != 1:
        raise InputError(f"numtaps: expected an odd integer >= 3, got {numtaps!r}")
    half = (numtaps - 1) / 2
    n = np.arange(numtaps, dtype=np.float64) - half
    fc = cutoff_hz / rate_hz
    h = _WINDOWS[window](numtaps) * 2 * fc * np.sinc(2 * fc * n)
    return h / h.sum()


def lowpass(x, cutoff_hz: float, rate_hz: float, numtaps: int | None = None, window: str = "blackman"):
    """Zero-phase low-pass of a uniformly sampled signal with a windowed-sinc FIR.

    The symmetric filter of :func:`lowpass_coeffs` is applied centred on each sample, so
    there is no delay and no phase shift: its group delay is 0 (the same filter run
    causally would delay by (numtaps-1)/2 samples). Before filtering, the signal is
    extended at each end by (numtaps-1)/2 samples reflected through the end value
    (x₀ - (x_j - x₀), "odd" padding, as in scipy's ``filtfilt``), which keeps a straight
    line straight and limits the edge transient; still, trust the first and last
    (numtaps-1)/2 outputs less.

    Arguments:
        x: (T, ...) samples at the uniform rate ``rate_hz`` (T > (numtaps-1)/2).
        cutoff_hz, rate_hz, numtaps, window: as in :func:`lowpass_coeffs`.

    Returns:
        (T, ...) the filtered signal.

    Noise: interior gain ‖h‖₂ ≈ √(2 f_c/f_s); the output noise is correlated over numtaps
    samples.

    >>> t = np.arange(200) / 100.0
    >>> np.allclose(lowpass(2.0 + 3.0 * t, 5.0, 100.0), 2.0 + 3.0 * t, atol=1e-4)
    True
    """
    h = lowpass_coeffs(cutoff_hz, rate_hz, numtaps, window)
    half = (h.shape[0] - 1) // 2
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[0] <= half:
        raise InputError(
            f"x: expected shape (T, ...) with T > {half} (half the filter length), got {tuple(x.shape)}"
        )
    head = 2 * x[:1] - x[half:0:-1]
    tail = 2 * x[-1:] - x[-2 : -half - 2 : -1]
    padded = jnp.concatenate([head, x, tail], axis=0)
    return _correlate_valid(padded, h)  # h is symmetric: correlation == convolution


# --------------------------------------------------------------------------- time stamps


def _as_times(t, name: str = "t") -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise InputError(f"{name}: expected shape (T,), got {t.shape}")
    return t


def find_gaps(t, max_gap: float) -> np.ndarray:
    """Intervals between consecutive samples longer than ``max_gap``.

    Arguments:
        t: (T,) s, increasing sample times.
        max_gap: s, the longest allowed interval between samples.

    Returns:
        (K, 2) float64 array of (start, end) times: the sample before and after each gap.

    >>> find_gaps(np.array([0.0, 0.1, 0.2, 0.9, 1.0]), 0.15).tolist()
    [[0.2, 0.9]]
    """
    t = _as_times(t)
    if not max_gap > 0:
        raise InputError(f"max_gap: expected a positive duration in s, got {max_gap!r}")
    if t.shape[0] < 2:
        return np.zeros((0, 2))
    k = np.nonzero(np.diff(t) > max_gap)[0]
    return np.stack([t[k], t[k + 1]], axis=1)


def median_interval(t) -> float:
    """The median interval between samples, s (1 / the nominal rate).

    Arguments:
        t: (T,) s, T ≥ 2.

    >>> median_interval(np.array([0.0, 0.01, 0.02, 0.05]))
    0.01
    """
    t = _as_times(t)
    if t.shape[0] < 2:
        raise InputError(f"t: expected at least 2 samples, got {t.shape[0]}")
    return float(np.median(np.diff(t)))


def is_uniform(t, rtol: float = 0.01) -> bool:
    """Whether every interval is within ``rtol`` (relative) of the median interval.

    Arguments:
        t: (T,) s.
        rtol: relative tolerance on the interval.

    >>> is_uniform(np.arange(10) * 0.01), is_uniform(np.array([0.0, 0.01, 0.03]))
    (True, False)
    """
    t = _as_times(t)
    if t.shape[0] < 3:
        return True
    dt = np.diff(t)
    med = np.median(dt)
    return bool(med > 0 and np.all(np.abs(dt - med) <= rtol * med))


def check_uniform(t, rtol: float = 0.01, name: str = "t") -> float:
    """Raise :class:`~omnijax.errors.InputError` unless ``t`` is uniform; return its spacing, s.

    Arguments:
        t: (T,) s, T ≥ 2.
        rtol: relative tolerance on each interval.
        name: how the error names the stream.

    >>> check_uniform(np.arange(5) * 0.5)
    0.5
    """
    dt0 = median_interval(_as_times(t, name))
    t = np.asarray(t, dtype=np.float64)
    dt = np.diff(t)
    bad = np.abs(dt - dt0) > rtol * abs(dt0)
    if dt0 <= 0 or np.any(bad):
        k = int(np.argmax(np.abs(dt - dt0)))
        raise InputError(
            f"{name}: expected uniform samples (interval {dt0:.6g} s ± {rtol:.0%}), "
            f"got an interval of {dt[k]:.6g} s at t={t[k]:.6f} s ({int(bad.sum())} such)"
        )
    return dt0


def overlap(t_a, t_b, offset: float = 0.0) -> tuple[float, float]:
    """The time range, on clock a, covered by both streams when b's clock = a's + offset.

    Arguments:
        t_a: (T,) s, times of stream a; t_b: (K,) s, times of stream b on its own clock.
        offset: s, clock b minus clock a (the ``offset`` of :func:`resample` with b as source).

    Returns:
        (start, end) in s on clock a; start > end when the streams do not overlap.

    >>> overlap(np.array([0.0, 10.0]), np.array([2.0, 20.0]), offset=1.0)
    (1.0, 10.0)
    """
    t_a = _as_times(t_a, "t_a")
    t_b = _as_times(t_b, "t_b")
    if t_a.shape[0] == 0 or t_b.shape[0] == 0:
        raise InputError("overlap: expected two non-empty streams")
    return (max(float(t_a[0]), float(t_b[0]) - offset), min(float(t_a[-1]), float(t_b[-1]) - offset))
