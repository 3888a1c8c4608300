"""Residual streams: the registry the fit is assembled from.

A *stream* is one kind of evidence a log holds about the robot — the odometry of the wheel
angles against a tracked pose, the wrench balance of the wheel torques, a prior — written as
one :class:`Stream` entry:

- ``prepare(context)`` (host, numpy): the stream's arrays from a log and a spec, or None when
  the log lacks what it needs. Row counts are padded to a few bucket sizes
  (:func:`bucket`), so logs of different lengths share compiled code.
- ``residuals(data, point)`` (traceable): raw residuals (K, d) in the stream's units at a
  parameter point (the robot, the extras such as the clock offset, every physical value).
- ``whiten(raw, noise, data)``, ``estimate_noise(raw, data, noise)`` and ``initial_noise(context,
  data)`` (host): its noise model (``whiten`` may read the data, e.g. which rows are
  neighbours for a correlated noise model), a pytree of arrays with an ``estimate`` flag per level
  (False where the spec fixed it).
- ``channels``: the names and units its residual columns are reported under.
- ``owns``: the parameters its own stage of the fit estimates first (the radii and the clock
  offset for the odometry; the inertial and friction parameters for the dynamics);
  ``depends_on``: every parameter its residuals depend on (the Jacobian is taken for those
  only); ``order``: when its stage runs.
- ``lags(config, data)``: how its scores are correlated in time, for the sandwich covariance;
  ``channel_noise(noise)``: each channel's noise level, and whether it was estimated;
  ``independent_lag(config)``: the first lag (in rows) at which its residuals share no
  measured sample, so that the model itself predicts no correlation there (1 for white
  per-sample residuals; more where windows overlap): the whiteness check reads that lag;
  ``pooled_lags(config)``: for residuals whose noise is stationary and correlated over at most
  that many rows, the sandwich is also formed from their pooled autocovariances (each standard
  error the wider of the two, ``uncertainty.wider_of``); 0 (default): from the scores only.

Every stream's data is a dict with at least ``time`` (K,) s, ``valid`` (K,) 0/1 (the rows that
hold data), ``weight`` (K,) (the rows the fit uses: ``valid``, or its early part in the
validation), ``chunk`` (K,) int (rows whose scores are summed together for the covariance) and
``chunks`` (C,) (its length is the number of chunks, static). Rows of weight 0 give residuals
that count for nothing; padded rows have ``valid`` 0.

Adding a stream is adding an entry (:func:`register`); ``fitting.py`` never names one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

__all__ = ["Channel", "Stream", "Point", "PrepareContext", "REGISTRY", "register", "unregister", "bucket",
           "pad_rows", "segment_mean"]


@dataclasses.dataclass(frozen=True)
class Channel:
    """Residual columns reported together: ``name`` (e.g. "pose_position"), ``unit``, their ``components``."""

    name: str
    unit: str
    components: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class Point:
    """Where the residuals are evaluated: the robot, the extras (``time_offset``), all physical values by name."""

    robot: Any
    extras: dict
    values: dict


@dataclasses.dataclass
class PrepareContext:
    """What a stream's ``prepare`` may read.

    Attributes:
        log: the ``omnijax.logs.Log``.
        spec: the ``FitSpec``.
        robot: the initial robot (float64, the spec's values).
        layout: the ``parameters.Layout`` of θ.
        offset_guess: s, the starting clock offset (joint clock minus pose clock).
        free_names: the parameters the spec frees.
        notes: a list the stream may append plain-words notes to (they reach the report).
    """

    log: Any
    spec: Any
    robot: Any
    layout: Any
    offset_guess: float
    free_names: tuple
    notes: list


@dataclasses.dataclass(frozen=True)
class Stream:
    """One residual stream (module docstring). Callables are plain functions, so entries are hashable."""

    name: str
    title: str
    needs: str  # what the log lacks when the stream is absent, as in "the log has no {needs}"
    channels: tuple[Channel, ...]
    owns: tuple[str, ...]
    depends_on: tuple[str, ...]
    order: int
    prepare: Callable
    residuals: Callable
    whiten: Callable
    estimate_noise: Callable
    initial_noise: Callable
    lags: Callable
    channel_noise: Callable = lambda noise: ()  # noise -> ((σ, estimated?), ...) per channel, traceable
    absolute_scale: bool = False  # its residuals fix lengths absolutely (a tracked pose does; torques alone do not)
    padding: Any = dataclasses.field(default_factory=dict)  # data key -> "zeros" (default), "edge" or "linear"
    robust: bool = True  # Huber's loss applies (priors are exact statements, not data)
    meat: str = "scores"  # "scores": the sandwich uses its scores; "information": its JᵀJ (priors)
    warm_start: bool = False  # linear in its owned parameters' physical values: a Gauss–Newton start
    validates: bool = True  # held out by the validation split
    independent_lag: Callable = lambda config: 1  # rows apart at which the model predicts uncorrelated residuals
    # Rows over which its residuals may correlate when its sandwich uses pooled autocovariances
    # (``uncertainty.covariance``); 0: its meat is from its chunks' scores.
    pooled_lags: Callable = lambda config: 0


REGISTRY: dict[str, Stream] = {}


def register(stream: Stream) -> Stream:
    """Add ``stream`` to the registry (replacing one of the same name) and return it."""
    REGISTRY[stream.name] = stream
    return stream


def unregister(name: str) -> None:
    """Remove the stream ``name`` from the registry (a no-op if it is not there)."""
    REGISTRY.pop(name, None)


# --------------------------------------------------------------------------- shared helpers

BUCKET_STEPS = 4  # sizes per doubling: padding costs at most 2^(1/4) − 1 ≈ 19 % of a stream's rows
BUCKET_QUANTUM = 64


def bucket(n: int) -> int:
    """The padded size for ``n`` rows: the next of a geometric ladder of sizes (ratio 2^(1/4)), ≥ n.

    Logs whose lengths fall in one bucket share every compiled function of the fit (and the
    persistent compilation cache), at the price of computing on up to 19 % padding.

    >>> [bucket(n) for n in (1, 64, 65, 1000, 60000)]
    [64, 64, 128, 1024, 65536]
    """
    n = max(int(n), 1)
    if n <= BUCKET_QUANTUM:
        return BUCKET_QUANTUM
    k = math.ceil(BUCKET_STEPS * math.log2(n / BUCKET_QUANTUM) - 1e-9)
    size = BUCKET_QUANTUM * 2.0 ** (k / BUCKET_STEPS)
    return int(BUCKET_QUANTUM * math.ceil(size / BUCKET_QUANTUM - 1e-9))


def pad_rows(array: np.ndarray, size: int, mode: str = "edge") -> np.ndarray:
    """``array`` (K, ...) padded along axis 0 to ``size`` rows: repeating the last row ("edge"),
    with zeros ("zeros"), or continuing the last step linearly ("linear": keeps times increasing
    and an interpolation's end slope unchanged)."""
    array = np.asarray(array)
    extra = size - array.shape[0]
    if extra <= 0:
        return array
    if mode == "zeros" or array.shape[0] == 0:
        pad = np.zeros((extra,) + array.shape[1:], array.dtype)
    elif mode == "linear" and array.shape[0] >= 2:
        step = array[-1] - array[-2]
        pad = array[-1] + step * np.arange(1, extra + 1).reshape((-1,) + (1,) * (array.ndim - 1))
    else:
        pad = np.repeat(array[-1:], extra, axis=0)
    return np.concatenate([array, pad.astype(array.dtype)], axis=0)


def segment_mean(values, weight, segment, count):
    """Weighted mean of ``values`` (K, ...) per segment (S,) given ids (K,), broadcast back to (K, ...).

    ``count`` (S,) is the segments' total weight; a segment with no weight has mean 0.
    """
    import jax

    expand = (slice(None),) + (None,) * (values.ndim - 1)
    sums = jax.ops.segment_sum(values * weight[expand], segment, num_segments=count.shape[0])
    mean = sums / jnp.maximum(count, 1e-300)[expand]
    return mean[segment]
