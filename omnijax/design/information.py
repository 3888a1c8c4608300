"""The information a trajectory gives the fit: the Jacobians of its residual streams on noise-free data.

A log recorded along a reference q(t) by a robot with the nominal parameters p₀ holds, without
noise, wheel speeds ω = K(r₀) ν and torques T = the inverse dynamics; the fit compares them
with the model at parameters p through two residual streams (``omnijax.identify``):

- *kinematic* (the wheel odometry against the tracked pose; radii and clock offset): the path
  dead-reckoned from the wheel speeds with the radii r (twist K⁺(r) ω, heading and position
  integrated by the trapezoid rule), the wheel clock shifted by the offset δ, against the pose,
  each segment's start pose eliminated as the fit does (heading: the mean of φ − P_φ; position:
  the mean of q − R(φ₀) P). White pose noise σ_xy, σ_φ per pose sample.
- *dynamic* (the wrench balance; M, J, η, J_w, b, and the radii again): per wheel sample,
  A diag(1/ρ) (T − friction(ω) − J_w ω̇) − B (ν̇ + ω × ν) with ν = K⁺(r) ω, whitened by the
  wrench that white torque noise σ_T per wheel sample gives, σ_T² A diag(1/ρ²) Aᵀ. The
  internal (null-space) torques of N > 3 wheels do not enter it.

With J the Jacobian of the whitened residuals at p₀ the information is H = Jᵀ J, summed over
the samples of each stream at its own rate (the time grid may be coarser: each grid sample
then stands for rate × step samples). The fit's own estimator reaches it: its standard errors
match the Cramér–Rao bound of these two noise models within a few percent
(``benchmarks/bench_identification.py``). Noise on the wheel angles and speeds is left out;
it is small next to the pose and torque noise.

*What the fit's odometry adds* (:func:`fit_prediction`). The fit integrates each pose interval
as an arc of a body twist corrected to second order for its change along the interval
(``kinematics.second_order_increments``), exact only for a twist that changes linearly: on a
noise-free log it leaves residuals r₀ of order (pose interval)³ of the motion's turn and its
changes (:func:`odometry_error`). They shift the estimate by b = −H⁻¹ Jᵀ r₀ (one Gauss–Newton step: the
predicted bias), and the fit's sandwich covariance, which takes what is left, r₀ + J b, summed
over its covariance chunks, for noise, reports H⁻¹ (H + Σ_k m_k m_kᵀ) H⁻¹ with m_k the chunk's
score of it. That is the standard error the fit will print; √(H⁻¹)ᵢᵢ is the noise's alone.

Parameters are in *relative* units z: p = p₀ + s z with s = |p₀| (its typical size where
p₀ = 0, and 10 ms for the clock offset), so H's inverse holds relative variances.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.dynamics import coriolis, mass_matrix, torque_wrench, wheel_friction, wheel_torques_body
from omnijax.frames import rotate_components, world_to_body
from omnijax.identify.kinematic import interior_steps
from omnijax.identify.parameters import LOG, TABLE, Layout, robot_of
from omnijax.kinematics import integrate_twist, second_order_increments, twist_estimator, wheel_jacobian
from omnijax.robot import effective_geometry, wrench_matrix
from omnijax.design.trajectory import Trajectory, states

__all__ = ["Noise", "Rates", "Problem", "make_problem", "time_grid", "motion", "kinematic_residuals", "dynamic_residuals",
           "information", "free_information", "covariance", "standard_errors", "odometry_error",
           "jacobians", "fit_prediction"]


@dataclasses.dataclass(frozen=True)
class Noise:
    """Standard deviations per sample: ``pose_position`` m (each of x, y), ``pose_heading`` rad,
    ``torque`` N·m (each wheel)."""

    pose_position: float
    pose_heading: float
    torque: float


@dataclasses.dataclass(frozen=True)
class Rates:
    """Sample rates of the log the trajectory is for: ``pose_hz`` and ``joint_hz`` (Hz)."""

    pose_hz: float
    joint_hz: float


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """What the information is computed for (build it with :func:`make_problem`).

    Attributes:
        robot: the nominal robot p₀ (float64 leaves).
        nominal: (P,) the physical value of every entry of the fit's parameter layout.
        scale: (P,) s, the size of one relative unit of each entry.
        layout: the fit's parameter layout (static).
        free: (P,) bool, the entries the fit estimates (static, a tuple).
        noise, rates: the log's (static).
        window: s, the odometry segments' length (0: the whole log; static).
        covariance_block: s, the fit's covariance chunks of the odometry (static).
    """

    robot: Any
    nominal: Any
    scale: Any
    layout: Layout = dataclasses.field(metadata=dict(static=True))
    free: tuple = dataclasses.field(metadata=dict(static=True))
    noise: Noise = dataclasses.field(metadata=dict(static=True))
    rates: Rates = dataclasses.field(metadata=dict(static=True))
    window: float = dataclasses.field(default=0.0, metadata=dict(static=True))
    covariance_block: float = dataclasses.field(default=2.0, metadata=dict(static=True))

    @property
    def free_indices(self) -> np.ndarray:
        """The free entries' indices into the layout (sorted)."""
        return np.nonzero(np.asarray(self.free, bool))[0]


OFFSET_SCALE = 0.01  # s: one relative unit of the clock offset (the fit's own scale for it, parameters.TABLE)


def make_problem(robot, layout: Layout, free_names, noise: Noise, rates: Rates, time_offset: float = 0.0,
                 window: float = 0.0, covariance_block: float = 2.0) -> Problem:
    """A :class:`Problem` (host).

    Arguments:
        robot: the nominal :class:`omnijax.Robot` (the parameters the information is taken at).
        layout: the fit's parameter layout (``omnijax.identify.problem.layout_of(spec)``).
        free_names: the parameters the fit frees.
        noise, rates: the log's noise levels and sample rates.
        time_offset: s, the nominal clock offset (joint clock minus pose clock).
        window: s, the fit's odometry window (0: one segment).
        covariance_block: s, the fit's ``[method] covariance_block``.
    """
    with jax.enable_x64(True):
        robot = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), robot)
    values = {}
    for name, size in layout.entries:
        if name == "time_offset":
            values[name] = np.full(size, float(time_offset))
        else:
            value = np.asarray(getattr(robot, name), float)
            values[name] = np.full(size, float(np.mean(value))) if size == 1 else np.broadcast_to(value, (size,))
    nominal = layout.flatten(values)
    scale = []
    for (name, size), start in zip(layout.entries, np.cumsum([0] + [s for _, s in layout.entries])):
        for k in range(size):
            value = abs(float(nominal[start + k]))
            typical = OFFSET_SCALE if name == "time_offset" else float(TABLE[name].typical(robot))
            scale.append(typical if name == "time_offset" or value == 0.0 else value)
    free = tuple(bool(f) for f in layout.mask(tuple(free_names)))
    return Problem(robot=robot, nominal=np.asarray(nominal, float), scale=np.asarray(scale, float), layout=layout,
                   free=free, noise=noise, rates=rates, window=float(window),
                   covariance_block=float(covariance_block))


def time_grid(duration: float, rate_hz: float) -> np.ndarray:
    """(T,) s: k / rate_hz for k = 0 … ⌈duration · rate_hz⌉ − 1 (samples at t < duration)."""
    return np.arange(int(np.ceil(duration * rate_hz - 1e-9))) / rate_hz


def _point(problem: Problem, z):
    """(robot, clock offset) at relative parameters z (P,) (traceable)."""
    physical = jnp.asarray(problem.nominal) + jnp.asarray(problem.scale) * z
    is_log = jnp.asarray(problem.layout.transforms() == LOG)
    internal = jnp.where(is_log, jnp.log(jnp.where(is_log, physical, 1.0)), physical)
    robot, extras = robot_of(problem.robot, problem.layout, internal)
    return robot, extras.get("time_offset", jnp.zeros((), z.dtype))


def _offset0(problem: Problem):
    """The nominal clock offset (traceable; 0 where the fit has none)."""
    names = problem.layout.owners()
    return jnp.asarray(problem.nominal)[names.index("time_offset")] if "time_offset" in names else 0.0


def _cumulative_trapezoid(values, dt):
    """∫₀^{t_j} (T, ...) by the trapezoid rule on a uniform grid, 0 at j = 0."""
    steps = 0.5 * (values[1:] + values[:-1]) * dt
    return jnp.concatenate([jnp.zeros_like(values[:1]), jnp.cumsum(steps, axis=0)], axis=0)


def _segment_mean(values, segment, count):
    sums = jax.ops.segment_sum(values, segment, num_segments=count.shape[0])
    return (sums / count.reshape((-1,) + (1,) * (values.ndim - 1)))[segment]


def _segments(problem: Problem, t):
    t = np.asarray(t)
    segment = np.floor(t / problem.window).astype(np.int32) if problem.window > 0 else np.zeros(len(t), np.int32)
    segment = np.unique(segment, return_inverse=True)[1].astype(np.int32)
    return segment, np.bincount(segment).astype(float)


def motion(trajectory: Trajectory, t) -> dict:
    """The reference's motion at times t (T,) s: ``pose``, ``rate``, ``accel`` (T, 3) world frame,
    ``twist`` ν and ``twist_rate`` ν̇ (T, 3) in body axes (ν̇ = Rᵀ q̈ − ω × ν)."""
    pose, rate, accel = states(trajectory, jnp.asarray(t))
    twist = world_to_body(pose, rate)
    return {"pose": pose, "rate": rate, "accel": accel, "twist": twist,
            "twist_rate": world_to_body(pose, accel) - coriolis(twist)}


def kinematic_residuals(problem: Problem, motion: dict, t, z):
    """Whitened odometry residuals (T, 3) [x, y, φ] at relative parameters z (P,), along ``motion``
    (:func:`motion`) on the uniform grid t (T,) s."""
    robot, offset = _point(problem, z)
    dt = float(t[1] - t[0])
    segment, count = _segments(problem, t)
    count = jnp.asarray(count)
    pose = motion["pose"]
    # The wheels as logged (nominal radii), read on a clock shifted by δ − δ₀ and mapped back with
    # the radii r. To first order in the shift, which is all the Jacobian at δ₀ sees, the twist at
    # t + Δ is ν + Δ ν̇.
    shift = offset - _offset0(problem)
    speeds = (motion["twist"] + shift * motion["twist_rate"]) @ wheel_jacobian(problem.robot).T
    twist = speeds @ twist_estimator(robot).T
    heading = _cumulative_trapezoid(twist[:, 2], dt)
    vx, vy = rotate_components(heading, twist[:, 0], twist[:, 1])
    path = _cumulative_trapezoid(jnp.stack([vx, vy], axis=-1), dt)
    phi0 = _segment_mean(pose[:, 2] - heading, segment, count)
    px, py = rotate_components(phi0, path[:, 0], path[:, 1])
    ex, ey = pose[:, 0] - px, pose[:, 1] - py
    ex = ex - _segment_mean(ex, segment, count)
    ey = ey - _segment_mean(ey, segment, count)
    noise = problem.noise
    return jnp.stack([ex / noise.pose_position, ey / noise.pose_position,
                      (pose[:, 2] - heading - phi0) / noise.pose_heading], axis=-1)


def _wrench_factor(problem: Problem):
    """The Cholesky factor (3, 3) of the wrench covariance of white torque noise, σ_T² A diag(1/ρ²) Aᵀ."""
    a = wrench_matrix(problem.robot)
    rho = effective_geometry(problem.robot)[1]
    return jnp.linalg.cholesky(problem.noise.torque**2 * (a / rho**2) @ a.T)


def dynamic_residuals(problem: Problem, motion: dict, z):
    """Whitened wrench-balance residuals (T, 3) [force x, force y, moment] at relative parameters z (P,)."""
    robot, _ = _point(problem, z)
    twist, twist_rate = motion["twist"], motion["twist_rate"]
    jacobian = wheel_jacobian(problem.robot)
    speeds, accels = twist @ jacobian.T, twist_rate @ jacobian.T  # as logged
    torques = wheel_torques_body(problem.robot, twist, twist_rate)  # minimum-norm: no internal torques
    estimator = twist_estimator(robot)
    nu, nu_rate = speeds @ estimator.T, accels @ estimator.T
    wrench = torque_wrench(robot, torques - wheel_friction(robot, speeds) - robot.wheel_inertia * accels)
    inertial = (nu_rate + coriolis(nu)) * jnp.diagonal(mass_matrix(robot))
    return jax.scipy.linalg.solve_triangular(_wrench_factor(problem), (wrench - inertial).T, lower=True).T


def information(problem: Problem, trajectory: Trajectory, rate_hz: float):
    """The information H (P, P) of a log along ``trajectory``, in relative units (module docstring).

    Arguments:
        problem: the :class:`Problem`.
        trajectory: the reference.
        rate_hz: the grid the streams are evaluated on (the log's own rates give the exact
            sums; a coarser grid approximates them, each sample weighted by rate / rate_hz).
    """
    t = time_grid(trajectory.basis.duration, rate_hz)
    along = motion(trajectory, t)
    z = jnp.zeros(len(problem.nominal), jnp.result_type(float))
    kinematic = jax.jacfwd(lambda v: kinematic_residuals(problem, along, t, v).reshape(-1))(z)
    dynamic = jax.jacfwd(lambda v: dynamic_residuals(problem, along, v).reshape(-1))(z)
    return (problem.rates.pose_hz / rate_hz) * kinematic.T @ kinematic \
        + (problem.rates.joint_hz / rate_hz) * dynamic.T @ dynamic


def free_information(problem: Problem, h):
    """H restricted to the free entries (F, F)."""
    index = problem.free_indices
    return h[np.ix_(index, index)]


def covariance(problem: Problem, h):
    """The covariance (F, F) of the free entries in relative units: H_free⁻¹."""
    return jnp.linalg.inv(free_information(problem, h))


def standard_errors(problem: Problem, h) -> dict:
    """{scalar parameter name: predicted standard error in its unit} for the free entries (host)."""
    cov = np.asarray(covariance(problem, h))
    names = problem.layout.scalar_names()
    index = problem.free_indices
    scale = np.asarray(problem.scale)[index]
    return {names[i]: float(np.sqrt(max(cov[k, k], 0.0)) * scale[k]) for k, i in enumerate(index)}


# Simpson's rule on this many sub-steps of each pose interval gives the exact increments ∫ν dt
# to (h / 16)⁴ of the twist's fourth derivative: 1e-12 of the arc error it is compared with.
SUBSTEPS = 16


def odometry_error(problem: Problem, trajectory: Trajectory) -> np.ndarray:
    """The whitened residuals (T, 3) [x, y, φ] the fit's odometry leaves on the noise-free log along
    ``trajectory`` at the pose rate: each pose interval's exact body-frame increment ∫ν dt (what
    the wheel angles give), corrected as the fit does (``kinematics.second_order_increments``
    within each window) and integrated along arcs (``kinematics.integrate_twist``), against the
    exact poses, each window's start pose eliminated (host)."""
    t = time_grid(trajectory.basis.duration, problem.rates.pose_hz)
    h = 1.0 / problem.rates.pose_hz
    offsets = np.arange(SUBSTEPS + 1) / SUBSTEPS * h
    weights = np.ones(SUBSTEPS + 1)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    weights *= h / (3.0 * SUBSTEPS)
    with jax.enable_x64(True):
        fine = jnp.asarray((t[:-1, None] + offsets[None, :]).reshape(-1))
        pose, rate, _ = states(trajectory, fine)
        twist = np.asarray(world_to_body(pose, rate)).reshape(len(t) - 1, SUBSTEPS + 1, 3)
        segment, count = _segments(problem, t)
        increments = second_order_increments(jnp.asarray(np.einsum("s,tsk->tk", weights, twist)),
                                             interior_steps(segment))  # as the fit: within each window
        path = np.asarray(integrate_twist(jnp.zeros(3), increments))
        exact = np.asarray(states(trajectory, jnp.asarray(t))[0])
    mean = lambda v: (np.bincount(segment, v) / count)[segment]  # noqa: E731
    phi0 = mean(exact[:, 2] - path[:, 2])
    px = np.cos(phi0) * path[:, 0] - np.sin(phi0) * path[:, 1]
    py = np.sin(phi0) * path[:, 0] + np.cos(phi0) * path[:, 1]
    ex, ey = exact[:, 0] - px, exact[:, 1] - py
    noise = problem.noise
    return np.stack([(ex - mean(ex)) / noise.pose_position, (ey - mean(ey)) / noise.pose_position,
                     (exact[:, 2] - path[:, 2] - phi0) / noise.pose_heading], axis=-1)


@functools.partial(jax.jit, static_argnames="rate_hz")
def jacobians(problem: Problem, trajectory: Trajectory, rate_hz: float):
    """The Jacobians (3T, P) of the whitened kinematic and dynamic residuals (:func:`kinematic_residuals`,
    :func:`dynamic_residuals`) at the nominal point, on the grid of ``rate_hz`` (Hz) over the
    trajectory (jitted): H = (pose_hz / rate_hz) J_kᵀ J_k + (joint_hz / rate_hz) J_dᵀ J_d."""
    t = time_grid(trajectory.basis.duration, rate_hz)
    along = motion(trajectory, t)
    z = jnp.zeros(len(problem.nominal), jnp.result_type(float))
    kinematic = jax.jacfwd(lambda v: kinematic_residuals(problem, along, t, v).reshape(-1))(z)
    dynamic = jax.jacfwd(lambda v: dynamic_residuals(problem, along, v).reshape(-1))(z)
    return kinematic, dynamic


def fit_prediction(problem: Problem, trajectory: Trajectory, h, kinematic=None) -> dict:
    """What the fit will report on a log along ``trajectory`` (module docstring), in relative units
    of the free entries: ``bias`` (F,) the odometry's discretisation bias and ``covariance`` (F, F)
    its sandwich covariance with that residual in it; ``information_covariance`` (F, F) = H⁻¹ (host).

    Arguments:
        problem: the :class:`Problem`; h: (P, P) the information of the log (:func:`information`
            at the log's rates).
        kinematic: (3T, P) the kinematic Jacobian at the pose rate (:func:`jacobians`), if at hand.
    """
    t = time_grid(trajectory.basis.duration, problem.rates.pose_hz)
    index = problem.free_indices
    residual = odometry_error(problem, trajectory).reshape(-1)
    if kinematic is None:
        with jax.enable_x64(True):
            kinematic = jacobians(problem, trajectory, rate_hz=float(problem.rates.pose_hz))[0]
    jac = np.asarray(kinematic)[:, index]
    hf = np.asarray(free_information(problem, np.asarray(h)))
    inverse = np.linalg.inv(hf)
    bias = -inverse @ (jac.T @ residual)
    left = (residual + jac @ bias).reshape(len(t), 3)
    rows = np.einsum("tcf,tc->tf", jac.reshape(len(t), 3, -1), left)  # each pose sample's score
    segment, _ = _segments(problem, t)
    start = np.array([t[segment == s][0] for s in range(segment.max() + 1)])
    within = np.floor((t - start[segment]) / problem.covariance_block + 1e-9).astype(np.int64)
    chunk = np.unique(segment.astype(np.int64) * (within.max() + 1) + within, return_inverse=True)[1]
    scores = np.stack([np.bincount(chunk, rows[:, f]) for f in range(rows.shape[1])], axis=1)
    return {"bias": bias, "covariance": inverse @ (hf + scores.T @ scores) @ inverse,
            "information_covariance": inverse}
