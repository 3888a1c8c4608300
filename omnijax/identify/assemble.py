"""From the arrays of :func:`~omnijax.identify.fitting.fit_core` to a :class:`FitResult` (host, numpy).

Shared by ``fit`` and ``fit_many`` (which hands in one log's slice of its batched outputs):
the estimates in physical units with their standard errors, the covariance widened by the
stated uncertainty of fixed parameters, the identifiability verdicts in plain words, the
residual statistics per channel, the validation, and the plot series (``fitting.series_stage``).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import numpy as np

from omnijax.identify import fitting
from omnijax.identify.fitting import SCALE_DIRECTION, channels_of, scale_mask, series_stage
from omnijax.identify.parameters import ACTUATOR, LOG, TABLE
from omnijax.identify.problem import Prepared
from omnijax.errors import FitError
from omnijax.identify import adequacy, uncertainty
from omnijax.identify.derived import DERIVED_LIMIT, derived_warning, increment_agreement, is_derived
from omnijax.identify.freerun import free_run
from omnijax.identify.kinematic import kinematic_window, log_span, wheel_angle_signal
from omnijax.identify.solver import CONVERGED_STATUS, NON_FINITE, STATUS
from omnijax.identify.streams import REGISTRY
from omnijax.identify.twist import derived_twist_warning

__all__ = ["assemble", "free_run_request", "LOW_ROTATION", "BOUND_TOLERANCE"]

LOW_ROTATION = 0.05  # rad/s: below this yaw rate (95th percentile) a log "has no rotation"
# s: below this a fit's standard errors are noted as approximate. Measured on omni3 logs, each its
# own trajectory (benchmarks/bench_identification.py --duration D --logs 60): 95 % coverage
# 73-92 % at 4 s (sd/SE up to 1.39), 87-92 % at 8 s, 83-97 % at 12 s, 91-96 % at 30 s (100 logs).
SHORT_LOG_S = 10.0
BOUND_TOLERANCE = 1e-9  # of an entry's scale: an estimate this close to a bound sits on it


@functools.partial(jax.jit, static_argnums=1)
def _fitted_point_program(base, layout, x):
    """The fitted robot, its extras, θ's physical values and the robot's wheel Jacobian, as one program.

    Run eagerly these are ~20 small device operations, each its own lowering and compilation-cache
    read (0.15–0.25 s of a warm 10-minute fit); one program is one. In the same program, a report
    value and the exported robot's field are the same floating-point operation (agree to the bit).
    """
    from omnijax.identify.parameters import robot_of
    from omnijax.kinematics import wheel_jacobian

    robot, extras = robot_of(base, layout, x)
    return robot, extras, layout.to_physical(x), wheel_jacobian(robot)


def _fitted_point(problem, x) -> tuple:
    """(robot, extras, physical (P,), wheel Jacobian (N, 3)) on the host at internal θ ``x`` (P,)."""
    with jax.enable_x64(True):
        robot, extras, physical, jacobian = jax.device_get(
            _fitted_point_program(problem.robot, problem.config.layout, np.asarray(x, np.float64)))
    return robot, extras, np.asarray(physical, float), np.asarray(jacobian, float)


def _excitation(log, jacobian) -> tuple[float, float]:
    """(95th percentile of |yaw rate|, of |speed|) of the wheel-derived body twist (``jacobian``: the
    robot's (N, 3) wheel Jacobian)."""
    from omnijax.identify.dynamic import wheel_speed_signal

    twist = wheel_speed_signal(log.joints) @ np.linalg.pinv(jacobian).T
    return float(np.percentile(np.abs(twist[:, 2]), 95)), float(np.percentile(np.hypot(twist[:, 0], twist[:, 1]), 95))


def _direction_words(names, present, yaw_rate) -> str:
    """A plain-words reason for a direction of the information that the data do not pin down."""
    bases = [n.split("[")[0] for n in names]
    if "inertia" in bases and yaw_rate < LOW_ROTATION:
        return (f"inertia: the log has almost no rotation (|φ̇| < {LOW_ROTATION} rad/s in 95 % of it, "
                f"{yaw_rate:.3f} rad/s); J cannot be identified and is not reported")
    if "time_offset" in bases:
        return "time_offset: the log's motion is too smooth or too short to tell the clocks apart"
    combo = " and ".join(names[:4])
    if yaw_rate < LOW_ROTATION and "mass" in bases:
        return (f"{combo}: without rotation the wheels' spin inertia and the mass act alike on the "
                "motion; they cannot be told apart (fix one of them, with its uncertainty)")
    return f"{combo}: the log does not excite this combination enough to identify it; not reported"


def _bounds_hit(x, problem, free) -> list[str | None]:
    tol = BOUND_TOLERANCE * np.asarray(problem.scale)
    lower = np.isfinite(problem.lower) & (x <= problem.lower + tol)
    upper = np.isfinite(problem.upper) & (x >= problem.upper - tol)
    return ["lower" if lo and f else "upper" if hi and f else None for lo, hi, f in zip(lower, upper, free)]


def _label(problem, outputs) -> str:
    method = problem.config.covariance
    if method == "gauss_newton":
        return "Gauss–Newton (JᵀJ)⁻¹ with estimated noise"
    if method == "bootstrap":
        return f"moving-block bootstrap of the leave-one-block-out scores, {problem.config.bootstrap_samples} samples"
    parts, pooled = [], []
    for name, (lag, flat) in outputs["lags"].items():
        if REGISTRY[name].meat != "scores":
            continue
        parts.append(f"{int(lag)}{f' (flat to {int(flat)})' if int(flat) else ''} ({name})")
        reach = REGISTRY[name].pooled_lags(problem.config)
        if reach:
            pooled.append(f"{reach} ({name})")
    label = "sandwich (leave-one-block-out scores), Newey–West lag " + ", ".join(parts)
    if pooled:
        label += "; the wider of that and pooled autocovariances to lag " + ", ".join(pooled)
    return label


OVERFLOWING_RESIDUAL = 1e150  # its square is within a few decades of float64's largest, 1.8e308


def _check_finite(prepared: Prepared, outputs: dict, log) -> None:
    """Raise FitError naming the first stage whose cost was not finite, and the streams whose
    residuals are not finite at the end (a non-finite value that passed the reader's checks)."""
    failed = [stage for stage, (_, _, status) in outputs["stages"].items() if int(status) == NON_FINITE]
    if not failed and int(outputs["status"]) != NON_FINITE and np.all(np.isfinite(np.asarray(outputs["x"], float))):
        return
    streams = []
    for name, block in outputs["statistics"].items():
        raw = np.asarray(block["raw"])[np.asarray(block["valid"]) > 0]
        bad = int((~np.isfinite(raw)).sum())
        largest = float(np.max(np.abs(raw[np.isfinite(raw)]), initial=0.0))
        if bad:
            streams.append(f"{bad} {name} residual value(s) not finite")
        elif largest > OVERFLOWING_RESIDUAL:
            streams.append(f"{name} residuals up to {largest:.3g}, whose squares overflow")
    where = f"in its {failed[0]} stage" if failed else "at the end"
    raise FitError(f"{log.source or 'log'}: the fit failed {where}: {STATUS[NON_FINITE]}"
                   + (f" ({'; '.join(streams)})" if streams else "") + "; no estimates are reported")


def assemble(prepared: Prepared, outputs: dict, log, spec, timings: dict, t_start: float | None = None,
             free_runs: list | None = None):
    """The FitResult of one fit (``outputs``: numpy arrays of one problem's ``fit_core``).

    ``free_runs``: the free run's rows for this fit where the caller computed them (``fit_many``
    runs every log's at once from :func:`free_run_request`); None: computed here.

    Raises FitError where a stage's cost was not finite (every estimate would be a start value)
    or where the host's linear algebra breaks down on the outputs.
    """
    _check_finite(prepared, outputs, log)
    try:
        return _assemble(prepared, outputs, log, spec, timings, t_start, free_runs)
    except (np.linalg.LinAlgError, FloatingPointError) as error:
        raise FitError(f"{log.source or 'log'}: the fit failed while computing its report: {error}") from None


def free_run_request(prepared: Prepared, outputs: dict, log, spec) -> tuple | None:
    """The arguments of ``freerun.free_run`` for this fit (the fitted robot and clock offset, the
    measured streams, the pose noise estimates), or None where the spec or the log has no free run."""
    if not spec.method.free_run or log.pose is None:
        return None
    config = prepared.problem.config
    robot, extras, _, _ = _fitted_point(prepared.problem, outputs["x"])
    noise = {channel.name: float(numbers["sigma"]) for name in config.streams
             for channel, numbers in zip(channels_of(REGISTRY[name], config), outputs["statistics"][name]["channels"])}
    return _free_run_args(spec, robot, extras, series_inputs(log, spec, robot.n_wheels, extras), noise)


def _free_run_args(spec, robot, extras: dict, measured: tuple, noise: dict) -> tuple | None:
    """``free_run_request``'s tuple from the fitted robot, its extras, the measured (joints, pose)
    and each channel's noise {name: σ}; None where there is no free run to make."""
    joints, pose = measured
    if not spec.method.free_run or pose is None or "pose_position" not in noise or "pose_heading" not in noise:
        return None
    return (robot, float(extras.get("time_offset", 0.0)), joints, pose,
            (noise["pose_position"], noise["pose_heading"]), spec.noise.torque)


def _assemble(prepared: Prepared, outputs: dict, log, spec, timings: dict, t_start: float | None,
              free_runs: list | None):
    from omnijax.identify.result import FitResult, Identifiability, ParameterEstimate, StreamResidual

    problem = prepared.problem
    config, layout = problem.config, problem.config.layout
    t0 = time.perf_counter()
    names, owners = layout.scalar_names(), layout.owners()
    kinds = layout.transforms()
    x = np.asarray(outputs["x"], float)
    robot, extras, physical, jacobian = _fitted_point(problem, x)
    initial = np.asarray(prepared.initial, float)
    free = np.asarray(problem.free, bool)
    joint_free = np.asarray(outputs["joint_free"], bool)
    yaw_rate, _ = _excitation(log, jacobian)

    # --- identifiability: unexcited directions, and the scale without an absolute reference
    warnings: list[str] = []
    unidentified_info: list[dict] = []
    unidentified = np.asarray(outputs["unidentified"], bool) & joint_free
    solved = free & joint_free & ~unidentified  # what the solve's own covariance covers
    torque_scale = _torque_scale(prepared, layout, free, joint_free, warnings)
    if torque_scale is not None:
        held = layout.mask(prepared.torque_scale)
        free = free | held  # a held gain is the spec's free parameter, reported as not identifiable
        unidentified = unidentified | torque_scale
        joint_free = joint_free | held
    scale_flag = scale_mask(problem) & joint_free
    if scale_flag.any() and np.any(scale_flag & layout.mask(["wheel_radius"])):
        weights = np.array([SCALE_DIRECTION.get(o, 0.0) for o in owners]) * scale_flag
        norm = float(np.linalg.norm(weights)) or 1.0
        unidentified_info.append({"eigenvalue": 0.0, "direction": {
            names[i]: float(weights[i] / norm) for i in np.nonzero(weights)[0]}})
        warnings.append("the log has no tracked pose: wheel radii, mass, inertia and friction can only be found "
                        "up to a common scale (r–M–J ambiguity); add a pose track or fix the wheel radii")
    values, vectors = np.asarray(outputs["eigenvalues"]), np.asarray(outputs["eigenvectors"])
    for j in np.nonzero(np.asarray(outputs["unexcited"], bool))[0]:
        v = vectors[:, j]
        hit = [i for i in range(len(v)) if unidentified[i] and abs(v[i]) > 1e-6 and not scale_flag[i]
               and v[i] ** 2 / max(values[j], 1e-300) > float(problem.threshold)**2]
        if not hit:
            continue
        direction = {names[i]: float(v[i]) for i in range(len(v)) if abs(v[i]) > 1e-3 and joint_free[i]}
        unidentified_info.append({"eigenvalue": float(values[j]), "direction": direction})
        ranked = [k for k, w in sorted(direction.items(), key=lambda kv: -abs(kv[1])) if abs(w) > 0.2]
        ranked += [names[i] for i in hit if names[i] not in ranked]
        text = _direction_words(ranked, config.streams, yaw_rate)
        if text not in warnings:
            warnings.append(text)
    weak = np.asarray(outputs["weak"], bool) & joint_free
    for i in np.nonzero(weak)[0]:
        text = _direction_words([names[i]], config.streams, yaw_rate)
        if text.endswith("not reported") and "excite this combination" in text:
            text = (f"{names[i]}: its standard error exceeds {float(problem.threshold):g} of its scale "
                    "(the log barely excites it); not reported")
        if text not in warnings:
            warnings.append(text)
    pose_record, pose_warning, blind = _pose_source(log, spec, float(extras.get("time_offset", 0.0)), layout)
    if pose_warning:
        warnings.append(pose_warning)
    if not bool(np.all(outputs.get("noise_settled", True))):
        passes = int(np.max(outputs.get("joint_passes", fitting.JOINT_PASSES)))
        warnings.append(f"the streams' noise estimates were still moving after {passes} joint solves (each "
                        f"re-weighted by the last one's residuals, settled when none moves by {fitting.NOISE_TOLERANCE:g}): the "
                        "weights and standard errors rest on an unsettled noise model; a stream whose residuals are "
                        "far from its noise model's form (see the residual table) is the usual cause")
    twist_warning = derived_twist_warning(log) if "twist" in REGISTRY else None
    if twist_warning:
        warnings.append(twist_warning)
    unidentified = unidentified | (blind & free & joint_free)
    identifiable = ~free | (joint_free & ~unidentified)
    final = free & joint_free & ~unidentified
    idx = np.nonzero(final)[0]

    # --- covariance in physical units, widened by the stated uncertainty of fixed parameters
    cov_internal = np.asarray(outputs["covariance"], float)[np.ix_(idx, idx)]
    derivative = np.where(kinds == LOG, physical, 1.0)
    se_before = np.sqrt(np.maximum(np.diag(cov_internal), 0.0)) if len(idx) else np.zeros(0)
    dependencies = []
    sensitivity = np.asarray(outputs["sensitivity"], float)
    for j, owner in enumerate(owners):
        u = spec.parameters[owner].uncertainty if owner in spec.parameters else None
        if u is None or free[j]:
            continue
        u_internal = u / physical[j] if kinds[j] == LOG else u
        column = sensitivity[idx, j] * u_internal
        cov_internal = cov_internal + np.outer(column, column)
        shifts = {names[i]: float(column[k] / se_before[k]) for k, i in enumerate(idx)
                  if se_before[k] > 0 and abs(column[k]) > 0.1 * se_before[k]}
        dependencies.append({"fixed": names[j], "value": float(physical[j]), "uncertainty": float(u), "shifts": shifts})
        if shifts:
            top = ", ".join(f"{k} by {abs(v):.1f} s.e." for k, v in sorted(shifts.items(), key=lambda kv: -abs(kv[1]))[:4])
            warnings.append(f"{names[j]} is fixed at {physical[j]:.4g} ± {u:.2g} {TABLE[owner].unit}: the estimates "
                            f"that depend on it move with it ({top} per its uncertainty); their standard errors include it")
    cov = cov_internal * np.outer(derivative[idx], derivative[idx]) if len(idx) else np.zeros((0, 0))
    se_full = np.full(len(x), np.nan)
    dof_full, quantile_full = np.full(len(x), np.inf), np.full(len(x), np.nan)
    if len(idx):
        se_full[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        # A fixed value's stated uncertainty is a known variance: it adds no estimation noise.
        data_variance, total = se_before**2, np.diag(cov_internal)
        dof = np.asarray(outputs["degrees_of_freedom"], float)[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            dof = np.where(total > data_variance, total**2 / (data_variance**2 / dof), dof)
        dof_full[idx] = np.where(np.isnan(dof), np.inf, dof)
        quantile_full[idx] = uncertainty.t_quantile(0.975, dof_full[idx])
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300)) if len(idx) else np.zeros(0)
    corr = cov / np.outer(sd, sd) if len(idx) else cov
    condition = float(outputs["condition"]) if len(idx) else math.inf
    rank = int(outputs["rank"]) if len(idx) else 0

    # --- the estimates
    bounds = _bounds_hit(x, problem, final)
    params = []
    for i, name in enumerate(names):
        owner = owners[i]
        if free[i] and not joint_free[i]:
            needs = sorted({e.needs for e in REGISTRY.values() if owner in e.depends_on and channels_of(e, config)})
            warnings.append(f"{name}: the log has no {' or '.join(needs) or 'data'} to fit it: not estimated, "
                            "and not reported")
        if bounds[i] is not None:
            side = problem.lower[i] if bounds[i] == "lower" else problem.upper[i]
            bound_value = math.exp(side) if kinds[i] == LOG else side
            warnings.append(f"{name} is at its {bounds[i]} bound ({bound_value:.4g} {TABLE[owner].unit}): the data "
                            f"put it there or beyond; its standard error is that of an estimate free to cross it")
        value = float(initial[i]) if (not free[i] or not joint_free[i]) else float(physical[i])
        reach = float(quantile_full[i] * se_full[i]) if final[i] else None
        params.append(ParameterEstimate(
            name=name, value=value, standard_error=float(se_full[i]) if final[i] else None,
            initial=float(initial[i]), free=bool(free[i]), identifiable=bool(identifiable[i]),
            unit=TABLE[owner].unit, bound=bounds[i], degrees_of_freedom=float(dof_full[i]) if final[i] else None,
            interval_95=(value - reach, value + reach) if final[i] else None))
    warnings.extend(_implausible_scale(params, spec))
    adequacy_records, adequacy_warnings = adequacy.checks(problem, outputs, names, kinds, owners, final, params, robot)
    warnings.extend(adequacy_warnings)

    # --- residual statistics, per channel
    stats, series = [], {}
    for name in config.streams:
        entry = REGISTRY[name]
        block = outputs["statistics"][name]
        raw, valid = np.asarray(block["raw"]), np.asarray(block["valid"]) > 0
        for channel, numbers in zip(channels_of(entry, config), block["channels"]):
            lag1 = tuple(float(v) for v in np.atleast_1d(numbers["lag1"]))
            sigma = float(numbers["sigma"])
            stats.append(StreamResidual(
                name=channel.name, unit=channel.unit, count=int(numbers["count"]), rms=float(numbers["rms"]),
                mean=float(numbers["mean"]), noise_estimate=sigma,
                noise_assumed=None if bool(numbers["estimated"]) else sigma,
                lag1_autocorrelation=float(np.mean(lag1)) if lag1 else 0.0, lag1_per_axis=lag1))
            rows = raw[valid][:, list(channel.components)]
            series[f"residual/{channel.name}"] = rows.reshape(-1) / sigma
            # Per row, on the stream's own clock (s): what --mcap-out writes beside the log.
            series[f"residual_rows/{channel.name}"] = rows
            # (fit_many hands in outputs padded to its batch: the rows past this log's are not valid)
            times = np.asarray(problem.streams[name]["time"], float)
            series[f"residual_time/{channel.name}"] = times[valid[:len(times)]]
    measured = series_inputs(log, spec, robot.n_wheels, extras)
    offset = float(extras.get("time_offset", 0.0))
    series.update(series_stage(robot, offset, *measured))
    adequacy_records = list(adequacy_records) + ([pose_record] if pose_record else [])
    request = _free_run_args(spec, robot, extras, measured, {s.name: s.noise_estimate for s in stats})
    if request is not None:
        records, run_warnings = adequacy.free_run_checks(free_run(*request) if free_runs is None else free_runs)
        adequacy_records += records
        warnings.extend(run_warnings)

    # --- validation
    validation = None
    held = outputs.get("validation")
    if held is not None:
        lo, split, hi = (float(v) for v in np.asarray(held["span"]))
        streams = {}
        for name, channels in held["predictions"].items():
            for channel, numbers in zip(channels_of(REGISTRY[name], config), channels):
                if int(numbers["count"]) > 0:
                    streams[channel.name] = {"rms": float(numbers["rms"]), "noise_floor": float(numbers["floor"]),
                                             "unit": channel.unit}
        validation = {"fit_span_s": [lo, split], "predict_span_s": [split, hi], "streams": streams}

    status = int(outputs["status"])
    titles = ", ".join(REGISTRY[name].title for name in config.streams if channels_of(REGISTRY[name], config))
    present = {name for name in config.streams if channels_of(REGISTRY[name], config)}
    settings = ([f"{spec.method.dynamic} dynamic residuals (window {spec.method.dynamic_window} s)"]
                if "dynamic" in present else [])
    settings += ([f"kinematic odometry segments ({kinematic_window(spec, log) or 'whole'} s)"]
                 if "kinematic" in present else [])
    method = (" + ".join(settings) + "; " if settings else "") + (
        f"streams: {titles}; Levenberg–Marquardt, {'Huber' if spec.method.loss == 'huber' else 'least squares'}")
    notes = list(prepared.notes)
    span = log_span(log)
    if 0 < span < SHORT_LOG_S:
        notes.append(f"the log spans only {math.floor(span * 10) / 10:.1f} s: standard errors from so few independent windows are "
                     f"approximate (on simulated logs under {SHORT_LOG_S:g} s they came out 10-40 % too small; "
                     "a longer log, or several, gives honest ones)")
    message = STATUS[status] + "".join(f"; {note}" for note in notes)
    timings = dict(timings)
    timings["assemble"] = time.perf_counter() - t0
    if t_start is not None:
        timings["total"] = time.perf_counter() - t_start
    feedforward = _feedforward(prepared, outputs, spec, log, robot, extras, solved, derivative, names)
    return FitResult(
        feedforward=feedforward,
        parameters=tuple(params), robot=robot, free_names=tuple(names[i] for i in idx),
        covariance=cov, correlation=corr, covariance_method=_label(problem, outputs), residuals=tuple(stats),
        identifiability=Identifiability(rank=rank, n_free=int((free & joint_free).sum()), condition_number=condition,
                                        unidentified=tuple(unidentified_info), warnings=tuple(warnings),
                                        dependencies=tuple(dependencies)),
        converged=status in CONVERGED_STATUS, iterations=int(sum(int(i) for i in outputs["joint_iterations"])),
        cost=float(outputs["cost"]),
        message=message, method=method, validation=validation, timings=timings, series=series,
        adequacy=tuple(adequacy_records))


def _torque_scale(prepared: Prepared, layout, free, joint_free, warnings: list):
    """(P,) bool of the entries the torque's scale leaves open (``problem.torque_scale_held``), or None."""
    from omnijax.identify.problem import TORQUE_SCALE

    if not prepared.torque_scale:
        return None
    flagged = (layout.mask(TORQUE_SCALE) & free & joint_free) | layout.mask(prepared.torque_scale)
    names = [n for n, flag in zip(layout.scalar_names(), flagged) if flag]
    gains = " and ".join(prepared.torque_scale)
    warnings.append(f"the effort's torque scale is not in the log: with {gains} free and mass and inertia free, "
                    f"the torque per effort and {', '.join(names)} can only be found together (scaling all of them "
                    "alike fits as well); not reported. What the log does fix is reported: the feedforward gains "
                    "kS, kV, kA in the effort's unit (report 'feedforward', --export sysid). For the physical "
                    f"values give one of them: weigh the robot (mass, free = false), or state {gains}")
    return flagged


def _feedforward(prepared: Prepared, outputs: dict, spec, log, robot, extras, solved, derivative, names):
    """The SysId gains with their delta-method errors, where the effort is a voltage or a motor constant was fitted."""
    from omnijax.export.formats import feedforward_gains
    from omnijax.identify.dynamic import fitted_actuator

    freed = [name for name in ACTUATOR if spec.parameters[name].free]
    if spec.torque.source not in ("voltage", "duty") and not freed:
        return None
    n = robot.n_wheels
    actuator = jax.tree.map(np.asarray, fitted_actuator(spec.torque.actuator(n), extras))
    idx = np.nonzero(solved)[0]
    covariance = np.asarray(outputs["covariance"], float)[np.ix_(idx, idx)] * np.outer(derivative[idx], derivative[idx])
    joint_names = list(getattr(log.joints, "names", None) or []) or None
    gains = feedforward_gains(robot, actuator, covariance, [names[i] for i in idx],
                              joint_names if joint_names and len(joint_names) == n else None)
    if prepared.torque_scale:
        gains["notes"] = list(gains["notes"]) + [
            f"computed at {', '.join(prepared.torque_scale)} held at the spec's value: the gains do not depend on it "
            "(the torque's scale cancels), so their standard errors are complete"]
    return gains


def _pose_source(log, spec, offset: float, layout):
    """(adequacy record or None, warning or None, mask of θ the pose cannot tell): a wheel-derived pose
    (``omnijax.identify.derived``) tells neither the radii nor the clock offset."""
    none = np.zeros(len(layout.scalar_names()), bool)
    if log.pose is None or log.joints is None:
        return None, None, none
    angles, _ = wheel_angle_signal(log.joints)  # the speeds integrated where no angles were logged
    agreement = increment_agreement(log.pose.time, log.pose.pose, log.joints.time, angles, offset)
    detected = is_derived(agreement)
    record = None
    if agreement is not None:
        ratios = [agreement[k] for k in ("position", "heading") if agreement[k] is not None]
        record = {"check": "pose_source", "subject": "pose", "value": float(min(ratios)), "limit": DERIVED_LIMIT,
                  "passed": not detected}
    declared = spec.pose_source == "wheels"
    if declared or (detected and spec.pose_source == "auto"):
        radii_free = bool(spec.parameters["wheel_radius"].free)
        return record, derived_warning(agreement, declared, radii_free), layout.mask(["wheel_radius", "time_offset"])
    if detected:  # the spec says "tracker": kept as a reference, but said
        return record, ("the spec says the pose is an independent tracker ([log] pose_source = \"tracker\"), but "
                        + derived_warning(agreement, False, True).split(", so it", 1)[0]
                        + "; the radii fitted against it are the radii its odometry used"), none
    return record, None, none


# Before any fit a robot's mass is known to a factor 2 (anyone who lifted it), its yaw inertia
# to a factor 4 (the default guess ½ M R² is rough): an estimate further off its guess says the
# torques are in another unit than assumed (a current through a 19:1 gearbox read as N·m: 2.5×).
# A freed motor constant starts from a datasheet, right to tens of percent; one fitted 3× or more
# away says the effort's unit is another (a current in mA: 1000×, a duty in percent: 100×).
PLAUSIBLE_FACTOR = {"mass": 2.0, "inertia": 4.0, "torque_constant": 3.0, "back_emf": 3.0, "resistance": 3.0}
_EFFORT_UNITS = {"current": "A", "voltage": "V", "duty": "duty (−1 to 1)"}


def _implausible_scale(params, spec) -> list[str]:
    """Warnings for a mass, inertia or motor-constant estimate further than PLAUSIBLE_FACTOR from the
    spec's guess: the usual cause is an effort in another unit (a motor current read as N·m: a
    forgotten [torque]; a current logged in mA)."""
    out = []
    for p in params:
        base = p.name.split("[")[0]  # a per-wheel entry's parameter
        factor = PLAUSIBLE_FACTOR.get(base)
        if factor is None or not p.free or not p.identifiable or not p.initial > 0:
            continue
        ratio = p.value / p.initial
        if 1.0 / factor <= ratio <= factor:
            continue
        source = spec.torque.source
        if base in ACTUATOR:
            why = f", in {_EFFORT_UNITS.get(source, 'its unit')}? A current in mA or a duty in percent scales it"
        elif source == "effort":
            why = ": a motor current or voltage read as N·m scales M and J by 1/(η G k_t)"
        else:
            why = ", and its motor constants"
        out.append(f"{p.name} = {p.value:.4g} {p.unit} is {ratio:.3g}× the spec's guess {p.initial:.4g}: check "
                   f"what the effort is ([torque] source = {source!r}{why}) before using these numbers")
    return out


def series_inputs(log, spec, n_wheels: int, extras: dict | None = None) -> tuple[dict, dict | None]:
    """The measured streams the plot series compare with the model: (joints, pose) for ``series_stage``
    (the torques through the fitted motor constants where ``extras`` holds any)."""
    from omnijax.identify.dynamic import wheel_speed_signal, wheel_torque_signal

    joints = log.joints
    pose = None if log.pose is None else {"time": log.pose.time, "pose": log.pose.pose}
    return ({"time": joints.time, "speed": wheel_speed_signal(joints),
             "torque": wheel_torque_signal(spec, joints, n_wheels, extras)}, pose)
