"""Sweep throughput against tuned numpy and the core models, both rooflines, sharded scaling, chunked memory.

    python benchmarks/bench_sweep.py [--quick] [--full-scale]

Writes benchmarks/results/bench_sweep.json and benchmarks/results/sweep_throughput.png (with
``--quick``: bench_sweep_quick.json and sweep_throughput_quick.png) and prints the JSON. Units:
"samples" are robot-trajectory-samples (one robot at one time sample of one trajectory: N
wheel speeds and torques evaluated and reduced).

What is measured, all in this run on this machine (printed first: CPU model, SIMD flags,
caches, load, the XLA:CPU options detected for it):

1. Throughput of the jitted sweep kernel (``omnijax.sweep.core.chunk_kernel()``: per-robot
   coefficients, the fused per-(robot, trajectory) reductions and the per-robot summaries,
   compiled with ``core.CPU_COMPILER_OPTIONS``, which ``omnijax.cpu`` detects) for batches of
   1 … 1e7 samples, float32 and float64, 4-wheel robots. Compilation is timed apart; runs block
   on the outputs. A batch is T = 1000 samples × up to 100 trajectories × the rest in robots
   (``shape_for``); 1e4–1e6 again with robots first (up to 100 robots × the rest in
   trajectories). From 1e5 on, the same kernel with XLA's default emitters and with the other
   vector width (512-bit where the CPU lacks AVX-512, 256-bit where it has it).
2. numpy doing the same computation, written apart from the JAX code (its own coefficients),
   checked against the JAX result, two formulations, the fastest kept:
   - ``broadcast`` (the first baseline): broadcasting over robots × trajectories × wheels ×
     samples, chunked over robots at 4 M elements: 16–32 MB temporaries, streamed from memory.
   - ``chunked_matmul`` (per chunk budget and thread count): all robots' wheel speeds and the
     linear part of their torques from one (2 R N × 8) @ (8 × m) matmul of the trajectory
     features (viscous friction folded into the torque rows), then ω/ε, tanh, the friction
     term and the reductions in place, on chunks of whole trajectories (and of robots, when
     one trajectory's R robots overflow the budget) whose working set (4 N floats per
     robot-sample) fits a budget of 1/2, 1 or 2 L2 caches of one core, detected at run time.
     Threads: 1, and one per usable core over the chunks (numpy releases the GIL). Reductions
     run over the contiguous axis first (time, then wheels), which numpy vectorises.
   Every variant is measured at batches ≤ 1e6; at 1e7 the broadcast one and the chunked
   variant that was fastest at 1e6. JAX and numpy are timed in alternating rounds (best of
   each), so each ratio is measured back to back under the same load.
3. The core models on the same sweep (from 1e5 on), two ways, each jitted with the detected
   and with XLA's default options: "world", ``wheel_speeds_world`` and ``wheel_torques`` on the
   world-frame trajectories vmapped over robots and trajectories, then 7 jnp reductions (what a
   user composes); "body", ``wheel_speeds`` and ``wheel_torques_body`` on the kernel's shared
   body-frame features with the kernel's one variadic time reduction (only the physics differs
   from the fused kernel). The fastest of the four is what the fused kernel must beat to be
   kept (issue 14: by ≥ 1.5×).
4. Both rooflines (``_roofline``) of every row: bytes, with what the kernel must move per
   sample: the 9 trajectory features once per call (shared by its R robots: 9/R values per
   sample) and the 7 reductions per (robot, trajectory) over T samples; arithmetic:
   :func:`flops_per_sample` (counted below) against the FMA-loop peak of the dtype. The copy
   bandwidth is measured in this process, the peaks in this process (one thread) and in one
   child pinned to each CPU at once (summed: the machine's peak; the fastest: one core's, the
   ceiling of a kernel XLA runs on one thread), at the start and the end of the run, the best
   kept (``_roofline.best_peaks``). The binding roofline is the smaller one; every row also
   gives its fraction of one core's arithmetic peak.
5. Scaling of the sharded sweep over 1, 2 and 4 host devices (subprocesses with
   ``XLA_FLAGS=--xla_force_host_platform_device_count=K``), same sweep each time.
6. Peak resident memory (VmHWM of a fresh subprocess) of chunked sweeps of G geometries × 1000
   trajectories × 1000 samples for two G, and the extrapolation to G = 1e5 (memory and time).
7. The floating-point instructions XLA emitted for the kernel (vector against scalar, from its
   optimised LLVM IR; a child with ``--xla_dump_to``), in the full run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# numpy's matmuls here are (2RN × 8) @ (8 × m) per chunk; the chunked baseline threads over
# chunks itself, and OpenBLAS's own threads, woken per chunk, cost more than they gain
# (bench_models.py). Set before numpy loads, unless given.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import _roofline  # noqa: E402

import omnijax as oj  # noqa: E402
from omnijax.cpu import cpu_info  # noqa: E402
from omnijax.dynamics import wheel_torques_body  # noqa: E402
from omnijax.robot import STANDARD_GRAVITY, omni  # noqa: E402
from omnijax.sweep import Trajectories, core, stack_robots, trajectory_features  # noqa: E402

N_WHEELS = 4
FEATURES = 9
PAIR_OUTPUTS = 7
PREVIOUS_RUNS = 3  # earlier runs kept in bench_sweep.json
ROBOT_MAJOR_BATCHES = (10**4, 10**5, 10**6)  # 1e7 is 100 x 100 x 1000 either way
ALTERNATIVES_FROM = 10**5  # batches from which the other compiler options and the core models are timed

# FLOPs per robot-sample of core.pair_metrics (N wheels), by _roofline.FLOP_CONVENTION:
#   per wheel: ω = K ν 5 (1 mul + 2 FMA); the linear torque, 5 terms, 9; ω/ε 1; tanh (omnijax's
#   fast_tanh: clip 2, x² 1, numerator 6 FMA in float32 (9 in float64), denominator 3 FMA (9),
#   × x 1, division 1, |x| test, sign and select 4: 28 in float32, 45 in float64); + rolling ×
#   tanh 2 (FMA), + viscous × ω 2: 19 + TANH;
#   its reductions: |ω| and max 2, ω² accumulated 2 (FMA), |T| and max 2, T² 2, ω T into the
#   power 2 (FMA), |ω T| and its sum 2: 12;
#   per sample: max(P, 0) × w 2, |P|-sum × w 1, and the variadic time reduction's combine 7: 10.
TANH_FLOPS = {"float32": 28, "float64": 45}


def flops_per_sample(dtype_name: str, n_wheels: int = N_WHEELS) -> int:
    """FLOPs per robot-sample of the sweep kernel's maths (see above)."""
    return n_wheels * (19 + TANH_FLOPS[dtype_name] + 12) + 10


def bytes_per_sample(itemsize: int, robots: int, samples: int) -> float:
    """Bytes per robot-sample a streaming kernel must move: 9 features once per call, 7 reductions per pair."""
    return itemsize * (FEATURES / robots + PAIR_OUTPUTS / samples)


def machine() -> dict:
    description = _roofline.machine()
    description["xla_cpu_options"] = core.CPU_COMPILER_OPTIONS  # what the kernel was compiled with here
    return description


def machine_figures(quick: bool) -> dict:
    """Copy bandwidth and the peak FLOP/s of both dtypes (one thread here; every core in pinned children)."""
    return {"copy_bandwidth": _roofline.copy_bandwidth(), "peaks": _roofline.measure_peaks(3 if quick else 10)}


def best_figures(runs: list[dict]) -> dict:
    """The best bandwidth and peaks over the measurements of a run."""
    return {"bytes_per_s": max(r["copy_bandwidth"]["bytes_per_s"] for r in runs),
            **_roofline.best_peaks([r["peaks"] for r in runs])}


def make_robots(count: int, dtype):
    robots = [omni(N_WHEELS, 0.04 + 0.03 * i / max(count - 1, 1), 0.2, 10.0, rolling_friction=0.002,
                   wheel_inertia=2e-4, viscous_friction=1e-3) for i in range(count)]
    robot = stack_robots(robots)
    return jax.tree.map(lambda x: np.asarray(x, dtype), robot), np.ones((count, N_WHEELS), bool)


def make_trajectories(n: int, samples: int, dtype, seed=0) -> Trajectories:
    rng = np.random.default_rng(seed)
    shape = (n, samples, 3)
    traj = Trajectories(rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape), 0.01)
    return jax.tree.map(lambda x: np.asarray(x, dtype), traj)


def make_features(n: int, samples: int, dtype, seed=0) -> np.ndarray:
    traj = make_trajectories(n, samples, dtype, seed)
    return np.asarray(trajectory_features(jax.tree.map(jnp.asarray, traj)))


# ----------------------------------------------------------------------------- numpy baselines


def numpy_coefficients(robot) -> dict:
    """The kernel's per-robot constants in numpy (written apart from omnijax.sweep.core)."""
    alpha, delta = np.asarray(robot.wheel_angle), np.asarray(robot.roller_angle)
    beta = alpha + delta
    rho = np.asarray(robot.wheel_radius) * np.cos(delta)
    pos = np.asarray(robot.wheel_position)
    lever = pos[..., 0] * np.cos(beta) + pos[..., 1] * np.sin(beta)
    a = np.stack([-np.sin(beta), np.cos(beta), lever], axis=-2)  # (R, 3, N)
    pinv = np.swapaxes(np.linalg.solve(a @ np.swapaxes(a, -1, -2), a), -1, -2)  # (R, N, 3)
    k = np.swapaxes(a, -1, -2) / rho[..., None]
    b = np.stack([robot.mass, robot.mass, robot.inertia], axis=-1)[:, None, :]
    jw = np.asarray(robot.wheel_inertia)[..., None]
    g = rho[..., None] * pinv * b + jw * k
    w = np.concatenate([g, -jw * k[..., :2]], axis=-1)
    n = a.shape[-1]
    gravity = np.asarray(getattr(robot, "gravity", STANDARD_GRAVITY))  # the robots' g where they carry one
    roll = (np.asarray(robot.mass) * gravity / n)[:, None] * np.broadcast_to(
        np.asarray(robot.rolling_friction)[..., None] if np.ndim(robot.rolling_friction) == 1
        else robot.rolling_friction, k.shape[:2])
    visc = np.broadcast_to(np.asarray(robot.viscous_friction)[..., None] if np.ndim(robot.viscous_friction) == 1
                           else robot.viscous_friction, k.shape[:2])
    return {"k": k, "w": w, "roll": roll, "visc": visc, "inv": 1.0 / np.asarray(robot.friction_width)}


def numpy_sweep(c: dict, features: np.ndarray, chunk_elements=2**22) -> np.ndarray:
    """``broadcast``: per-(robot, trajectory) reductions (R, n, 7) by numpy broadcasting, chunked over robots."""
    n_robots, n_wheels = c["k"].shape[:2]
    n_traj, _, samples = features.shape
    f = features[None, :, None, :, :]  # (1, n, 1, 9, T)
    step = max(1, chunk_elements // (n_traj * n_wheels * samples))
    out = np.empty((n_robots, n_traj, PAIR_OUTPUTS), features.dtype)
    for start in range(0, n_robots, step):
        s = slice(start, start + step)
        k = c["k"][s][:, None, :, :, None]  # (r, 1, N, 3, 1)
        w = c["w"][s][:, None, :, :, None]
        omega = k[:, :, :, 0] * f[:, :, :, 0] + k[:, :, :, 1] * f[:, :, :, 1] + k[:, :, :, 2] * f[:, :, :, 2]
        torque = sum(w[:, :, :, i] * f[:, :, :, 3 + i] for i in range(5))
        torque += c["roll"][s][:, None, :, None] * np.tanh(omega * c["inv"][s][:, None, None, None])
        torque += c["visc"][s][:, None, :, None] * omega
        power = omega * torque  # (r, n, N, T)
        total = power.sum(axis=2)
        weight = features[None, :, 8, :]
        out[s, :, 0] = np.abs(omega).max(axis=(2, 3))
        out[s, :, 1] = (omega**2).sum(axis=(2, 3))
        out[s, :, 2] = np.abs(torque).max(axis=(2, 3))
        out[s, :, 3] = (torque**2).sum(axis=(2, 3))
        out[s, :, 4] = (np.maximum(total, 0.0) * weight).sum(axis=-1)
        out[s, :, 5] = (np.abs(power).sum(axis=2) * weight).sum(axis=-1)
        out[s, :, 6] = total.max(axis=-1)
    return out


class ChunkedMatmulSweep:
    """``chunked_matmul`` (module docstring): the per-(robot, trajectory) reductions (R, n, 7) of ``features``.

    Args:
        c: :func:`numpy_coefficients`; features: (n, 9, T) of the sweep (their layout is fixed
            once here: (8, n·T) rows for the matmul, (n, T) weights).
        budget: bytes of one chunk's working set; threads: worker threads over the chunks.
    """

    def __init__(self, c: dict, features: np.ndarray, budget: int, threads: int):
        dtype = features.dtype
        n_robots, n_wheels = c["k"].shape[:2]
        n_traj, _, samples = features.shape
        rows = n_robots * n_wheels
        matrix = np.zeros((2 * rows, 8), dtype)
        matrix[:rows, :3] = c["k"].reshape(rows, 3)
        matrix[rows:, :3] = (c["visc"][..., None] * c["k"]).reshape(rows, 3)
        matrix[rows:, 3:8] = c["w"].reshape(rows, 5)
        self.matrix = matrix.reshape(2, n_robots, n_wheels, 8)
        self.inverse_width = np.broadcast_to(np.asarray(c["inv"], dtype)[:, None, None], (n_robots, n_wheels, 1))
        self.rolling = np.asarray(c["roll"], dtype)[..., None]
        # The features as (8, n, T) and the weights as (n, T): a one-off layout of the inputs.
        self.features = np.ascontiguousarray(np.moveaxis(features[:, :8, :], 1, 0))
        self.weight = np.ascontiguousarray(features[:, 8, :])
        self.shape, self.dtype = (n_robots, n_wheels, n_traj, samples), dtype
        pair_bytes = samples * 4 * n_wheels * dtype.itemsize  # working set of one (robot, trajectory)
        pairs = max(1, int(budget) // pair_bytes)
        self.robot_step = min(n_robots, pairs)
        self.traj_step = max(1, pairs // self.robot_step)
        self.threads = int(threads)
        self.pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def _piece(self, robots: slice, trajs: slice, out: np.ndarray):
        _, n_wheels, _, samples = self.shape
        r = len(range(*robots.indices(self.shape[0])))
        t = len(range(*trajs.indices(self.shape[2])))
        x = self.features[:, trajs, :].reshape(8, t * samples)
        matrix = self.matrix[:, robots].reshape(2 * r * n_wheels, 8)
        result = (matrix @ x).reshape(2, r, n_wheels, t * samples)
        speeds, torques = result[0], result[1]
        smooth = speeds * self.inverse_width[robots]
        np.tanh(smooth, out=smooth)
        smooth *= self.rolling[robots]
        torques += smooth
        shape = (r, n_wheels, t, samples)
        block = out[robots, trajs]  # a view: written in place
        # Reductions over time (the contiguous axis) first, then over wheels.
        np.abs(speeds, out=smooth)
        block[..., 0] = smooth.reshape(shape).max(axis=3).max(axis=1)
        np.square(speeds, out=smooth)
        block[..., 1] = smooth.reshape(shape).sum(axis=3).sum(axis=1)
        np.abs(torques, out=smooth)
        block[..., 2] = smooth.reshape(shape).max(axis=3).max(axis=1)
        np.square(torques, out=smooth)
        block[..., 3] = smooth.reshape(shape).sum(axis=3).sum(axis=1)
        np.multiply(speeds, torques, out=smooth)  # wheel powers
        power = smooth.reshape(shape).sum(axis=1)  # (r, t, T)
        weight = self.weight[trajs]
        block[..., 6] = power.max(axis=2)
        np.maximum(power, 0.0, out=power)
        block[..., 4] = np.einsum("rtk,tk->rt", power, weight)
        np.abs(smooth, out=smooth)
        block[..., 5] = np.einsum("rtk,tk->rt", smooth.reshape(shape).sum(axis=1), weight)

    def __call__(self) -> np.ndarray:
        n_robots, _, n_traj, _ = self.shape
        out = np.empty((n_robots, n_traj, PAIR_OUTPUTS), self.dtype)
        pieces = [(slice(r, r + self.robot_step), slice(j, j + self.traj_step))
                  for r in range(0, n_robots, self.robot_step) for j in range(0, n_traj, self.traj_step)]
        if self.pool is None:
            for robots, trajs in pieces:
                self._piece(robots, trajs, out)
        else:
            list(self.pool.map(lambda piece: self._piece(*piece, out), pieces))
        return out


def chunk_budgets() -> tuple[dict, str]:
    """The chunked baseline's working-set budgets [bytes]: 1/2, 1 and 2 L2 caches of one core."""
    l2 = cpu_info().l2_bytes
    source = "detected L2"
    if l2 is None:
        l2, source = 256 * 2**10, "L2 not detected: 256 KiB taken"
    return {"L2/2": l2 // 2, "L2": l2, "2 L2": 2 * l2}, source


# ----------------------------------------------------------------------------- the core models


def _core_model_pairs(robot, pose, rate, accel, weight):
    """The 7 per-(robot, trajectory) reductions of :func:`core.pair_metrics` from the core models as
    a user composes them: ``wheel_speeds_world`` and ``wheel_torques`` on the world-frame
    trajectories, vmapped over robots and trajectories, then seven jnp reductions."""

    def pair(one_robot, p, r, a):
        speeds = oj.wheel_speeds_world(one_robot, p, r)  # (T, N)
        torques = oj.wheel_torques(one_robot, p, r, a)
        wheel_power = speeds * torques
        power = jnp.sum(wheel_power, axis=-1)
        return jnp.stack([jnp.max(jnp.abs(speeds)), jnp.sum(speeds**2), jnp.max(jnp.abs(torques)),
                          jnp.sum(torques**2), jnp.sum(jnp.maximum(power, 0.0) * weight),
                          jnp.sum(jnp.sum(jnp.abs(wheel_power), axis=-1) * weight), jnp.max(power)])

    return jax.vmap(lambda one: jax.vmap(lambda p, r, a: pair(one, p, r, a))(pose, rate, accel))(robot)


def _core_model_body_pairs(robot, features):
    """The same reductions from the core models on the sweep's shared body-frame features.

    What a sweep on the core physics does: ν and ν̇ = a − ω × ν come from the (n, 9, T) features
    computed once per trajectory (as the fused kernel's), the wheel speeds and torques from
    ``kinematics.wheel_speeds`` and ``dynamics.wheel_torques_body`` (their own constants, their
    own ``jnp.tanh`` smooth sign), and the seven reductions from one variadic ``lax.reduce``
    over time, as in :func:`core.pair_metrics`, so that only the physics differs.
    """

    def pair(one_robot, f):
        twist = f[0:3].T  # (T, 3)
        twist_rate = jnp.stack([f[3] - f[6], f[4] - f[7], f[5]], axis=-1)  # ν̇ = a − ω × ν
        speeds = oj.wheel_speeds(one_robot, twist)  # (T, N)
        torques = wheel_torques_body(one_robot, twist, twist_rate)
        wheel_power = speeds * torques
        power = jnp.sum(wheel_power, axis=-1)
        weight = f[8]
        operands = (jnp.max(jnp.abs(speeds), axis=-1), jnp.sum(speeds**2, axis=-1), jnp.max(jnp.abs(torques), axis=-1),
                    jnp.sum(torques**2, axis=-1), jnp.maximum(power, 0.0) * weight,
                    jnp.sum(jnp.abs(wheel_power), axis=-1) * weight, power)
        zero = jnp.zeros((), f.dtype)
        inits = (zero,) * 6 + (jnp.asarray(-jnp.inf, f.dtype),)

        def combine(a, b):
            return (jnp.maximum(a[0], b[0]), a[1] + b[1], jnp.maximum(a[2], b[2]), a[3] + b[3],
                    a[4] + b[4], a[5] + b[5], jnp.maximum(a[6], b[6]))

        return jnp.stack(jax.lax.reduce(operands, inits, combine, (0,)))

    return jax.vmap(lambda one: jax.vmap(lambda f: pair(one, f))(features))(robot)


# ----------------------------------------------------------------------------- throughput


def shape_for(batch: int, order: str = "trajectories") -> tuple[int, int, int]:
    """(robots, trajectories, samples) of a batch: T = 1000 samples, then up to 100 trajectories
    and the rest robots ("trajectories", the table's shape), or up to 100 robots first ("robots")."""
    samples = min(batch, 1000)
    first = min(batch // samples, 100)
    rest = batch // (samples * first)
    return (rest, first, samples) if order == "trajectories" else (first, rest, samples)


def _pairs_fn(robot, mask, features):
    coefficients = jax.vmap(core.wheel_coefficients)(robot, mask)
    return jax.vmap(lambda c: jax.vmap(lambda f: core.pair_metrics(c, f))(features))(coefficients)


def _cpu(options):
    return options if jax.default_backend() == "cpu" else None


# Compiled as the timed kernel is (the same XLA:CPU options), so the check covers its codegen.
_pairs_jit = jax.jit(_pairs_fn, compiler_options=_cpu(core.CPU_COMPILER_OPTIONS))


def other_width_options() -> tuple[str, dict]:
    """The detected options at the other vector width (informs the choice; see the module docstring)."""
    detected = core.CPU_COMPILER_OPTIONS
    if "xla_cpu_prefer_vector_width" in detected:
        return "detected_at_256_bit", {**detected, "xla_cpu_prefer_vector_width": 256}
    return "detected_plus_512_bit", {**detected, "xla_cpu_prefer_vector_width": 512}


def add_roofline(row: dict, dtype_name: str, figures: dict) -> None:
    """Both rooflines of a throughput row, and its fraction of one core's arithmetic ceiling."""
    itemsize = np.dtype(dtype_name).itemsize
    row["roofline"] = _roofline.roofline(row["jax_samples_per_s"], bytes_per_sample(itemsize, row["robots"], row["samples"]),
                                         flops_per_sample(dtype_name), figures["bytes_per_s"],
                                         figures[f"flops_per_s_{dtype_name}"])
    row["fraction_of_one_core_arithmetic_roofline"] = (
        row["jax_samples_per_s"] * flops_per_sample(dtype_name) / figures[f"flops_per_s_one_core_{dtype_name}"])


def throughput(batch: int, dtype, numpy_limit: int, order: str, figures: dict, quick: bool,
               numpy_choice: dict) -> dict:
    """One row: the kernel, its alternatives, the numpy variants and the core models at one batch."""
    name = np.dtype(dtype).name
    n_robots, n_traj, samples = shape_for(batch, order)
    robot, mask = make_robots(n_robots, dtype)
    trajectories = make_trajectories(n_traj, samples, dtype)
    features = np.asarray(trajectory_features(jax.tree.map(jnp.asarray, trajectories)))
    args = (robot, mask, features, np.asarray(np.inf, dtype), np.asarray(np.inf, dtype))
    device_args = jax.device_put(args)
    start = time.perf_counter()
    compiled = core.chunk_kernel().lower(*device_args).compile()
    compile_s = time.perf_counter() - start
    total = n_robots * n_traj * samples
    timed = {"jax": lambda: jax.block_until_ready(compiled(*device_args))}
    on_cpu = jax.default_backend() == "cpu"
    if on_cpu and batch >= (10**6 if quick else ALTERNATIVES_FROM):
        width_name, width_options = other_width_options()
        for label, options in (("xla_default_options", None), (width_name, width_options)):
            kernel = jax.jit(core._summary_only).lower(*device_args).compile(compiler_options=options)
            timed[f"jax/{label}"] = lambda kernel=kernel: jax.block_until_ready(kernel(*device_args))
        core_inputs = {
            "world": (_core_model_pairs, jax.device_put((robot, trajectories.pose, trajectories.rate,
                                                         trajectories.accel, features[0, 8]))),
            "body": (_core_model_body_pairs, jax.device_put((robot, features))),
        }
        for form, (function, inputs) in core_inputs.items():
            for label, options in (("detected", core.CPU_COMPILER_OPTIONS), ("xla_default", None)):
                kernel = jax.jit(function).lower(*inputs).compile(compiler_options=options)
                timed[f"core_models/{form}/{label}"] = (
                    lambda kernel=kernel, inputs=inputs: jax.block_until_ready(kernel(*inputs)))
    reference = None
    variants = {}
    if batch <= numpy_limit:
        coeffs = numpy_coefficients(robot)
        variants["broadcast"] = lambda: numpy_sweep(coeffs, features)
        budgets, _ = chunk_budgets()
        threads = (1,) if quick else sorted({1, _roofline.usable_cores()})
        choices = [(b, t) for b in budgets for t in threads]
        if batch > 10**6 and (name, order) in numpy_choice:
            choices = [numpy_choice[(name, order)]]  # the fastest chunked variant at 1e6
        elif quick:
            choices = [("L2", 1)]
        for label, count in choices:
            variants[f"chunked_matmul/{label}/threads={count}"] = ChunkedMatmulSweep(coeffs, features, budgets[label], count)
        reference = numpy_sweep(coeffs, features)
        timed.update({f"numpy/{v}": f for v, f in variants.items()})
    rounds = 2 if quick else (3 if batch >= 10**7 else 5)  # best of several: the machine is shared
    best = _roofline.interleaved_best(timed, rounds, min_seconds=0.05 if batch >= 10**6 else (0.1 if quick else 0.2))
    run_s = best["jax"]["s"]
    row = {"batch": total, "robots": n_robots, "trajectories": n_traj, "samples": samples, "compile_s": compile_s,
           "jax_s": run_s, "jax_samples_per_s": total / run_s, "jax_cpu_over_wall": best["jax"]["cpu_over_wall"]}
    add_roofline(row, name, figures)
    alternatives = {k.split("/", 1)[1]: total / v["s"] for k, v in best.items() if k.startswith("jax/")}
    if alternatives:
        row["jax_alternative_options_samples_per_s"] = alternatives
    core_rows = {k.split("/", 1)[1]: total / v["s"] for k, v in best.items() if k.startswith("core_models/")}
    if core_rows:
        core_best = max(core_rows, key=core_rows.get)
        row["core_models_samples_per_s"] = core_rows
        row["core_models_fastest"] = core_best
        row["fused_over_core_models"] = row["jax_samples_per_s"] / core_rows[core_best]
        pairs_core = {form: np.asarray(jax.jit(function)(*inputs)) for form, (function, inputs) in core_inputs.items()}
    if reference is not None:
        numpy_rows = {v: {"s": best[f"numpy/{v}"]["s"], "samples_per_s": total / best[f"numpy/{v}"]["s"],
                          "cpu_over_wall": best[f"numpy/{v}"]["cpu_over_wall"]} for v in variants}
        fastest = min(numpy_rows, key=lambda v: numpy_rows[v]["s"])
        row.update({"numpy": numpy_rows, "numpy_fastest": fastest, "numpy_s": numpy_rows[fastest]["s"],
                    "numpy_samples_per_s": numpy_rows[fastest]["samples_per_s"],
                    "speedup_vs_numpy": numpy_rows[fastest]["s"] / run_s,
                    "speedup_vs_numpy_broadcast": numpy_rows["broadcast"]["s"] / run_s})
        # The implementations agree (float32: single-precision sums over T samples).
        tolerance = 1e-3 if dtype == np.float32 else 1e-9
        scale = np.max(np.abs(reference), axis=(0, 1)) + 1e-30
        pairs = np.asarray(_pairs_jit(robot, mask, features))
        row["max_relative_difference_vs_numpy"] = float(np.max(np.abs(pairs - reference) / scale))
        assert row["max_relative_difference_vs_numpy"] < tolerance, row
        for v, f in variants.items():
            if v != "broadcast":
                difference = float(np.max(np.abs(f() - reference) / scale))
                numpy_rows[v]["max_relative_difference_vs_broadcast"] = difference
                assert difference < tolerance, (v, difference)
        if core_rows:
            # jnp.tanh in the core models against the kernel's fast_tanh: equal to rounding.
            row["core_models_max_relative_difference_vs_numpy"] = {
                form: float(np.max(np.abs(pairs - reference) / scale)) for form, pairs in pairs_core.items()}
            assert max(row["core_models_max_relative_difference_vs_numpy"].values()) < tolerance, row
        peak = np.asarray(compiled(*device_args)["peak_torque"])
        assert np.allclose(peak, reference[..., 2].max(axis=1), rtol=tolerance), "timed kernel != numpy"
    return row

# ----------------------------------------------------------------------------- subprocesses

SCALING_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np, jax
    sys.path.insert(0, sys.argv[1])
    from omnijax import omni
    from omnijax.sweep import evaluate, stack_robots, Trajectories
    n_robots, n_traj, samples = (int(v) for v in sys.argv[2:5])
    rng = np.random.default_rng(0)
    shape = (n_traj, samples, 3)
    traj = Trajectories(*(np.asarray(rng.normal(size=shape), np.float32) for _ in range(3)), np.float32(0.01))
    robots = stack_robots([omni(4, 0.04 + 1e-4 * i, 0.2, 10.0, rolling_friction=0.002) for i in range(n_robots)])
    evaluate(robots, traj, dtype=np.float32)  # compile
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        result = evaluate(robots, traj, dtype=np.float32)
        best = min(best, time.perf_counter() - start)
    print(json.dumps({"devices": result.devices, "seconds": best,
                      "samples_per_s": n_robots * n_traj * samples / best}))
    """
)

MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys, time
    import numpy as np, jax
    sys.path.insert(0, sys.argv[1])
    from omnijax.robot import Robot
    from omnijax.sweep import evaluate, sines
    n_robots, n_traj, samples, budget = (int(v) for v in sys.argv[2:6])
    def kib():
        # VmHWM: this process's own peak RSS. (ru_maxrss would also count the parent's peak,
        # which Linux carries over fork and exec.)
        try:
            with open("/proc/self/status") as status:
                return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
        except (OSError, StopIteration):
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    traj = sines(n_traj, (samples - 1) * 0.01, 0.01, dtype=np.float32)
    # G geometries built directly as a stacked pytree (4-wheel omni layouts, radius and distance
    # varying), as a large grid would be.
    radius = np.linspace(0.03, 0.08, n_robots, dtype=np.float32)
    theta = np.arange(4) * np.pi / 2
    distance = np.linspace(0.15, 0.25, n_robots, dtype=np.float32)[:, None]
    robot = Robot(
        wheel_position=np.stack([distance * np.cos(theta), distance * np.sin(theta)], -1).astype(np.float32),
        wheel_angle=np.broadcast_to(theta, (n_robots, 4)).astype(np.float32),
        wheel_radius=np.repeat(radius[:, None], 4, 1), roller_angle=np.zeros((n_robots, 4), np.float32),
        mass=np.full(n_robots, 10.0, np.float32), inertia=np.full(n_robots, 0.2, np.float32),
        rolling_friction=np.full(n_robots, 0.002, np.float32), wheel_inertia=np.full((n_robots, 4), 2e-4, np.float32),
        viscous_friction=np.full(n_robots, 1e-3, np.float32), friction_width=np.full(n_robots, 0.05, np.float32))
    before = kib()
    start = time.perf_counter()
    result = evaluate(robot, traj, dtype=np.float32, memory_budget=budget, progress=len(sys.argv) > 6)
    first = seconds = time.perf_counter() - start
    if len(sys.argv) <= 6:  # a second, compiled call gives the steady rate
        start = time.perf_counter()
        result = evaluate(robot, traj, dtype=np.float32, memory_budget=budget)
        seconds = time.perf_counter() - start
    print(json.dumps({"geometries": n_robots, "trajectories": n_traj, "samples": traj.samples,
                      "rss_before_sweep_MiB": before / 1024, "peak_rss_MiB": kib() / 1024,
                      "first_call_s": first, "seconds": seconds,
                      "samples_per_s": n_robots * n_traj * traj.samples / seconds,
                      "chunk_robots": min(n_robots, budget // (16 * n_traj * 4))}))
    """
)


def run_script(script: str, args: list, env_extra: dict | None = None, timeout: float = 900) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **(env_extra or {}))
    done = subprocess.run([sys.executable, "-c", script, str(ROOT), *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def full_scale(out: Path) -> int:
    """Run the 1e5-geometry sweep once in a subprocess (single call, compilation included)."""
    path = out / "bench_sweep.json"
    results = json.loads(path.read_text()) if path.is_file() else {"machine": machine(), "chunked_memory": {}}
    print("full-scale sweep: 100000 geometries x 1000 trajectories x 1000 samples", file=sys.stderr)
    row = run_script(MEMORY_SCRIPT, [100_000, 1000, 1000, 16 * 2**20, "once"], timeout=3600)
    row["load_average_end"] = os.getloadavg()
    row["source"] = _roofline.machine()["source"]
    out.mkdir(parents=True, exist_ok=True)
    results["chunked_memory"]["full_scale_run"] = row
    path.write_text(json.dumps(results, indent=1))
    print(json.dumps(row, indent=1))
    return 0


# ----------------------------------------------------------------------------- main


def plot(path: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7.5, 4.8))
    colours = {"float32": "tab:blue", "float64": "tab:orange"}
    for dtype, rows in results["throughput"].items():
        batch = [r["batch"] for r in rows]
        axis.loglog(batch, [r["jax_samples_per_s"] for r in rows], "o-", color=colours[dtype], label=f"omnijax {dtype}")
        numpy_rows = [r for r in rows if "numpy_samples_per_s" in r]
        axis.loglog([r["batch"] for r in numpy_rows], [r["numpy_samples_per_s"] for r in numpy_rows], "s--",
                    color=colours[dtype], alpha=0.6, label=f"numpy {dtype} (fastest variant)")
        axis.loglog(batch, [r["roofline"]["binding_samples_per_s"] for r in rows], ":", color=colours[dtype],
                    label=f"binding roofline {dtype}")
        first = results.get("throughput_robots_first", {}).get(dtype, [])
        if first:
            axis.loglog([r["batch"] for r in first], [r["jax_samples_per_s"] for r in first], "^-.",
                        color=colours[dtype], alpha=0.8, label=f"omnijax {dtype}, robots first")
    m = results["machine"]
    axis.set_xlabel("batch (robot-trajectory-samples per call)")
    axis.set_ylabel("robot-trajectory-samples / s")
    flags = " ".join(m.get("simd_flags") or ["?"])
    axis.set_title(f"sweep throughput, {m['cpu_model']} ({flags}), {m['usable_cores']} cores, "
                   f"load {m['load_average'][0] if m.get('load_average') else '?'}", fontsize=9)
    axis.grid(alpha=0.3, which="both")
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def emitted_code() -> dict | None:
    """FP instructions XLA emits for the float32 kernel at 10 × 100 × 1000 (a child with the IR dump on)."""
    counts = _roofline.dump_and_count([sys.executable, __file__, "--emit"], ["jit__summary_only"])
    return None if counts is None else counts["jit__summary_only"][:2]


def compile_only() -> None:
    """Compile the float32 kernel at 10 × 100 × 1000 with the detected options (the child of :func:`emitted_code`)."""
    robot, mask = make_robots(10, np.float32)
    features = jax.ShapeDtypeStruct((100, FEATURES, 1000), jnp.float32)
    limit = jax.ShapeDtypeStruct((), jnp.float32)
    core.chunk_kernel().lower(robot, mask, features, limit, limit).compile()


def fastest_chunked(row: dict) -> tuple[str, int] | None:
    """(budget label, threads) of the fastest chunked numpy variant of a row."""
    chunked = {v: r for v, r in row.get("numpy", {}).items() if v.startswith("chunked_matmul/")}
    if not chunked:
        return None
    _, label, threads = min(chunked, key=lambda v: chunked[v]["s"]).split("/")
    return label, int(threads.removeprefix("threads="))


def targets(results: dict) -> dict:
    """Issue 14's targets, at batch ≥ 1e6 (both shapes, both dtypes): ≥ 10× the fastest numpy, ≥ 50 % of the binding roofline."""
    rows = {f"{name}/{order}": [r for r in series[name] if r["batch"] >= 10**6]
            for order, series in (("trajectories_first", results["throughput"]),
                                  ("robots_first", results["throughput_robots_first"])) for name in series}
    out = {"goal": {"speedup_vs_numpy": 10.0, "fraction_of_binding_roofline": 0.5, "fused_over_core_models": 1.5}}
    for key, selected in rows.items():
        out[key] = {str(r["batch"]): {"speedup_vs_numpy": r.get("speedup_vs_numpy"),
                                      "fraction_of_binding_roofline": r["roofline"]["fraction_of_binding_roofline"],
                                      "binding": r["roofline"]["binding"],
                                      "fused_over_core_models": r.get("fused_over_core_models")} for r in selected}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="batches 1, 1e2, 1e4, 1e5, 1e6 (robots first: 1e6), the alternatives at 1e6 only, "
                             "one chunked numpy variant, 2 rounds, 1 and 2 devices (about 2 minutes on 2 cores)")
    parser.add_argument("--out", default=str(HERE / "results"), help="results folder")
    parser.add_argument("--full-scale", action="store_true",
                        help="only run the whole 1e5 × 1000 × 1000 chunked sweep once (about 10 min on 2 "
                             "cores) and add it to the existing bench_sweep.json")
    parser.add_argument("--emit", action="store_true", help=argparse.SUPPRESS)  # compile only (IR dump child)
    args = parser.parse_args(argv)
    if args.emit:
        compile_only()
        return 0
    if args.full_scale:
        return full_scale(Path(args.out))
    quick = args.quick
    log = lambda *a: print(*a, file=sys.stderr, flush=True)
    results = {"quick": quick, "machine": machine(), "throughput": {}, "throughput_robots_first": {}}
    log(_roofline.describe_machine(results["machine"]))
    measured = [machine_figures(quick)]
    figures = best_figures(measured)
    log(f"copy {figures['bytes_per_s'] / 1e9:.1f} GB/s, peak float32 {figures['flops_per_s_float32'] / 1e9:.0f} "
        f"GFLOP/s ({figures['flops_per_s_one_core_float32'] / 1e9:.0f} one core), float64 "
        f"{figures['flops_per_s_float64'] / 1e9:.0f} GFLOP/s ({figures['flops_per_s_one_core_float64'] / 1e9:.0f} one core)")

    batches = [1, 100, 10**4, 10**5, 10**6] if quick else [1, 10, 100, 10**3, 10**4, 10**5, 10**6, 10**7]
    robots_first = (10**6,) if quick else ROBOT_MAJOR_BATCHES
    numpy_limit = 10**6 if quick else 10**7
    numpy_choice = {}
    for name, dtype in (("float32", np.float32), ("float64", np.float64)):
        with jax.enable_x64(dtype == np.float64):

            def series(sizes, order):
                rows = []
                for batch in sizes:
                    row = throughput(batch, dtype, numpy_limit, order, figures, quick, numpy_choice)
                    row["load_average"] = _roofline.load_average()
                    if row["batch"] == 10**6 and fastest_chunked(row):
                        numpy_choice[(name, order)] = fastest_chunked(row)
                    rows.append(row)
                    roof = row["roofline"]
                    log(f"{name} batch {row['batch']:>9} ({row['robots']} x {row['trajectories']} x "
                        f"{row['samples']}): {row['jax_samples_per_s']:.3g}/s, {roof['binding']} roofline "
                        f"{roof['fraction_of_binding_roofline']:.0%}"
                        + (f", numpy {row['numpy_samples_per_s']:.3g}/s ({row['speedup_vs_numpy']:.1f}x, "
                           f"{row['numpy_fastest']})" if "numpy_samples_per_s" in row else "")
                        + (f", {row['fused_over_core_models']:.2f}x the core models" if "fused_over_core_models" in row else "")
                        + f", load {row['load_average'][0]}")
                return rows

            results["throughput"][name] = series(batches, "trajectories")
            # The same batch sizes with robots first: a call then reuses each trajectory's
            # features across its robots (with one robot, the trajectory-major 1e5 streams them).
            results["throughput_robots_first"][name] = series(robots_first, "robots")

    scaling_shape = (128, 64, 1000) if quick else (256, 100, 1000)
    results["sharded_scaling"] = {"shape": scaling_shape, "rows": []}
    for count in (1, 2) if quick else (1, 2, 4):  # --quick: within its 2 minutes
        row = run_script(SCALING_SCRIPT, list(scaling_shape),
                         {"XLA_FLAGS": f"--xla_force_host_platform_device_count={count}"})
        row["load_average"] = _roofline.load_average()
        results["sharded_scaling"]["rows"].append(row)
        log(f"sharded over {count} host devices: {row['samples_per_s']:.3g} samples/s")

    fractions = (32, 128) if quick else (256, 1024, 8192)
    # 65 (quick) or 262 robots per chunk at 1000 trajectories: the larger runs take 2, 4 or 32 chunks.
    budget = (4 if quick else 16) * 2**20
    memory_rows = []
    for geometries in fractions:
        row = run_script(MEMORY_SCRIPT, [geometries, 1000, 1000, budget])
        memory_rows.append(row)
        log(f"chunked sweep {geometries} x 1000 x 1000: peak RSS {row['peak_rss_MiB']:.0f} MiB, {row['seconds']:.1f} s")
    largest = memory_rows[-1]
    target = 10**5
    per_geometry_bytes = 4 * (2 * 4 + 4 * 6 + 6) + 4 * 9  # host leaves of one 4-wheel robot + its 9 results
    results["chunked_memory"] = {
        "rows": memory_rows,
        "memory_budget_bytes": budget,
        "extrapolation_to_1e5_geometries": {
            "geometries": target,
            "samples": target * 1000 * largest["samples"],
            "peak_rss_MiB": largest["peak_rss_MiB"] + (target - largest["geometries"]) * per_geometry_bytes / 2**20,
            "seconds": target * 1000 * largest["samples"] / largest["samples_per_s"],
            "reasoning": "Per chunk the sweep holds the trajectory features (1000 × 9 × 1000 floats) and "
                         "one chunk's (robot, trajectory) arrays, both independent of G; only the host "
                         "robot leaves and the per-robot results grow with G (≈ 200 bytes per geometry). "
                         "The time is the sample count over the measured throughput of the largest run.",
        },
    }
    if not quick:
        results["emitted_code_float32_10x100x1000"] = emitted_code()
    if not quick:
        measured.append(machine_figures(quick))
    figures_end = best_figures(measured)
    results["machine_figures"] = {"measurements": measured, "best_at_start": figures, "best": figures_end,
                                  "flop_convention": _roofline.FLOP_CONVENTION,
                                  "note": "the rows' rooflines use best: the best of the start and end measurements"}
    for series in (results["throughput"], results["throughput_robots_first"]):
        for name, rows in series.items():
            for row in rows:
                add_roofline(row, name, figures_end)
    base = results["sharded_scaling"]["rows"][0]["samples_per_s"]
    for row in results["sharded_scaling"]["rows"]:
        row["speedup"] = row["samples_per_s"] / base
        robots = scaling_shape[0]
        row["roofline"] = _roofline.roofline(row["samples_per_s"], bytes_per_sample(4, robots, scaling_shape[2]),
                                             flops_per_sample("float32"), figures_end["bytes_per_s"],
                                             figures_end["flops_per_s_float32"])
    results["machine"]["load_average_end"] = _roofline.load_average()
    results["targets"] = targets(results)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # A --quick run writes beside the full one, never over it.
    stem = "bench_sweep_quick" if quick else "bench_sweep"
    path = out / f"{stem}.json"
    if path.is_file():
        # Keep the history: the last runs' figures, and the (5-minute) --full-scale run.
        earlier = json.loads(path.read_text())
        kept = {k: earlier[k] for k in ("quick", "machine", "bandwidth", "roofline", "machine_figures", "throughput",
                                        "throughput_robots_first", "sharded_scaling", "targets", "note")
                if k in earlier}
        results["previous_runs"] = ([kept] + earlier.get("previous_runs", []))[:PREVIOUS_RUNS]
        if "full_scale_run" in earlier.get("chunked_memory", {}):
            results["chunked_memory"]["full_scale_run"] = earlier["chunked_memory"]["full_scale_run"]
    path.write_text(json.dumps(results, indent=1))
    plot(out / ("sweep_throughput_quick.png" if quick else "sweep_throughput.png"), results)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
