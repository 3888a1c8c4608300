"""``fit(log, spec)``: the stages of an identification, in float64.

1. *kinematic*: wheel radii and the clock offset from the kinematic stream (the offset starts
   from a cross-correlation of wheel and pose speeds);
2. *dynamic*: M, J, η, J_w (, b) from the dynamic stream with the radii held, from a
   Gauss–Newton warm start in the physical parameters (the wrench balance is linear in them);
3. *joint*: everything free together, each stream whitened by its estimated noise (estimated
   from its residuals, then the fit repeated once with the new weights);
4. *covariance*: sandwich with Newey–West scores (default), block bootstrap or plain
   Gauss–Newton; identifiability from the information's eigen-directions: parameters in an
   unexcited direction are held at their initial values, refitted without, and reported with
   no standard error;
5. *validation*: the joint fit on the first part of the log, residuals predicted on the rest.

One compiled residual+Jacobian function serves every stage (the stages differ only in host-side
weights and which columns move), so a fit compiles once per problem shape.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from omnijax.errors import InputError
from omnijax.robot import geometry_numpy
from omnijax.identify import transforms
from omnijax.identify.residuals import (
    Data, Layout, build_layout, prepare, residuals_and_jacobian, unpack, wheel_speed_signal,
)
from omnijax.identify.result import FitResult, Identifiability, ParameterEstimate, StreamResidual
from omnijax.identify.solver import huber_weights, levenberg_marquardt
from omnijax.identify.spec import PARAMETERS, FitSpec
from omnijax.identify.uncertainty import auto_lag, block_bootstrap, sandwich, unexcited_directions

__all__ = ["Problem", "fit", "KINEMATIC", "DYNAMIC"]

KINEMATIC = ("wheel_radius", "time_offset")
DYNAMIC = ("mass", "inertia", "rolling_friction", "wheel_inertia", "viscous_friction")
OFFSET_SCALE = 0.01  # s: a time-offset standard error above threshold × this counts as unidentified
LOW_ROTATION = 0.05  # rad/s: below this yaw rate (95th percentile) a log "has no rotation"
TYPICAL_START = {  # a start for a free positive parameter given as 0, relative to the robot
    "rolling_friction": lambda robot: 0.02 * float(np.mean(robot.wheel_radius)),
    "wheel_inertia": lambda robot: 0.01 * float(robot.mass) * float(np.mean(robot.wheel_radius)) ** 2,
    "viscous_friction": lambda robot: 1e-4,
}


def _stream_names(method: str):
    if method == "impulse":
        return ("impulse_force", "N·s"), ("impulse_moment", "N·m·s")
    return ("wrench_force", "N"), ("wrench_moment", "N·m")


def check_log_matches_spec(log, spec: FitSpec) -> None:
    """Raise InputError unless the log has wheel joint states with the spec robot's wheel count."""
    if log.joints is None:
        raise InputError(f"{log.source or 'log'}: no wheel joint states to fit")
    n = spec.robot.n_wheels
    if np.shape(log.joints.position)[1] != n:
        raise InputError(
            f"{log.source or 'log'}: the joint states have {np.shape(log.joints.position)[1]} wheels, "
            f"the spec's robot has {n}")


class Problem:
    """A log and a spec turned into whitened residuals of θ, and the bookkeeping around them.

    ``residuals_numpy(x)`` and ``jacobian_numpy(x)`` give the whitened residuals (M,) and their
    Jacobian (M, F) as numpy arrays in the free internal parameters x (F,) — the same residuals
    the fit minimises — for use with ``scipy.optimize.least_squares(problem.residuals_numpy,
    problem.x0(), jac=problem.jacobian_numpy)``.
    """

    def __init__(self, log, spec: FitSpec, offset_guess: float = 0.0):
        check_log_matches_spec(log, spec)
        self.spec = spec
        self.log = log
        robot = spec.robot
        for name, p in spec.parameters.items():
            if p.free and name in TYPICAL_START and np.all(np.asarray(getattr(robot, name)) == 0):
                robot = robot.replace(**{name: np.full(np.shape(getattr(robot, name)), TYPICAL_START[name](robot))})
        self.robot0 = robot
        self.layout: Layout = build_layout(spec.parameters, robot)
        scale = 1.0 if spec.torque.source == "effort" else np.asarray(spec.torque.torque_constant)
        self.data: Data = prepare(log, robot, spec.method, scale, offset_guess)
        self.names = self.layout.scalar_names()
        self.kinds = self.layout.kinds()
        self.owner = [name for name, size, _ in self.layout.entries for _ in range(size)]
        theta0, free, lower, upper, initial = [], [], [], [], []
        for name, size, kind in self.layout.entries:
            p = spec.parameters[name]
            if name == "time_offset":
                value = np.full(size, p.initial if offset_guess == 0.0 else offset_guess)
            else:
                value = np.asarray(getattr(robot, name), float)
                value = np.full(size, float(np.mean(value))) if size == 1 else np.broadcast_to(value, (size,))
            theta0.extend(transforms.to_internal(kind, value))
            initial.extend(np.asarray(value, float).tolist())
            free.extend([p.free] * size)
            lo = -np.inf if p.lower is None else (transforms.to_internal(kind, p.lower) if p.lower > 0 or kind != "log" else -np.inf)
            hi = np.inf if p.upper is None else transforms.to_internal(kind, p.upper)
            lower.extend([lo] * size)
            upper.extend([hi] * size)
        self.theta0 = np.array(theta0)
        self.initial_values = np.array(initial)
        self.free = np.array(free, bool)
        self.lower = np.array(lower, float)
        self.upper = np.array(upper, float)
        self.has_pose = self.data.arrays["kin_time"].shape[0] > 0 and self.data.arrays["kin_mask"].sum() > 0
        self.has_torque = self.data.arrays["dyn_torque"].shape[0] > 0 and self.data.arrays["dyn_mask"].sum() > 0
        self.device = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), self.data.arrays)
        self.sigma_xy = spec.noise.pose_position or 1e-3
        self.sigma_phi = spec.noise.pose_heading or 1e-3
        self.dyn_cov = self._assumed_dyn_cov() if spec.noise.torque else np.eye(3)
        self.use = {"kin": True, "dyn": True}
        self.row_kin = np.ones(self.data.arrays["kin_time"].shape[0])
        self.row_dyn = np.ones(self.data.arrays["dyn_torque"].shape[0])
        self.fixed_theta = self.theta0.copy()
        self.evaluations = 0
        self._cache = None

    # --- evaluation

    def raw(self, theta):
        """Unwhitened residuals and Jacobians at θ (P,), as numpy: (kin, dyn, J_kin, J_dyn)."""
        key = theta.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        (kin, dyn), (jk, jd) = residuals_and_jacobian(jnp.asarray(theta, jnp.float64), self.device, self.layout)
        out = tuple(np.asarray(x) for x in (kin, dyn, jk, jd))
        self.evaluations += 1
        self._cache = (key, out)
        return out

    def _assumed_dyn_cov(self) -> np.ndarray:
        a, rho = geometry_numpy(self.robot0)
        psi2 = float(np.mean(self.data.dyn_psi2)) if len(self.data.dyn_psi2) else 1.0
        return psi2 * (a / rho**2) @ a.T * self.spec.noise.torque**2

    def whitened(self, theta, parts=None):
        """(kin (B, m, 3), dyn (W, 3), J_kin (B, m, 3, P), J_dyn (W, 3, P)) whitened and row-weighted."""
        kin, dyn, jk, jd = parts if parts is not None else self.raw(theta)
        s = np.array([self.sigma_xy, self.sigma_xy, self.sigma_phi])
        wk = (self.row_kin * self.use["kin"])[:, None, None]
        kin_w = kin / s * wk
        jk_w = jk / s[:, None] * wk[..., None]
        chol = np.linalg.cholesky(self.dyn_cov)
        inv = np.linalg.inv(chol)
        wd = (self.row_dyn * self.use["dyn"])[:, None]
        dyn_w = dyn @ inv.T * wd
        jd_w = np.einsum("ij,wjp->wip", inv, jd) * wd[..., None]
        return kin_w, dyn_w, jk_w, jd_w

    def prior_rows(self, theta):
        """Prior residuals (K,) and Jacobian (K, P) for the free parameters that have a prior."""
        rows, jac = [], []
        for i, owner in enumerate(self.owner):
            p = self.spec.parameters[owner]
            if p.prior_mean is None or not self.free[i]:
                continue
            value = float(transforms.to_physical(self.kinds[i], theta[i]))
            row = np.zeros(len(theta))
            row[i] = float(transforms.physical_derivative(self.kinds[i], theta[i])) / p.prior_sd
            rows.append((value - p.prior_mean) / p.prior_sd)
            jac.append(row)
        return np.array(rows), np.array(jac).reshape(len(rows), len(theta))

    def evaluate(self, theta):
        """Whitened residual vector (M,) and Jacobian (M, P) at θ, priors included."""
        kin, dyn, jk, jd = self.whitened(theta)
        pr, pj = self.prior_rows(theta)
        p = len(theta)
        r = np.concatenate([kin.reshape(-1), dyn.reshape(-1), pr])
        j = np.concatenate([jk.reshape(-1, p), jd.reshape(-1, p), pj])
        return r, j

    def x0(self) -> np.ndarray:
        """The free internal parameters (F,) at the start (for scipy)."""
        return self.theta0[self.free].copy()

    def _full(self, x):
        theta = self.fixed_theta.copy()
        theta[self.free] = x
        return theta

    def residuals_numpy(self, x) -> np.ndarray:
        """Whitened residuals (M,) at the free internal parameters x (F,) (numpy in, numpy out)."""
        return self.evaluate(self._full(np.asarray(x, float)))[0]

    def jacobian_numpy(self, x) -> np.ndarray:
        """Their Jacobian (M, F) with respect to x (F,)."""
        return self.evaluate(self._full(np.asarray(x, float)))[1][:, self.free]

    def physical(self, theta) -> np.ndarray:
        """Physical values (P,) of θ (P,)."""
        return np.array([float(transforms.to_physical(k, t)) for k, t in zip(self.kinds, theta)])

    def robot(self, theta):
        robot, offset = unpack(jnp.asarray(theta), self.layout, jax.tree.map(jnp.asarray, self.data.arrays["geometry"]))
        return jax.tree.map(np.asarray, robot), float(offset)

    # --- noise

    def estimate_noise(self, theta, which=("kin", "dyn")):
        """Update each stream's noise from its residuals at θ (where the spec says "estimate")."""
        kin, dyn, _, _ = self.raw(theta)
        if "kin" in which and self.has_pose:
            mask = self.data.arrays["kin_mask"] * self.row_kin[:, None]
            counts = mask.sum(axis=1)
            dof = float(np.sum(np.maximum(counts[counts > 0] - 1, 0)))
            if dof > 0:
                if self.spec.noise.pose_position is None:
                    self.sigma_xy = math.sqrt(float(np.sum(kin[..., :2] ** 2 * mask[..., None])) / (2 * dof)) or 1e-12
                if self.spec.noise.pose_heading is None:
                    self.sigma_phi = math.sqrt(float(np.sum(kin[..., 2] ** 2 * mask)) / dof) or 1e-12
        if "dyn" in which and self.has_torque and self.spec.noise.torque is None:
            mask = self.data.arrays["dyn_mask"] * self.row_dyn
            count = float(mask.sum())
            if count > 3:
                cov = (dyn * mask[:, None]).T @ dyn / count
                cov = 0.5 * (cov + cov.T)
                scale = np.sqrt(np.maximum(np.diag(cov), 1e-300))
                self.dyn_cov = cov + 1e-10 * np.diag(scale**2)

    def solve(self, theta, free, stage, progress, max_iterations=None):
        huber = self.spec.method.huber_threshold if self.spec.method.loss == "huber" else None
        return levenberg_marquardt(
            self.evaluate, theta, free & self.free, self.lower, self.upper,
            max_iterations=max_iterations or self.spec.method.max_iterations,
            tolerance=self.spec.method.tolerance, huber=huber, progress=progress, stage=stage)


def _offset_guess(log, robot, search: float) -> float:
    """s, joint clock minus pose clock, maximising the match of wheel and pose world velocities.

    Every candidate offset on the grid is scored at once (a prefix-sum mean and variance per
    candidate, one interpolation per twist component), not in a Python loop.
    """
    if search <= 0 or log.pose is None or len(log.pose.time) < 10:
        return 0.0
    tw = np.asarray(log.joints.time, float)
    tp = np.asarray(log.pose.time, float)
    pose = np.asarray(log.pose.pose, float)
    speed = wheel_speed_signal(log.joints)
    k = wheel_matrix(robot)
    twist = speed @ np.linalg.pinv(k).T
    dt = float(np.median(np.diff(tp)))
    h = max(1, int(round(0.025 / dt)))
    rate = (pose[2 * h:] - pose[:-2 * h]) / (tp[2 * h:] - tp[:-2 * h])[:, None]
    tc, phi = tp[h:-h], pose[h:-h, 2]
    c, s = np.cos(phi), np.sin(phi)
    body = np.stack([c * rate[:, 0] + s * rate[:, 1], -s * rate[:, 0] + c * rate[:, 1], rate[:, 2]], axis=-1)
    keep = slice(None, None, max(1, len(tc) // 4000))
    tc, body = tc[keep], body[keep]
    step = min(0.002, search / 50)
    deltas = np.arange(-search, search + step / 2, step)
    query = tc[None, :] + deltas[:, None]  # (D, n): the same sums as the loop's tc[inside] + delta
    inside = (query > tw[0]) & (query < tw[-1])
    count = inside.sum(axis=1)
    # tc increases, so each delta's inside samples are one run [lo, lo + count): prefix sums give
    # the mean and variance of body over it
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
    cost = np.where(count >= 10, total / (3 * n[:, 0]), np.inf)
    if not np.any(np.isfinite(cost)):
        return 0.0
    return float(deltas[int(np.argmin(cost))])


def wheel_matrix(robot) -> np.ndarray:
    """The wheel Jacobian K (N, 3) of eq 1.9 in numpy float64, for host-side preparation."""
    a, rho = geometry_numpy(robot)
    return a.T / rho[:, None]


def _warm_start_dynamic(problem: Problem, theta, free):
    """Gauss–Newton in the physical dynamic parameters (the balance is linear in them but for M·η)."""
    mask = free & (problem.kinds == transforms.LOG)
    if not mask.any() or not problem.has_torque:
        return theta
    problem.use = {"kin": False, "dyn": True}
    theta = theta.copy()
    for _ in range(4):
        r, j = problem.evaluate(theta)
        value = np.exp(theta[mask])
        jn = j[:, mask] / value  # d r / d p
        step = np.linalg.lstsq(jn, -r, rcond=None)[0]
        new = np.maximum(value + step, 1e-3 * value)
        theta[mask] = np.clip(np.log(new), problem.lower[mask], problem.upper[mask])
    return theta


def _scores(problem: Problem, theta, with_blocks=False):
    """Time-ordered per-block scores of each stream (K, P) and the information (P, P)."""
    kin, dyn, jk, jd = problem.whitened(theta)
    huber = problem.spec.method.huber_threshold if problem.spec.method.loss == "huber" else None
    p = len(theta)
    wk = np.ones_like(kin) if huber is None else huber_weights(kin, huber)
    wd = np.ones_like(dyn) if huber is None else huber_weights(dyn, huber)
    # Kinematic scores per chunk of ``covariance_block`` seconds of pose samples (a nuisance block
    # may be longer: its samples' noise is independent, so its chunks' scores are too).
    chunk = _chunk_index(problem)
    per_sample = np.einsum("bjc,bjcp->bjp", kin * wk, jk).reshape(-1, p)
    s_kin_all = np.zeros((chunk.max() + 1 if chunk.size else 0, p))
    np.add.at(s_kin_all, chunk, per_sample)
    s_dyn = np.einsum("wc,wcp->wp", dyn * wd, jd)
    h = np.einsum("bjcp,bjc,bjcq->pq", jk, wk, jk) + np.einsum("wcp,wc,wcq->pq", jd, wd, jd)
    pr, pj = problem.prior_rows(theta)
    h_prior = pj.T @ pj if len(pr) else np.zeros((p, p))
    weight = (problem.data.arrays["kin_mask"] * problem.row_kin[:, None]).reshape(-1)
    used = np.zeros(len(s_kin_all))
    np.add.at(used, chunk, weight)
    keep_k = used > 0
    s_kin = s_kin_all
    keep_d = problem.data.arrays["dyn_mask"] * problem.row_dyn > 0
    if not with_blocks:
        return [s_kin[keep_k], s_dyn[keep_d]], h, h_prior
    a_all = np.einsum("bjcp,bjc,bjcq->bjpq", jk, wk, jk).reshape(-1, p, p)
    a_kin = np.zeros((len(s_kin_all), p, p))
    np.add.at(a_kin, chunk, a_all)
    a_kin = a_kin[keep_k]
    a_dyn = np.einsum("wcp,wc,wcq->wpq", jd[keep_d], wd[keep_d], jd[keep_d])
    return [s_kin[keep_k], s_dyn[keep_d]], h, h_prior, [a_kin, a_dyn]


def _chunk_index(problem: Problem) -> np.ndarray:
    """(B·m,) the covariance chunk of every kinematic sample, in time order."""
    times = problem.data.arrays["kin_time"].reshape(-1)
    if not times.size:
        return np.zeros(0, int)
    length = problem.spec.method.covariance_block
    block = np.repeat(np.arange(problem.data.arrays["kin_time"].shape[0]), problem.data.arrays["kin_time"].shape[1])
    # A chunk never spans two nuisance blocks.
    start = problem.data.arrays["kin_time"][:, 0][block]
    within = np.floor((times - start) / length).astype(int)
    key = block * (within.max() + 1) + within
    _, index = np.unique(key, return_inverse=True)
    return index


def _leverage_adjusted(scores, blocks, h_inv):
    """Scores (K, F) of each block as if it had been left out of the fit: (I − A_b H⁻¹)⁻¹ s_b.

    At the optimum the scores sum to zero, so their spread understates the noise by the share
    of the information each block carries (a few long kinematic blocks carry much of r's):
    this is the cluster jackknife (CR3) correction of the sandwich's meat.
    """
    if not len(scores):
        return scores
    eye = np.eye(scores.shape[1])
    return np.linalg.solve(eye[None] - blocks @ h_inv[None], scores[..., None])[..., 0]


def _covariance(problem: Problem, theta, free):
    method = problem.spec.method
    streams, h, h_prior, blocks = _scores(problem, theta, with_blocks=True)
    idx = np.nonzero(free)[0]
    hf = (h + h_prior)[np.ix_(idx, idx)]
    h_inv = np.linalg.pinv(hf)
    streams_f = [s[:, idx] for s in streams]
    if method.covariance != "gauss_newton":
        streams_f = [_leverage_adjusted(s, b[:, idx][:, :, idx], h_inv) for s, b in zip(streams_f, blocks)]
    if method.covariance == "gauss_newton":
        cov = np.linalg.pinv(hf)
        label = "Gauss–Newton (JᵀJ)⁻¹ with estimated noise"
    elif method.covariance == "bootstrap":
        block = method.hac_lag or max(auto_lag(len(s)) for s in streams_f if len(s))
        cov = block_bootstrap(hf, streams_f, 2 * block + 1, method.bootstrap_samples, method.seed)
        cov = cov + np.linalg.pinv(hf) @ h_prior[np.ix_(idx, idx)] @ np.linalg.pinv(hf)
        label = f"moving-block bootstrap of the scores, block {2 * block + 1}, {method.bootstrap_samples} samples"
    else:
        # Kinematic chunks (covariance_block s each) are independent when the pose noise is
        # white, and correlated only at their edges when it is filtered: lag 0. Adding lags to
        # few chunks whose scores sum to ~0 biases the meat low (by ~2L/K; measured 10 % on
        # 15 chunks). The dynamic windows overlap: Newey–West's automatic lag.
        lags = [method.hac_lag if method.hac_lag is not None else 0,
                method.hac_lag if method.hac_lag is not None else auto_lag(len(streams_f[1]))]
        # Impulse windows overlap their neighbours up to 3 hops (a quarter window each): those
        # lags' correlations count in full; SG samples overlap up to 1 hop.
        overlap = 3 if method.dynamic == "impulse" else 1
        flats = [0, overlap if method.hac_lag is None else 0]
        cov = sandwich(hf, streams_f, lags, h_prior[np.ix_(idx, idx)], flats)
        names = ("kinematic", "dynamic")
        label = "sandwich (leave-one-block-out scores), Newey–West lag " + ", ".join(
            f"{lag}{f' (flat to {flat})' if flat else ''} ({name})"
            for lag, flat, name, s in zip(lags, flats, names, streams_f) if len(s))
    return cov, hf, label


def _excitation(problem: Problem, robot):
    """(95th percentile of |yaw rate|, of |speed|) of the wheel-derived body twist (numpy)."""
    speed = wheel_speed_signal(problem.log.joints)
    twist = speed @ np.linalg.pinv(wheel_matrix(robot)).T
    return float(np.percentile(np.abs(twist[:, 2]), 95)), float(np.percentile(np.hypot(twist[:, 0], twist[:, 1]), 95))


def _warnings_for(direction: dict, problem: Problem, yaw_rate: float) -> str:
    top = sorted(direction.items(), key=lambda kv: -abs(kv[1]))
    names = [k for k, v in top if abs(v) > 0.2]
    if not problem.has_pose and any(n.startswith("wheel_radius") for n in names):
        return ("the log has no tracked pose: wheel radii, mass, inertia and friction can only be found "
                "up to a common scale (r–M–J ambiguity); add a pose track or fix the wheel radii")
    if not problem.has_torque and any(n.split("[")[0] in DYNAMIC for n in names):
        return "the log has no wheel torques: mass, inertia and friction cannot be identified"
    if "inertia" in names and yaw_rate < LOW_ROTATION:
        return (f"inertia: the log has almost no rotation (|φ̇| < {LOW_ROTATION} rad/s in 95 % of it, "
                f"{yaw_rate:.3f} rad/s); J cannot be identified and is not reported")
    if "time_offset" in names:
        return "time_offset: the log's motion is too smooth or too short to tell the clocks apart"
    combo = " and ".join(names[:4])
    if yaw_rate < LOW_ROTATION and "mass" in names:
        return (f"{combo}: without rotation the wheels' spin inertia and the mass act alike on the "
                "motion; they cannot be told apart (fix one of them)")
    return f"{combo}: the log does not excite this combination enough to identify it"


def _stream_stats(problem: Problem, theta, names):
    kin, dyn, _, _ = problem.raw(theta)
    out, series = [], {}
    km = problem.data.arrays["kin_mask"] > 0
    if problem.has_pose:
        xy = kin[..., :2][km]
        phi = kin[..., 2][km]
        for name, unit, values, sigma, assumed in (
            ("pose_position", "m", xy.reshape(-1), problem.sigma_xy, problem.spec.noise.pose_position),
            ("pose_heading", "rad", phi, problem.sigma_phi, problem.spec.noise.pose_heading),
        ):
            out.append(_stat(name, unit, values, sigma, assumed))
            series[f"residual/{name}"] = values / sigma
    if problem.has_torque:
        dm = problem.data.arrays["dyn_mask"] > 0
        force = dyn[dm][:, :2]
        moment = dyn[dm][:, 2]
        (fname, funit), (mname, munit) = names
        assumed = None
        if problem.spec.noise.torque is not None:
            assumed = float(np.sqrt(np.mean(np.diag(problem.dyn_cov)[:2])))
        out.append(_stat(fname, funit, force.reshape(-1), float(np.sqrt(np.mean(np.diag(problem.dyn_cov)[:2]))), assumed))
        out.append(_stat(mname, munit, moment, float(np.sqrt(problem.dyn_cov[2, 2])),
                         None if assumed is None else float(np.sqrt(problem.dyn_cov[2, 2]))))
        series[f"residual/{fname}"] = force.reshape(-1) / np.sqrt(np.mean(np.diag(problem.dyn_cov)[:2]))
        series[f"residual/{mname}"] = moment / np.sqrt(problem.dyn_cov[2, 2])
    return tuple(out), series


def _stat(name, unit, values, sigma, assumed):
    values = np.asarray(values, float)
    lag1 = 0.0
    if len(values) > 2 and np.std(values) > 0:
        lag1 = float(np.corrcoef(values[:-1], values[1:])[0, 1])
    return StreamResidual(name=name, unit=unit, count=int(len(values)), rms=float(np.sqrt(np.mean(values**2))) if len(values) else 0.0,
                          mean=float(np.mean(values)) if len(values) else 0.0, noise_estimate=float(sigma),
                          noise_assumed=assumed, lag1_autocorrelation=lag1)


def _plot_series(problem: Problem, robot, offset):
    """Measured and model wheel speeds and torques on the wheel clock (numpy; for the plots)."""
    from omnijax.signals import resample, savgol_coeffs

    joints = problem.log.joints
    t = np.asarray(joints.time, float)
    speed = wheel_speed_signal(joints)
    n = speed.shape[1]
    out = {"time": t, "wheel_speed_measured": speed}
    a, rho = geometry_numpy(robot)
    k = a.T / rho[:, None]
    model = np.full_like(speed, np.nan)
    log = problem.log
    if log.pose is not None and len(log.pose.time) > 15:
        tp = np.asarray(log.pose.time, float)
        q = np.asarray(log.pose.pose, float)
        dt = float(np.median(np.diff(tp)))
        win = max(5, int(round(0.1 / dt)) | 1)
        c = savgol_coeffs(win, 2, 1, dt)
        half = win // 2
        rate = np.full_like(q, np.nan)
        for i in range(3):
            rate[half:-half, i] = np.convolve(q[:, i], c[::-1], mode="valid")
        phi = q[:, 2]
        body = np.stack([np.cos(phi) * rate[:, 0] + np.sin(phi) * rate[:, 1],
                         -np.sin(phi) * rate[:, 0] + np.cos(phi) * rate[:, 1], rate[:, 2]], axis=-1)
        good = np.all(np.isfinite(body), axis=1)
        body_w = np.asarray(resample(tp[good], body[good], t, offset=-offset))
        inside = (t - offset >= tp[good][0]) & (t - offset <= tp[good][-1])
        model = np.where(inside[:, None], body_w @ k.T, np.nan)
    out["wheel_speed_model"] = model
    effort = np.asarray(joints.effort, float)
    scale = 1.0 if problem.spec.torque.source == "effort" else np.asarray(problem.spec.torque.torque_constant)
    torque = effort * scale
    out["torque_measured"] = torque
    dt_w = float(np.median(np.diff(t)))
    win = max(5, int(round(0.1 / dt_w)) | 1)
    if len(t) > win and np.all(np.isfinite(speed)):
        half = win // 2
        cs, cd = savgol_coeffs(win, 3, 0, dt_w), savgol_coeffs(win, 3, 1, dt_w)
        ws = np.full_like(speed, np.nan)
        wd = np.full_like(speed, np.nan)
        for i in range(n):
            ws[half:-half, i] = np.convolve(speed[:, i], cs[::-1], mode="valid")
            wd[half:-half, i] = np.convolve(speed[:, i], cd[::-1], mode="valid")
        kp = np.linalg.pinv(k)
        nu, dnu = ws @ kp.T, wd @ kp.T
        inertial = dnu + np.stack([-nu[:, 2] * nu[:, 1], nu[:, 2] * nu[:, 0], np.zeros(len(nu))], axis=-1)
        wrench = inertial * np.array([float(robot.mass), float(robot.mass), float(robot.inertia)])
        forces = wrench @ np.linalg.pinv(a).T
        g = 9.80665
        fric = float(robot.mass) * g * np.asarray(robot.rolling_friction) / n * np.tanh(ws / float(robot.friction_width)) \
            + np.asarray(robot.viscous_friction) * ws
        t_model = rho * forces + fric + np.asarray(robot.wheel_inertia) * wd
        # Add the measured torques' null-space part (internal forces that move nothing), so
        # model and measurement are comparable wheel by wheel for N > 3.
        f_meas = (torque - fric - np.asarray(robot.wheel_inertia) * wd) / rho
        null = np.eye(n) - np.linalg.pinv(a) @ a
        out["torque_model"] = t_model + rho * (f_meas @ null.T)
    else:
        out["torque_model"] = np.full_like(torque, np.nan)
    return out


def _stages(problem: Problem, theta, progress, timings, stage_prefix="", hold=None):
    """The kinematic and dynamic stages from θ (entries in ``hold`` stay put): (θ, joint free mask)."""
    free = problem.free.copy() if hold is None else problem.free & ~hold
    kin_free = np.array([o in KINEMATIC for o in problem.owner]) & free
    dyn_free = np.array([o in DYNAMIC for o in problem.owner]) & free
    if not problem.has_pose:
        kin_free[:] = False
    if not problem.has_torque:
        dyn_free[:] = False
    t0 = time.perf_counter()
    if kin_free.any():
        problem.use = {"kin": True, "dyn": False}
        sol = problem.solve(theta, kin_free, stage_prefix + "kinematic", progress)
        problem.estimate_noise(sol.theta, ("kin",))
        theta = sol.theta
    timings[stage_prefix + "kinematic"] = timings.get(stage_prefix + "kinematic", 0.0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    if dyn_free.any():
        theta = _warm_start_dynamic(problem, theta, dyn_free)
        problem.use = {"kin": False, "dyn": True}
        sol = problem.solve(theta, dyn_free, stage_prefix + "dynamic", progress)
        problem.estimate_noise(sol.theta, ("dyn",))
        theta = sol.theta
    timings[stage_prefix + "dynamic"] = timings.get(stage_prefix + "dynamic", 0.0) + time.perf_counter() - t0
    problem.use = {"kin": problem.has_pose, "dyn": problem.has_torque}
    joint_free = kin_free | dyn_free
    if not problem.has_pose and problem.has_torque:
        # The radii still enter the dynamics (ν = K⁺(r) ω, forces T/ρ): keep them free, so that
        # the information shows the r–M–J scale direction instead of hiding it behind a guess.
        joint_free |= np.array([o == "wheel_radius" for o in problem.owner]) & free
    return theta, joint_free


def _joint(problem: Problem, theta, free, progress, timings, stage_prefix=""):
    """Everything in ``free`` together, twice: the second time with the noise re-estimated."""
    t0 = time.perf_counter()
    problem.use = {"kin": problem.has_pose, "dyn": problem.has_torque}
    sol = problem.solve(theta, free, stage_prefix + "joint", progress)
    problem.estimate_noise(sol.theta)
    sol2 = problem.solve(sol.theta, free, stage_prefix + "joint", progress)
    problem.estimate_noise(sol2.theta)
    sol2.iterations += sol.iterations
    timings[stage_prefix + "joint"] = timings.get(stage_prefix + "joint", 0.0) + time.perf_counter() - t0
    return sol2


def _unidentified(problem: Problem, theta, free, threshold, yaw_rate):
    """(mask of parameters in unexcited directions, [direction dicts], [warnings]) at θ."""
    idx = np.nonzero(free)[0]
    bad = np.zeros(len(theta), bool)
    if not len(idx):
        return bad, [], []
    problem.use = {"kin": problem.has_pose, "dyn": problem.has_torque}
    _, h, h_prior = _scores(problem, theta)
    hf = (h + h_prior)[np.ix_(idx, idx)]
    scale = np.where(problem.kinds[idx] == transforms.IDENTITY, OFFSET_SCALE, 1.0)
    values, vectors, unexcited, _, _ = unexcited_directions(hf, scale, threshold)
    directions, texts = [], []
    for j in np.nonzero(unexcited)[0]:
        v = vectors[:, j]
        # Components at rounding level are not part of the direction.
        involved = np.abs(v) > 1e-6
        spread = v[involved] ** 2 / max(values[j], 1e-300)
        hit = idx[involved][spread > threshold**2]
        if not len(hit):
            continue
        bad[hit] = True
        direction = {problem.names[idx[i]]: float(v[i]) for i in range(len(idx)) if abs(v[i]) > 1e-3}
        directions.append({"eigenvalue": float(values[j]), "direction": direction})
        text = _warnings_for(direction, problem, yaw_rate)
        if text not in texts:
            texts.append(text)
    return bad, directions, texts


def fit(log, spec: FitSpec, *, progress=None) -> FitResult:
    """Identify the robot's parameters from a log.

    Arguments:
        log: an ``omnijax.logs.Log`` (wheel joint states with angles, speeds and efforts, and a
            tracked pose; either stream may be missing, and the report then says what that
            leaves unidentified).
        spec: a :class:`~omnijax.identify.FitSpec` (``load_spec``).
        progress: optional callable progress(stage, step, total, cost), called from the host
            between solver iterations.

    Returns:
        a :class:`~omnijax.identify.FitResult`.

    Raises:
        InputError: the log does not fit the spec (wheel count) or has nothing to fit.
    """
    with jax.enable_x64(True):
        return _fit(log, spec, progress)


def _fit(log, spec: FitSpec, progress, problem: Problem | None = None, prepare_s: float = 0.0) -> FitResult:
    """``fit``; with ``problem``, the log's preparation (offset guess, Problem) was done by the caller
    in ``prepare_s`` seconds (``fleet.fit_many`` checks every log before fitting any)."""
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    if problem is None:
        check_log_matches_spec(log, spec)  # before the offset search, which indexes wheels
        offset_spec = spec.parameters["time_offset"]
        guess = offset_spec.initial
        if offset_spec.free and log.pose is not None and log.joints is not None:
            guess = _offset_guess(log, spec.robot, spec.method.offset_search) if spec.method.offset_search > 0 else offset_spec.initial
        problem = Problem(log, spec, guess)
        if not problem.has_pose and not problem.has_torque:
            raise InputError(f"{log.source or 'log'}: neither a usable pose track nor wheel torques: nothing to fit")
    timings["prepare"] = time.perf_counter() - t0 + prepare_s
    t0 = time.perf_counter()
    problem.raw(problem.theta0)  # compiles (once per problem shape)
    timings["compile"] = time.perf_counter() - t0

    theta, joint_free = _stages(problem, problem.theta0.copy(), progress, timings)

    # --- identifiability: hold what the data cannot see (at their initial values), fit the rest
    yaw_rate, _ = _excitation(problem, problem.robot(theta)[0])
    identifiable = np.ones(len(theta), bool)
    unidentified_info: list[dict] = []
    warnings: list[str] = []
    threshold = spec.method.identifiable_threshold
    radius = np.array([o == "wheel_radius" for o in problem.owner])
    if not problem.has_pose and problem.has_torque and np.any(radius & problem.free):
        # Scaling every r_i by s scales the wheel-derived motion by s and so M, J by 1/s² and η by
        # s²; only the centripetal term (∝ s²) breaks this, weakly. Report the ambiguity (the
        # user can fix the radii to fit the rest) rather than numbers that ride on a guess.
        scaled = np.array([o in ("wheel_radius", "mass", "inertia", "rolling_friction", "viscous_friction")
                           for o in problem.owner]) & joint_free
        identifiable &= ~scaled
        warnings.append(_warnings_for({"wheel_radius[0]": 1.0}, problem, yaw_rate))
        unidentified_info.append({"eigenvalue": 0.0, "direction": {
            name: float(w) for name, w in zip(problem.names, np.where(radius, 1.0, np.where(
                np.isin(problem.owner, ["mass", "inertia"]), -2.0, np.where(
                    np.isin(problem.owner, ["rolling_friction"]), 2.0, 0.0))) / math.sqrt(15.0)) if w and scaled[problem.names.index(name)]}})
        theta = problem.theta0.copy()
        theta, _ = _stages(problem, theta, None, timings, stage_prefix="refit ", hold=~identifiable)
    joint_done = False
    for _ in range(5):
        bad, directions, texts = _unidentified(problem, theta, joint_free & identifiable, threshold, yaw_rate)
        if bad.any():
            unidentified_info.extend(directions)
            warnings.extend(t for t in texts if t not in warnings)
            identifiable &= ~bad
            theta = theta.copy()
            theta[~identifiable] = problem.theta0[~identifiable]
            theta, _ = _stages(problem, theta, None, timings, stage_prefix="refit ", hold=~identifiable)
            joint_done = False
            continue
        if joint_done:  # checked after the joint fit too
            break
        sol = _joint(problem, theta, joint_free & identifiable, progress, timings)
        theta = sol.theta
        joint_done = True
    if not joint_done:
        sol = _joint(problem, theta, joint_free & identifiable, progress, timings)
        theta = sol.theta
    if progress is not None:
        progress("covariance", 0, None, sol.cost)
    # --- validation: fit the first part, predict the rest (_validate restores every state it
    # changes, so it may run before the covariance)
    t0 = time.perf_counter()
    validation = None
    fraction = spec.method.validation_fraction
    free_final = joint_free & identifiable
    if fraction > 0 and free_final.any():
        validation = _validate(problem, theta, free_final, fraction, _stream_names(spec.method.dynamic), progress)
    timings["validation"] = time.perf_counter() - t0
    result = result_of(problem, theta, sol, joint_free, identifiable, unidentified_info, warnings,
                       problem.robot(theta), timings, validation)
    result.timings["total"] = time.perf_counter() - t_start
    return result


def result_of(problem: Problem, theta, sol, joint_free, identifiable, unidentified_info, warnings,
              robot_unpacked, timings, validation) -> FitResult:
    """The FitResult of a finished fit: covariance, estimates, stream statistics and plot series.

    Shared by ``fit`` and ``fleet.fit_many`` (which hands in its batched robots and validations).
    ``robot_unpacked`` is ``problem.robot(theta)``; ``validation`` is ``_validate``'s or None.
    """
    spec = problem.spec
    t0 = time.perf_counter()
    free_final = joint_free & identifiable
    idx = np.nonzero(free_final)[0]
    if len(idx):
        cov_theta, hf, label = _covariance(problem, theta, free_final)
        scale = np.where(problem.kinds[idx] == transforms.IDENTITY, OFFSET_SCALE, 1.0)
        values, vectors, unexcited, condition, _ = unexcited_directions(
            hf, scale, spec.method.identifiable_threshold)
        rank = int(np.sum(values > 1e-12 * max(float(values.max()), 1e-300)))
    else:
        cov_theta, label, condition, rank = np.zeros((0, 0)), "none (nothing identifiable)", math.inf, 0
    timings["covariance"] = time.perf_counter() - t0

    phys = problem.physical(theta)
    deriv = np.array([float(transforms.physical_derivative(k, t)) for k, t in zip(problem.kinds, theta)])
    cov = cov_theta * np.outer(deriv[idx], deriv[idx]) if len(idx) else cov_theta
    se_full = np.full(len(theta), np.nan)
    if len(idx):
        se_full[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300)) if len(idx) else np.zeros(0)
    corr = cov / np.outer(sd, sd) if len(idx) else cov
    initial = problem.initial_values
    phys = np.where(theta == problem.theta0, initial, phys)
    units = {name: PARAMETERS[name][0] for name in PARAMETERS}
    warnings = list(warnings)
    params = []
    for i, name in enumerate(problem.names):
        free_i = bool(problem.free[i])
        ident = bool(identifiable[i]) and (free_i is False or bool(joint_free[i]))
        if free_i and not joint_free[i]:
            what = "tracked pose" if problem.owner[i] in KINEMATIC else "wheel torques"
            warnings.append(f"{name}: the log has no {what} to fit it; held at its initial value")
        params.append(ParameterEstimate(
            name=name, value=float(phys[i]), standard_error=float(se_full[i]) if free_final[i] else None,
            initial=float(initial[i]), free=free_i, identifiable=ident, unit=units[problem.owner[i]]))

    robot, offset = robot_unpacked
    names = _stream_names(spec.method.dynamic)
    stream_stats, series = _stream_stats(problem, theta, names)
    series.update(_plot_series(problem, robot, offset))
    method = (f"{spec.method.dynamic} dynamic residuals (window {spec.method.dynamic_window} s) + kinematic "
              f"odometry blocks ({spec.method.kinematic_window} s), Levenberg–Marquardt, "
              f"{'Huber' if spec.method.loss == 'huber' else 'least squares'}")
    message = sol.message + "".join(f"; {note}" for note in problem.data.notes)
    return FitResult(
        parameters=tuple(params), robot=robot, free_names=tuple(problem.names[i] for i in idx),
        covariance=cov, correlation=corr, covariance_method=label, residuals=stream_stats,
        identifiability=Identifiability(rank=rank, n_free=int(joint_free.sum()), condition_number=float(condition),
                                        unidentified=tuple(unidentified_info), warnings=tuple(warnings)),
        converged=bool(sol.converged), iterations=int(sol.iterations), cost=float(sol.cost), message=message,
        method=method, validation=validation, timings=dict(timings), series=series)



def _set_kinematic_masks(problem: Problem, mask, out):
    """Swap the kinematic masks (host and device): ``mask`` fits the nuisances, ``out`` counts."""
    problem.data.arrays["kin_mask"], problem.data.arrays["kin_out"] = mask, out
    problem.device["kin_mask"] = jnp.asarray(mask, jnp.float64)
    problem.device["kin_out"] = jnp.asarray(out, jnp.float64)
    problem._cache = None


def _validate(problem: Problem, theta, free, fraction, names, progress):
    """Fit the first (1 − fraction) of the log, predict the rest: RMS next to the noise floor.

    Kinematic blocks that straddle the split keep their start pose fitted on the first part
    only, so the held-out samples are dead-reckoned forward from it (a prediction, not a refit).
    """
    data = problem.data
    kin_t = data.arrays["kin_time"]
    times = np.concatenate([kin_t.reshape(-1), data.dyn_window_time])
    t_lo, t_hi = float(np.min(times)), float(np.max(times))
    split = t_lo + (1 - fraction) * (t_hi - t_lo)
    saved = (problem.row_kin.copy(), problem.row_dyn.copy(), problem.sigma_xy, problem.sigma_phi,
             problem.dyn_cov.copy(), data.arrays["kin_mask"], data.arrays["kin_out"])
    mask = data.arrays["kin_mask"]
    early = mask * (kin_t < split)
    late = mask * (kin_t >= split)
    try:
        _set_kinematic_masks(problem, early, early)
        problem.row_dyn = (data.dyn_window_time < split).astype(float)
        problem.use = {"kin": problem.has_pose, "dyn": problem.has_torque}
        sol = problem.solve(theta, free, "validation", progress)
        problem.estimate_noise(sol.theta)
        _set_kinematic_masks(problem, early, late)
        kin, dyn, _, _ = problem.raw(sol.theta)
        streams = {}
        if problem.has_pose:
            hold = late > 0
            if hold.any():
                # Predicted samples carry their own noise and that of the fitted start pose.
                streams["pose_position"] = {"rms": float(np.sqrt(np.mean(kin[..., :2][hold] ** 2))),
                                            "noise_floor": float(problem.sigma_xy), "unit": "m"}
                streams["pose_heading"] = {"rms": float(np.sqrt(np.mean(kin[..., 2][hold] ** 2))),
                                           "noise_floor": float(problem.sigma_phi), "unit": "rad"}
        if problem.has_torque:
            hold = (data.dyn_window_time >= split) & (data.arrays["dyn_mask"] > 0)
            (fname, funit), (mname, munit) = names
            if hold.any():
                streams[fname] = {"rms": float(np.sqrt(np.mean(dyn[hold][:, :2] ** 2))),
                                  "noise_floor": float(np.sqrt(np.mean(np.diag(problem.dyn_cov)[:2]))), "unit": funit}
                streams[mname] = {"rms": float(np.sqrt(np.mean(dyn[hold][:, 2] ** 2))),
                                  "noise_floor": float(np.sqrt(problem.dyn_cov[2, 2])), "unit": munit}
    finally:
        (problem.row_kin, problem.row_dyn, problem.sigma_xy, problem.sigma_phi, problem.dyn_cov,
         mask_saved, out_saved) = saved
        _set_kinematic_masks(problem, mask_saved, out_saved)
    return {"fit_span_s": [t_lo, split], "predict_span_s": [split, t_hi], "streams": streams}
