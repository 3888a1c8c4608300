"""Levenberg–Marquardt in the graph: one pure ``lax.while_loop``, in the style of MJX's solver.

Minimises ½‖r(x)‖² over the free entries of x within box bounds, given ``linearize(x) ->
(cost, H = JᵀJ, g = Jᵀr, aux)`` and ``cost(x)``. Each iteration linearises at the current
(accepted) point, tests for convergence there, then tries damped steps (H + λ diag H) δ = −g
with growing λ — each try one residual evaluation — until one lowers the cost. So the
Jacobian is taken at accepted points only (also under ``vmap``, where the tries run until
every problem of the batch still stepping has accepted one), the loop always ends having linearised at the
point it returns (``aux`` belongs to it), and the graph holds one copy of each function.

Bounds: a step is projected onto the box, and an entry on a bound whose gradient points out
of the box is held for that step (active set), so the other entries still move as far as
they should. Marquardt's scaling by diag H makes the damping indifferent to each entry's
unit. The first ``warm_steps`` iterations may be Gauss–Newton steps in the *physical*
values of the ``warm`` entries instead (a warm start for residuals linear in them: the
wrench balance is, in M, J, J_w, b and M·η).

Why not optimistix's ``LevenbergMarquardt``: it linearises at every trial point (rejected
ones included), damps with λI (sensitive to the units of mixed parameters) and has no
bounds; ``benchmarks/bench_fit_speed.py`` times both on the fit's own residuals.

Stopping: the relative decrease of the cost ≤ ``tolerance`` with every step below 1e-6 of
its entry's ``scale`` (converged), a vanishing gradient (converged), no step that lowers the
cost after 12 tries (converged to working precision), a non-finite cost, ``max_iterations``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from omnijax.identify import linalg
from omnijax.identify.objective import zeros_like_shapes

__all__ = ["Solution", "levenberg_marquardt", "STATUS", "CONVERGED_STATUS", "RUNNING", "CONVERGED", "GRADIENT",
           "STALLED", "LIMIT", "NOTHING_FREE", "NON_FINITE"]

RUNNING, CONVERGED, GRADIENT, STALLED, LIMIT, NOTHING_FREE, NON_FINITE = range(7)
STATUS = {
    RUNNING: "running",
    CONVERGED: "converged: cost and step stopped changing",
    GRADIENT: "converged: gradient vanished",
    STALLED: "converged: no step decreases the cost (at a minimum to working precision)",
    LIMIT: "iteration limit reached",
    NOTHING_FREE: "nothing free",
    NON_FINITE: "the cost is not finite: the data or the starting values are unusable",
}
CONVERGED_STATUS = (CONVERGED, GRADIENT, STALLED, NOTHING_FREE)
MAX_TRIES = 12  # damping increases per iteration before a step is declared impossible
STEP_TOLERANCE = 1e-6  # of each entry's scale
INITIAL_DAMPING = 1e-4


class Solution(NamedTuple):
    """Where a solve stopped: x (P,), cost (), iterations () (accepted steps), status (), and the
    ``aux`` of ``linearize`` at x."""

    x: jax.Array
    cost: jax.Array
    iterations: jax.Array
    status: jax.Array
    aux: Any


def _damped_step(h, g, active, damping):
    """δ solving (H + λ diag H) δ = −g on the active entries (0 elsewhere)."""
    diagonal = jnp.diag(h)
    floor = 1e-12 * jnp.maximum(jnp.max(jnp.where(active, diagonal, 0.0)), 1e-300)
    d = jnp.maximum(diagonal, floor)
    both = active[:, None] & active[None, :]
    matrix = jnp.where(both, h, 0.0) + jnp.diag(jnp.where(active, damping * d, 1.0))
    return -linalg.cholesky_solve(matrix, jnp.where(active, g, 0.0))


def _physical_step(x, h, g, mask, scale, lower, upper, to_physical, derivative, is_log, ridge):
    """A Gauss–Newton step in the physical values of the ``mask`` entries, along the directions
    the data pin down.

    In units of each entry's scale (z = Δp / (dp/dθ · scale)) the information is S H S; the step
    solves (S H S + μ I) z = −S g with μ = ``ridge``: a direction whose information λ is far above
    μ (standard error far below 1/√μ scale units) takes the full Gauss–Newton step, one the data
    barely see — J in a log without rotation — hardly moves, where a plain Gauss–Newton step
    would send it anywhere. A log entry keeps at least 1e-3 of its value; every entry stays
    within its bounds.
    """
    both = mask[:, None] & mask[None, :]
    information = jnp.where(both, h * jnp.outer(scale, scale), 0.0) + jnp.diag(jnp.where(mask, ridge, 1.0))
    step_z = -linalg.cholesky_solve(information, jnp.where(mask, g * scale, 0.0))
    delta = jnp.where(mask, step_z * scale * derivative(x), 0.0)
    p = to_physical(x)
    new = jnp.where(is_log, jnp.maximum(p + delta, 1e-3 * p), p + delta)
    internal = jnp.where(is_log, jnp.log(jnp.where(is_log, new, 1.0)), new)
    return jnp.where(mask, jnp.clip(internal, lower, upper), x)


def levenberg_marquardt(linearize, cost, x0, free, lower, upper, scale, *, max_iterations, tolerance,
                        warm=None, warm_steps: int = 0, physical=None) -> Solution:
    """Minimise the cost over the free entries of x (module docstring).

    Arguments:
        linearize: x (P,) -> (cost (), H (P, P), g (P,), aux).
        cost: x (P,) -> cost ().
        x0: (P,) start (projected onto the bounds).
        free: (P,) bool, the entries that move.
        lower, upper: (P,) bounds (±inf for none).
        scale: (P,) the size of a change of each entry that matters (the step test).
        max_iterations: accepted damped steps at most (may be traced); tolerance: of the
            relative cost decrease.
        warm: (P,) bool, the entries of the physical Gauss–Newton warm start (None: none), taken
            for the first ``warm_steps`` iterations.
        physical: (to_physical, derivative, is_log, ridge) of the parametrisation, for the warm
            start (``ridge``: in scaled information units, how little a barely seen direction moves).
    """
    x0 = jnp.clip(x0, lower, upper)
    warm = jnp.zeros_like(free) if warm is None else warm & free
    warm_left0 = jnp.where(jnp.any(warm), warm_steps, 0)
    nothing_free = ~jnp.any(free)
    # The loop's carry needs the shape of linearize's aux before its body is built (a jitted
    # linearize traces once for both).
    zeros_aux = zeros_like_shapes(jax.eval_shape(linearize, x0)[3])

    def body(state):
        x, c_before, moved, stepped, lam, iteration, warm_left, _, _, _ = state
        c, h, g, aux = linearize(x)
        pushing_out = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
        active = free & ~pushing_out
        settled = stepped & (c_before - c <= tolerance * jnp.maximum(c, 1e-300)) & (moved < STEP_TOLERANCE)
        small_gradient = jnp.max(jnp.where(active, jnp.abs(g) * scale, 0.0)) < 1e-12 * jnp.maximum(c, 1.0)
        status = jnp.select(
            [~jnp.isfinite(c), nothing_free, settled, small_gradient & (warm_left == 0),
             (iteration >= max_iterations) & (warm_left == 0)],
            [NON_FINITE, NOTHING_FREE, CONVERGED, GRADIENT, LIMIT], RUNNING).astype(jnp.int32)

        def warm_step():
            trial = _physical_step(x, h, g, warm, scale, lower, upper, *physical)
            return lam, jnp.ones((), bool), trial

        def damped_steps():
            def untried(inner):
                return (~inner[2]) & (inner[1] < MAX_TRIES)

            def attempt(inner):
                lam, tries, _, _ = inner
                trial = jnp.where(active, jnp.clip(x + _damped_step(h, g, active, lam), lower, upper), x)
                trial_cost = cost(trial)
                accepted = jnp.isfinite(trial_cost) & (trial_cost <= c)
                return jnp.where(accepted, lam, lam * 6.0), tries + 1, accepted, trial

            # A problem that is not taking damped steps (stopped, or in its warm start) starts with
            # its tries used up: under vmap both branches of the conds around this run for the
            # whole batch, and a stopped problem's steps, never accepted, would otherwise hold
            # the batch in this loop for MAX_TRIES cost evaluations per iteration.
            idle = (status != RUNNING) | ((warm_left > 0) & (physical is not None))
            tries0 = jnp.where(idle, MAX_TRIES, 0).astype(jnp.int32)
            lam1, _, accepted, trial = jax.lax.while_loop(
                untried, attempt, (lam, tries0, jnp.zeros((), bool), x))
            return jnp.maximum(lam1 / 5.0, 1e-12), accepted, trial

        def step():
            if physical is None:
                return damped_steps()
            return jax.lax.cond(warm_left > 0, warm_step, damped_steps)

        def hold():
            return lam, jnp.zeros((), bool), x

        lam1, accepted, trial = jax.lax.cond(status == RUNNING, step, hold)
        status = jnp.where((status == RUNNING) & ~accepted, STALLED, status).astype(jnp.int32)
        damped = (warm_left == 0) & accepted
        return (jnp.where(accepted, trial, x), c, jnp.max(jnp.abs(trial - x) / scale), damped, lam1,
                iteration + damped.astype(jnp.int32), jnp.maximum(warm_left - 1, 0), status, c, aux)

    init = (x0, jnp.asarray(jnp.inf, x0.dtype), jnp.asarray(jnp.inf, x0.dtype), jnp.zeros((), bool),
            jnp.asarray(INITIAL_DAMPING, x0.dtype), jnp.zeros((), jnp.int32), jnp.asarray(warm_left0, jnp.int32),
            jnp.asarray(RUNNING, jnp.int32), jnp.zeros((), x0.dtype), zeros_aux)
    x, _, _, _, _, iterations, _, status, c, aux = jax.lax.while_loop(lambda s: s[7] == RUNNING, body, init)
    return Solution(x, c, iterations, status, aux)
