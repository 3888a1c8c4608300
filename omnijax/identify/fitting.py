"""``fit(log, spec)``: an identification as a sequence of pure stages on a :class:`FitProblem`.

1. *own stages*, one per stream that owns parameters, in stream order: the parameters it owns
   are fitted to it alone (the odometry fits the radii and the clock offset; the dynamics fits
   M, J, η, J_w, b from a Gauss–Newton warm start in the physical values, the radii held),
   then its noise is estimated from its residuals;
2. *joint*: every free parameter some stream depends on, with every stream weighted by its
   estimated noise, re-estimated after each solve and the solve repeated until the noise
   settles (``NOISE_TOLERANCE``, at most ``JOINT_PASSES`` solves);
3. *covariance*: sandwich (default), bootstrap or Gauss–Newton; identifiability from the
   scaled information's eigen-directions;
4. *statistics* of every stream's residuals, per channel and axis;
5. *validation*: the joint fit on the first part of the log, residuals predicted on the rest.

Each stage is a jitted pure function of (problem, θ, free mask, which streams are used), so
a fit compiles each once per problem structure and bucket of shapes, and :func:`fit_core`
— the stages in order — is itself a pure function of the problem: ``fit_many`` maps it over
a stack of problems. No stage holds a parameter at a guess: a parameter the data cannot pin
down is estimated within its bounds and reported without a number.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from omnijax import sharding
from omnijax.identify import objective, programs, uncertainty
from omnijax.identify.parameters import LOG
from omnijax.identify.problem import FitProblem, build_problem
from omnijax.identify.solver import Solution, levenberg_marquardt
from omnijax.identify.streams import REGISTRY

__all__ = ["fit", "fit_core", "Stages", "DEFAULT_STAGES", "stage_program", "finish_program", "validation_weights", "prediction_program",
           "series_stage", "joint_mask", "scale_mask", "channels_of", "JOINT", "SCALE_DIRECTION"]

JOINT = "joint"
# XLA:CPU's classic fusion emitters: the fit's programs compile in 60–70 % of the time the
# default (MLIR) emitters take, and run as fast (measured on the 10-minute log: the stage
# program 7.4 against 10.7 s to compile, 1.0 against 1.2 s to run). A debug option of this one
# compilation, not global configuration; backends other than the CPU do not read it.
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def _use(problem: FitProblem, names) -> dict:
    return {name: np.bool_(name in names) for name in problem.config.streams}


# ----------------------------------------------------------------------------------- stages

WARM_STEPS = 4  # Gauss–Newton steps in physical values before a stage's damped steps (where a stream asks)


def stage_program_impl(problem: FitProblem, x, use, free, warm, max_iterations, blocks):
    """One stage: Levenberg–Marquardt from θ (P,) over the ``free`` entries on the streams in ``use``
    (after a warm start on the ``warm`` entries), then every used stream's noise re-estimated at
    the optimum. ``blocks``: also the per-chunk information at the optimum (for the covariance).

    Returns (``solver.Solution`` whose ``aux`` holds the terms of ``objective.linearize`` at its
    ``x``, the new noise {stream: noise}). The fit's only large compiled function: every stage
    of every fit of a problem's shape runs it.
    """
    config, layout = problem.config, problem.config.layout
    physical = (layout.to_physical, layout.derivative, jnp.asarray(layout.transforms() == LOG),
                1.0 / problem.threshold**2)
    solution = levenberg_marquardt(
        lambda y: objective.linearize(problem, y, use, blocks), lambda y: objective.cost(problem, y, use),
        x, free, problem.lower, problem.upper, problem.scale, max_iterations=max_iterations,
        tolerance=config.tolerance, warm=warm, warm_steps=WARM_STEPS, physical=physical)
    noise = {}
    for name in config.streams:
        entry, data, old = REGISTRY[name], problem.streams[name], problem.noise[name]
        estimated = entry.estimate_noise(solution.aux[name]["raw"], data, old)
        noise[name] = jax.tree.map(lambda new, keep: jnp.where(use[name], new, keep), estimated, old)
    return solution, noise


def _lag1(values, valid):
    """Lag-1 autocorrelation (c,) of each column of values (K, c) over consecutive valid rows."""
    count = jnp.maximum(jnp.sum(valid), 1.0)
    mean = jnp.sum(values * valid[:, None], axis=0) / count
    centred = (values - mean) * valid[:, None]
    pairs = valid[1:] * valid[:-1]
    numerator = jnp.sum(centred[1:] * centred[:-1] * pairs[:, None], axis=0)
    denominator = jnp.sum(centred**2, axis=0)
    return jnp.where(denominator > 0, numerator / jnp.maximum(denominator, 1e-300), 0.0)


def channels_of(entry, config):
    """A stream's report channels (a tuple, or a function of the config for streams whose form varies)."""
    return entry.channels(config) if callable(entry.channels) else entry.channels


def _statistics(problem: FitProblem, terms) -> dict:
    """Per stream: raw residuals (K, d) and validity, and per channel count, rms, mean, lag-1
    autocorrelation per axis, noise level and whether it was estimated."""
    out = {}
    for name in problem.config.streams:
        entry, data = REGISTRY[name], problem.streams[name]
        raw, valid = terms[name]["raw"], data["valid"]
        noise = entry.channel_noise(problem.noise[name])
        channels = []
        for k, channel in enumerate(channels_of(entry, problem.config)):
            values = raw[:, list(channel.components)]
            count = jnp.sum(valid) * len(channel.components)
            mask = valid[:, None]
            channels.append(dict(
                count=count, rms=jnp.sqrt(jnp.sum(mask * values**2) / jnp.maximum(count, 1.0)),
                mean=jnp.sum(mask * values) / jnp.maximum(count, 1.0), lag1=_lag1(values, valid),
                sigma=noise[k][0], estimated=jnp.asarray(noise[k][1])))
        out[name] = dict(raw=raw, valid=valid, channels=channels)
    return out


def finish_program_impl(problem: FitProblem, x, free, scale_ambiguous, terms) -> dict:
    """Identifiability, covariance, sensitivities, lags and residual statistics at the optimum.

    ``scale_ambiguous`` (P,) marks the entries of the r–M–J scale direction when no stream fixes
    lengths absolutely (:func:`scale_mask`). The information H (data and priors) gives the
    unexcited directions; the covariance (P, P, internal units) is the marginal one of every free
    entry, reported for those left identified (``identified``: in no unexcited direction, and a
    standard error within the threshold of the entry's scale). ``sensitivity`` is
    dθ_identified/dθ_fixed = −H_II⁻¹ H_IX (P, P), for the stated uncertainties of fixed values.
    """
    h = sum((terms[name]["information"].sum(axis=0) for name in problem.config.streams), 0.0)
    # The r–M–J scale of a log without an absolute length reference: its entries are reported as
    # not identifiable even where the centripetal term pins the scale weakly (that rests on the
    # model being exact); what couples to the scale (J_w through it) the eigen-test flags.
    ident = uncertainty.identifiability(h, free, jnp.asarray(problem.scale), problem.threshold)
    ident["unidentified"] = ident["unidentified"] | (free & scale_ambiguous)
    # The covariance of every free entry (marginal: each variance holds every direction's
    # uncertainty, the unexcited ones' too, so no estimate rests on a value the data leave open).
    cov, _, dof = uncertainty.covariance(problem, terms, free)
    # The eigen-test reads the Gauss–Newton information; the standard errors reported are the
    # sandwich's, larger where the residuals are correlated. An entry whose own standard error
    # (in its scale) exceeds the threshold is not reported either: its number would not hold.
    scale = jnp.asarray(problem.scale)
    weak = free & ~ident["unidentified"] & (jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0)) > problem.threshold * scale)
    ident["weak"] = weak
    ident["unidentified"] = ident["unidentified"] | weak
    identified = free & ~ident["unidentified"]
    cov = jnp.where(identified[:, None] & identified[None, :], cov, 0.0)
    sensitivity = -uncertainty.masked_inverse(h, identified) @ jnp.where(identified[:, None] & ~free[None, :], h, 0.0)
    lags = {}
    for name in problem.config.streams:
        lag, flat = REGISTRY[name].lags(problem.config, problem.streams[name])
        lags[name] = (jnp.asarray(lag), jnp.asarray(flat))
    g = sum((terms[name]["g"] for name in problem.config.streams), jnp.zeros_like(x))
    # the same units the covariance uses (a stream's chunks, or its clusters)
    scores = [uncertainty.cluster_scores(problem.streams[name], terms[name]["scores"], terms[name]["information"])[0]
              for name in problem.config.streams if REGISTRY[name].meat == "scores"]
    fixed_pull = uncertainty.score_test(h, g, scores, identified)
    # What the priors (streams whose meat is their information) contribute to each entry's information.
    prior_information = sum((jnp.diag(terms[name]["h"]) for name in problem.config.streams
                             if REGISTRY[name].meat == "information"), jnp.zeros_like(x))
    return dict(covariance=cov, degrees_of_freedom=dof, information=h, sensitivity=sensitivity, lags=lags, identified=identified,
                statistics=_statistics(problem, terms), fixed_pull=fixed_pull,
                prior_information=prior_information, **ident)


def validation_weights_impl(problem: FitProblem, start, end) -> tuple:
    """(span (3,) [first, split, last] s, {stream: its weights for fitting the stretch from
    ``start`` to ``end`` (fractions of the log's span; ``end`` ≥ 1 includes the last sample)});
    ``split`` is the stretch's end. Streams that do not validate (priors) keep their weights."""
    lo, hi = jnp.inf, -jnp.inf
    for name in problem.config.streams:
        if REGISTRY[name].validates:
            data = problem.streams[name]
            on = data["valid"] > 0
            lo = jnp.minimum(lo, jnp.min(jnp.where(on, data["time"], jnp.inf)))
            hi = jnp.maximum(hi, jnp.max(jnp.where(on, data["time"], -jnp.inf)))
    first, split = lo + start * (hi - lo), lo + end * (hi - lo)
    weights = {}
    for name in problem.config.streams:
        data = problem.streams[name]
        part = (data["time"] >= first) & ((data["time"] < split) | (end >= 1.0))
        weights[name] = data["valid"] * (part if REGISTRY[name].validates else 1.0)
    return jnp.stack([lo, split, hi]), weights


def prediction_program_impl(problem: FitProblem, terms, span) -> dict:
    """Per stream and channel: rms of the residuals on the valid rows at or after the split
    (``span`` (3,) [first, split, last] s: predicted, the fit saw only the rows before), their
    count, and the noise floor."""
    split = span[1]
    out = {}
    for name in problem.config.streams:
        entry, data = REGISTRY[name], problem.streams[name]
        if not entry.validates:
            continue
        raw = terms[name]["raw"]
        late = data["valid"] * (data["time"] >= split)
        noise = entry.channel_noise(problem.noise[name])
        channels = []
        for k, channel in enumerate(channels_of(entry, problem.config)):
            values = raw[:, list(channel.components)]
            count = jnp.sum(late) * len(channel.components)
            channels.append(dict(rms=jnp.sqrt(jnp.sum(late[:, None] * values**2) / jnp.maximum(count, 1.0)),
                                 count=count, floor=noise[k][0]))
        out[name] = channels
    return out


SCALE_DIRECTION = {"wheel_radius": 1.0, "mass": -2.0, "inertia": -2.0, "rolling_friction": 2.0}


def scale_mask(problem: FitProblem) -> np.ndarray:
    """(P,) bool: the r–M–J scale direction's entries when no present stream fixes lengths absolutely.

    Scaling every r_i by s scales the wheel-derived motion by s, so M and J scale by 1/s² and η
    by s² in the wrench balance; only the centripetal term (∝ s²) breaks this, weakly. Without a
    stream whose residuals fix lengths (a tracked pose), these are reported as not identifiable.
    """
    config, layout = problem.config, problem.config.layout
    entries = [REGISTRY[name] for name in config.streams if channels_of(REGISTRY[name], config)]
    if not entries or any(e.absolute_scale for e in entries):
        return np.zeros(layout.size, bool)
    return layout.mask(list(SCALE_DIRECTION))


def joint_mask(problem: FitProblem) -> np.ndarray:
    """(P,) bool: the entries some present stream with data depends on (static)."""
    names = set()
    for name in problem.config.streams:
        entry = REGISTRY[name]
        if channels_of(entry, problem.config):
            names.update(entry.depends_on)
    return problem.config.layout.mask(sorted(names))


# The joint solve is repeated, each time with the noise re-estimated at the last optimum, until
# no stream's noise moves by more than NOISE_TOLERANCE (relative, :func:`_noise_change`) between
# passes, or JOINT_PASSES solves have run. A relative change δ of a stream's weight moves the
# estimate by about δ times the distance between that stream's own optimum and the joint one
# (a few standard errors at most), so 1e-3 leaves it far closer to the fixed point than its
# spread. Measured on the 200 logs of the benchmark's sensor_imu and sensor_imu_accel sets
# (30 s), whose near-unit-root MA(1) noise is slowest to settle: 3–4 passes (at most 5; 1–3 on
# omni3), every z-score (error / s.e.) within 7e-4 of the fixed point (tolerance 1e-7), where
# the former two fixed passes left the radius up to 1.7 s.e. from it (sd 0.35 s.e.).
NOISE_TOLERANCE = 1e-3
JOINT_PASSES = 6


def _noise_change(old: dict, new: dict, batch_ndim: int) -> np.ndarray:
    """The largest relative change of any stream's noise (its whitening scale) from old to new:
    per log, () or (B,) with ``batch_ndim`` 1 (host numpy; the noise dicts are gathered).

    Scales (σ, pose noise) by their relative change; an MA(1) correlation ρ by the relative
    change of the smallest value σ²(1 − 2|ρ|) of its spectrum, 2|Δρ| / (1 − 2|ρ|) (near the unit
    root the low-frequency weight 1/(1 + 2ρ) is what moves); a covariance matrix Σ by
    |ΔΣ_ij| / √(Σ_ii Σ_jj). Flags (``estimate``) are skipped.
    """
    old, new = sharding.gather(old), sharding.gather(new)
    change = np.zeros(np.shape(jax.tree.leaves(new)[0])[:batch_ndim]) if batch_ndim else np.float64(0.0)
    for name in new:
        flat_old = dict(jax.tree_util.tree_flatten_with_path(old[name])[0])
        for path, b in jax.tree_util.tree_flatten_with_path(new[name])[0]:
            a, b = np.asarray(flat_old[path]), np.asarray(b)
            if a.dtype.kind not in "fc":
                continue
            key = getattr(path[-1], "key", None) if path else None
            per_log = a.shape[batch_ndim:]
            with np.errstate(invalid="ignore", over="ignore"):  # a fit gone non-finite: NaN, below
                if key == "rho":
                    step = 2.0 * np.abs(b - a) / np.maximum(1.0 - 2.0 * np.abs(a), 1e-12)
                elif len(per_log) >= 2 and per_log[-1] == per_log[-2]:
                    d = np.sqrt(np.maximum(np.abs(np.diagonal(a, axis1=-2, axis2=-1)), 1e-300))
                    step = np.abs(b - a) / (d[..., :, None] * d[..., None, :])
                else:
                    step = np.abs(b - a) / np.maximum(np.abs(a), 1e-300)
            step = np.reshape(step, np.shape(step)[:batch_ndim] + (-1,))
            # NaN counts as unsettled (it runs to the cap, as a fit that fails does anyway)
            worst = np.max(np.where(np.isnan(step), np.inf, step), axis=-1, initial=0.0)
            change = np.maximum(change, worst)
    return change


def _keep(settled: np.ndarray, new, old):
    """new, with the logs that have ``settled`` (B,) keeping old (host numpy; any leading B axis)."""
    def pick(n, o):
        n, o = np.asarray(n), np.asarray(o)
        return np.where(np.reshape(settled, settled.shape + (1,) * (n.ndim - settled.ndim)), o, n)
    return jax.tree.map(pick, sharding.gather(new), sharding.gather(old))


@dataclasses.dataclass(frozen=True)
class Stages:
    """The stage functions :func:`fit_core` runs: these jitted ones for one problem, or their
    batched versions for a stack of problems (``fleet.batched_stages``)."""

    stage_program: Callable = None
    finish_program: Callable = None
    validation_weights: Callable = None
    prediction_program: Callable = None
    batched: bool = False
    host_free: Any = None  # batched: the stack's free masks (B, P) on the host


def fit_core(problem: FitProblem, progress=None, stages: Stages | None = None, put=None, also_ahead=None) -> dict:
    """Every stage of the fit on one problem (module docstring); a pure function of the problem.

    Arguments:
        problem: a :class:`FitProblem`, or a stack of them with ``stages`` batched.
        progress: optional callable progress(stage, step, total, cost), called between stages
            (it reads the stage's results: the most iterations and the summed cost of a stack).
        stages: the stage functions (default: this module's, for one problem).
        put: how a host array with the problem's leading shape (the free masks) is placed for
            the stages (default: as it is; a fleet shards it like the problem).
        also_ahead: optional callable returning a ``compile`` thunk (or None), run in the
            thread that compiles the later stages ahead (``fit`` passes the plot series').

    Returns:
        a dict of arrays: ``x`` (P,) the estimate, ``cost`` and ``status`` of the last joint
        solve, ``joint_iterations`` (the iterations of each joint solve: a tuple of one to
        ``JOINT_PASSES``; 0 for a stacked log that had settled), ``joint_passes`` (the joint
        solves each log used, until its noise settled), ``noise_settled`` (whether it did within
        ``JOINT_PASSES``), ``stages`` {stage:
        (iterations, cost, status)}, ``noise`` (the final noise models), ``joint_free``, the
        outputs of :func:`finish_program`, and ``validation`` (or None).

    The glue between the stages is host arithmetic on the spec's masks: every operation on a
    device array outside a compiled stage would be a compiled program of its own (each one a
    lowering and a cache read, 40 ms apiece measured).
    """
    program = stages or DEFAULT_STAGES
    put = put or (lambda a: a)
    config, layout = problem.config, problem.config.layout
    free = np.asarray(problem.free) if not stages or not stages.batched else stages.host_free
    nowhere = np.zeros_like(free)
    limit = np.int32(config.max_iterations)
    record = {}

    def run(stage, problem, x, use, mask, warm=nowhere, max_iterations=limit, blocks=False):
        solution, noise = program.stage_program(problem, x, use, put(mask), put(warm), max_iterations, np.bool_(blocks))
        if stage is not None:
            record[stage] = (solution.iterations, solution.cost, solution.status)
            if progress is not None:
                progress(stage, int(np.max(solution.iterations)), config.max_iterations,
                         float(np.sum(solution.cost)))
        return solution, noise

    x = problem.x0
    if not program.batched and hasattr(program.stage_program, "ahead"):
        _compile_ahead(program, problem, free, also_ahead)
    for name in config.streams:
        entry = REGISTRY[name]
        if not entry.owns:
            continue
        mask = free & layout.mask(entry.owns)
        solution, noise = run(name, problem, x, _use(problem, {name}), mask, warm=mask if entry.warm_start else nowhere)
        x = solution.x
        problem = problem.replace(noise=noise)
    joint_free = free & joint_mask(problem)
    use = _use(problem, config.streams)
    # Solve, re-estimate the noise at the optimum, and again until it settles (NOISE_TOLERANCE).
    # A stack stops when every log has settled; a log that settled keeps its last pass through
    # the later ones (its x, noise and solve; 0 iterations), so that it ends as its own fit would.
    batch_ndim = 1 if program.batched else 0
    settled = np.zeros(np.shape(free)[:batch_ndim], bool)
    passes = np.zeros(settled.shape, np.int32)
    joint_iterations, last = [], None
    for _ in range(JOINT_PASSES):
        solution, noise = run(JOINT, problem, x, use, joint_free)
        change = _noise_change(problem.noise, noise, batch_ndim)
        if np.any(settled):  # a stack only: a single fit stops when it settles
            solution = Solution(x=put(_keep(settled, solution.x, x)), cost=_keep(settled, solution.cost, last.cost),
                                iterations=np.where(settled, 0, np.asarray(sharding.gather(solution.iterations))),
                                status=_keep(settled, solution.status, last.status), aux=None)
            noise = put(_keep(settled, noise, problem.noise))
            change = np.where(settled, 0.0, change)
        passes += ~settled
        x, last = solution.x, solution
        joint_iterations.append(solution.iterations)
        problem = problem.replace(noise=noise)
        settled = settled | (change < NOISE_TOLERANCE)
        if np.all(settled):
            break
    record[JOINT] = (solution.iterations, solution.cost, solution.status)
    if progress is not None:
        progress("covariance", 0, None, float(np.sum(solution.cost)))
    final, _ = run(None, problem, x, use, joint_free, max_iterations=np.int32(0), blocks=True)
    outputs = dict(x=x, cost=solution.cost, joint_iterations=tuple(joint_iterations), joint_passes=passes,
                   noise_settled=settled,
                   status=solution.status,
                   stages=record, noise=problem.noise, joint_free=joint_free,
                   **program.finish_program(problem, x, put(joint_free), scale_mask(problem), final.aux))
    outputs["validation"] = None
    if config.validation_fraction > 0:
        if progress is not None:
            progress("validation", 0, None, None)
        span, weights = program.validation_weights(problem, np.float64(0.0), np.float64(1.0 - config.validation_fraction))
        early = problem.replace(streams={name: dict(data, weight=weights[name])
                                         for name, data in problem.streams.items()})
        held, noise = run(None, early, x, use, joint_free)
        early = early.replace(noise=noise)
        outputs["validation"] = dict(span=span, predictions=program.prediction_program(early, held.aux, span),
                                     iterations=held.iterations, status=held.status)
    outputs["consistency"] = None
    if config.consistency:
        # The split-sample check: the joint fit of each block (the halves by default) on its own,
        # from the full fit's optimum, with its own noise and covariance (the same compiled
        # programs: only weights change). Parameters whose blocks disagree beyond their errors
        # are not constant over the log, or the model misses something (``adequacy``).
        k = config.consistency_blocks
        if progress is not None:
            progress("consistency", 0, k, None)
        blocks = []
        for b in range(k):
            span, weights = program.validation_weights(problem, np.float64(b / k), np.float64((b + 1) / k))
            part = problem.replace(streams={name: dict(data, weight=weights[name])
                                            for name, data in problem.streams.items()})
            solution, noise = run(None, part, x, use, joint_free)
            part = part.replace(noise=noise)
            last, _ = run(None, part, solution.x, use, joint_free, max_iterations=np.int32(0), blocks=True)
            finish = program.finish_program(part, solution.x, put(joint_free), scale_mask(problem), last.aux)
            blocks.append(dict(x=solution.x, covariance=finish["covariance"], identified=finish["identified"],
                               status=solution.status))
            if progress is not None:
                progress("consistency", b + 1, k, None)
        outputs["consistency"] = dict(span=span, blocks=blocks)
    return outputs


def _compile_ahead(program: Stages, problem: FitProblem, free, also_ahead=None) -> None:
    """Compile the stage program here and, meanwhile, in a second thread the programs that follow it.

    A cold fit compiles the stage program (~10 s on the 10-minute log, 2 cores) and then the
    finish program (~4 s); XLA compiles one program on one core, so the second core compiles
    the finish, validation and prediction programs while the first compiles (and then runs)
    the stages. Their inputs' shapes are known before any of them runs: the stage program's
    outputs come from its lowering. Any failure here only means the call compiles as usual.
    """
    config = problem.config
    use = _use(problem, config.streams)
    first = program.stage_program.ahead(problem, problem.x0, use, free, free, np.int32(0), np.bool_(False))
    if first is None:
        return
    (solution, _), compile_stage = first
    x = jax.ShapeDtypeStruct(problem.x0.shape, problem.x0.dtype)

    def the_rest() -> None:
        _, compile_finish = program.finish_program.ahead(problem, x, free, scale_mask(problem), solution.aux)
        compile_finish()
        if config.validation_fraction > 0 or config.consistency:
            (span, _), compile_weights = program.validation_weights.ahead(problem, np.float64(0.0), np.float64(0.5))
            compile_weights()
            if config.validation_fraction > 0:
                program.prediction_program.ahead(problem, solution.aux, span)[1]()

    def the_extras() -> None:
        compile_also = also_ahead()
        if compile_also is not None:
            compile_also()

    programs.in_background(the_rest)
    if also_ahead is not None:
        # The report's programs (plot series, free run) in a thread of their own: they wait for
        # nothing of the fit's, and compiling beside the stages ends sooner than after them.
        programs.in_background(the_extras)
    compile_stage()


# The stages as compiled programs (through the traced-program cache of ``programs``, a plain
# jit unless it is enabled); their *_impl bodies are what a fleet maps over a stack.
stage_program = programs.cached("stage", stage_program_impl, COMPILER_OPTIONS)
finish_program = programs.cached("finish", finish_program_impl, COMPILER_OPTIONS)
validation_weights = programs.cached("validation_weights", validation_weights_impl, COMPILER_OPTIONS)
prediction_program = programs.cached("prediction", prediction_program_impl, COMPILER_OPTIONS)
DEFAULT_STAGES = Stages(stage_program=stage_program, finish_program=finish_program,
                        validation_weights=validation_weights, prediction_program=prediction_program)


# ---------------------------------------------------------------------------- plot series


def _window(dt: float) -> int:
    return max(5, int(round(0.1 / dt)) | 1)


def series_stage(robot, offset, joints, pose):
    """Measured and model wheel speeds and torques on the wheel clock, with the core models (for the plots).

    The model wheel speeds are ``kinematics.wheel_speeds`` of the tracked pose's body twist
    (Savitzky–Golay derivative over 0.1 s, rotated into the body frame, resampled onto the wheel
    clock with the fitted offset); the model torques are ``dynamics.wheel_torques_body`` of the
    wheel-derived twist and its rate (Savitzky–Golay over 0.1 s), plus the measured torques'
    internal (null-space) part, so that model and measurement compare wheel by wheel for N > 3.

    Arguments:
        robot: the fitted robot; offset: () s, the fitted clock offset.
        joints: dict of time (T,), speed (T, N), torque (T, N) (numpy; padded inside).
        pose: dict of time (P,), pose (P, 3), or None.

    Returns:
        dict of numpy arrays: time, wheel_speed_measured, wheel_speed_model, torque_measured,
        torque_model (T, N), NaN where the model has no data.
    """
    program, inputs, n_t = _series_inputs(joints, pose)
    speed_model, torque_model = program(robot, np.float64(offset), *inputs)
    return {"time": np.asarray(joints["time"], float), "wheel_speed_measured": np.asarray(joints["speed"], float),
            "wheel_speed_model": np.asarray(speed_model)[:n_t], "torque_measured": np.asarray(joints["torque"], float),
            "torque_model": np.asarray(torque_model)[:n_t]}


def series_ahead(robot, joints, pose):
    """:func:`series_stage`'s program traced for these inputs (``robot`` may be abstract); its
    ``compile`` (see ``programs.cached``'s ``ahead``), or None."""
    program, inputs, _ = _series_inputs(joints, pose)
    ahead = program.ahead(robot, jax.ShapeDtypeStruct((), np.float64), *inputs)
    return None if ahead is None else ahead[1]


def _series_inputs(joints, pose):
    """(the series program for these windows, its inputs after robot and offset, the row count)."""
    from omnijax.identify.streams import bucket, pad_rows

    t = np.asarray(joints["time"], float)
    n_t = len(t)
    size = bucket(n_t)
    dt_w = float(np.median(np.diff(t)))
    args = dict(time=pad_rows(t, size, "linear"), speed=pad_rows(joints["speed"], size),
                torque=pad_rows(joints["torque"], size))
    pose_args = None
    if pose is not None and len(pose["time"]) > 15:
        tp = np.asarray(pose["time"], float)
        psize = bucket(len(tp))
        pose_args = dict(time=pad_rows(tp, psize, "linear"), pose=pad_rows(pose["pose"], psize, "linear"),
                         end=np.float64(tp[-1]), dt=np.float64(np.median(np.diff(tp))),
                         window=_window(float(np.median(np.diff(tp)))))
    window = _window(dt_w) if n_t > _window(dt_w) else 0
    program = _SERIES[(window, 0 if pose_args is None else pose_args["window"])]
    pose_inputs = None if pose_args is None else {k: v for k, v in pose_args.items() if k != "window"}
    return program, (args, np.float64(dt_w), pose_inputs), n_t


def _series_impl(robot, offset, joints, dt_w, window, pose, pose_window):
    from omnijax.dynamics import force_distribution, wheel_friction, wheel_torques_body
    from omnijax.frames import world_to_body
    from omnijax.kinematics import body_twist, wheel_speeds
    from omnijax.robot import effective_geometry, wrench_matrix
    from omnijax.signals import resample, savgol

    t, speed, torque = joints["time"], joints["speed"], joints["torque"]
    nan = jnp.full_like(speed, jnp.nan)
    speed_model = nan
    if pose is not None:
        rate = savgol(pose["pose"], pose_window, 2, deriv=1) / pose["dt"]
        twist = world_to_body(pose["pose"], rate)
        on_wheel_clock = resample(pose["time"], twist, t, offset=-offset, method="linear")
        inside = (t - offset >= pose["time"][0]) & (t - offset <= pose["end"])
        speed_model = jnp.where(inside[:, None], wheel_speeds(robot, on_wheel_clock), jnp.nan)
    torque_model = nan
    if window:
        smooth = savgol(speed, window, 3)
        accel = savgol(speed, window, 3, deriv=1) / dt_w
        model = wheel_torques_body(robot, body_twist(robot, smooth), body_twist(robot, accel))
        _, rho, _ = effective_geometry(robot)
        measured_force = (torque - wheel_friction(robot, smooth) - robot.wheel_inertia * accel) / rho
        moving = measured_force @ wrench_matrix(robot).T @ force_distribution(robot).T
        torque_model = model + rho * (measured_force - moving)
    return speed_model, torque_model


class _SeriesPrograms(dict):
    """One cached program per (window, pose window) pair: the windows are static sizes."""

    def __missing__(self, windows):
        window, pose_window = windows
        program = programs.cached(f"series-{window}-{pose_window}", lambda robot, offset, joints, dt_w, pose:
                                  _series_impl(robot, offset, joints, dt_w, window, pose, pose_window),
                                  COMPILER_OPTIONS)
        self[windows] = program
        return program


_SERIES = _SeriesPrograms()


# ----------------------------------------------------------------------------------- fit


def _series_ahead(prepared, log, spec):
    """The plot series' and the free run's programs for this fit, traced on the fitted robot's
    shapes; one compile thunk for both, or None."""
    from omnijax.identify.assemble import series_inputs
    from omnijax.identify.parameters import robot_of

    problem = prepared.problem
    robot = jax.eval_shape(lambda x: robot_of(problem.robot, problem.config.layout, x)[0],
                           jax.ShapeDtypeStruct(np.shape(problem.x0), np.float64))
    measured = series_inputs(log, spec, problem.robot.n_wheels)
    thunks = [series_ahead(robot, *measured)]
    if spec.method.free_run and measured[1] is not None:
        from omnijax.identify.freerun import free_run_ahead

        thunks.append(free_run_ahead(robot, prepared.offset_guess, *measured, spec.noise.torque))
    thunks = [thunk for thunk in thunks if thunk is not None]

    def compile_all():
        for thunk in thunks:
            thunk()

    return compile_all if thunks else None


def fit(log, spec, *, progress=None, streams=None):
    """Identify the robot's parameters from a log.

    Arguments:
        log: an ``omnijax.logs.Log`` (wheel joint states with angles, speeds and efforts, and a
            tracked pose; either stream may be missing, and the report then says what that
            leaves unidentified).
        spec: a :class:`~omnijax.identify.FitSpec` (``load_spec``).
        progress: optional callable progress(stage, step, total, cost), called from the host
            between the fit's stages.
        streams: names of the registered residual streams to use (default: all).

    Returns:
        a :class:`~omnijax.identify.FitResult`.

    Raises:
        InputError: the log does not fit the spec (wheel count) or has nothing to fit.
    """
    from omnijax.identify.assemble import assemble

    with jax.enable_x64(True):
        t_start = time.perf_counter()
        prepared = build_problem(log, spec, streams=streams)
        timings = {"prepare": time.perf_counter() - t_start}
        t0 = time.perf_counter()
        # On the device once (committed): every stage then gets the same kind of input.
        problem = jax.device_put(prepared.problem, jax.devices()[0])
        outputs = fit_core(problem, progress, also_ahead=functools.partial(_series_ahead, prepared, log, spec))
        outputs = jax.tree.map(np.asarray, outputs)
        timings["solve"] = time.perf_counter() - t0
        return assemble(prepared, outputs, log, spec, timings, t_start)
