"""Throughput of the core models against tuned numpy, both rooflines, and the gradient's cost.

Measures, in one run on this machine, for a 4-wheel omni robot (rolling friction, wheel
inertia) in float32 at 1000 × 1000 and 4096 × 1000 samples (``--quick``: the first only):

* samples/s of ``wheel_speeds_world`` and ``wheel_torques``, jitted (compile timed apart), with
  the XLA:CPU options :func:`omnijax.cpu.xla_cpu_options` detects for this CPU ("detected"),
  and, to inform that choice, XLA's defaults and the other vector width (512-bit where the CPU
  lacks AVX-512, 256-bit where it has it);
* samples/s of numpy doing the same maths, every variant below, the fastest one kept;
* both rooflines (``_roofline``): bytes (the inputs read and the N outputs written per sample)
  against the copy bandwidth (measured in this process, on one thread and on one per core), and
  arithmetic (:func:`flops_per_sample`, counted below) against the float32 peak of an FMA loop
  (in this process, and one child pinned to each CPU at once: their sum is the machine's peak), both at the start and the
  end of the run (best of each); the binding one is reported, with the fraction of one core's
  peak beside it;
* ``jax.grad`` of Σ ω² and of Σ T² over every robot parameter, against the forward pass;
* a profile: process CPU time over wall time of each timed call (the cores it kept busy), the
  FLOP rate reached, and the floating-point instructions XLA emitted for each kernel (vector
  against scalar, from its optimised LLVM IR, in a child process with ``--xla_dump_to``).

The numpy baselines, and how they were tuned (all measured in every run, the fastest kept):

* ``stacked``: the equations on whole arrays, one ufunc per term and small stacked matmuls
  (the first baseline): every temporary is a 4–16 M-element array streamed through memory.
* ``chunked_matmul`` (per chunk size and thread count): the maths as matmuls on chunks that fit
  the L2 cache detected at run time. Speeds: the rotation folds into the matrix, ω =
  [c ẋ, s ẏ, s ẋ, c ẏ, φ̇] @ M (5 × N), c, s = cos φ, sin φ. Torques: one (2N × 8) @ (8 × m)
  matmul of the features [ν, a, ω_z v_y, ω_z v_x] (ν the body twist, a the body-frame
  acceleration) gives the wheel speeds (first N rows, viscous friction folded into the torque
  rows) and the torques' linear part together; then ω/ε, tanh, × M g η / N and the sum, each in
  place on the chunk. Written per chunk into a fresh output (the function returns a new array,
  as the jitted one does). Chunk candidates: the chunks whose working set (bytes per sample
  below) fills 1/2, 1, 2 and 4 L2 caches of one core (:data:`CHUNK_L2_FRACTIONS`). Threads: 1,
  and one per usable core over contiguous runs of chunks (numpy releases the GIL in ufuncs and
  matmul).
  OpenBLAS is held to one thread (``OPENBLAS_NUM_THREADS=1``, set before numpy loads unless
  given): its threads woke for every (8 × 8) @ (8 × 8192) chunk matmul and made the whole
  chunk 13× slower on the loaded 2-core machine (6.4 ms against 0.49 ms).

On this project's 2-core AMD EPYC (AVX2, 512 KiB L2 per core; load 6–8 from other jobs), the
chunked matmul beat the stacked arrays 1.4× (speeds, 1e6 samples) to 2.3× (4.1e6), and 4.8–6.5×
(torques); the fastest chunks were 2–4 L2 caches' worth (8–30 Ki samples), and one thread and
two were within the load's noise of each other (the fastest was one thread in 6 of 8 rows).
JAX and numpy are timed in alternating rounds (best of each), so a ratio is
measured back to back under the same load.

glibc's allocator changes the figures: arrays above 32 MB are mmap'ed and returned to the OS
on free, so every call page-faults its 16–65 MB output afresh (a 4.1e6-sample output is 65 MB;
a 1e6-sample one, 16 MB, is reused from the heap). A long-running estimator reuses its
buffers; ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=<large>`` makes a process do so. The full
run repeats itself in a child process with that environment (``--allocator reuse``), handing
it the parent's bandwidth and peak figures.

Usage: python benchmarks/bench_models.py [--quick] [--trajectories 1000 4096] [--samples 1000] [--repeats 7]
Writes benchmarks/results/bench_models.json (keeping the three runs before it under
``previous_runs``; --quick: bench_models_quick.json) and prints it.
"""

from __future__ import annotations

import os

# Before numpy loads (module docstring: the chunked baselines thread over chunks themselves).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _roofline  # noqa: E402

import omnijax as oj  # noqa: E402
from omnijax.cpu import cpu_info, xla_cpu_options  # noqa: E402

GRAVITY = 9.80665
REUSE_ENVIRONMENT = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}
ITEMSIZE = 4  # float32
PREVIOUS_RUNS = 3  # earlier runs kept in bench_models.json

# FLOPs per sample of each model's maths (N wheels), by _roofline.FLOP_CONVENTION:
#   sin and cos of φ (omnijax._ops, Cody–Waite float32): k = round(2φ/π) 2, three-part
#     reduction 6, r² 1, sin polynomial 7, cos polynomial 9, quadrant k mod 4 4, the swap and
#     sign selections 13: SINCOS = 42;
#   a planar rotation (c x − s y, s x + c y): 6; the heading's negation: 1;
#   a row of (N, 3) @ (3,): 1 mul + 2 FMA = 5 per wheel;
#   tanh (XLA's float32 rational function): clamp 2, x² 1, numerator 6 FMA 12 and × x 1,
#     denominator 3 FMA 6, division 1, the |x| test and select 3: TANH = 26.
# wheel_speeds_world: 1 + SINCOS + 6 + 5 N.
# wheel_torques: 1 + SINCOS + 2 rotations 12 + the ω × ν terms 2 FMA 4, then per wheel forces,
#   speeds and accelerations 15, ω/ε 1, tanh, × M g η / N 1, + viscous ω (FMA) 2, ρ f +
#   friction + J_w ω̇ 4: 1 + SINCOS + 16 + N (23 + TANH) = 59 + 49 N.
SINCOS_FLOPS, TANH_FLOPS = 42, 26


def flops_per_sample(name: str, n_wheels: int) -> int:
    """FLOPs of one sample of ``name`` ("wheel_speeds_world" or "wheel_torques") for N wheels (see above)."""
    if name == "wheel_speeds_world":
        return 1 + SINCOS_FLOPS + 6 + 5 * n_wheels
    return 1 + SINCOS_FLOPS + 12 + 4 + n_wheels * (15 + 1 + TANH_FLOPS + 1 + 2 + 4)


def bytes_per_sample(name: str, n_wheels: int) -> int:
    """Bytes a streaming kernel moves per sample: pose, rate (and accel) in, N wheel values out."""
    inputs = 2 if name == "wheel_speeds_world" else 3
    return ITEMSIZE * (3 * inputs + n_wheels)


# ----------------------------------------------------------------------------- numpy baselines


def numpy_constants(robot) -> dict:
    """The robot's per-wheel constants for the numpy baselines (float64 maths, float32 results)."""
    beta = np.asarray(robot.wheel_angle + robot.roller_angle, np.float64)
    rho = np.asarray(robot.wheel_radius, np.float64) * np.cos(np.asarray(robot.roller_angle, np.float64))
    n = rho.shape[0]
    position = np.asarray(robot.wheel_position, np.float64)
    lever = position[:, 0] * np.cos(beta) + position[:, 1] * np.sin(beta)
    matrix = np.stack([-np.sin(beta), np.cos(beta), lever])  # A (3, N)
    jacobian = matrix.T / rho[:, None]  # K (N, 3)
    inertia = np.array([float(robot.mass), float(robot.mass), float(robot.inertia)])
    distribution = matrix.T @ np.linalg.inv(matrix @ matrix.T) * inertia  # A⁺ B (N, 3)
    wheel_inertia = np.broadcast_to(np.asarray(robot.wheel_inertia, np.float64), (n,))
    gravity = float(getattr(robot, "gravity", GRAVITY))  # the robot's g where it carries one
    rolling = float(robot.mass) * gravity / n * np.broadcast_to(np.asarray(robot.rolling_friction, np.float64), (n,))
    viscous = np.broadcast_to(np.asarray(robot.viscous_friction, np.float64), (n,))
    # ω = [c ẋ, s ẏ, s ẋ, c ẏ, φ̇] @ speeds_matrix: v_x = c ẋ + s ẏ, v_y = c ẏ − s ẋ.
    speeds_matrix = np.stack([jacobian[:, 0], jacobian[:, 0], -jacobian[:, 1], jacobian[:, 1], jacobian[:, 2]])
    # [ω; linear torque] = torques_matrix @ [v_x, v_y, ω_z, a_x, a_y, α, ω_z v_y, ω_z v_x].
    torques_matrix = np.zeros((2 * n, 8))
    torques_matrix[:n, :3] = jacobian
    torques_matrix[n:, :3] = viscous[:, None] * jacobian
    torques_matrix[n:, 3:6] = rho[:, None] * distribution + wheel_inertia[:, None] * jacobian
    # J_w K ν̇ with ν̇ = a − ω × ν = (a_x + ω_z v_y, a_y − ω_z v_x, α):
    torques_matrix[n:, 6] = wheel_inertia * jacobian[:, 0]
    torques_matrix[n:, 7] = -wheel_inertia * jacobian[:, 1]
    as32 = lambda value: np.ascontiguousarray(value, np.float32)
    return {"jacobian": as32(jacobian), "distribution": as32(distribution), "rho": as32(rho),
            "rolling": as32(rolling), "viscous": as32(viscous), "wheel_inertia": as32(wheel_inertia),
            "inverse_width": np.float32(1.0 / float(robot.friction_width)), "inertia": as32(inertia),
            "speeds_matrix": as32(speeds_matrix), "torques_matrix": as32(torques_matrix), "n": n}


def numpy_stacked(constants: dict):
    """(speeds, torques): the equations on whole arrays, stacked, as first written (the first baseline)."""
    jacobian, distribution, rho = constants["jacobian"], constants["distribution"] / constants["inertia"], constants["rho"]
    inertia, rolling, viscous = constants["inertia"], constants["rolling"], constants["viscous"]
    wheel_inertia, inverse_width = constants["wheel_inertia"], constants["inverse_width"]

    def to_body(pose, vector):
        cos, sin = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        return np.stack([cos * vector[..., 0] + sin * vector[..., 1],
                         -sin * vector[..., 0] + cos * vector[..., 1], vector[..., 2]], -1)

    def speeds(pose, rate):
        return to_body(pose, rate) @ jacobian.T

    def torques(pose, rate, accel):
        twist = to_body(pose, rate)
        inertial = to_body(pose, accel)
        coriolis = np.stack([-twist[..., 2] * twist[..., 1], twist[..., 2] * twist[..., 0],
                             np.zeros_like(twist[..., 0])], -1)
        wheel_speeds = twist @ jacobian.T
        wheel_accel = (inertial - coriolis) @ jacobian.T
        forces = (inertial * inertia) @ distribution.T
        return (rho * forces + rolling * np.tanh(wheel_speeds * inverse_width) + viscous * wheel_speeds
                + wheel_inertia * wheel_accel)

    return speeds, torques


# Working set of one sample in a chunk [bytes], for the chunk sizes: speeds: 6 input floats, c, s,
# 5 features, N outputs; torques: 9 inputs, c, s, 8 features, 2N matmul results, N outputs.
def chunk_bytes_per_sample(name: str, n_wheels: int) -> int:
    if name == "wheel_speeds_world":
        return ITEMSIZE * (6 + 2 + 5 + n_wheels)
    return ITEMSIZE * (9 + 2 + 8 + 3 * n_wheels)


# Working sets of 1/2, 1, 2 and 4 L2 caches of one core. The larger two spill into L3 but halve
# and quarter numpy's per-call overhead (about 1 µs a ufunc, some 30 ufuncs a chunk): on the
# 2-core AMD EPYC (512 KiB L2) the speeds ran at 59, 67, 73, 78 M samples/s with chunks of 2, 4,
# 8 and 16 Ki samples, so the sweep over sizes must reach past the L2.
CHUNK_L2_FRACTIONS = (0.5, 1, 2, 4)


def chunk_candidates(name: str, n_wheels: int, l2_bytes: int | None) -> tuple[list[int], str]:
    """Chunk sizes [samples] whose working set fills :data:`CHUNK_L2_FRACTIONS` of one core's L2 (and where that came from)."""
    source = "detected L2"
    if l2_bytes is None:
        l2_bytes, source = 256 * 2**10, "L2 not detected: 256 KiB taken"
    per_sample = chunk_bytes_per_sample(name, n_wheels)
    return [max(256, int(l2_bytes * k) // per_sample // 256 * 256) for k in CHUNK_L2_FRACTIONS], source


class ChunkedNumpy:
    """The ``chunked_matmul`` baselines (module docstring): ``speeds(pose, rate)``, ``torques(pose, rate, accel)``."""

    def __init__(self, constants: dict, chunk: int, threads: int):
        self.c, self.chunk, self.threads = constants, int(chunk), int(threads)
        self.pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def _speeds_chunk(self, pose, rate, out, scratch):
        m = pose.shape[0]
        cos, sin, features = scratch[0, :m], scratch[1, :m], scratch[2:7, :m]
        np.cos(pose[:, 2], out=cos)
        np.sin(pose[:, 2], out=sin)
        np.multiply(cos, rate[:, 0], out=features[0])
        np.multiply(sin, rate[:, 1], out=features[1])
        np.multiply(sin, rate[:, 0], out=features[2])
        np.multiply(cos, rate[:, 1], out=features[3])
        features[4] = rate[:, 2]
        np.matmul(features.T, self.c["speeds_matrix"], out=out)

    def _torques_chunk(self, pose, rate, accel, out, scratch):
        m, n = pose.shape[0], self.c["n"]
        cos, sin, tmp, features = scratch[0, :m], scratch[1, :m], scratch[2, :m], scratch[3:11, :m]
        result = scratch[11:11 + 2 * n, :m]
        np.cos(pose[:, 2], out=cos)
        np.sin(pose[:, 2], out=sin)
        for row, vector in ((0, rate), (3, accel)):  # body frame: (c x + s y, c y − s x)
            np.multiply(cos, vector[:, 0], out=features[row])
            np.multiply(sin, vector[:, 1], out=tmp)
            features[row] += tmp
            np.multiply(cos, vector[:, 1], out=features[row + 1])
            np.multiply(sin, vector[:, 0], out=tmp)
            features[row + 1] -= tmp
            features[row + 2] = vector[:, 2]
        np.multiply(features[2], features[1], out=features[6])  # ω_z v_y
        np.multiply(features[2], features[0], out=features[7])  # ω_z v_x
        np.matmul(self.c["torques_matrix"], features, out=result)
        speeds = result[:n]
        np.multiply(speeds, self.c["inverse_width"], out=speeds)
        np.tanh(speeds, out=speeds)
        np.multiply(speeds, self.c["rolling"][:, None], out=speeds)
        np.add(result[n:], speeds, out=out.T)

    def _run(self, kernel, arrays, rows: int):
        flat = [np.reshape(array, (-1, 3)) for array in arrays]
        total = flat[0].shape[0]
        out = np.empty((total, self.c["n"]), np.float32)
        starts = list(range(0, total, self.chunk))

        def work(part):
            scratch = np.empty((rows, self.chunk), np.float32)
            for start in part:
                piece = slice(start, start + self.chunk)
                kernel(*(array[piece] for array in flat), out[piece], scratch)

        if self.pool is None:
            work(starts)
        else:
            k = len(starts)
            parts = [starts[i * k // self.threads:(i + 1) * k // self.threads] for i in range(self.threads)]
            list(self.pool.map(work, parts))
        return out.reshape(np.shape(arrays[0])[:-1] + (self.c["n"],))

    def speeds(self, pose, rate):
        return self._run(self._speeds_chunk, (pose, rate), 7)

    def torques(self, pose, rate, accel):
        return self._run(self._torques_chunk, (pose, rate, accel), 11 + 2 * self.c["n"])


# ----------------------------------------------------------------------------- timing


def compiler_option_sets(info) -> dict:
    """The XLA:CPU option sets timed: the detected ones, XLA's defaults, and the other vector width."""
    detected = xla_cpu_options(info)
    sets = {"detected": detected, "xla_default": None}
    if "xla_cpu_prefer_vector_width" in detected:
        sets["detected_at_256_bit"] = {**detected, "xla_cpu_prefer_vector_width": 256}
    else:
        sets["detected_plus_512_bit"] = {**detected, "xla_cpu_prefer_vector_width": 512}
    return sets


def machine_figures(repeats: int) -> dict:
    """Copy bandwidth and the peak FLOP/s (one thread here; every core in pinned children)."""
    return {"copy_bandwidth": _roofline.copy_bandwidth(), "peaks": _roofline.measure_peaks(max(repeats, 5))}


def best_figures(start: dict, end: dict) -> dict:
    """The best bandwidth and float32 peaks of the two measurements (start and end of a run)."""
    peaks = _roofline.best_peaks([f["peaks"] for f in (start, end)])
    return {"bytes_per_s": max(f["copy_bandwidth"]["bytes_per_s"] for f in (start, end)),
            "flops_per_s": peaks["flops_per_s_float32"],
            "flops_per_s_one_core": peaks["flops_per_s_one_core_float32"],
            "machine_peak_from": peaks["machine_peak_from"]}


# ----------------------------------------------------------------------------- one size


def make_inputs(trajectories: int, samples: int):
    rng = np.random.default_rng(1)
    shape = (trajectories, samples, 3)
    return [rng.normal(size=shape).astype(np.float32) for _ in range(3)]


def measure_size(robot, trajectories: int, samples: int, repeats: int, options: dict, quick: bool) -> dict:
    """Every JAX option set and numpy variant of both models at one size, timed in alternating rounds."""
    n = robot.n_wheels
    host = make_inputs(trajectories, samples)
    device = [jnp.asarray(x) for x in host]
    total = trajectories * samples
    constants = numpy_constants(robot)
    stacked = numpy_stacked(constants)
    threads = (1,) if quick else sorted({1, _roofline.usable_cores()})
    info = cpu_info()
    rows = {}
    for index, name in enumerate(("wheel_speeds_world", "wheel_torques")):
        function = getattr(oj, name)
        jax_inputs, numpy_inputs = device[:2 + index], host[:2 + index]
        compiled, compile_s = {}, {}
        for option_name, option in options.items():
            start = time.perf_counter()
            compiled[option_name] = jax.jit(function).lower(robot, *jax_inputs).compile(compiler_options=option)
            compile_s[option_name] = time.perf_counter() - start
        reference = np.asarray(compiled["detected"](robot, *jax_inputs))
        candidates, chunk_source = chunk_candidates(name, n, info.l2_bytes)
        if quick:
            candidates = candidates[2:3]  # 2 L2: the fastest of the full run's candidates here
        variants = {"stacked": lambda f=stacked[index]: f(*numpy_inputs)}
        for chunk in candidates:
            for count in threads:
                chunked = ChunkedNumpy(constants, chunk, count)
                method = chunked.speeds if index == 0 else chunked.torques
                variants[f"chunked_matmul/chunk={chunk}/threads={count}"] = lambda f=method: f(*numpy_inputs)
        differences = {variant: float(np.max(np.abs(f() - reference))) for variant, f in variants.items()}
        timed = {f"jax/{o}": (lambda c=c: c(robot, *jax_inputs).block_until_ready()) for o, c in compiled.items()}
        timed.update({f"numpy/{v}": f for v, f in variants.items()})
        best = _roofline.interleaved_best(timed, repeats)
        numpy_rows = {v: {"s": best[f"numpy/{v}"]["s"], "samples_per_s": total / best[f"numpy/{v}"]["s"],
                          "cpu_over_wall": best[f"numpy/{v}"]["cpu_over_wall"],
                          "max_abs_difference_vs_jax": differences[v]} for v in variants}
        fastest = min(numpy_rows, key=lambda v: numpy_rows[v]["s"])
        rows[name] = {
            "samples": total, "bytes_per_sample": bytes_per_sample(name, n), "flops_per_sample": flops_per_sample(name, n),
            "jax": {o: {"compile_s": compile_s[o], "s": best[f"jax/{o}"]["s"], "samples_per_s": total / best[f"jax/{o}"]["s"],
                        "cpu_over_wall": best[f"jax/{o}"]["cpu_over_wall"]} for o in options},
            "numpy": numpy_rows, "numpy_fastest": fastest, "chunk_candidates": candidates, "chunk_source": chunk_source,
            "numpy_fastest_samples_per_s": numpy_rows[fastest]["samples_per_s"],
            "stacked_over_fastest_numpy_time": numpy_rows["stacked"]["s"] / numpy_rows[fastest]["s"],
        }
        for o in options:
            rows[name]["jax"][o]["speedup_vs_numpy"] = numpy_rows[fastest]["s"] / best[f"jax/{o}"]["s"]
            rows[name]["jax"][o]["speedup_vs_numpy_stacked"] = numpy_rows["stacked"]["s"] / best[f"jax/{o}"]["s"]
    return rows


def measure_gradient(robot, trajectories: int, samples: int, repeats: int, options: dict) -> dict:
    """``jax.grad`` of Σ ω² and Σ T² over every robot parameter against the forward pass (same options)."""
    inputs = [jnp.asarray(x) for x in make_inputs(trajectories, samples)]
    out = {}
    for index, name in enumerate(("wheel_speeds_world", "wheel_torques")):
        function = getattr(oj, name)
        arguments = inputs[:2 + index]

        def loss(robot_, function=function, arguments=arguments):
            return jnp.sum(function(robot_, *arguments) ** 2)

        forward = jax.jit(loss).lower(robot).compile(compiler_options=options)
        gradient = jax.jit(jax.grad(loss)).lower(robot).compile(compiler_options=options)
        best = _roofline.interleaved_best({"forward": lambda: forward(robot).block_until_ready(),
                                 "gradient": lambda: jax.block_until_ready(gradient(robot))}, repeats)
        out[name] = {"loss": f"sum of squares of {name}", "samples": trajectories * samples,
                     "forward_s": best["forward"]["s"], "gradient_s": best["gradient"]["s"],
                     "gradient_over_forward": best["gradient"]["s"] / best["forward"]["s"],
                     "forward_cpu_over_wall": best["forward"]["cpu_over_wall"],
                     "gradient_cpu_over_wall": best["gradient"]["cpu_over_wall"]}
    return out


def emitted_code(trajectories: int, samples: int) -> dict | None:
    """FP instructions XLA emits for each model with the detected options (a child with the IR dump on)."""
    command = [sys.executable, __file__, "--emit", "--trajectories", str(trajectories), "--samples", str(samples)]
    counts = _roofline.dump_and_count(command, ["jit_wheel_speeds_world", "jit_wheel_torques"])
    if counts is None:
        return None
    return {module.removeprefix("jit_"): rows[:2] for module, rows in counts.items()}


def compile_only(trajectories: int, samples: int) -> None:
    """Compile both models with the detected options (the child of :func:`emitted_code`)."""
    robot = make_robot()
    spec = jax.ShapeDtypeStruct((trajectories, samples, 3), jnp.float32)
    for index, name in enumerate(("wheel_speeds_world", "wheel_torques")):
        jax.jit(getattr(oj, name)).lower(robot, *[spec] * (2 + index)).compile(compiler_options=xla_cpu_options())


def make_robot(n_wheels: int = 4):
    return oj.omni(n_wheels, 0.05, 0.2, 12.0, rolling_friction=1e-3, wheel_inertia=2e-4, dtype=jnp.float32)


# ----------------------------------------------------------------------------- report


def add_rooflines(rows: dict, figures: dict) -> None:
    """Both rooflines (all cores), and the arithmetic one of a single core, into every JAX row."""
    for row in rows.values():
        for result in row["jax"].values():
            result["roofline"] = _roofline.roofline(result["samples_per_s"], row["bytes_per_sample"],
                                                    row["flops_per_sample"], figures["bytes_per_s"],
                                                    figures["flops_per_s"])
            if figures.get("flops_per_s_one_core"):
                result["fraction_of_one_core_arithmetic_roofline"] = (
                    result["samples_per_s"] * row["flops_per_sample"] / figures["flops_per_s_one_core"])


def targets(sizes: dict, gradient: dict) -> dict:
    """The acceptance targets (issue 14) at every size ≥ 1e6 samples, for each XLA:CPU option set.

    ``xla_default`` is what a user's plain ``jax.jit(oj.wheel_torques)`` gets (the model
    functions are not jitted by the library); ``detected`` is :func:`omnijax.cpu.xla_cpu_options`,
    which the library's own jitted kernels use.
    """
    out = {"goal": {"speedup_vs_fastest_numpy": 10.0, "fraction_of_binding_roofline": 0.5, "gradient_over_forward": 3.0}}
    for name in ("wheel_speeds_world", "wheel_torques"):
        out[name] = {}
        for key, size in sizes.items():
            row = size[name]
            if row["samples"] < 10**6:
                continue
            out[name][key] = {option: {"speedup_vs_fastest_numpy": result["speedup_vs_numpy"],
                                       "fraction_of_binding_roofline": result["roofline"]["fraction_of_binding_roofline"],
                                       "binding": result["roofline"]["binding"],
                                       "met": bool(result["speedup_vs_numpy"] >= 10
                                                   and result["roofline"]["fraction_of_binding_roofline"] >= 0.5)}
                              for option, result in row["jax"].items()}
    out["gradient_over_forward"] = {name: {"ratio": g["gradient_over_forward"], "met": bool(g["gradient_over_forward"] <= 3)}
                                    for name, g in gradient.items()}
    return out


def summary_lines(report: dict) -> list[str]:
    lines = []
    for key, size in report["sizes"].items():
        for name, row in size.items():
            for option, result in row["jax"].items():
                roof = result["roofline"]
                lines.append(
                    f"{report['allocator']:>7} {key:>11} {name:<19} {option:<21} jax {result['samples_per_s']:.3g}/s  "
                    f"numpy {row['numpy_fastest_samples_per_s']:.3g}/s ({row['numpy_fastest']})  "
                    f"×{result['speedup_vs_numpy']:.1f}  bytes {roof['fraction_of_bytes_roofline']:.0%}  "
                    f"arith {roof['fraction_of_arithmetic_roofline']:.0%}  binding {roof['binding']} "
                    f"{roof['fraction_of_binding_roofline']:.0%}  cpu/wall {result['cpu_over_wall']:.2f}")
    for name, g in report["gradient"].items():
        lines.append(f"{report['allocator']:>7} gradient {name}: {g['gradient_over_forward']:.2f}× forward")
    return lines


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="1000 × 1000 samples only, 3 rounds, one chunk size and one thread, no child "
                             "process (a smoke run; to bench_models_quick.json)")
    parser.add_argument("--trajectories", type=int, nargs="+", default=None, help="(default 1000 4096)")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--wheels", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=None, help="alternating rounds (default 7, --quick 3)")
    parser.add_argument("--out", default=None,
                        help="where to write the JSON ('-': print it only; default results/bench_models.json)")
    parser.add_argument("--allocator", choices=["both", "default", "reuse"], default="both",
                        help="both: this process, then a child with REUSE_ENVIRONMENT")
    parser.add_argument("--figures", default=None, help=argparse.SUPPRESS)  # the parent's, for the child
    parser.add_argument("--emit", action="store_true", help=argparse.SUPPRESS)  # compile only (IR dump child)
    args = parser.parse_args(argv)
    args.trajectories = args.trajectories or ([1000] if args.quick else [1000, 4096])
    if args.emit:
        compile_only(args.trajectories[-1], args.samples)
        return {}
    args.repeats = args.repeats or (3 if args.quick else 7)
    if args.quick:
        args.allocator = "default"
    args.out = args.out or str(Path(__file__).parent / "results" / f"bench_models{'_quick' if args.quick else ''}.json")
    log = lambda *a: print(*a, file=sys.stderr, flush=True)

    description = _roofline.machine()
    log(_roofline.describe_machine(description))
    parent_figures = json.loads(args.figures) if args.figures else None
    start_figures = None if parent_figures else machine_figures(args.repeats)
    robot = make_robot(args.wheels)
    options = compiler_option_sets(cpu_info())
    sizes = {}
    for trajectories in args.trajectories:
        key = f"{trajectories}x{args.samples}"
        sizes[key] = measure_size(robot, trajectories, args.samples, args.repeats, options, args.quick)
        sizes[key]["load_average_after"] = _roofline.load_average()
        log(f"{key}: done, load {sizes[key]['load_average_after']}")
    largest = args.trajectories[-1]
    gradient = measure_gradient(robot, largest, args.samples, args.repeats, options["detected"])
    end_figures = None if parent_figures else machine_figures(args.repeats)
    figures = parent_figures or {"start": start_figures, "end": end_figures,
                                 "best": best_figures(start_figures, end_figures)}
    load_after = {key: size.pop("load_average_after") for key, size in sizes.items()}
    for size in sizes.values():
        add_rooflines(size, figures["best"])
    report = {
        "benchmark": "bench_models",
        "allocator": args.allocator,
        "machine": description,
        "load_average_end": _roofline.load_average(),
        "load_average_after_each_size": load_after,
        "config": {"trajectories": args.trajectories, "samples": args.samples, "wheels": args.wheels,
                   "dtype": "float32", "rounds": args.repeats, "quick": args.quick,
                   "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS")},
        "compiler_options": options,
        "machine_figures": figures if not parent_figures else {"from_parent": True, "best": figures["best"]},
        "flop_convention": _roofline.FLOP_CONVENTION,
        "sizes": sizes,
        "gradient": gradient,
    }
    report["targets"] = targets(sizes, gradient)
    if not args.quick and args.allocator == "both":
        report["emitted_code"] = emitted_code(largest, args.samples)
    for line in summary_lines(report):
        log(line)
    if args.allocator == "both":
        command = [sys.executable, __file__, "--allocator", "reuse", "--out", "-", "--samples", str(args.samples),
                   "--wheels", str(args.wheels), "--repeats", str(args.repeats), "--figures",
                   json.dumps({"best": figures["best"]}), "--trajectories", *map(str, args.trajectories)]
        child = subprocess.run(command, env={**os.environ, **REUSE_ENVIRONMENT}, capture_output=True, text=True,
                               check=True)
        reuse = json.loads(child.stdout)
        for line in summary_lines(reuse):
            log(line)
        report = {"default_allocator": report, "reusing_allocator": reuse, "reusing_environment": REUSE_ENVIRONMENT}
    if args.out == "-":
        print(json.dumps(report))
        return report
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_file() and args.allocator == "both":
        # Keep the history: the last runs before this one (another load, another machine).
        earlier = json.loads(path.read_text())
        previous = earlier.pop("previous_runs", [])
        report["previous_runs"] = ([earlier] + previous)[:PREVIOUS_RUNS]
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
