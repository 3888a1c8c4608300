"""``FitProblem``: a log and a spec turned, once on the host, into a frozen pytree of arrays.

Everything the fit computes is a pure function of a ``FitProblem`` and a parameter vector:
the problem holds each present stream's arrays (on their own clocks, padded to bucket sizes,
with masks), each stream's noise model, the initial robot (its fixed geometry and starting
values), the starting θ, the free mask and the bounds. Its static part (:class:`FitConfig`:
the parameter layout, the streams present, the estimator's options) is what a compiled
function is specialised on; two problems with equal configs and bucketed shapes share every
compiled function, so a stack of them is a batch for ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from omnijax.errors import InputError
from omnijax.identify import dynamic, imu, kinematic, prior  # noqa: F401  (they register the built-in streams)
from omnijax.identify import twist as _twist_stream  # noqa: F401  (registers it; `twist` names arrays below)
from omnijax.identify.parameters import LOG, NONNEGATIVE, TABLE, Layout, initial_value
from omnijax.identify.streams import REGISTRY, PrepareContext
from omnijax.robot import Robot, geometry_numpy

__all__ = ["FitConfig", "FitProblem", "Prepared", "build_problem", "pad_problem", "check_log_matches_spec",
           "offset_guess", "layout_of"]


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """The static part of a problem: what compiled code is specialised on (hashable).

    Attributes:
        layout: the parameter layout of θ.
        streams: names of the streams present, in stage order.
        dynamic: "impulse" or "savgol" (the dynamic stream's form, for its covariance lags).
        hac_lag: None (each stream's own rule) or a Newey–West lag for every stream.
        covariance: "sandwich", "bootstrap" or "gauss_newton".
        bootstrap_samples, seed: of the bootstrap.
        max_iterations, tolerance: the solver's stopping rules.
        validation_fraction: the held-out tail of the log (0: no validation).
        consistency: also fit each of ``consistency_blocks`` equal stretches of the log on its
            own (the split-sample check; 2: the halves).
    """

    layout: Layout
    streams: tuple[str, ...]
    dynamic: str
    hac_lag: int | None
    covariance: str
    bootstrap_samples: int
    seed: int
    max_iterations: int
    tolerance: float
    validation_fraction: float
    consistency: bool = True
    consistency_blocks: int = 2


@dataclasses.dataclass(frozen=True)
class FitProblem:
    """A fit's data: every leaf an array (see the module docstring).

    Attributes:
        robot: the initial robot (float64): fixed geometry, and the starting or held values.
        streams: {stream name: its data dict} for the streams present.
        noise: {stream name: its noise dict}.
        x0: (P,) the starting θ in internal coordinates.
        free: (P,) bool, the entries the spec frees.
        lower, upper: (P,) bounds of θ (±inf for none).
        scale: (P,) the size of a change of each entry that matters (``parameters``).
        huber: () Huber's threshold in noise standard deviations (inf: least squares).
        threshold: () a direction whose scaled standard error exceeds it is unexcited.
        config: the static :class:`FitConfig`.

    The loss and the thresholds are data, not part of the config, so that trying another loss
    or threshold on the same log compiles nothing.
    """

    robot: Robot
    streams: dict
    noise: dict
    x0: np.ndarray
    free: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    scale: np.ndarray
    huber: np.ndarray
    threshold: np.ndarray
    config: FitConfig

    def replace(self, **changes) -> "FitProblem":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    FitProblem, data_fields=["robot", "streams", "noise", "x0", "free", "lower", "upper", "scale", "huber", "threshold"],
    meta_fields=["config"])


# A wheel whose angle spans less than this over the whole log has not turned (encoder noise and
# a robot nudged by hand stay far below it: 0.1 rad is 5 mm of travel on a 5 cm wheel).
MIN_WHEEL_TRAVEL = 0.1  # rad


# rad: how far an unwrapped angle step may sit from the logged speeds' trapezoid over it. Encoder
# noise, speed noise × Δt and the trapezoid's error stay at milliradians; a glitch of a few
# radians that unwrapping folds back by 2π stays far above it.
WRAP_MISMATCH = 0.25


def unwrapped_wheel_angles(log, notes: list):
    """``log`` with wheel angles that a driver wrapped (to ±π or [0, 2π)) unwrapped, and a note; as
    it is where no step between samples exceeds π.

    Every stream reads the wheel angles (the odometry, the dynamic stream's speed moments, the
    friction's sign), and a wrapped angle's 2π jumps wreck them all: the fit then ends
    unconverged at nonsense (mass 0.001 kg for 12). A real angle steps by more than π per sample
    only above π / Δt (314 rad/s at 100 Hz), so such steps are wraps; where the logged speeds say
    otherwise (an unwrapped step more than :data:`WRAP_MISMATCH` from their trapezoid), the
    angles are refused.

    Raises:
        InputError: steps over π that unwrapping does not reconcile with the logged speeds.
    """
    joints = log.joints
    angle = np.asarray(joints.position, float) if joints is not None else np.zeros((0, 0))
    if angle.shape[0] < 2 or not np.all(np.isfinite(angle)) or not np.any(np.abs(np.diff(angle, axis=0)) > np.pi):
        return log
    unwrapped = np.unwrap(angle, axis=0)
    speed, t = np.asarray(joints.velocity, float), np.asarray(joints.time, float)
    expected = 0.5 * (speed[1:] + speed[:-1]) * np.diff(t)[:, None]
    mismatch = np.abs(np.diff(unwrapped, axis=0) - expected)
    if np.any(np.isfinite(mismatch) & (mismatch > WRAP_MISMATCH)):
        j, wheel = np.unravel_index(int(np.nanargmax(mismatch)), mismatch.shape)
        raise InputError(
            f"{log.source or 'log'}: wheel {wheel}'s angle jumps by {float(np.diff(angle, axis=0)[j, wheel]):.3g} rad "
            f"between samples {j} and {j + 1} (at t = {t[j + 1] - t[0]:.3f} s from the start), which neither its logged speed "
            f"({float(expected[j, wheel]):.3g} rad over that step) nor a wrap of 2π explains: an encoder reset or glitch; "
            "cut the log there")
    jumps = int(np.sum(np.abs(np.diff(angle, axis=0)) > np.pi))
    notes.append(f"wheel angles wrapped by the driver (to ±π or [0, 2π)): unwrapped them ({jumps} jumps of 2π)")
    return dataclasses.replace(log, joints=dataclasses.replace(joints, position=unwrapped))


def check_log_matches_spec(log, spec) -> None:
    """Raise InputError unless the log has wheel joint states with the spec robot's wheel count,
    and some wheel turns (a robot at rest tells nothing: it gave radii of 1.8 m and 2e-5 m)."""
    if log.joints is None:
        raise InputError(f"{log.source or 'log'}: no wheel joint states to fit")
    n = spec.robot.n_wheels
    got = np.shape(log.joints.position)[1]
    if got != n:
        raise InputError(f"{log.source or 'log'}: the joint states have {got} wheels, the spec's robot has {n}")
    angle, _ = kinematic.wheel_angle_signal(log.joints)
    travel = np.ptp(angle, axis=0) if len(angle) else np.zeros(n)
    if not np.any(travel >= MIN_WHEEL_TRAVEL):
        free = [name for name in TABLE if spec.parameters[name].free]
        span = float(log.joints.time[-1] - log.joints.time[0]) if len(log.joints.time) else 0.0
        raise InputError(
            f"{log.source or 'log'}: the wheels do not turn: every wheel's angle spans less than {MIN_WHEEL_TRAVEL} rad "
            f"(the most {float(np.max(travel, initial=0.0)):.3g} rad) over the log's {span:.1f} s, and a robot at rest "
            f"cannot tell any of {', '.join(free) or 'its parameters'}: record it driving")


def layout_of(spec) -> Layout:
    """The parameter layout of a spec: one entry per parameter of the table, per wheel or shared.

    A layout length (``wheel_distance``, ``half_length``, ``half_width``) or a motor constant of
    ``[torque]`` is an entry only where the spec frees it: held, it is the [robot] geometry (the
    [torque] table) itself, and neither θ nor the report carries it.
    """
    n = spec.robot.n_wheels
    def present(name):
        p = spec.parameters[name]
        if TABLE[name].sensor:
            return p.free or p.initial != 0.0
        return not (TABLE[name].geometry or TABLE[name].actuator) or p.free

    return Layout(tuple((name, n if spec.parameters[name].per_wheel else 1) for name in TABLE if present(name)), n)


def offset_guess(log, robot, search: float) -> float:
    """s, joint clock minus pose clock, maximising the match of wheel and pose velocities.

    Every candidate offset on a grid within ±``search`` is scored at once: the pose's body
    twist (central differences over 50 ms, rotated into the body frame) against the wheels'
    least-squares twist resampled at the shifted times, each component normalised by its
    variance (prefix sums give the mean and variance over each candidate's overlap).
    """
    if search <= 0 or log.pose is None or log.joints is None or len(log.pose.time) < 10:
        return 0.0
    from omnijax.identify.dynamic import wheel_speed_signal

    tw = np.asarray(log.joints.time, float)
    tp = np.asarray(log.pose.time, float)
    pose = np.asarray(log.pose.pose, float)
    a, rho = geometry_numpy(robot)  # numpy: an eager jax op would be a compiled program of its own
    twist = wheel_speed_signal(log.joints) @ np.linalg.pinv(a.T / rho[:, None]).T
    dt = float(np.median(np.diff(tp)))
    h = max(1, int(round(0.025 / dt)))
    if len(tp) <= 2 * h + 10:
        return 0.0
    rate = (pose[2 * h:] - pose[:-2 * h]) / (tp[2 * h:] - tp[:-2 * h])[:, None]
    tc, phi = tp[h:-h], pose[h:-h, 2]
    c, s = np.cos(phi), np.sin(phi)
    body = np.stack([c * rate[:, 0] + s * rate[:, 1], -s * rate[:, 0] + c * rate[:, 1], rate[:, 2]], axis=-1)
    keep = slice(None, None, max(1, len(tc) // 4000))
    tc, body = tc[keep], body[keep]
    step = min(0.002, search / 50)
    # Coarse to fine: the match varies on the scale of the motion's bandwidth (~0.1 s), so a grid
    # 5× coarser finds the basin and the fine grid around it the minimum (62 candidates, not 251).
    coarse = np.arange(-search, search + 2.5 * step, 5 * step)
    best = coarse[int(np.argmin(_offset_costs(tc, body, tw, twist, coarse)))]
    fine = np.arange(best - 5 * step, best + 5.5 * step, step)
    fine = fine[np.abs(fine) <= search + 1e-12]
    costs = _offset_costs(tc, body, tw, twist, fine)
    if not np.any(np.isfinite(costs)):
        return 0.0
    return float(fine[int(np.argmin(costs))])


def _offset_costs(tc, body, tw, twist, deltas):
    """The mismatch of the wheel and pose twists (normalised per component) at each candidate offset."""
    query = tc[None, :] + deltas[:, None]
    inside = (query > tw[0]) & (query < tw[-1])
    count = inside.sum(axis=1)
    # tc increases, so each candidate's inside samples are one run [lo, lo + count)
    lo = np.argmax(inside, axis=1)
    hi = lo + count
    n = np.maximum(count, 1)[:, None]
    s1 = np.concatenate([np.zeros((1, 3)), np.cumsum(body, axis=0)])
    s2 = np.concatenate([np.zeros((1, 3)), np.cumsum(body**2, axis=0)])
    mean = (s1[hi] - s1[lo]) / n
    var = np.maximum((s2[hi] - s2[lo]) / n - mean**2, 0.0)
    total = np.zeros(len(deltas))
    flat = query.reshape(-1)
    for i in range(3):
        model = np.interp(flat, tw, twist[:, i]).reshape(query.shape)
        model -= body[None, :, i]
        model *= model
        total += np.einsum("dn,dn->d", model, inside) / (var[:, i] + 1e-12)
    return np.where(count >= 10, total / (3 * n[:, 0]), np.inf)


def _initial_values(spec, layout: Layout, offset: float) -> np.ndarray:
    robot = spec.robot
    values = {}
    for name, size in layout.entries:
        if name == "time_offset":
            values[name] = offset
        elif TABLE[name].sensor:
            values[name] = spec.parameters[name].initial
        elif TABLE[name].actuator:  # a motor constant: [torque]'s value is the start
            value = np.asarray(getattr(spec.torque.actuator(robot.n_wheels), TABLE[name].actuator), float)
            values[name] = np.full(size, float(np.mean(value))) if size == 1 else np.broadcast_to(value, (size,))
        else:
            value = initial_value(robot, name)
            values[name] = np.full(size, float(np.mean(value))) if size == 1 else np.broadcast_to(value, (size,))
    return layout.flatten(values)


RUNAWAY = 1e4  # without bounds in the spec, a parameter stays within this factor of its start
TIME_OFFSET_LIMIT = 10.0  # s: the clock offset's range without bounds in the spec


def _bounds(spec, layout: Layout, initial: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Internal bounds (P,): the spec's, else a wide box (a factor of :data:`RUNAWAY` about the start).

    The default box is far outside any plausible estimate; it only keeps a direction the data do
    not see (the r–M–J scale of a log without a pose) from running to overflow.
    """
    lower, upper = [], []
    start = 0
    for name, size in layout.entries:
        p, table = spec.parameters[name], TABLE[name]
        value = float(np.max(np.abs(initial[start:start + size])))
        start += size
        if table.transform == LOG:
            lo = math.log(p.lower) if p.lower else math.log(value / RUNAWAY)
            hi = math.log(p.upper) if p.upper is not None else math.log(value * RUNAWAY)
        elif table.transform == NONNEGATIVE:
            lo = max(p.lower or 0.0, 0.0)
            hi = p.upper if p.upper is not None else RUNAWAY * max(value, table.typical(spec.robot))
        else:
            lo = p.lower if p.lower is not None else -TIME_OFFSET_LIMIT
            hi = p.upper if p.upper is not None else TIME_OFFSET_LIMIT
        lower.extend([lo] * size)
        upper.extend([hi] * size)
    return np.array(lower, float), np.array(upper, float)


def _config(spec, layout: Layout, streams: tuple[str, ...]) -> FitConfig:
    m = spec.method
    return FitConfig(layout=layout, streams=streams, dynamic=m.dynamic, hac_lag=m.hac_lag, covariance=m.covariance,
                     bootstrap_samples=int(m.bootstrap_samples), seed=int(m.seed),
                     max_iterations=int(m.max_iterations), tolerance=float(m.tolerance),
                     validation_fraction=float(m.validation_fraction), consistency=bool(m.consistency),
                     consistency_blocks=int(m.consistency_blocks))


@dataclasses.dataclass
class Prepared:
    """A built problem and what the host keeps beside it: the notes, the starting offset, and the
    starting values (P,) in physical units exactly as the spec gave them (a fixed one is reported
    as given, not as exp(log(value)))."""

    problem: FitProblem
    notes: list
    offset_guess: float
    initial: np.ndarray
    torque_scale: tuple = ()  # motor gains held at their start: the torque's scale is free (torque_scale_held)


# Scaling the torque per effort by s (k_t, or 1/R) scales what it drives by s too: the
# inertial terms and the viscous friction (the rolling friction M g η/N scales through M).
TORQUE_SCALE = ("mass", "inertia", "wheel_inertia", "viscous_friction")
MOTOR_GAINS = ("torque_constant", "resistance")


def torque_scale_held(spec) -> tuple:
    """The freed motor gains a fit must hold at their start because nothing fixes the torque's scale.

    A free k_t (or R) with mass and inertia free and no prior on any of them: the wrench balance
    is unchanged when the torque per effort and every inertia scale together, so that scale is not
    in the data. The gain is then held (the solve stays well posed), the scaled parameters are
    reported as not identifiable, and what the data do fix — the feedforward gains kS, kV, kA in
    the effort's unit — is reported instead.
    """
    gains = tuple(name for name in MOTOR_GAINS if spec.parameters[name].free)
    if not gains:
        return ()
    p = spec.parameters
    anchored = any(not p[name].free and (name in ("mass", "inertia") or float(np.max(initial_value(spec.robot, name))) > 0)
                   for name in TORQUE_SCALE)
    priors = any(p[name].prior_mean is not None for name in TORQUE_SCALE + gains)
    return () if anchored or priors else gains


def build_problem(log, spec, streams=None) -> Prepared:
    """The :class:`FitProblem` of a log and a spec (host, numpy float64).

    Arguments:
        log: an ``omnijax.logs.Log``.
        spec: a ``FitSpec``.
        streams: names of the registered streams to use (default: all of them); a stream whose
            ``prepare`` finds nothing in the log is left out.

    Raises:
        InputError: the log does not fit the spec, or no stream finds data in it.
    """
    notes: list[str] = []
    log = unwrapped_wheel_angles(log, notes)
    check_log_matches_spec(log, spec)
    layout = layout_of(spec)
    free_names = tuple(name for name in TABLE if spec.parameters[name].free)
    offset_spec = spec.parameters["time_offset"]
    guess = offset_spec.initial
    if offset_spec.free and spec.method.offset_search > 0:
        guess = offset_guess(log, spec.robot, spec.method.offset_search)
    context = PrepareContext(log=log, spec=spec, robot=spec.robot, layout=layout, offset_guess=guess,
                             free_names=free_names, notes=notes)
    names = tuple(REGISTRY) if streams is None else tuple(streams)
    for name in names:
        if name not in REGISTRY:
            raise InputError(f"streams: no stream {name!r} is registered (have {', '.join(REGISTRY)})")
    entries = sorted((REGISTRY[name] for name in names), key=lambda s: (s.order, s.name))
    data, noise = {}, {}
    for entry in entries:
        prepared = entry.prepare(context)
        if prepared is None:
            continue
        data[entry.name] = prepared
        noise[entry.name] = entry.initial_noise(context, prepared)
    if not any(REGISTRY[name].channels for name in data):
        raise InputError(f"{log.source or 'log'}: neither a usable pose track nor wheel torques: nothing to fit")
    initial = _initial_values(spec, layout, guess)
    lower, upper = _bounds(spec, layout, initial)
    x0 = np.clip(layout.to_internal(initial), lower, upper)
    held = torque_scale_held(spec)
    free = layout.mask([name for name in free_names if name not in held])
    as_arrays = jax.tree.map(lambda a: np.asarray(a), (data, noise))
    problem = FitProblem(robot=jax.tree.map(lambda a: np.asarray(a, float), spec.robot), streams=as_arrays[0],
                         noise=as_arrays[1], x0=x0, free=free, lower=lower, upper=upper,
                         scale=layout.scales(spec.robot),
                         huber=np.float64(spec.method.huber_threshold if spec.method.loss == "huber" else np.inf),
                         threshold=np.float64(spec.method.identifiable_threshold),
                         config=_config(spec, layout, tuple(data)))
    return Prepared(problem=problem, notes=notes, offset_guess=guess, initial=initial, torque_scale=held)



def pad_problem(problem: FitProblem, target) -> FitProblem:
    """``problem`` with every stream array padded along its row axis to the row counts of ``target``
    (a pytree of ints shaped like the problem), each key with its stream's padding rule
    (``Stream.padding``: "zeros" by default, "edge" or "linear"). Padded rows have ``valid`` and
    ``weight`` 0, so they change no residual, estimate or error."""
    from omnijax.identify.streams import pad_rows

    streams = {}
    for name, data in problem.streams.items():
        rules = REGISTRY[name].padding
        streams[name] = {key: jax.tree.map(lambda leaf, rows, key=key: pad_rows(np.asarray(leaf), rows, rules.get(key, "zeros"))
                                           if np.ndim(leaf) else leaf, value, target.streams[name][key])
                         for key, value in data.items()}
    return problem.replace(streams=streams)
