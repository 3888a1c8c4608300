"""``excitation(...)``: the reference whose log pins the fit's parameters down best, within the limits.

The coefficients of a :class:`~omnijax.design.trajectory.Trajectory` (sums of sines on fixed
frequencies, faded in from rest, and a steady turn) are optimised with optax (Adam, learning
rate warmed up then cosine-decayed) on

    loss = criterion(H) + μ Σ_limits mean_t max(0, r(t) − (1 − margin))²,

H the information of the fit's residual streams (:mod:`omnijax.design.information`) on a coarse
time grid, r the limits' ratios (:mod:`omnijax.design.limits`) on a grid ``LIMIT_OVERSAMPLING``
times finer (the peaks between coarse samples count), μ growing
geometrically over the iterations (a smooth penalty that tightens). Criteria, on the free
parameters in relative units: ``"d"`` (D-optimal) −log det H / F; ``"a"`` (A-optimal) the log
of the summed relative variances of the named parameters, Σ (H⁻¹)_ii. Gradients are
``jax.grad`` through the model, the streams' Jacobians and the criterion.

The result is then made feasible on a fine grid (a step of 1/(200 f_max), at most 10 ms): where
a limit is still exceeded, the oscillation and the turn are scaled down by the largest common
factor ≤ 1 (bisection) that keeps every ratio ≤ 1 − ``final_margin``. The coefficients are parametrised
in units of the speed limits (a unit sine coefficient moves at ``max_speed`` or ``max_rate``),
so one learning rate suits every frequency. The predicted standard errors are then those the
fit will report (``information.fit_prediction``: the noise's, with the residual the fit's
odometry leaves on this motion counted as its sandwich counts it), with that residual's bias.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.design import information as info
from omnijax.design.limits import NAMES, Limits, ratios
from omnijax.design.trajectory import Basis, Trajectory
from omnijax.errors import InputError

__all__ = ["Design", "excitation", "criterion", "feasible_scale", "fine_grid", "CRITERIA"]

CRITERIA = ("d", "a")
# XLA:CPU's classic fusion emitters, as the fit's programs use them (identify.fitting): they
# compile this step in less time than the default emitters; other backends do not read it.
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
# Bisection steps of the final scaling: the factor to 2⁻³⁰ of its range.
BISECTION_STEPS = 30
# The penalty's grid against the design grid: at 4 × 25 Hz a 1.2 Hz sine's peak between samples
# is missed by (π f Δt)²/2 < 0.1 % of it, well inside the margin.
LIMIT_OVERSAMPLING = 4
DEFAULT_SPEED = 1.0  # m/s: the coefficients' unit when no speed limit is given
DEFAULT_RATE = 1.0  # rad/s: likewise for the heading


@dataclasses.dataclass(frozen=True)
class Design:
    """A designed excitation.

    Attributes:
        trajectory: the reference (a :class:`Trajectory`, float64).
        information: (P, P) the information of a log along it at the log's own rates, in
            relative units (``information.information``).
        standard_errors: {scalar parameter: the standard error the fit will report, in its unit}
            (free ones): the noise's, with the fit's odometry discretisation counted as its
            sandwich counts it (``information.fit_prediction``).
        noise_standard_errors: {scalar parameter: √(H⁻¹)ᵢᵢ in its unit}: the noise's alone.
        bias: {scalar parameter: the odometry discretisation's predicted bias in its unit}.
        relative_errors: {scalar parameter: standard error / |nominal value|} (its scale where 0).
        criterion: "d" or "a"; parameters: the names the A criterion sums over.
        history: (iterations,) the loss at each step; criterion_history: its criterion part.
        scaled: the factor the final projection applied (1: none needed).
        worst: {limit: the largest ratio on the fine grid} after the projection.
        seconds: wall time of the optimisation (compilation included).
    """

    trajectory: Trajectory
    information: np.ndarray
    standard_errors: dict
    noise_standard_errors: dict
    bias: dict
    relative_errors: dict
    criterion: str
    parameters: tuple
    history: np.ndarray
    criterion_history: np.ndarray
    scaled: float
    worst: dict
    seconds: float


def criterion(problem: info.Problem, h, kind: str, weights=None):
    """The criterion to minimise (module docstring) of the information h (P, P).

    Arguments:
        problem: the :class:`information.Problem`.
        h: (P, P) in relative units.
        kind: "d" or "a".
        weights: (F,) 0/1 per free entry, the entries the A criterion sums (default all).
    """
    hf = info.free_information(problem, h)
    if kind == "d":
        return -jnp.linalg.slogdet(hf)[1] / hf.shape[0]
    inverse = jnp.linalg.inv(hf)
    w = jnp.ones(hf.shape[0]) if weights is None else jnp.asarray(weights)
    return jnp.log(jnp.sum(w * jnp.diagonal(inverse)))


def fine_grid(basis: Basis) -> np.ndarray:
    """(T,) s: the grid limits are checked on, a step of min(10 ms, 1 / (200 f_max))."""
    step = min(0.01, 1.0 / (200.0 * max(basis.frequencies)))
    return np.arange(0.0, basis.duration + 0.5 * step, step)


def _units(limits: Limits) -> np.ndarray:
    speed = limits.max_speed or DEFAULT_SPEED
    rate = limits.max_rate or DEFAULT_RATE
    return np.array([speed, speed, rate])


def _trajectory(params: dict, basis: Basis, units: np.ndarray) -> Trajectory:
    omega = 2.0 * np.pi * np.asarray(basis.frequencies)
    amp = jnp.asarray(units[:, None] / omega[None, :])
    return Trajectory(params["sine"] * amp, params["cosine"] * amp, params["spin"] * units[2], basis)


def _penalty(limits: Limits, robot, trajectory: Trajectory, t, margin: float):
    total = 0.0
    for value in ratios(limits, robot, trajectory, t).values():
        total = total + jnp.mean(jnp.maximum(value - (1.0 - margin), 0.0) ** 2)
    return total


def _scaled(trajectory: Trajectory, factor) -> Trajectory:
    return Trajectory(trajectory.sine * factor, trajectory.cosine * factor, trajectory.spin * factor, trajectory.basis)


def feasible_scale(limits: Limits, robot, trajectory: Trajectory, margin: float = 0.0) -> tuple[float, dict]:
    """The largest factor s ≤ 1 on the oscillation and turn with every limit ratio ≤ 1 − margin
    on the fine grid, and the worst ratios at it (host; s = 0 leaves the robot at rest at its start).

    Raises:
        InputError: the robot at rest at its start already breaks a limit (outside the arena,
            or a torque reserve that leaves no room), named.
    """
    t = fine_grid(trajectory.basis)
    if not any(getattr(limits, field) is not None for field, _ in NAMES.values()):
        return 1.0, {}
    bound = 1.0 - margin

    def worst(factor):
        return float(_largest_ratio(limits, robot, _scaled(trajectory, factor), t))

    if worst(1.0) <= bound:
        factor = 1.0
    else:
        if worst(0.0) > bound:
            at_rest = _ratio_peaks(limits, robot, _scaled(trajectory, 0.0), t)
            broken = [name for name, value in at_rest.items() if float(value) > bound]
            raise InputError(f"limits: the robot at rest at its start already breaks {', '.join(broken)} "
                             f"(largest value / limit {max(float(v) for v in at_rest.values()):.3g} with "
                             f"{100 * margin:g} % kept free)")
        low, high = 0.0, 1.0
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (low + high)
            low, high = (mid, high) if worst(mid) <= bound else (low, mid)
        factor = low
    return factor, {name: float(v) for name, v in _ratio_peaks(limits, robot, _scaled(trajectory, factor), t).items()}


@jax.jit
def _ratio_peaks(limits, robot, trajectory, t):
    return {name: jnp.max(v) for name, v in ratios(limits, robot, trajectory, t).items()}


@jax.jit
def _largest_ratio(limits, robot, trajectory, t):
    return jnp.max(jnp.stack(list(_ratio_peaks(limits, robot, trajectory, t).values())))


def _optimiser(learning_rate: float, iterations: int):
    """Adam with the learning rate warmed up over the first 5 % of the steps, then cosine-decayed to 1/20."""
    import optax

    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, iterations // 20), iterations,
                                                  learning_rate / 20.0)
    return optax.adam(schedule)


def _loss(params, mu, problem, limits, weights, basis, kind, rate_hz, margin, units):
    trajectory = _trajectory(params, basis, np.asarray(units))
    value = criterion(problem, info.information(problem, trajectory, rate_hz), kind, weights)
    fine = info.time_grid(basis.duration, LIMIT_OVERSAMPLING * rate_hz)
    return value + mu * _penalty(limits, problem.robot, trajectory, fine, margin), value


@functools.partial(jax.jit, static_argnames=("basis", "kind", "rate_hz", "margin", "learning_rate", "iterations", "units"),
                   compiler_options=COMPILER_OPTIONS)
def _step(params, state, mu, problem, limits, weights, *, basis, kind, rate_hz, margin, learning_rate, iterations, units):
    """One Adam step on the loss (module docstring); compiled once per problem structure and settings."""
    import optax

    (total, value), grad = jax.value_and_grad(_loss, has_aux=True)(params, mu, problem, limits, weights, basis, kind,
                                                                   rate_hz, margin, units)
    updates, state = _optimiser(learning_rate, iterations).update(grad, state, params)
    return optax.apply_updates(params, updates), state, total, value


def _weights(problem: info.Problem, parameters) -> np.ndarray:
    owners = problem.layout.owners()
    index = problem.free_indices
    if not parameters:
        return np.ones(len(index))
    return np.array([1.0 if owners[i] in parameters else 0.0 for i in index])


def excitation(problem: info.Problem, limits: Limits, basis: Basis, *, criterion_kind: str = "d",
               parameters=(), iterations: int = 300, learning_rate: float = 0.03, rate_hz: float = 25.0,
               seed: int = 0, margin: float = 0.02, final_margin: float = 0.005, penalty_weight=(10.0, 1e4),
               initial: Trajectory | None = None, progress: Callable | None = None) -> Design:
    """Design an excitation trajectory (module docstring).

    Arguments:
        problem: the robot, the fit's parameters and the log's noise and rates
            (:func:`omnijax.design.information.make_problem`).
        limits: the :class:`~omnijax.design.limits.Limits` it must keep.
        basis: the frequencies (Hz), start pose, fade-in (s) and duration (s).
        criterion_kind: "d" (D-optimal) or "a" (A-optimal on ``parameters``).
        parameters: names of the parameters the A criterion sums (default: every free one).
        iterations: Adam steps.
        learning_rate: the peak step, in units of the speed limits per coefficient.
        rate_hz: the design's time grid (the information is summed on it, weighted to the
            log's rates).
        seed: the random start's seed (ignored with ``initial``).
        margin: the fraction of each limit the penalty keeps free (room for the closed loop's
            tracking and the final scaling).
        final_margin: the fraction kept free on the fine grid by the final scaling.
        penalty_weight: (first, last) μ, geometric in between.
        initial: a trajectory to start from (its coefficients; its basis must be ``basis``).
        progress: optional callable progress(step, iterations, loss, criterion).

    Returns:
        a :class:`Design`.
    """
    if criterion_kind not in CRITERIA:
        raise InputError(f"criterion: expected one of {', '.join(CRITERIA)}, got {criterion_kind!r}")
    unknown = [p for p in parameters if p not in problem.layout.owners()]
    if unknown:
        raise InputError(f"parameters: {unknown[0]!r} is not a parameter of the fit "
                         f"(expected some of {', '.join(dict.fromkeys(problem.layout.owners()))})")
    weights = _weights(problem, tuple(parameters))
    if criterion_kind == "a" and not weights.any():
        raise InputError(f"parameters: none of {list(parameters)} is free in the fit")
    if iterations < 1:
        raise InputError(f"iterations: expected an integer >= 1, got {iterations}")
    started = time.perf_counter()
    units = _units(limits)
    k = len(basis.frequencies)
    with jax.enable_x64(True):
        robot = problem.robot
        if initial is None:
            rng = np.random.default_rng(seed)
            # rms speed a third of the limits: a start that moves but keeps most limits
            size = 1.0 / (3.0 * math.sqrt(k))
            params = {"sine": jnp.asarray(rng.normal(0.0, size, (3, k))),
                      "cosine": jnp.asarray(rng.normal(0.0, size, (3, k))),
                      "spin": jnp.asarray(0.3 * rng.choice([-1.0, 1.0]))}
            factor, _ = feasible_scale(limits, robot, _trajectory(params, basis, units), margin)
            params = jax.tree.map(lambda p: p * factor, params)
        else:
            params = {"sine": jnp.asarray(initial.sine) / (units[:, None] / (2 * np.pi * np.asarray(basis.frequencies))),
                      "cosine": jnp.asarray(initial.cosine) / (units[:, None] / (2 * np.pi * np.asarray(basis.frequencies))),
                      "spin": jnp.asarray(initial.spin) / units[2]}
        statics = dict(basis=basis, kind=criterion_kind, rate_hz=float(rate_hz), margin=float(margin),
                       learning_rate=float(learning_rate), iterations=int(iterations), units=tuple(map(float, units)))
        state = _optimiser(learning_rate, iterations).init(params)
        first, last = penalty_weight
        weights = jnp.asarray(weights)

        history, values = np.zeros(iterations), np.zeros(iterations)
        for i in range(iterations):
            mu = first * (last / first) ** (i / max(iterations - 1, 1))
            params, state, total, value = _step(params, state, jnp.float64(mu), problem, limits, weights, **statics)
            history[i], values[i] = float(total), float(value)
            if not np.isfinite(history[i]):
                raise InputError(f"the design diverged at step {i} (loss {history[i]}): lower optimizer.learning_rate")
            if progress is not None:
                progress(i + 1, iterations, history[i], values[i])
        trajectory = _trajectory(params, basis, units)
        scaled, worst = feasible_scale(limits, robot, trajectory, final_margin)
        trajectory = jax.tree.map(lambda a: np.asarray(a, np.float64), _scaled(trajectory, scaled))
        rates = problem.rates
        rate = float(max(rates.pose_hz, rates.joint_hz))
        kinematic, dynamic = (np.asarray(j) for j in info.jacobians(problem, trajectory, rate_hz=rate))
        h = rates.pose_hz / rate * kinematic.T @ kinematic + rates.joint_hz / rate * dynamic.T @ dynamic
        noise_errors = info.standard_errors(problem, h)
        # the odometry's prediction needs its Jacobian at the pose rate: the one above where it is
        predicted = info.fit_prediction(problem, trajectory, h, kinematic if rate == rates.pose_hz else None)
    names = problem.layout.scalar_names()
    index = problem.free_indices
    scale = np.asarray(problem.scale)[index]
    errors = {names[i]: float(np.sqrt(predicted["covariance"][k, k]) * scale[k]) for k, i in enumerate(index)}
    bias = {names[i]: float(predicted["bias"][k] * scale[k]) for k, i in enumerate(index)}
    relative = {names[i]: errors[names[i]] / float(problem.scale[i]) for i in index}
    return Design(trajectory=trajectory, information=h, standard_errors=errors, noise_standard_errors=noise_errors,
                  bias=bias, relative_errors=relative,
                  criterion=criterion_kind, parameters=tuple(parameters), history=history, criterion_history=values,
                  scaled=float(scaled), worst=worst, seconds=time.perf_counter() - started)
