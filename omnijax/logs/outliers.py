"""Isolated spikes in a logged signal: values no robot makes, found before anything is fitted.

A bit flip in a stored float, a driver that writes garbage for one message, a tracker that
loses the body for one frame: each leaves one sample (or two) far off its neighbours, and one
such sample in a least-squares fit moves every estimate (one wheel speed of 1e30 gave a mass
of 1e-26 kg). A sample is an outlier here when it is off the running median of its
neighbours (:data:`WINDOW` samples, which ignores up to two bad samples in a row and keeps
steps and ramps intact) by more than both

- :data:`NOISE_FACTOR` times the 95th percentile of that deviation over the whole series
  (the signal's own noise and curvature), and
- :data:`RANGE_FACTOR` times the signal's own range: for a level signal (a speed, a
  torque) half the range of its median-filtered values, for an integrating one (an angle,
  a position) the largest step of its median-filtered values between two samples.

The second test keeps this to values "far outside what the robot does": a sign flip of the
peak speed is caught (off by twice the peak), a noisy sample or a genuine fast transient
(a few samples long) never is.
"""

from __future__ import annotations

import numpy as np

__all__ = ["WINDOW", "NOISE_FACTOR", "RANGE_FACTOR", "spikes"]

WINDOW = 5  # samples in the running median: odd, tolerates two consecutive outliers
# 20 × the 95th percentile of |deviation| is ~40 σ of white noise: never reached by noise.
NOISE_FACTOR = 20.0
# Off the local median by more than 1.5 × the signal's half-range (or 5 × its largest step for
# an angle or a position): a value the rest of the log shows the robot never takes.
RANGE_FACTOR = {"level": 1.5, "integrating": 5.0}
# Absolute floor (in the signal's unit): a constant series with one sample 1e-12 off is not news.
FLOOR = 1e-9


def _running_median(x: np.ndarray) -> np.ndarray:
    half = WINDOW // 2
    if x.shape[0] <= half:
        return np.median(x, axis=0, keepdims=True).repeat(x.shape[0], axis=0)
    padded = np.pad(x, [(half, half)] + [(0, 0)] * (x.ndim - 1), mode="reflect")
    windows = np.lib.stride_tricks.sliding_window_view(padded, WINDOW, axis=0)  # (T, ..., WINDOW)
    return np.median(windows, axis=-1)


def spikes(values: np.ndarray, kind: str = "level") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which samples of each column are isolated spikes.

    Arguments:
        values: (T,) or (T, C) finite samples of C signals on one clock.
        kind: "level" (speeds, torques: the range is the spread of the values) or
            "integrating" (angles, positions: the range is the largest filtered step).

    Returns:
        (outlier (T, C) bool, deviation (T, C) off the running median, threshold (C,)),
        in the unit of ``values``.
    """
    if kind not in RANGE_FACTOR:
        raise ValueError(f"spikes: kind must be one of {sorted(RANGE_FACTOR)}, got {kind!r}")
    x = np.asarray(values, float)
    x = x[:, None] if x.ndim == 1 else x
    if x.shape[0] < WINDOW:
        return np.zeros(x.shape, bool), np.zeros(x.shape), np.full(x.shape[1], np.inf)
    smooth = _running_median(x)
    deviation = np.abs(x - smooth)
    noise = np.quantile(deviation, 0.95, axis=0)
    if kind == "level":
        spread = 0.5 * (smooth.max(axis=0) - smooth.min(axis=0))
    else:
        spread = np.abs(np.diff(smooth, axis=0)).max(axis=0)
    threshold = np.maximum(np.maximum(NOISE_FACTOR * noise, RANGE_FACTOR[kind] * spread), FLOOR)
    return deviation > threshold, deviation, threshold
