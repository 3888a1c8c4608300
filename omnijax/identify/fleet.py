"""Fleet fits: many logs identified at once, with the single fit's method and results.

``fit_many(logs, spec)`` returns, for every log, the :class:`~omnijax.identify.FitResult` that
``fit(log, spec)`` returns (to rounding: the tests compare them field by field), but runs the
logs together:

1. *host preparation, per log*: the clock-offset search (the single fit's grid and cost, the
   candidate offsets evaluated together) and :class:`~omnijax.identify.fitting.Problem`
   (``residuals.prepare``), as ``fit`` does.
2. *stacking*: each log's residual data are stacked along a new leading *log axis*. Logs of
   equal shape stack as they are; unequal ones are padded to the largest (kinematic blocks
   and samples per block, dynamic windows, wheel samples) with masks of 0 on the padded
   rows, which the residuals multiply by: a padded row's residual and Jacobian row are exact
   zeros, so padding changes neither the estimate nor the covariance. Wheel series are padded
   by continuing their last step linearly, which keeps the cubic interpolation's end slope
   (and so every real residual) unchanged. Logs with another parameter layout (wheel count,
   per-wheel parameters) form their own batch.
3. *one jitted evaluation for all logs*: the single fit's residuals (``residuals.residuals``),
   their Jacobian, the whitening of ``Problem.whitened`` and the normal equations JᵀWJ, JᵀWr
   and the cost (W: Huber's IRLS weights, or 1) of every log, mapped over the log axis
   (``lax.map`` on CPU, where it runs each log's kernels as fast as a single fit's; ``vmap``
   on accelerators). The streams a stage weighs by 0, and logs that stopped moving, are
   skipped under ``lax.cond``. The log axis is sharded across ``devices`` (a 1-D
   ``jax.sharding.Mesh`` from :mod:`omnijax.sharding`, with ``shard_map`` so each log's work
   stays on the device that holds it).
4. *batched Levenberg–Marquardt*: ``solver.levenberg_marquardt`` as one state machine over
   the logs: each round evaluates every moving log's next point in one call; a log that
   converged stops moving while the others go on; the damped normal equations of all logs
   are solved as one stacked (K, F, F) ``numpy.linalg.solve``. λ updates, the 12 tries, the
   three stopping tests and the bounds are the single solver's.
5. *the single fit's own code, replayed*: the stages (``fitting._stages``, ``_joint``,
   ``_unidentified``, ``_validate``, ``_covariance``, ``_stream_stats``, ``_plot_series``) run
   per log unchanged, on a ``Problem`` whose solves and residual evaluations come from the
   batch. A step runs for every log until each asks for something not yet computed (a solve,
   or residuals at a new point and state); those requests are computed for all logs in
   batched calls; the logs run again and get further. Only ``_fit``'s orchestration between
   these steps and its assembly of the result are mirrored here (:func:`_result`).

Where it pays: on a single CPU device a batched evaluation costs the sum of its logs (XLA:CPU
runs one device's loops on one core) and the batch's bookkeeping comes on top, so by default
``fit_many`` there checks every log and then fits them one by one with ``fit``'s code
(``batched=None``; measured 0.8–0.9× the loop's speed batched, ``benchmarks/bench_fleet.py``).
On several devices — GPUs, or a CPU split into one host device per core by
:func:`omnijax.sharding.split_cpu`, as ``omnijax fit LOG1 LOG2 …`` does — the batch is the
default (1.3–1.4× the loop on this project's 2-core machine, whose floor — the evaluations
alone, spread evenly — allows at most 4.6×).

Logs that leave the common path — no usable pose track or no torques (the single fit's
scale-ambiguity branch), or a parameter the data do not identify (the single fit then holds
it and refits the rest) — are fitted by ``fit`` itself, one by one, after the batch; their
results are the single fit's by construction (``FleetInfo.reasons`` says which and why).

Bad input: every log is checked and prepared before any fitting; the first log that cannot be
fitted raises :class:`~omnijax.errors.InputError` naming its index and source, and no result
is returned (a fleet run that silently drops a robot is worse than one that stops). A fit that
runs but does not converge is reported in its result (``converged=False``), as for ``fit``.

Agreement with ``fit``: the batch sums the normal equations on the device where ``fit`` sums
them in numpy, so iterates agree to ~1e-13 relative; at the optimum, a last step that changes
the cost by ~1e-13 of itself may count as a decrease in one and not the other (the stopping
message then differs, the estimates by < 1e-9 relative).

>>> from omnijax.identify.fleet import fit_many              # doctest: +SKIP
>>> results = fit_many([log_a, log_b], load_spec("fitting/omni3.toml"))   # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from omnijax import sharding
from omnijax.errors import InputError
from omnijax.identify import fitting as _fitting
from omnijax.identify import transforms
from omnijax.identify.fitting import KINEMATIC, Problem
from omnijax.identify.residuals import Layout, _with_jacobian, unpack, wheel_speed_signal
from omnijax.identify.result import FitResult, Identifiability, ParameterEstimate
from omnijax.identify.solver import Solution, huber_weights, robust_cost
from omnijax.identify.spec import PARAMETERS, FitSpec

__all__ = ["fit_many", "FleetInfo"]

_MAX_TRIES = 12  # damping increases per iteration before a step is declared impossible (as the solver)


@dataclasses.dataclass
class FleetInfo:
    """How a fleet fit went, for benchmarks and tests (``fit_many(..., info=FleetInfo())`` fills it).

    Attributes:
        batched: indices of the logs fitted in the batch.
        single: indices fitted one by one by ``fit`` (and why, in ``reasons``).
        rounds: batched evaluations (each a call of the jitted evaluation over its group).
        evaluations: log evaluations those rounds computed (logs still moving, summed over rounds).
        evaluation_s: s spent in the batched evaluations (device time and transfers).
        unserved: residual evaluations the batch did not provide (each one a single-log call;
            0 when the batch served every evaluation the per-log code asked for).
        timings: s per stage of the whole fleet fit.
        devices: the number of devices the log axis was sharded over.
        check_served: set it (before the fit) to compare every residual evaluation the batch
            serves with the single fit's own (``Problem.raw``) for the streams in use: slow,
            for tests. ``checked`` counts the comparisons.
    """

    batched: list = dataclasses.field(default_factory=list)
    single: list = dataclasses.field(default_factory=list)
    reasons: dict = dataclasses.field(default_factory=dict)
    rounds: int = 0
    evaluations: int = 0
    evaluation_s: float = 0.0
    unserved: int = 0
    timings: dict = dataclasses.field(default_factory=dict)
    devices: int = 1
    check_served: bool = False
    checked: int = 0


class _Need(BaseException):
    """Raised inside a replayed per-log function: it asked for something the batch has not served yet.

    A BaseException, so that no ``except Exception`` in the code it passes through swallows it.
    """

    def __init__(self, request):
        super().__init__(request[0])
        self.request = request


# Data arrays the single fit's code swaps during a fit (the validation's masks): uploaded with
# the weights of each solve rather than once with the data.
_MUTABLE = ("kin_mask", "kin_out")


# ----------------------------------------------------------------------------- per-log problem


def _digest(*arrays) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


class _FleetProblem(Problem):
    """``Problem`` whose residual evaluations and solves come from the batch.

    Served residuals are keyed by θ and the data's mutable masks, presolved solutions by stage,
    θ, free mask and the whole whitening state, so the single fit's code gets exactly what it
    would have computed. With ``replaying`` set, a request the batch has not served raises
    :class:`_Need` (to be batched and the function replayed); otherwise it is computed here,
    for this log alone, and counted in ``unserved``.
    """

    def __init__(self, log, spec, offset_guess):
        super().__init__(log, spec, offset_guess)
        self.served: dict = {}
        self.presolved: dict = {}
        self.evaluated: dict = {}
        self.unserved = 0
        self.replaying = False
        self.info = None  # the FleetInfo, for check_served
        self.has_prior = any(spec.parameters[o].prior_mean is not None and self.free[i]
                             for i, o in enumerate(self.owner))

    # --- the state the residuals and the solves depend on

    def masks(self) -> tuple:
        return tuple(self.data.arrays[k] for k in _MUTABLE if k in self.data.arrays)

    def state(self) -> dict:
        """Copies of everything a solve depends on besides θ and the free mask."""
        return dict(sigma_xy=self.sigma_xy, sigma_phi=self.sigma_phi, dyn_cov=self.dyn_cov.copy(),
                    use=dict(self.use), row_kin=self.row_kin.copy(), row_dyn=self.row_dyn.copy(),
                    masks={k: self.data.arrays[k].copy() for k in _MUTABLE if k in self.data.arrays})

    def set_state(self, state: dict) -> None:
        self.sigma_xy, self.sigma_phi = state["sigma_xy"], state["sigma_phi"]
        self.dyn_cov, self.use = state["dyn_cov"].copy(), dict(state["use"])
        self.row_kin, self.row_dyn = state["row_kin"].copy(), state["row_dyn"].copy()
        for k, v in state["masks"].items():
            self.data.arrays[k] = v.copy()

    def _raw_key(self, theta) -> bytes:
        # The streams in use are part of the key: the batch evaluates only those (the others
        # are served as zeros), so residuals served for one use never answer another.
        use = np.array([self.use["kin"], self.use["dyn"]], bool)
        return np.asarray(theta, float).tobytes() + _digest(use, *self.masks())

    def _solve_key(self, stage, theta, free, max_iterations) -> tuple:
        s = self.state()
        return (stage, max_iterations, np.asarray(theta, float).tobytes(), np.asarray(free & self.free).tobytes(),
                _digest(np.array([s["sigma_xy"], s["sigma_phi"]]), s["dyn_cov"], np.array([s["use"]["kin"], s["use"]["dyn"]]),
                        s["row_kin"], s["row_dyn"], *self.masks()))

    # --- served evaluations

    def _check(self, theta, parts):
        """Served residuals against the single fit's evaluation (the streams in use; the others are 0)."""
        self.device = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), self.data.arrays)
        self._cache = None
        reference = super().raw(np.asarray(theta, float))
        for j, name in enumerate(("kin", "dyn", "J_kin", "J_dyn")):
            stream = "kin" if j in (0, 2) else "dyn"
            expected = reference[j] if self.use[stream] else np.zeros_like(reference[j])
            scale = max(float(np.max(np.abs(reference[j]))) if reference[j].size else 0.0, 1e-300)
            err = float(np.max(np.abs(parts[j] - expected))) if expected.size else 0.0
            if parts[j].shape != expected.shape or err > 1e-9 * scale:
                raise AssertionError(f"fit_many: served {name} differs from the single fit's by {err:.3g} "
                                     f"(scale {scale:.3g}, shapes {parts[j].shape} vs {expected.shape})")
        self.info.checked += 1

    def serve(self, theta, parts):
        # kept for the whole phase (a replay asks again for every point it read before)
        self.served[self._raw_key(theta)] = parts

    def raw(self, theta):
        key = self._raw_key(theta)
        if key in self.served:
            if self.info is not None and self.info.check_served:
                self._check(theta, self.served[key])
            return self.served[key]
        if self.replaying:
            raise _Need(("raw", np.array(theta, float), self.state()))
        self.unserved += 1
        return super().raw(theta)

    def evaluate(self, theta):
        # Memoised for the phase: a replay runs the single fit's code again from the start (the
        # warm start's Gauss–Newton steps evaluate the same points each time).
        key = self._solve_key("evaluate", theta, self.free, None)
        if key not in self.evaluated:
            self.evaluated[key] = super().evaluate(theta)
        return self.evaluated[key]

    def solve(self, theta, free, stage, progress, max_iterations=None):
        key = self._solve_key(stage, theta, free, max_iterations)
        if key in self.presolved:
            return dataclasses.replace(self.presolved[key])
        if self.replaying:
            raise _Need(("solve", np.array(theta, float), self.state(), np.array(free, bool), stage, max_iterations))
        return super().solve(theta, free, stage, progress, max_iterations)

    def weights(self):
        """Whitening of ``Problem.whitened`` as arrays: s (3,), kin rows (B,), inv(chol) (3, 3), dyn rows (W,),
        and the mutable masks (B, m)."""
        s = np.array([self.sigma_xy, self.sigma_xy, self.sigma_phi], float)
        inv = np.linalg.inv(np.linalg.cholesky(self.dyn_cov))
        out = dict(s=s, kin_rows=(self.row_kin * self.use["kin"]).astype(float), inv=inv,
                   dyn_rows=(self.row_dyn * self.use["dyn"]).astype(float))
        for k in _MUTABLE:
            if k in self.data.arrays:
                out[k] = np.asarray(self.data.arrays[k], float)
        return out

    @property
    def huber(self) -> float:
        return self.spec.method.huber_threshold if self.spec.method.loss == "huber" else math.inf


# ------------------------------------------------------------------------- host preparation


def _yaw_rate(problem: Problem, robot) -> float:
    """``fitting._excitation``'s yaw rate (95th percentile of |ω|), in numpy (no compilation per call)."""
    twist = wheel_speed_signal(problem.log.joints) @ np.linalg.pinv(_fitting.wheel_matrix(robot)).T
    return float(np.percentile(np.abs(twist[:, 2]), 95))


def _name(i: int, log) -> str:
    return f"logs[{i}]" + (f" ({log.source})" if getattr(log, "source", None) else "")


def _build_problem(i, log, spec: FitSpec, kind=None) -> Problem:
    """The single fit's preparation of one log (offset guess, a ``kind`` problem: default
    :class:`_FleetProblem`), errors naming the log."""
    kind = _FleetProblem if kind is None else kind
    try:
        if log.joints is None:
            raise InputError(f"{log.source or 'log'}: no wheel joint states to fit")
        wheels = np.shape(log.joints.position)[1]
        if wheels != spec.robot.n_wheels:  # before the offset search, which would trip on it
            raise InputError(f"{log.source or 'log'}: the joint states have {wheels} wheels, "
                             f"the spec's robot has {spec.robot.n_wheels}")
        offset = spec.parameters["time_offset"]
        guess = offset.initial
        if offset.free and log.pose is not None and log.joints is not None and spec.method.offset_search > 0:
            guess = _fitting._offset_guess(log, spec.robot, spec.method.offset_search)
        problem = kind(log, spec, guess)
    except InputError as error:
        raise InputError(f"{_name(i, log)}: {error}") from None
    except (ValueError, TypeError, IndexError, np.linalg.LinAlgError) as error:
        raise InputError(f"{_name(i, log)}: cannot prepare the log for fitting: {error}") from None
    if not problem.has_pose and not problem.has_torque:
        raise InputError(f"{_name(i, log)}: neither a usable pose track nor wheel torques: nothing to fit")
    return problem


# ---------------------------------------------------------------------------- stacking, padding


def _pad_axis(a: np.ndarray, axis: int, size: int, mode: str) -> np.ndarray:
    extra = size - a.shape[axis]
    if extra <= 0:
        return a
    if mode == "zero":
        widths = [(0, 0)] * a.ndim
        widths[axis] = (0, extra)
        return np.pad(a, widths)
    if mode == "edge":
        return np.concatenate([a, np.repeat(np.take(a, [-1], axis=axis), extra, axis=axis)], axis=axis)
    # "linear": continue the last step (keeps the cubic interpolation's end slope, see module doc)
    last = np.take(a, [-1], axis=axis)
    step = last - np.take(a, [-2], axis=axis)
    shape = [1] * a.ndim
    shape[axis] = extra
    ramp = np.arange(1, extra + 1, dtype=float).reshape(shape)
    return np.concatenate([a, last + ramp * step], axis=axis)


# per key: (axis -> (size name, mode)); zero padding where a mask of 0 covers the padded rows
_PADDING = {
    "wheel_time": {0: ("T", "linear")},
    "wheel_angle": {0: ("T", "linear")},
    "kin_time": {0: ("B", "edge"), 1: ("m", "edge")},
    "kin_pose": {0: ("B", "zero"), 1: ("m", "zero")},
    "kin_mask": {0: ("B", "zero"), 1: ("m", "zero")},
    "kin_out": {0: ("B", "zero"), 1: ("m", "zero")},
    "dyn_torque": {0: ("W", "zero")},
    "dyn_friction": {0: ("W", "zero")},
    "dyn_speed": {0: ("W", "zero")},
    "dyn_dspeed": {0: ("W", "zero")},
    "dyn_second": {0: ("W", "zero")},
    "dyn_mask": {0: ("W", "zero")},
}


def _sizes(arrays: dict) -> dict:
    b, m = arrays["kin_time"].shape
    return {"T": arrays["wheel_time"].shape[0], "B": b, "m": m, "W": arrays["dyn_mask"].shape[0]}


def _stack_data(problems) -> tuple[dict, dict]:
    """Stacked (K, ...) host arrays of every problem's data, padded to the largest sizes; the sizes."""
    sizes = [_sizes(p.data.arrays) for p in problems]
    top = {k: max(s[k] for s in sizes) for k in sizes[0]}
    unknown = set(problems[0].data.arrays) - set(_PADDING) - {"geometry"}
    if unknown:  # a new array in residuals.prepare: refuse rather than pad it wrongly
        raise NotImplementedError(f"fit_many: no padding rule for the residual data {sorted(unknown)}")

    def padded(arrays):
        out = {"geometry": arrays["geometry"]}
        for key in arrays:
            if key != "geometry" and key not in _MUTABLE:  # the masks travel with the weights
                out[key] = _pad(key, arrays[key], top)
        return out

    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x, float) for x in xs]),
                           *[padded(p.data.arrays) for p in problems])
    return stacked, top


def _pad(key: str, a, top: dict) -> np.ndarray:
    a = np.asarray(a, float)
    for axis, (size, mode) in _PADDING[key].items():
        a = _pad_axis(a, axis, top[size], mode)
    return a


def _stack_weights(problems, top) -> dict:
    ws = [p.weights() for p in problems]
    out = dict(
        s=np.stack([w["s"] for w in ws]),
        inv=np.stack([w["inv"] for w in ws]),
        kin_rows=np.stack([_pad_axis(w["kin_rows"], 0, top["B"], "zero") for w in ws]),
        dyn_rows=np.stack([_pad_axis(w["dyn_rows"], 0, top["W"], "zero") for w in ws]),
        huber=np.array([p.huber for p in problems], float),
    )
    for key in _MUTABLE:
        if key in ws[0]:
            out[key] = np.stack([_pad(key, w[key], top) for w in ws])
    return out


# ------------------------------------------------------------------------ the batched evaluation


_DYN_KEYS = ("dyn_torque", "dyn_friction", "dyn_speed", "dyn_dspeed", "dyn_second", "dyn_mask")
_KIN_KEYS = ("kin_time", "kin_pose", "kin_mask", "kin_out")


def _normal_terms(r, jac, c):
    """Huber-weighted (cost, Jᵀwr, JᵀwJ) of whitened rows r (M,), J (M, P); c = inf: least squares."""
    a = jnp.abs(r)
    inside = a <= c
    # Huber's IRLS weights and cost (c = inf: least squares; the other branch is never chosen)
    w = jnp.where(inside, 1.0, c / jnp.maximum(a, 1e-300))
    cost = 0.5 * jnp.sum(jnp.where(inside, a * a, 2 * c * a - c * c))
    jw = jac * w[:, None]
    return cost, jw.T @ r, jw.T @ jac


def _evaluate_one(theta, data, weights, flags, layout: Layout):
    """One log: (cost, g (P,), H (P, P), raw parts) of the whitened residuals at θ (P,).

    The streams are evaluated apart (``residuals._with_jacobian`` on the log's data with the
    other stream's arrays empty), each only where ``flags`` (need kinematic, need dynamic) asks
    for it: a stage that weighs a stream by 0, or a log that stopped moving, skips it (its rows
    are zeros either way).
    """
    p = theta.shape[0]
    data = dict(data, **{k: weights[k] for k in _MUTABLE if k in weights})
    kin_data = {k: (v[:0] if k in _DYN_KEYS else v) for k, v in data.items()}
    dyn_data = {k: (v[:0] if k in _KIN_KEYS else v) for k, v in data.items()}
    b, m = data["kin_time"].shape
    w_count = data["dyn_mask"].shape[0]
    c = weights["huber"]

    def kin_branch(theta):
        (kin, _), (jk, _) = _with_jacobian(theta, kin_data, layout)
        s = weights["s"]
        wk = weights["kin_rows"][:, None, None]
        r = (kin / s * wk).reshape(-1)
        jac = (jk / s[:, None] * wk[..., None]).reshape(-1, p)
        cost, g, h = _normal_terms(r, jac, c)
        return cost, g, h, kin, jk

    def kin_skip(theta):
        return jnp.zeros((), theta.dtype), jnp.zeros(p), jnp.zeros((p, p)), jnp.zeros((b, m, 3)), jnp.zeros((b, m, 3, p))

    def dyn_branch(theta):
        (_, dyn), (_, jd) = _with_jacobian(theta, dyn_data, layout)
        inv = weights["inv"]
        wd = weights["dyn_rows"][:, None]
        r = (dyn @ inv.T * wd).reshape(-1)
        jac = (jnp.einsum("ij,wjp->wip", inv, jd) * wd[..., None]).reshape(-1, p)
        cost, g, h = _normal_terms(r, jac, c)
        return cost, g, h, dyn, jd

    def dyn_skip(theta):
        return jnp.zeros((), theta.dtype), jnp.zeros(p), jnp.zeros((p, p)), jnp.zeros((w_count, 3)), jnp.zeros((w_count, 3, p))

    ck, gk, hk, kin, jk = jax.lax.cond(flags[0] > 0, kin_branch, kin_skip, theta)
    cd, gd, hd, dyn, jd = jax.lax.cond(flags[1] > 0, dyn_branch, dyn_skip, theta)
    return ck + cd, gk + gd, hk + hd, (kin, dyn, jk, jd)


@functools.lru_cache(maxsize=16)
def _evaluator(layout: Layout, devices: tuple, map_over_logs: bool):
    """The jitted evaluation of every log: (θ (K, P), data, weights, flags (K, 2)) -> (cost, g, H, raw),
    the log axis sharded over ``devices``."""
    one = functools.partial(_evaluate_one, layout=layout)

    def local(theta, data, weights, flags):
        if map_over_logs:
            # CPU: a loop over the logs inside one XLA call (2.1-2.6 ms a log, against 1.9-2.9 ms
            # vmapped and 1.5-2.0 ms for the single fit's own call: benchmarks/README.md), whose
            # conditionals really skip the logs and streams not needed this round.
            return jax.lax.map(lambda x: one(*x), (theta, data, weights, flags))
        return jax.vmap(one)(theta, data, weights, flags)

    if len(devices) == 1:
        return jax.jit(local)
    mesh = sharding.batch_mesh(list(devices))
    spec = PartitionSpec(mesh.axis_names[0])
    # check_vma off: the skipped branches' constant zeros are per-device values like the others
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))


class _Batch:
    """A group of logs sharing a parameter layout, stacked on the device(s)."""

    def __init__(self, problems, devices, info: FleetInfo):
        self.problems = problems
        self.devices = tuple(devices)
        self.mesh = sharding.batch_mesh(list(self.devices))
        self.k = len(problems)
        self.layout = problems[0].layout
        self.info = info
        data, self.top = _stack_data(problems)
        data, _ = sharding.pad_to_multiple(data, len(self.devices))
        self.k_padded = jax.tree.leaves(data)[0].shape[0]
        self.data = self._put(data)
        platform = self.devices[0].platform
        self.fn = _evaluator(self.layout, self.devices, platform == "cpu")
        self.weights = None
        # streams each log has (a stream it lacks is never evaluated)
        self.need = np.array([[p.has_pose, p.has_torque] for p in problems], bool)

    def _put(self, tree):
        if len(self.devices) == 1:
            return jax.device_put(jax.tree.map(lambda a: np.asarray(a, np.float64), tree), self.devices[0])
        return sharding.shard_batch(jax.tree.map(lambda a: np.asarray(a, np.float64), tree), self.mesh)

    def set_weights(self):
        """Upload every log's current whitening (noise estimates, row weights, stream use)."""
        w, _ = sharding.pad_to_multiple(_stack_weights(self.problems, self.top), len(self.devices))
        self.weights = self._put(w)

    def evaluate(self, thetas: np.ndarray, streams=None, running=None):
        """(cost (K,), g (K, P), H (K, P, P)) at θ (K, P), priors added on the host; and the raw outputs.

        Arguments:
            streams: (K, 2) bool, the streams (kinematic, dynamic) each log needs this round
                (default both; the others come back 0).
            running: (K,) bool, the logs to evaluate (default all; the others come back 0).
        """
        thetas = np.asarray(thetas, float)
        running = np.ones(self.k, bool) if running is None else np.asarray(running, bool)
        streams = np.ones((self.k, 2), bool) if streams is None else np.asarray(streams, bool)
        flags = running[:, None] & self.need & streams
        (padded, flags), _ = sharding.pad_to_multiple((thetas, flags.astype(float)), len(self.devices))
        flags[self.k:] = 0.0  # padding rows (copies of the last log) are skipped, not evaluated
        t0 = time.perf_counter()
        cost, g, h, raw = self.fn(self._put(padded), self.data, self.weights, self._put(flags))
        cost = np.array(sharding.gather(cost)[: self.k])  # waits for the round
        self.info.evaluation_s += time.perf_counter() - t0
        self.info.rounds += 1
        self.info.evaluations += int(np.sum(np.any(flags[: self.k] > 0, axis=1)))
        g = np.array(sharding.gather(g)[: self.k])
        h = np.array(sharding.gather(h)[: self.k])
        for i, p in enumerate(self.problems):
            if not p.has_prior or not running[i]:
                continue
            pr, pj = p.prior_rows(thetas[i])
            if len(pr):
                wp = huber_weights(pr, p.huber)
                cost[i] += robust_cost(pr, None if math.isinf(p.huber) else p.huber)
                g[i] += pj.T @ (wp * pr)
                h[i] += (pj * wp[:, None]).T @ pj
        return cost, g, h, raw

    def unpack_raw(self, raw, i, row=None):
        """Log i's (kin, dyn, J_kin, J_dyn) numpy arrays (row ``row`` of ``raw``, default i), padding removed."""
        size = _sizes(self.problems[i].data.arrays)
        b, m, w = size["B"], size["m"], size["W"]
        kin, dyn, jk, jd = raw
        j = i if row is None else row
        return (np.ascontiguousarray(kin[j, :b, :m]), np.ascontiguousarray(dyn[j, :w]),
                np.ascontiguousarray(jk[j, :b, :m]), np.ascontiguousarray(jd[j, :w]))


# ---------------------------------------------------------------------- batched Levenberg–Marquardt


def _solve_steps(h, g, lam, free_idx):
    """Damped Gauss–Newton steps of the solver for a group sharing free indices: (steps, singular mask)."""
    hf = h[:, free_idx[:, None], free_idx[None, :]]
    gf = g[:, free_idx]
    diag = np.diagonal(hf, axis1=1, axis2=2)
    d = np.maximum(diag, 1e-12 * np.maximum(np.max(diag, axis=1, keepdims=True), 1e-300))
    a = hf + lam[:, None, None] * (d[:, :, None] * np.eye(len(free_idx))[None])
    try:
        return -np.linalg.solve(a, gf[..., None])[..., 0], np.zeros(len(h), bool)
    except np.linalg.LinAlgError:
        steps = np.zeros_like(gf)
        singular = np.zeros(len(h), bool)
        for j in range(len(h)):
            try:
                steps[j] = -np.linalg.solve(a[j], gf[j])
            except np.linalg.LinAlgError:
                singular[j] = True
        return steps, singular


def _lm_batched(batch: _Batch, active, theta0, free, stage: str, progress, max_iterations=None):
    """``solver.levenberg_marquardt`` for the active logs together: {i: Solution}; each log's residuals
    at its solution are served to its problem.

    Arguments:
        active: indices of the logs to solve (the others are evaluated but do not move).
        theta0: (K, P) start points; free: (K, P) bool, the entries each log moves.
    """
    probs = batch.problems
    k = batch.k
    lower = np.stack([p.lower for p in probs])
    upper = np.stack([p.upper for p in probs])
    free = np.asarray(free, bool) & np.stack([p.free for p in probs])
    max_it = np.array([max_iterations or p.spec.method.max_iterations for p in probs])
    tol = np.array([p.spec.method.tolerance for p in probs])
    theta = np.clip(np.asarray(theta0, float), lower, upper)
    running = np.zeros(k, bool)
    running[list(active)] = True
    batch.set_weights()
    # the streams each log's residuals use in this solve (a stream weighed by 0 is skipped)
    streams = np.array([[p.use["kin"], p.use["dyn"]] for p in probs], bool)
    cost, g, h, raw = batch.evaluate(theta, streams, running)
    held = {i: raw for i in range(k)}  # which round's outputs hold each log's current point
    out = {}
    messages = [""] * k
    converged = np.zeros(k, bool)
    iteration = np.zeros(k, int)
    for i in np.nonzero(running & ~free.any(axis=1))[0]:
        out[i] = Solution(theta[i].copy(), float(cost[i]), 0, True, "nothing free")
        running[i] = False
    lam = np.full(k, 1e-4)
    tries = np.zeros(k, int)
    iteration[running] = 1
    trial = theta.copy()
    gradient = np.zeros(k)

    def finish(i, message, ok):
        messages[i], converged[i], running[i] = message, ok, False

    def damp(i, factor, queue):
        """Raise log i's damping after a failed try; it stops once _MAX_TRIES have failed."""
        lam[i] *= factor
        tries[i] += 1
        if tries[i] >= _MAX_TRIES:
            finish(i, "no step decreases the cost (at a minimum to working precision)", True)
        else:
            queue.append(i)

    def propose(idx):
        """Steps for logs ``idx`` from (h, g, λ); singular systems raise λ tenfold (one try each)."""
        idx = np.asarray(idx, int)
        while len(idx):
            groups: dict = {}
            for i in idx:
                groups.setdefault(free[i].tobytes(), []).append(i)
            retry = []
            for members in groups.values():
                members = np.array(members)
                fi = np.nonzero(free[members[0]])[0]
                steps, singular = _solve_steps(h[members], g[members], lam[members], fi)
                for j, i in enumerate(members):
                    if singular[j]:
                        damp(i, 10.0, retry)
                        continue
                    t = theta[i].copy()
                    t[fi] = np.clip(theta[i, fi] + steps[j], lower[i, fi], upper[i, fi])
                    trial[i] = t
            idx = np.array(retry, int)

    def start_iteration(idx):
        for i in idx:
            fi = free[i]
            gradient[i] = float(np.max(np.abs(g[i, fi]))) if fi.any() else 0.0
        tries[idx] = 0
        propose(idx)

    start_iteration(np.nonzero(running)[0])
    while running.any():
        points = np.where(running[:, None], trial, theta)
        cost_new, g_new, h_new, raw_new = batch.evaluate(points, streams, running)
        idx = np.nonzero(running)[0]
        accepted = idx[np.isfinite(cost_new[idx]) & (cost_new[idx] <= cost[idx])]
        rejected = np.setdiff1d(idx, accepted)
        restart = []
        for i in accepted:
            decrease = cost[i] - cost_new[i]
            moved = float(np.max(np.abs(trial[i] - theta[i])))
            theta[i], cost[i], g[i], h[i] = trial[i], cost_new[i], g_new[i], h_new[i]
            held[i] = raw_new
            lam[i] = max(lam[i] / 5.0, 1e-12)
            if decrease <= tol[i] * max(cost[i], 1e-300) and moved < 1e-6:
                finish(i, "converged: cost and step stopped changing", True)
            elif gradient[i] < 1e-12 * max(cost[i], 1.0):
                finish(i, "converged: gradient vanished", True)
            elif iteration[i] >= max_it[i]:
                finish(i, "iteration limit reached", False)
            else:
                iteration[i] += 1
                restart.append(i)
        again = []
        for i in rejected:
            damp(i, 6.0, again)
        start_iteration(np.array(restart, int))
        propose(np.array(again, int))
        if progress is not None and len(accepted):
            moving = int(running.sum())
            progress(f"{stage} ({moving}/{len(active)} logs moving)" if moving else stage,
                     int(iteration[list(active)].max()), int(max_it.max()), float(np.sum(cost[list(active)])))
    for i in active:
        if i not in out:
            out[i] = Solution(theta[i].copy(), float(cost[i]), int(iteration[i]), bool(converged[i]), messages[i])
    # Each log's residuals at its solution, fetched from the round that evaluated it.
    rounds: dict = {}
    for i in active:
        rounds.setdefault(id(held[i]), (held[i], []))[1].append(i)
    for raw_round, members in rounds.values():
        picked = _take(raw_round, members)
        for j, i in enumerate(members):
            probs[i].serve(out[i].theta, batch.unpack_raw(picked, i, j))
    return {i: out[i] for i in active}


def _take(raw, members):
    """Host copies of the rows ``members`` of a round's raw outputs (read from the shards holding them)."""
    return sharding.take_rows(raw, members)


def _serve_at(batch: _Batch, thetas, idx):
    """Evaluate logs ``idx`` at their θ (K, P) and serve the residuals to their problems.

    Each log's streams are evaluated where its ``use`` weighs them; the others are served as
    zeros (the single fit's code reads a stream's residuals only where it weighs it).
    """
    probs = batch.problems
    batch.set_weights()
    running = np.zeros(batch.k, bool)
    running[list(idx)] = True
    streams = np.array([[p.use["kin"], p.use["dyn"]] for p in probs], bool)
    _, _, _, raw = batch.evaluate(thetas, streams, running)
    idx = list(idx)
    picked = _take(raw, idx)
    for j, i in enumerate(idx):
        probs[i].serve(thetas[i], batch.unpack_raw(picked, i, j))


# ------------------------------------------------------- the single fit's code, replayed in batch


def _replay(batch: _Batch, idx, fn, progress, limit: int = 50) -> dict:
    """{i: fn(i)} for logs ``idx``, each run of the single fit's code with its requests batched.

    ``fn(i)`` runs with log i's problem in replay mode: the first residual evaluation or solve
    the batch has not served raises :class:`_Need`; the state is put back, the requests of all
    logs are served together, and the logs that asked are run again from the start (their code
    then gets further, up to its next request).
    """
    probs = batch.problems
    pending, out = list(idx), {}
    for _ in range(limit):
        needs = {}
        for i in pending:
            p = probs[i]
            saved = p.state()
            p.replaying = True
            try:
                out[i] = fn(i)
            except _Need as need:
                needs[i] = need.request
                p.set_state(saved)
            finally:
                p.replaying = False
        if not needs:
            return out
        _serve_requests(batch, needs, progress)
        pending = list(needs)
    raise RuntimeError(f"fit_many: the per-log code asked for more than {limit} batched evaluations")


def _serve_requests(batch: _Batch, needs: dict, progress) -> None:
    """Serve every log's request (a residual evaluation or a solve) in batched calls."""
    probs = batch.problems
    saved = {i: probs[i].state() for i in needs}
    try:
        raws = [i for i, r in needs.items() if r[0] == "raw"]
        if raws:
            thetas = np.stack([p.theta0 for p in probs])
            for i in raws:
                thetas[i] = needs[i][1]
                probs[i].set_state(needs[i][2])
            _serve_at(batch, thetas, raws)
        solves: dict = {}
        for i, r in needs.items():
            if r[0] == "solve":
                solves.setdefault((r[4], r[5]), []).append(i)
        for (stage, max_iterations), members in solves.items():
            thetas = np.stack([p.theta0 for p in probs])
            frees = np.zeros(thetas.shape, bool)
            keys = {}
            for i in members:
                _, theta, state, free, _, _ = needs[i]
                probs[i].set_state(state)
                thetas[i], frees[i] = theta, free
                keys[i] = probs[i]._solve_key(stage, theta, free, max_iterations)
            sols = _lm_batched(batch, members, thetas, frees, stage, progress, max_iterations)
            for i in members:
                probs[i].presolved[keys[i]] = sols[i]
    finally:
        for i, state in saved.items():
            probs[i].set_state(state)


# ------------------------------------------------------------------------------- the result


@functools.lru_cache(maxsize=16)
def _robots_fn(layout: Layout):
    return jax.jit(jax.vmap(lambda theta, geometry: unpack(theta, layout, geometry)))


def _robots(batch: _Batch, thetas, idx):
    """The fitted robots and time offsets of logs ``idx`` (one jitted unpack for all)."""
    geometry = jax.tree.map(lambda *xs: np.stack([np.asarray(x, float) for x in xs]),
                            *[batch.problems[i].data.arrays["geometry"] for i in idx])
    robots, offsets = _robots_fn(batch.layout)(jnp.asarray(thetas[idx]), geometry)
    robots = jax.tree.map(np.asarray, robots)
    offsets = np.asarray(offsets)
    return {i: (jax.tree.map(lambda a: np.asarray(a[j]), robots), float(offsets[j])) for j, i in enumerate(idx)}


def _phase(batch: _Batch, idx, fn, progress, timings, name) -> dict:
    """One step of the single fit, replayed for logs ``idx`` with fresh served evaluations."""
    t0 = time.perf_counter()
    for i in idx:
        # each phase's code asks again for what it reads: keep memory to one phase's points
        batch.problems[i].served.clear()
        batch.problems[i].presolved.clear()
        batch.problems[i].evaluated.clear()
    out = _replay(batch, idx, fn, progress)
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    return out


def _fit_group(batch: _Batch, idx, progress, timings, info) -> dict:
    """``fitting._fit`` for logs ``idx`` of one batch, on its common path: {i: FitResult}.

    The steps are the single fit's own functions (``_stages``, ``_unidentified``, ``_joint``,
    ``_validate``, ``_covariance``, ``_stream_stats``, ``_plot_series``), replayed with their
    solves and evaluations batched; the orchestration between them and the result's assembly
    mirror ``_fit``. A log whose identifiability check holds a parameter leaves (``fit`` then
    refits it alone), as does one with no pose track (the scale-ambiguity branch).
    """
    probs = batch.problems
    p_size = len(probs[0].theta0)
    staged = _phase(batch, idx, lambda i: _fitting._stages(probs[i], probs[i].theta0.copy(), None, {}),
                    progress, timings, "stages")
    thetas = np.stack([p.theta0.copy() for p in probs])
    joint_free = np.zeros((batch.k, p_size), bool)
    for i in idx:
        thetas[i], joint_free[i] = staged[i]
    stage_robots = _robots(batch, thetas, idx)
    yaw = {i: _yaw_rate(probs[i], stage_robots[i][0]) for i in idx}
    identifiable = {i: np.ones(p_size, bool) for i in idx}

    def check(i):
        return _fitting._unidentified(probs[i], thetas[i], joint_free[i] & identifiable[i],
                                      probs[i].spec.method.identifiable_threshold, yaw[i])

    def survivors(members, checked, why):
        keep = []
        for i in members:
            if checked[i][0].any():
                info.reasons[i] = why
            else:
                keep.append(i)
        return keep

    alive = survivors(idx, _phase(batch, idx, check, progress, timings, "identifiability"),
                      "a parameter the data do not identify (held and refitted)")
    sols = _phase(batch, alive, lambda i: _fitting._joint(probs[i], thetas[i], joint_free[i] & identifiable[i], None, {}),
                  progress, timings, "joint")
    for i in alive:
        thetas[i] = sols[i].theta
    done = survivors(alive, _phase(batch, alive, check, progress, timings, "identifiability"),
                     "a parameter the data do not identify after the joint fit (held and refitted)")
    if progress is not None and done:
        progress("covariance", 0, None, float(sum(sols[i].cost for i in done)))

    def validate(i):
        fraction = probs[i].spec.method.validation_fraction
        free_final = joint_free[i] & identifiable[i]
        if fraction > 0 and free_final.any():
            names = _fitting._stream_names(probs[i].spec.method.dynamic)
            return _fitting._validate(probs[i], thetas[i], free_final, fraction, names, None)
        return None

    # _validate restores every state it changes, so it may run before the covariance
    validations = _phase(batch, done, validate, progress, timings, "validation")
    final_robots = _robots(batch, thetas, done) if done else {}
    return _phase(batch, done, lambda i: _fitting.result_of(probs[i], thetas[i], sols[i], joint_free[i], identifiable[i], [], [],
                                                 final_robots[i], timings, validations[i]),
                  progress, timings, "covariance")


# ------------------------------------------------------------------------------- entry point


def fit_many(logs: Sequence, spec_or_specs, *, progress: Callable | None = None, devices=None,
             info: FleetInfo | None = None, batched: bool | None = None) -> list[FitResult]:
    """Identify the parameters of many logs at once; each result is what ``fit(log, spec)`` returns.

    Arguments:
        logs: K ``omnijax.logs.Log`` (any lengths and rates; logs of one robot layout are
            batched together, padded to the longest).
        spec_or_specs: one :class:`~omnijax.identify.FitSpec` for every log, or a sequence of K.
        progress: optional progress(stage, step, total, cost), called from the host between
            batched solver iterations (stage names as ``fit``'s, with the count of logs still
            moving; cost summed over the batch), then once per log fitted alone.
        devices: the devices to shard the log axis over (default ``jax.devices()``).
        info: an optional :class:`FleetInfo` to fill with how the fit went.
        batched: fit the logs in batches (True) or one by one with ``fit`` after checking them
            all (False). Default: batched unless ``devices`` is a single CPU device, where a
            batched evaluation costs the sum of its logs and the batch's bookkeeping makes the
            whole 0.8–0.9× the speed of the loop (``benchmarks/bench_fleet.py``; on 2 host
            devices it is 1.3–1.4×). A CPU becomes several devices with ``omnijax.sharding.split_cpu``
            before JAX starts (``omnijax fit LOG1 LOG2 …`` does it). Fitted one by one, the logs
            run on ``devices[0]``.

    Returns:
        K :class:`~omnijax.identify.FitResult`, in the order of ``logs``. ``timings`` of a
        batched result are the whole batch's stage times (``"batch_size"`` says how many logs
        shared them).

    Raises:
        InputError: ``spec_or_specs`` does not match ``logs``, or a log cannot be fitted (named
            by its index and source); raised before any fitting.
    """
    logs = list(logs)
    if not logs:
        raise InputError("logs: expected at least one log, got none")
    if isinstance(spec_or_specs, FitSpec):
        specs = [spec_or_specs] * len(logs)
    else:
        specs = list(spec_or_specs)
        if len(specs) != len(logs):
            raise InputError(f"spec_or_specs: expected one FitSpec or {len(logs)} (one per log), got {len(specs)}")
        for j, s in enumerate(specs):
            if not isinstance(s, FitSpec):
                raise InputError(f"spec_or_specs[{j}]: expected a FitSpec, got {type(s).__name__}")
    info = FleetInfo() if info is None else info
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise InputError("devices: expected at least one device, got none")
    info.devices = len(devices)
    if batched is None:
        batched = len(devices) > 1 or any(d.platform != "cpu" for d in devices)
        why = "fitted one by one: one CPU device, where the batch is slower than the loop"
    elif not isinstance(batched, bool):
        raise InputError(f"batched: expected True, False or None, got {batched!r}")
    else:
        why = "fitted one by one (batched=False)"
    with jax.enable_x64(True):
        if not batched:
            with jax.default_device(devices[0]):
                return _one_by_one(logs, specs, progress, info, why)
        return _fit_many(logs, specs, progress, devices, info)


def _one_by_one(logs, specs, progress, info: FleetInfo, why: str):
    """Every log checked and prepared first (errors before any fit), then fitted by ``fit``'s code
    (on the default device: the caller sets it)."""
    t_start = time.perf_counter()
    prepared = []
    for i, (log, spec) in enumerate(zip(logs, specs)):
        t0 = time.perf_counter()
        prepared.append((_build_problem(i, log, spec, kind=Problem), time.perf_counter() - t0))
    results = []
    for i, ((problem, prepare_s), log, spec) in enumerate(zip(prepared, logs, specs)):
        results.append(_fitting._fit(log, spec, progress, problem=problem, prepare_s=prepare_s))
        info.single.append(i)
        info.reasons[i] = why
    info.timings = {"total": time.perf_counter() - t_start}
    return results


def _fit_many(logs, specs, progress, devices, info: FleetInfo):
    timings: dict = {}
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    problems = [_build_problem(i, log, spec) for i, (log, spec) in enumerate(zip(logs, specs))]
    for p in problems:
        p.info = info
    timings["prepare"] = time.perf_counter() - t0
    groups: dict = {}
    single = []
    for i, p in enumerate(problems):
        if not (p.has_pose and p.has_torque):
            info.reasons[i] = "no usable pose track or no wheel torques"
            single.append(i)
            continue
        groups.setdefault(p.layout, []).append(i)
    results: list = [None] * len(logs)
    for members in groups.values():
        t0 = time.perf_counter()
        batch = _Batch([problems[i] for i in members], devices, info)
        batch.set_weights()
        batch.evaluate(np.stack([p.theta0 for p in batch.problems]))  # compiles (once per shape)
        group_timings = {"prepare": timings["prepare"], "compile": time.perf_counter() - t0}
        fitted = _fit_group(batch, list(range(batch.k)), progress, group_timings, info)
        group_timings["total"] = time.perf_counter() - t_start
        for j, i in enumerate(members):
            if j in fitted:
                r = fitted[j]
                times = dict(group_timings)
                times["batch_size"] = float(len(members))
                results[i] = dataclasses.replace(r, timings=times)
                info.batched.append(i)
                info.unserved += problems[i].unserved
            else:
                info.reasons[i] = info.reasons.pop(j, "left the batched path")
                single.append(i)
        timings.update(group_timings)
    for i in sorted(single):
        results[i] = _fitting.fit(logs[i], specs[i], progress=progress)
        info.single.append(i)
    timings["total"] = time.perf_counter() - t_start
    info.timings = timings
    return results
