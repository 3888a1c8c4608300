"""The kinematic stream: wheel odometry against the tracked pose (pins r_i and the clock offset).

The pose samples are cut into *segments*: stretches over which both streams are continuous
(a gap in the joint states or in the pose ends one: over 3 median sample intervals), further
cut into ``kinematic_window`` seconds (default "auto": 60 on logs up to 10 minutes, shorter on
longer ones, 20 from 30 minutes on — see :func:`kinematic_window`; 0: no cut). The wheel angles are resampled onto the
pose clock with the clock offset δ (joint clock minus pose clock, as ``omnijax.signals.resample``
defines it; cubic, differentiable in δ), their increments mapped to body-frame increments by
the least-squares twist estimator K⁺(r) (``omnijax.kinematics.twist_estimator``), corrected
for the twist's change along each step (the second Magnus term,
``omnijax.kinematics.second_order_increments``: with constant-twist steps a 100 Hz log's path
came out ~1e-5 short in translation, which a fit with the radii and the layout's length both
free took up as a common scale of them, 1 standard error on 10-minute logs) and integrated along
exact arcs (``omnijax.kinematics.integrate_twist``) into a path P_j.

Each segment's start pose is a nuisance, eliminated in closed form (variable projection):
its heading φ₀ is the mean of φ_j − P_φ,j over the segment, its position the mean of
q_j − R(φ₀) P_j. The residuals are q_j − (c + R(φ₀) P_j) and φ_j − (φ₀ + P_φ,j). A gap costs
only its own data: the path jumps across it, and the next segment's own start absorbs the jump.
That matters most for a gap in the *pose*: the path's step across it integrates the wheel
increment of the whole gap as one constant-twist arc, which is wrong for any gap in which the
robot turns (a 10 s pose gap fitted as one block gave radii of 0.017 m against 0.05 m; a
0.45 s dropout moved them by 8 standard errors).

The wheel angles are the regressor and the noisy pose the response, so pose noise does not
bias r_i (no errors in variables, unlike differentiating the pose); long segments use many
samples per nuisance, which is what makes the radii precise.

Noise: white per axis, σ_xy on x and y, σ_φ on φ, estimated from the residuals with the
segments' nuisances counted (n − 1 degrees of freedom per segment and coordinate).
"""

from __future__ import annotations


import jax.numpy as jnp
import numpy as np

from omnijax.frames import rotate_components
from omnijax.identify.parameters import GEOMETRY
from omnijax.identify.streams import Channel, PrepareContext, Stream, bucket, pad_rows, register, segment_mean
from omnijax.kinematics import integrate_twist, second_order_increments, twist_estimator
from omnijax.signals import interval_lookup, resample

__all__ = ["KINEMATIC", "wheel_angle_signal", "wheel_angles_at", "wheel_gaps", "stream_gaps", "kinematic_window", "log_span",
           "interior_steps"]

COVERAGE_MARGIN_S = 0.02  # s kept clear of the wheel stream's ends and gaps: room for the offset to move
MIN_SEGMENT_SAMPLES = 3  # a segment with fewer valid samples carries no information beyond its start pose
DEFAULT_POSE_NOISE = 1e-3  # m and rad: the first weighting, before the noise is estimated


GAP_INTERVALS = 3.0  # a step over this many median sample intervals is a gap (one or two lost samples are not)

# The "auto" window. Long windows use many samples per start pose (precise radii) but leave the
# radii's errors too small on long logs. Measured on omni3 logs, each its own trajectory: on 32
# of 10 min, 60 s windows cover the truth in 91-94 % per radius (rms error/SE 1.12-1.30) and 20 s
# ones no better (91 %, 1.10-1.13) at errors 50 % larger; on 48 of 30 min, 60 s windows cover it
# in 83-94 % and 20 s ones in 94-96 % (1.06-1.09), at errors about 25 % larger. Between the two
# the window shrinks as 1/T, 60 s at 10 min to 20 s at 30 min.
DEFAULT_WINDOW_S = 60.0
LONG_WINDOW_S = 20.0
_SHRINK_FROM_S = 600.0  # up to here: DEFAULT_WINDOW_S
LONG_LOG_S = _SHRINK_FROM_S * DEFAULT_WINDOW_S / LONG_WINDOW_S  # 30 min: from here on LONG_WINDOW_S


def log_span(log) -> float:
    """s, the time the log's pose (else its joint states) spans; 0 for fewer than two samples."""
    for stream in (log.pose, log.joints):
        time = getattr(stream, "time", None)
        if time is not None and len(time) > 1:
            return float(time[-1] - time[0])
    return 0.0


def kinematic_window(spec, log) -> float:
    """s, the odometry window a fit of ``log`` uses: the spec's ``[method] kinematic_window``, or
    for "auto" (the default) 60 s on logs whose pose spans up to 10 minutes, 60 s × 10 min / T
    on a log of T beyond, 20 s from 30 minutes on."""
    given = spec.method.kinematic_window
    if given is not None:
        return float(given)
    span = log_span(log)
    if span <= _SHRINK_FROM_S:
        return DEFAULT_WINDOW_S
    return max(LONG_WINDOW_S, DEFAULT_WINDOW_S * _SHRINK_FROM_S / span)


def stream_gaps(time: np.ndarray) -> np.ndarray:
    """Indices g where a stream sampled at ``time`` (K,) s has a gap between samples g and g + 1."""
    if len(time) < 2:
        return np.zeros(0, int)
    dt = float(np.median(np.diff(time)))
    return np.nonzero(np.diff(time) > GAP_INTERVALS * dt)[0]


def wheel_gaps(wheel_time: np.ndarray) -> np.ndarray:
    """Indices g where the joint stream has a gap between samples g and g + 1 (over 3 median intervals)."""
    return stream_gaps(wheel_time)


def wheel_angles_at(at, joint_time, angles) -> np.ndarray:
    """(K, N) wheel angles (T, N) at the times ``at`` (K,), linear between the joint samples (host)."""
    return np.stack([np.interp(at, joint_time, angles[:, i]) for i in range(angles.shape[1])], axis=1)


def wheel_angle_signal(joints) -> tuple[np.ndarray, bool]:
    """(T, N) rad: the logged wheel angles, or the speeds integrated (trapezoid) where angles are missing.

    Returns the angles and whether they were integrated.
    """
    angle = np.asarray(joints.position, float)
    if np.all(np.isfinite(angle)):
        return angle, False
    speed = np.asarray(joints.velocity, float)
    t = np.asarray(joints.time, float)
    steps = 0.5 * (speed[1:] + speed[:-1]) * np.diff(t)[:, None]
    return np.concatenate([np.zeros((1, angle.shape[1])), np.cumsum(steps, axis=0)]), True


def _segments(pose_time, wheel_time, offset_guess, window, pose_gaps):
    """(valid (K,) bool, segment key (K,) int): coverage by the wheel stream and the segment of each
    sample; ``pose_gaps``: :func:`stream_gaps` of the pose."""
    wheel_t = pose_time + offset_guess
    valid = (wheel_t >= wheel_time[0] + COVERAGE_MARGIN_S) & (wheel_t <= wheel_time[-1] - COVERAGE_MARGIN_S)
    gaps = wheel_gaps(wheel_time)
    for g in gaps:
        # Interpolating wheel angles across a gap would invent motion.
        valid &= ~((wheel_t >= wheel_time[g] - COVERAGE_MARGIN_S) & (wheel_t <= wheel_time[g + 1] + COVERAGE_MARGIN_S))
    after_gap = np.searchsorted(wheel_time[gaps], wheel_t) if len(gaps) else np.zeros(len(pose_time), int)
    # A pose gap starts a segment at the first sample after it (both counts never decrease in
    # time, so their sum steps at every gap of either stream).
    after_pose_gap = np.zeros(len(pose_time), np.int64)
    after_pose_gap[pose_gaps + 1] = 1
    key = after_gap.astype(np.int64) + np.cumsum(after_pose_gap)
    if window > 0:
        key = key * (int((pose_time[-1] - pose_time[0]) / window) + 2) + np.floor((pose_time - pose_time[0]) / window).astype(np.int64)
    return valid, key


def interior_steps(segment: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(K − 1,) 1.0 where step k (samples k to k + 1) has both neighbouring steps on its own stretch:
    samples k − 1 … k + 2 in one segment (``segment`` (K,) non-decreasing ids) and, where ``valid``
    (K,) bool is given, all valid; 0.0 elsewhere. Where the odometry's steps take the twist's
    change along them into account (``kinematics.second_order_increments``)."""
    segment = np.asarray(segment)
    interior = np.zeros(max(len(segment) - 1, 0))
    if len(segment) > 3:
        step = np.arange(1, len(segment) - 2)
        inside = segment[step - 1] == segment[step + 2]
        if valid is not None:
            valid = np.asarray(valid, bool)
            inside &= valid[step - 1] & valid[step] & valid[step + 1] & valid[step + 2]
        interior[step] = inside
    return interior


def _consecutive_ids(key: np.ndarray) -> np.ndarray:
    """Keys that are non-decreasing in time mapped to 0, 1, 2, ... in order."""
    return np.concatenate([[0], np.cumsum(np.diff(key) != 0)]).astype(np.int32) if len(key) else key.astype(np.int32)


def _prepare(context: PrepareContext):
    log, spec = context.log, context.spec
    if log.pose is None or len(log.pose.time) < MIN_SEGMENT_SAMPLES or log.joints is None:
        return None
    pose_time = np.asarray(log.pose.time, float)
    pose = np.asarray(log.pose.pose, float)
    joints = log.joints
    wheel_time = np.asarray(joints.time, float)
    angle, integrated = wheel_angle_signal(joints)
    if integrated:
        context.notes.append("wheel angles missing: integrated the wheel speeds instead")
    pose_gaps = stream_gaps(pose_time)
    valid, key = _segments(pose_time, wheel_time, context.offset_guess, kinematic_window(spec, log), pose_gaps)
    if len(pose_gaps):
        steps = np.diff(pose_time)[pose_gaps]
        worst = int(pose_gaps[np.argmax(steps)])
        context.notes.append(
            f"the pose has {len(pose_gaps)} gap(s) over {GAP_INTERVALS:g} sample intervals (longest "
            f"{steps.max():.3f} s after t = {pose_time[worst] - pose_time[0]:.3f} s from its start): the "
            f"odometry is fitted within the {len(pose_gaps) + 1} stretches between them, each with its own start pose")
    segment = _consecutive_ids(key)
    n_segments = int(segment[-1]) + 1
    counts = np.bincount(segment, weights=valid, minlength=n_segments)
    valid &= counts[segment] >= MIN_SEGMENT_SAMPLES
    if valid.sum() < MIN_SEGMENT_SAMPLES:
        return None
    # Covariance chunks: covariance_block seconds of samples, never across a segment's start.
    start = np.array([pose_time[segment == s][0] for s in range(n_segments)])
    within = np.floor((pose_time - start[segment]) / spec.method.covariance_block).astype(np.int64)
    chunk = _consecutive_ids(segment.astype(np.int64) * (int(within.max()) + 1) + within)
    n_chunks = int(chunk[-1]) + 1
    # Each window is its own cluster for the covariance: the path drifts inside it (encoder
    # noise in the heading that rotates every later step), which correlates its chunks.
    cluster = np.zeros(n_chunks, np.int32)
    cluster[chunk] = segment

    k = bucket(len(pose_time))
    t = bucket(len(wheel_time))
    interior = interior_steps(segment, valid)
    valid = valid.astype(float)
    data = {
        "time": pad_rows(pose_time, k, "linear"),
        "pose": pad_rows(pose, k),
        "valid": pad_rows(valid, k, "zeros"),
        "weight": pad_rows(valid, k, "zeros"),
        "segment": pad_rows(segment, k),  # padded rows join the last segment with weight 0
        "segments": np.zeros(bucket(n_segments)),
        "chunk": pad_rows(chunk, k),
        "chunks": np.zeros(bucket(n_chunks)),
        "cluster": pad_rows(cluster, bucket(n_chunks)),  # padded chunks hold no rows: any cluster
        "interior": pad_rows(interior, k - 1, "zeros"),
        "wheel_time": pad_rows(wheel_time, t, "linear"),
        "wheel_angle": pad_rows(angle, t, "linear"),
    }
    # Computed once: the cubic's slopes at the wheel samples, and the table that finds each pose
    # sample's wheel interval without a binary search (signals.interval_lookup).
    data["wheel_slope"] = np.gradient(data["wheel_angle"], data["wheel_time"], axis=0)
    lookup = interval_lookup(data["wheel_time"])
    data["lookup"] = {"index": pad_rows(lookup["index"], bucket(len(lookup["index"]))),
                      "origin": lookup["origin"], "inverse_cell": lookup["inverse_cell"]}
    return data


def _nuisance_weight(data):
    """The weights the segments' start poses are fitted with: the fit's, or — for a segment the
    fit does not use at all (held out by the validation) — all its valid samples, so that its
    shape, not its placement, is what is predicted."""
    import jax

    weight, valid, segment = data["weight"], data["valid"], data["segment"]
    n = data["segments"].shape[0]
    used = jax.ops.segment_sum(weight, segment, num_segments=n)
    return jnp.where(used[segment] > 0, weight, valid)


def _residuals(data, point):
    import jax

    offset = point.extras["time_offset"]
    angles = resample(data["wheel_time"], data["wheel_angle"], data["time"], offset=offset, method="cubic",
                      tangents=data["wheel_slope"], lookup=data["lookup"])
    estimator = twist_estimator(point.robot)  # (3, N)
    # A dot here (not linalg.rows_times): under the Jacobian's batch of tangents it is the faster
    # form, measured 71 against 84 ms on the 10-minute log.
    increments = second_order_increments(jnp.diff(angles, axis=0) @ estimator.T, data["interior"])
    # The yaw increments telescope: the heading needs no running sum.
    headings = (angles - angles[0]) @ estimator[2]
    path = integrate_twist(jnp.zeros(3, angles.dtype), increments, headings=headings)  # (K, 3)

    w = _nuisance_weight(data)
    segment = data["segment"]
    count = jax.ops.segment_sum(w, segment, num_segments=data["segments"].shape[0])
    q = data["pose"]
    phi0 = segment_mean(q[:, 2] - path[:, 2], w, segment, count)
    px, py = rotate_components(phi0, path[:, 0], path[:, 1])
    ex, ey = q[:, 0] - px, q[:, 1] - py
    cx = segment_mean(ex, w, segment, count)
    cy = segment_mean(ey, w, segment, count)
    return jnp.stack([ex - cx, ey - cy, q[:, 2] - path[:, 2] - phi0], axis=-1)


def _whiten(raw, noise, data=None):
    sigma = jnp.stack([noise["position"], noise["position"], noise["heading"]])
    return raw / sigma


def _estimate_noise(raw, data, noise):
    import jax

    weight, segment = data["weight"], data["segment"]
    count = jax.ops.segment_sum(weight, segment, num_segments=data["segments"].shape[0])
    dof = jnp.maximum(jnp.sum(jnp.maximum(count - 1.0, 0.0)), 1.0)
    position = jnp.sqrt(jnp.sum(weight[:, None] * raw[:, :2] ** 2) / (2.0 * dof))
    heading = jnp.sqrt(jnp.sum(weight * raw[:, 2] ** 2) / dof)
    tiny = 1e-12  # m, rad: a noise-free log keeps a finite weight
    estimate = noise["estimate"]
    return dict(noise,
                position=jnp.where(estimate[0], jnp.maximum(position, tiny), noise["position"]),
                heading=jnp.where(estimate[1], jnp.maximum(heading, tiny), noise["heading"]))


def _initial_noise(context, data) -> dict:
    """The noise before the fit: the spec's values, else a guess to be re-estimated."""
    given = (context.spec.noise.pose_position, context.spec.noise.pose_heading)
    return {
        "position": np.float64(given[0] or DEFAULT_POSE_NOISE),
        "heading": np.float64(given[1] or DEFAULT_POSE_NOISE),
        "estimate": np.array([given[0] is None, given[1] is None]),
    }


def _lags(config, data):
    # Chunks of covariance_block seconds are independent when the pose noise is white, and
    # correlated only at their edges when it is filtered: lag 0. Adding lags to few chunks
    # whose scores sum to ~0 biases the meat low (by ~2L/K; measured 10 % on 15 chunks).
    lag = config.hac_lag if config.hac_lag is not None else 0
    return lag, 0


KINEMATIC = register(Stream(
    name="kinematic",
    title="kinematic odometry (wheel angles against the tracked pose)",
    needs="tracked pose",
    channels=(Channel("pose_position", "m", (0, 1)), Channel("pose_heading", "rad", (2,))),
    owns=("wheel_radius", *GEOMETRY, "time_offset"),
    depends_on=("wheel_radius", *GEOMETRY, "time_offset"),
    order=0,
    prepare=_prepare,
    residuals=_residuals,
    whiten=_whiten,
    estimate_noise=_estimate_noise,
    initial_noise=_initial_noise,
    lags=_lags,
    channel_noise=lambda noise: ((noise["position"], noise["estimate"][0]), (noise["heading"], noise["estimate"][1])),
    absolute_scale=True,
    padding={"time": "linear", "pose": "edge", "segment": "edge", "chunk": "edge", "cluster": "edge", "wheel_time": "linear",
             "wheel_angle": "linear", "wheel_slope": "edge", "lookup": "edge"},
))
