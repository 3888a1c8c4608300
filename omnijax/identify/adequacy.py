"""Model-adequacy checks, run on every fit: does the model explain the log, or only fit it?

A least-squares fit always returns numbers; these checks say when they describe a model that
does not match the robot. Each check gives a record (``FitResult.adequacy``: ``check``,
``subject``, ``value``, ``limit``, ``passed``) and, when it fails, a plain-words warning with
the number that triggered it:

- **whiteness**, per stream channel and per axis: the autocorrelation of the residuals at the
  first lag where the model predicts none (``Stream.independent_lag``: 1 for per-sample
  residuals, 4 for impulse windows that overlap their neighbours by up to three quarters —
  comparing lag 1 there with 0 would flag the exact model, whose windows share samples).
  Unexplained structure (a missing term, a filtered pose, slip) is correlated over much
  longer times than a window, so it shows there.
- **stated noise**: where the spec gave a channel's noise, the residual rms against it (the
  whitened cost per degree of freedom, per channel). Estimated noise matches by construction.
- **split halves** (or **blocks**): the joint fit of each half of the log on its own (of each
  of ``[method] consistency_blocks`` equal stretches); a parameter whose two estimates differ
  by more than :data:`SPLIT_Z` combined standard errors (whose k estimates have a Cochran's Q
  beyond the χ²(k − 1) quantile of the same tail) is not constant over the log, or the model
  misses something that differs along it.
- **fixed values**: the score test of every parameter the spec holds fixed — the gradient
  the data put on it at the optimum (projected off what the free parameters absorb) against
  its standard deviation. A fixed value the model needs changed (wheel spin inertia left at 0
  on a robot whose wheels have it, a friction width that is too wide) pulls at :data:`PULL_Z`
  or more, even where the cost and the validation barely notice.
- **priors**: a parameter whose prior carries more than :data:`PRIOR_SHARE` of its
  information (the diagonal of the information matrix) is mostly the prior's number, not the
  log's.
- **free run** (``omnijax.identify.freerun``): the fitted model rolled out open-loop from
  measured states under the logged torques, 0.5–5 s ahead; a pose or wheel-speed prediction
  that misses by more than twice what the noise alone would give (rms) is a model that fits
  the log's short stretches without predicting its motion.
- **plausibility**: estimates far outside what a robot can be — the yaw inertia against
  M R² (R the farthest wheel), the rolling-friction lever against the wheel radius, the
  wheel spin inertia against M r².
"""

from __future__ import annotations

import math

import numpy as np

from omnijax.identify.fitting import channels_of
from omnijax.identify.parameters import LOG, NONNEGATIVE, TABLE
from omnijax.identify.streams import REGISTRY

__all__ = ["WHITENESS_LIMIT", "NOISE_RATIO_LIMIT", "SPLIT_Z", "PULL_Z", "MIN_PAIRS", "checks", "free_run_checks"]

# |autocorrelation| at the independent lag beyond WHITENESS_Z of its sampling error (Bartlett's
# (1 + 2 Σ_{k<L} ρ_k²)/n, which counts the overlap of neighbouring rows), and beyond
# WHITENESS_LIMIT at least, is structure the model does not explain. The exact model leaves
# |ρ| ≤ 0.08 there on the shipped samples; a geometry 5 mm off leaves 0.94 on the pose.
WHITENESS_LIMIT = 0.1
WHITENESS_Z = 4.0
NOISE_RATIO_LIMIT = 1.5  # residual rms over the stated noise beyond 1.5 (or below 1/1.5): the noise was misstated
# Two halves' estimates further apart than this many combined standard errors: a 1-in-15 000 event
# per parameter for a calibrated fit, so a dozen parameters give a false alarm in < 0.1 % of logs.
SPLIT_Z = 4.0
# A fixed value whose score is this many standard deviations from 0: the data want it moved (a
# 1-in-15 000 event per fixed parameter when the value is right).
PULL_Z = 4.0
MIN_PAIRS = 50  # fewer residual pairs than this: no whiteness verdict
PRIOR_SHARE = 0.5  # a prior with more of an entry's information than the log has dominates it
# Plausible ranges, as multiples of the scale each is compared with.
INERTIA_RANGE = (0.05, 2.0)  # J / (M R²): mass concentrated at the centre ... beyond the wheels
FRICTION_LEVER_MAX = 0.5  # η / r: a rolling-resistance lever is a small fraction of the radius
WHEEL_INERTIA_MAX = 1.0  # J_w / (M r²): the whole robot's mass on the rim of one wheel


def _autocorrelation(values: np.ndarray, valid: np.ndarray, lag: int) -> tuple[float, int]:
    """(ρ at ``lag``, number of pairs) of one residual column over rows where both are valid."""
    if len(values) <= lag:
        return 0.0, 0
    on = valid.astype(bool)
    x = np.where(on, values - values[on].mean() if on.any() else 0.0, 0.0)
    pairs = on[lag:] & on[:-lag]
    variance = np.sum(x[on] ** 2)
    if not pairs.any() or variance <= 0:
        return 0.0, int(pairs.sum())
    rho = float(np.sum(x[lag:][pairs] * x[:-lag][pairs]) / variance * on.sum() / pairs.sum())
    return rho, int(pairs.sum())


def _whiteness(problem, outputs) -> tuple[list, list]:
    records, warnings = [], []
    config = problem.config
    for name in config.streams:
        entry = REGISTRY[name]
        block = outputs["statistics"][name]
        raw, valid = np.asarray(block["raw"]), np.asarray(block["valid"]) > 0
        lag = int(entry.independent_lag(config))
        for channel, numbers in zip(channels_of(entry, config), block["channels"]):
            axes = "xyz" if len(channel.components) > 1 else ""
            for k, component in enumerate(channel.components):
                rho, pairs = _autocorrelation(raw[:, component], valid, lag)
                if pairs < MIN_PAIRS:
                    continue
                near = sum(_autocorrelation(raw[:, component], valid, j)[0] ** 2 for j in range(1, lag))
                limit = max(WHITENESS_LIMIT, WHITENESS_Z * math.sqrt((1.0 + 2.0 * near) / pairs))
                subject = channel.name + (f" ({axes[k]})" if axes else "")
                passed = abs(rho) <= limit
                records.append({"check": "whiteness", "subject": subject, "value": rho, "limit": limit,
                                "lag": lag, "passed": passed})
                if not passed:
                    warnings.append(
                        f"{subject} residuals are correlated {lag} sample(s) apart (autocorrelation {rho:+.2f}, where "
                        f"the model predicts 0 and the limit is ±{limit:.2f}): structure the model does not "
                        "explain (a missing term, wrong geometry, slip, or a filtered signal); the estimates and their "
                        "errors rest on the model being right")
    return records, warnings


def _stated_noise(problem, outputs) -> tuple[list, list]:
    records, warnings = [], []
    for name in problem.config.streams:
        entry = REGISTRY[name]
        block = outputs["statistics"][name]
        for channel, numbers in zip(channels_of(entry, problem.config), block["channels"]):
            if bool(numbers["estimated"]) or int(numbers["count"]) < MIN_PAIRS:
                continue
            sigma, rms = float(numbers["sigma"]), float(numbers["rms"])
            if not sigma > 0:
                continue
            ratio = rms / sigma
            passed = 1.0 / NOISE_RATIO_LIMIT <= ratio <= NOISE_RATIO_LIMIT
            records.append({"check": "stated_noise", "subject": channel.name, "value": ratio,
                            "limit": NOISE_RATIO_LIMIT, "passed": passed})
            if not passed:
                warnings.append(
                    f"{channel.name} residuals have rms {rms:.3g} {channel.unit}, {ratio:.2f}× the noise the spec "
                    f"states ({sigma:.3g}): the stated noise is wrong or the model misses something; the standard "
                    "errors assume the stated noise")
    return records, warnings


def chi2_sf(x: float, dof: int) -> float:
    """P(χ² > x) for an integer ``dof`` ≥ 1 (the recurrence over dof − 2 from 1 or 2)."""
    if x <= 0:
        return 1.0
    half = 0.5 * x
    if dof % 2:
        value, k = math.erfc(math.sqrt(half)), 1
    else:
        value, k = math.exp(-half), 2
    while k < dof:  # Q(k + 2) = Q(k) + (x/2)^(k/2) e^(−x/2) / Γ(k/2 + 1)
        value += math.exp(0.5 * k * math.log(half) - half - math.lgamma(0.5 * k + 1.0))
        k += 2
    return value


def chi2_limit(dof: int, tail: float) -> float:
    """The x with P(χ² > x) = ``tail`` for ``dof`` degrees of freedom (bisection)."""
    low, high = 0.0, 1.0
    while chi2_sf(high, dof) > tail:
        high *= 2.0
    for _ in range(200):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if chi2_sf(middle, dof) > tail else (low, middle)
    return 0.5 * (low + high)


def _split_blocks(problem, outputs, names, kinds, identified_full) -> tuple[list, list]:
    """Blocks of the log fitted on their own: for two (the halves), each parameter's distance
    in combined standard errors against :data:`SPLIT_Z`; for k > 2, Cochran's
    Q = Σ_b (x_b − x̄)² / v_b (x̄ the inverse-variance mean) against the χ²(k − 1) quantile of the
    same tail as SPLIT_Z (for k = 2, Q is the distance squared)."""
    held = outputs.get("consistency")
    if not held:
        return [], []
    records, warnings = [], []
    blocks = held["blocks"]
    k = len(blocks)
    xs = np.stack([np.asarray(b["x"], float) for b in blocks])
    vs = np.stack([np.diag(np.asarray(b["covariance"], float)) for b in blocks])
    ok = identified_full.copy()
    for b in blocks:
        ok &= np.asarray(b["identified"], bool)
    tail = math.erfc(SPLIT_Z / math.sqrt(2.0))
    limit_q = chi2_limit(k - 1, tail)
    for i in np.flatnonzero(ok):
        v = vs[:, i]
        if not np.all(v > 0):
            continue
        mean = np.sum(xs[:, i] / v) / np.sum(1.0 / v)
        q = float(np.sum((xs[:, i] - mean) ** 2 / v))  # internal units: of the logarithm for a log-parametrised value
        values = [math.exp(x) if kinds[i] == LOG else x for x in xs[:, i]]
        if k == 2:
            z = math.sqrt(q)
            passed = z <= SPLIT_Z
            records.append({"check": "split_halves", "subject": names[i], "value": z, "limit": SPLIT_Z,
                            "passed": passed})
            if not passed:
                first, _, last = (float(v) for v in np.asarray(held["span"]))
                split = 0.5 * (first + last)
                warnings.append(
                    f"{names[i]} is {values[0]:.6g} on the log's first half and {values[1]:.6g} on the second (split at "
                    f"{split:.1f} s; {z:.1f} combined standard errors apart, the limit is {SPLIT_Z:g}): it is not constant "
                    "over the log, or the model misses something that differs between the halves")
            continue
        passed = q <= limit_q
        records.append({"check": "split_blocks", "subject": names[i], "value": q, "limit": limit_q, "passed": passed,
                        "blocks": k})
        if not passed:
            warnings.append(
                f"{names[i]} differs between the log's {k} blocks ({', '.join(f'{v:.6g}' for v in values)}; "
                f"Cochran's Q = {q:.1f} on {k - 1} degrees of freedom, the limit is {limit_q:.1f}): it is not constant "
                "over the log, or the model misses something that differs along it")
    return records, warnings


def _fixed_pull(problem, outputs, names, kinds, owners, x, params) -> tuple[list, list]:
    """The score test of each entry the spec fixes (``uncertainty.score_test``)."""
    pull = outputs.get("fixed_pull")
    if pull is None:
        return [], []
    records, warnings = [], []
    score = np.asarray(pull["score"], float)
    gn, sandwich = np.asarray(pull["variance_gn"], float), np.asarray(pull["variance_scores"], float)
    # held, not fixed: a motor gain the torque's scale leaves open is the spec's free parameter
    free = np.asarray(problem.free, bool) | np.array([p.free for p in params], bool)
    h = np.diag(np.asarray(outputs["information"], float))
    for i in np.flatnonzero(~free):
        # An entry no stream depends on (h_ii = 0), or one the free entries absorb whole (gn ~ 0 of h_ii).
        if not h[i] > 0 or not gn[i] > 1e-9 * h[i]:
            continue
        sd = math.sqrt(max(gn[i], sandwich[i]))  # the wider of the two: the meat at lag 0 may be short
        z = -score[i] / sd  # positive: the data pull the value up
        step = -score[i] / gn[i]  # one Gauss–Newton step, internal units
        at_zero_bound = kinds[i] == NONNEGATIVE and x[i] <= 0.0
        passed = abs(z) <= PULL_Z or (at_zero_bound and z < 0)  # it cannot go below 0
        records.append({"check": "fixed_pull", "subject": names[i], "value": float(z), "limit": PULL_Z,
                        "passed": bool(passed)})
        if not passed:
            value = math.exp(x[i]) if kinds[i] == LOG else x[i]
            moved = value * math.expm1(step) if kinds[i] == LOG else step
            unit = TABLE[owners[i]].unit
            warnings.append(
                f"{names[i]} is fixed at {value:.4g} {unit}, but the data pull it {'up' if z > 0 else 'down'} "
                f"(score test {abs(z):.1f} standard deviations, the limit is {PULL_Z:g}; one Gauss–Newton step "
                f"moves it by {moved:+.3g} {unit}): the model with this value does not fit the log, and the "
                "estimates that depend on it are biased; free it, or check the value")
    return records, warnings


def _priors(outputs, names, identified) -> tuple[list, list]:
    prior = outputs.get("prior_information")
    if prior is None:
        return [], []
    prior = np.asarray(prior, float)
    total = np.diag(np.asarray(outputs["information"], float))
    records, warnings = [], []
    for i in np.flatnonzero(identified & (prior > 0)):
        share = float(prior[i] / total[i]) if total[i] > 0 else 1.0
        passed = share <= PRIOR_SHARE
        records.append({"check": "prior_share", "subject": names[i], "value": share, "limit": PRIOR_SHARE,
                        "passed": passed})
        if not passed:
            warnings.append(f"{names[i]}: its prior carries {share:.0%} of its information, the log only "
                            f"{1 - share:.0%}: the estimate is mostly the prior's, not a measurement")
    return records, warnings


def _plausibility(params, robot) -> tuple[list, list]:
    value = {p.name: p.value for p in params}
    reported = {p.name for p in params if p.free and p.identifiable}
    records, warnings = [], []
    mass = value.get("mass")
    positions = np.asarray(robot.wheel_position, float)
    reach = float(np.max(np.linalg.norm(positions, axis=-1)))
    radii = np.atleast_1d(np.asarray(robot.wheel_radius, float))

    def add(subject, ratio, low, high, text):
        passed = low <= ratio <= high
        records.append({"check": "plausibility", "subject": subject, "value": ratio, "limit": [low, high],
                        "passed": passed})
        if not passed:
            warnings.append(text)

    if "inertia" in reported and mass and reach > 0:
        ratio = value["inertia"] / (mass * reach**2)
        add("inertia", ratio, *INERTIA_RANGE,
            f"inertia = {value['inertia']:.4g} kg·m² is {ratio:.3g}× M R² (M = {mass:.4g} kg, R = {reach:.4g} m, the "
            f"farthest wheel): a robot's yaw inertia is {INERTIA_RANGE[0]:g}-{INERTIA_RANGE[1]:g}× that; check the "
            "torque units, the geometry and the model")
    for name in sorted(reported):
        # "rolling_friction[2]" is wheel 2's, a shared "rolling_friction" every wheel's (their mean radius)
        r = float(radii[int(name[name.index("[") + 1:-1])]) if "[" in name else float(radii.mean())
        if name.startswith("rolling_friction"):
            ratio = value[name] / r
            add(name, ratio, 0.0, FRICTION_LEVER_MAX,
                f"{name} = {value[name]:.4g} m is {ratio:.3g}× the wheel radius: a rolling-resistance lever is a small "
                "fraction of it; the friction is standing in for something the model lacks")
        if name.startswith("wheel_inertia") and mass:
            ratio = value[name] / (mass * r**2)
            add(name, ratio, 0.0, WHEEL_INERTIA_MAX,
                f"{name} = {value[name]:.4g} kg·m² is {ratio:.3g}× M r², more than the robot's whole mass on one "
                "wheel's rim: check the torque units and the model")
    return records, warnings


def free_run_checks(runs) -> tuple[list, list]:
    """Records and warnings of the free-run predictions (``freerun.free_run``'s rows): one record
    per horizon and channel, and one warning naming, per channel, the horizon whose error is the
    largest multiple of what the noise alone gives, where that is over ``FREE_RUN_LIMIT``."""
    from omnijax.identify.freerun import FREE_RUN_LIMIT

    records, worst = [], {}
    for run in runs:
        # one start alone does not fail it (freerun's module docstring)
        passed = run["ratio"] <= FREE_RUN_LIMIT or run["ratio_without_worst"] <= FREE_RUN_LIMIT
        records.append({"check": "free_run", "subject": f"{run['channel']} {run['horizon_s']:g} s ahead",
                        "value": run["ratio"], "limit": FREE_RUN_LIMIT, "passed": passed, "rms": run["rms"],
                        "floor": run["floor"], "unit": run["unit"], "starts": run["starts"],
                        "without_worst": run["ratio_without_worst"]})
        if not passed and run["ratio"] > worst.get(run["channel"], {"ratio": -1.0})["ratio"]:
            worst[run["channel"]] = run
    if not worst:
        return records, []
    if any(math.isinf(run["ratio"]) for run in worst.values()):
        return records, ["the fitted model, run open-loop from measured states under the logged torques, diverges "
                         "(its rollout overflows): the estimates do not describe a robot that moves as this one does"]
    misses = "; ".join(
        f"{run['channel'].replace('_', ' ')} {run['horizon_s']:g} s ahead by {run['rms']:.3g} {run['unit']} rms, "
        f"{run['ratio']:.2f}× what the noise alone would give ({run['floor']:.3g})" for run in worst.values())
    starts = next(iter(worst.values()))["starts"]
    return records, [
        f"the fitted model, run open-loop from measured states under the logged torques ({starts} starts), misses "
        f"the log: {misses} (the limit is {FREE_RUN_LIMIT:g}×): it does not predict the robot's motion (a missing "
        "term, wrong geometry, slip, or torques that are not the wheels')"]


def checks(problem, outputs, names, kinds, owners, identified, params, robot) -> tuple[tuple[dict, ...], list[str]]:
    """Every adequacy check of one fit: (records, warnings for those that failed).

    Arguments:
        problem: the fit's ``FitProblem``; outputs: its ``fit_core`` outputs (numpy);
        names (P,), kinds (P,), owners (P,): the scalar names, transforms and parameter
        names of θ; identified (P,) bool:
        the entries reported with an error; params: the ``ParameterEstimate`` s; robot: the
        fitted robot (numpy leaves).
    """
    records, warnings = [], []
    for part in (_whiteness(problem, outputs), _stated_noise(problem, outputs),
                 _split_blocks(problem, outputs, names, kinds, identified),
                 _fixed_pull(problem, outputs, names, kinds, owners, np.asarray(outputs["x"], float), params),
                 _priors(outputs, names, identified), _plausibility(params, robot)):
        records += part[0]
        warnings += part[1]
    return tuple(records), warnings
