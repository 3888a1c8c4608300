"""What the benchmarks share: the machine they ran on, its peak FLOP rate and copy bandwidth, rooflines.

A kernel's throughput has two ceilings (the roofline model), both computed here from figures
measured in the benchmark's own run:

- bytes:      samples/s ≤ B / b, with B the copy bandwidth [bytes/s] and b the bytes the kernel
  must move between memory and the core per sample;
- arithmetic: samples/s ≤ P / f, with P the peak FLOP rate of the dtype [FLOP/s] and f the
  floating-point operations per sample of the kernel's maths.

The smaller ceiling binds, and a benchmark reports the fraction of it that it reached.

How the two machine figures are measured:

- P (:func:`peak_flops`): an FMA loop jitted by XLA: every element of a 2^20-element array runs
  ``chains`` independent chains of ``depth`` dependent multiply–adds (x ← a·x + b), summed at
  the end. It reads and writes 8 bytes per 2·chains·depth FLOPs, so it is compute-bound. LLVM
  contracts each a·x + b into one FMA instruction (vfmadd…ps), counted as 2 FLOPs. Which chain
  count schedules best depends on register allocation and load (on the 2-core AMD EPYC, one
  thread: 8, 10 and 16 chains gave 68, 64 and 73 GFLOP/s in float32 in one run, 33, 40 and 57
  in a busier one), so the peak is the best over a few chain counts and repeats. XLA:CPU ran
  such a loop on one thread on the AVX2 EPYC (CPU time / wall time 1.0) and on both cores of the
  AVX-512 one (2.0–2.25), so :func:`peak_flops_cores` runs it in one child process per usable
  CPU, each pinned to its CPU, at once: their sum is the machine's peak, the fastest one that of
  one core (the ceiling of a kernel that XLA runs on one thread).
- B (:func:`copy_bandwidth`): numpy ``copyto`` of a 256 MB array into a reused target, read
  plus written bytes, the best of several rounds, on one thread and on one thread per core. Measured in the parent process only: a child
  process under the same load measures less, so it is handed the parent's figure instead.
  glibc's ``memcpy`` writes such a copy with streaming stores, so it moves exactly read + write
  bytes; a kernel that writes with ordinary stores also reads each output cache line first, so
  it cannot quite reach the bytes ceiling.

FLOP counting convention (:data:`FLOP_CONVENTION`): a fused multiply–add a·b + c counts 2;
every other arithmetic or comparison op on one element (add, mul, div, min, max, abs, negation,
round, floor, compare, select) counts 1. Against an FMA peak this makes the arithmetic ceiling
an upper bound: a compare or select costs an issue slot and does 1 FLOP, not 2.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from omnijax.cpu import cpu_info, xla_cpu_options  # noqa: E402

__all__ = ["FLOP_CONVENTION", "machine", "describe_machine", "load_average", "best_time",
           "interleaved_best", "peak_flops", "peak_flops_cores", "measure_peaks", "best_peaks", "copy_bandwidth", "roofline", "usable_cores", "emitted_fp_ops",
           "dump_and_count"]

FLOP_CONVENTION = ("FMA = 2 FLOPs; add, mul, div, min, max, abs, negation, round, floor, compare, "
                   "select = 1 FLOP each, per element")
PEAK_ELEMENTS = 2**20  # 4 MB in float32: XLA:CPU splits a loop this long over its threads
PEAK_CHAINS = (8, 10, 16)  # independent FMA chains per element; the best is kept (module docstring)
PEAK_DEPTH = 64  # dependent FMAs per chain: 2·chains·64 FLOPs per 8 bytes moved
COPY_ELEMENTS = 64 * 2**20  # 256 MB of float32, far beyond any cache here
_CHILD_TIMEOUT_S = 300


def load_average() -> list[float] | None:
    """The 1-, 5- and 15-minute load averages (None where the OS does not give them)."""
    try:
        return [round(value, 2) for value in os.getloadavg()]
    except OSError:
        return None


def usable_cores() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def _source_revision() -> str | None:
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                              text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def machine() -> dict:
    """The machine a benchmark runs on, as detected now: CPU, SIMD flags, cores, caches, load, software."""
    info = cpu_info()
    return {
        "cpu_model": info.model,
        "architecture": info.architecture,
        "logical_cores": info.logical_cores,
        "usable_cores": usable_cores(),
        "simd_flags": list(info.flags) if info.flags is not None else None,
        "vector_width_bits": info.vector_width_bits,
        "caches_bytes": {"l1d": info.l1d_bytes, "l2": info.l2_bytes, "l3": info.l3_bytes},
        "caches_shared_by": {"l1d": info.l1d_shared_by, "l2": info.l2_shared_by, "l3": info.l3_shared_by},
        "load_average": load_average(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": jax.__version__,
        "devices": [str(device) for device in jax.devices()],
        "xla_cpu_options_detected": xla_cpu_options(info),
        "source": _source_revision(),
    }


def _size(value: int | None) -> str:
    if value is None:
        return "?"
    return f"{value // 2**20} MiB" if value >= 2**20 else f"{value // 2**10} KiB"


def describe_machine(description: dict) -> str:
    """One line for a log: CPU model, flags, cores, caches and load of a :func:`machine` dict."""
    flags = description["simd_flags"]
    caches = description["caches_bytes"]
    return (f"{description['cpu_model']} ({description['architecture']}), {description['usable_cores']} of "
            f"{description['logical_cores']} cores, SIMD {' '.join(flags) if flags else '?'} "
            f"({description['vector_width_bits']}-bit), L1d {_size(caches['l1d'])}, L2 {_size(caches['l2'])}, "
            f"L3 {_size(caches['l3'])}, load {description['load_average']}, XLA:CPU options "
            f"{description['xla_cpu_options_detected']}")


def best_time(function, repeats: int, warmup: int = 2) -> dict:
    """Best wall time of ``function()`` (which must block on its outputs) over ``repeats`` calls.

    ``warmup`` untimed calls first: the first calls of a process pay for page faults on fresh
    buffers and the thread pool's start. Returns ``{"s": best seconds, "cpu_over_wall": process
    CPU time over wall time of that call}`` (≈ the cores it kept busy; below 1 when descheduled).
    """
    for _ in range(warmup):
        function()
    best, ratio = float("inf"), None
    for _ in range(max(int(repeats), 1)):
        wall, cpu = time.perf_counter(), time.process_time()
        function()
        elapsed = time.perf_counter() - wall
        if elapsed < best:
            best, ratio = elapsed, (time.process_time() - cpu) / max(elapsed, 1e-12)
    return {"s": best, "cpu_over_wall": ratio}


def interleaved_best(functions: dict, rounds: int, min_seconds: float = 0.0) -> dict:
    """Best per-call time of each ``functions[name]()`` over ``rounds`` rounds that run them in turn.

    One untimed call of each first. In a round each function is called until ``min_seconds``
    have passed (at least once) and its time per call is taken. Alternating rounds expose every
    function to the same load, so the ratios of the bests are back-to-back ratios. Returns
    name -> ``{"s": best seconds per call, "cpu_over_wall": CPU time over wall time then}``.
    """
    for function in functions.values():
        function()
    best = {name: {"s": float("inf"), "cpu_over_wall": None} for name in functions}
    for _ in range(max(int(rounds), 1)):
        for name, function in functions.items():
            calls, wall, cpu = 0, time.perf_counter(), time.process_time()
            while True:
                function()
                calls += 1
                elapsed = time.perf_counter() - wall
                if elapsed >= min_seconds:
                    break
            if elapsed / calls < best[name]["s"]:
                best[name] = {"s": elapsed / calls, "cpu_over_wall": (time.process_time() - cpu) / max(elapsed, 1e-12)}
    return best


def _fma_loop(chains: int, depth: int, dtype):
    multiplier, offset = np.asarray(0.999, dtype), np.asarray(1e-3, dtype)

    def loop(x):
        accumulators = [x + np.asarray(j, dtype) for j in range(chains)]
        for _ in range(depth):
            accumulators = [accumulator * multiplier + offset for accumulator in accumulators]
        total = accumulators[0]
        for accumulator in accumulators[1:]:
            total = total + accumulator
        return total

    return loop


def peak_flops(dtype, repeats: int = 5, chains=PEAK_CHAINS, depth: int = PEAK_DEPTH,
               elements: int = PEAK_ELEMENTS) -> dict:
    """Peak FLOP/s of ``dtype`` (float32 or float64) reached by an XLA FMA loop (module docstring): on one
    thread where XLA:CPU runs it on one, which ``cpu_over_wall`` tells (pinned to one CPU, it is one).

    Returns ``{"flops_per_s", "best_chains", "by_chains": {chains: FLOP/s}, "cpu_over_wall",
    "elements", "depth", "dtype"}``; FLOPs counted 2 per FMA (the loop's adds and its final sum
    excluded).
    """
    dtype = np.dtype(dtype)
    by_chains, ratios = {}, {}
    with jax.enable_x64(dtype == np.float64):
        x = jnp.ones(elements, dtype)
        for count in chains:
            compiled = jax.jit(_fma_loop(count, depth, dtype)).lower(x).compile()
            timing = best_time(lambda: compiled(x).block_until_ready(), repeats)
            by_chains[count] = 2 * count * depth * elements / timing["s"]
            ratios[count] = timing["cpu_over_wall"]
    best = max(by_chains, key=by_chains.get)
    return {"flops_per_s": by_chains[best], "best_chains": best, "by_chains": by_chains,
            "cpu_over_wall": ratios[best], "elements": elements, "depth": depth, "dtype": dtype.name}


_PINNED_SCRIPT = """
import json, os, sys
os.sched_setaffinity(0, {int(sys.argv[3])})
sys.path.insert(0, sys.argv[1])
import _roofline
print(json.dumps({name: _roofline.peak_flops(name, int(sys.argv[2])) for name in ("float32", "float64")}))
"""


def peak_flops_cores(repeats: int = 3) -> dict | None:
    """The machine's peak FLOP/s: :func:`peak_flops` in one child process per usable CPU, each
    pinned to its CPU (``os.sched_setaffinity``), all started at once.

    Where XLA:CPU runs an elementwise loop on one thread, two executions in one process do not
    overlap (measured on the AVX2 EPYC: two Python threads calling the loop at once reach the FLOP
    rate of one), so the cores are measured by processes. A child pinned to one CPU cannot exceed its
    core's rate, so the sum over children is the machine's peak even where they do not overlap
    exactly. Returns ``{"cpus": [...], "per_cpu": [{"float32": peak_flops, "float64": ...}],
    "total": {dtype: summed FLOP/s}, "one_core": {dtype: the fastest CPU's}}``, or None where the
    OS has no affinity call or a child fails.
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    children = [subprocess.Popen([sys.executable, "-c", _PINNED_SCRIPT, str(Path(__file__).parent), str(repeats),
                                  str(cpu)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env={**os.environ, "JAX_PLATFORMS": "cpu"}) for cpu in cpus]
    outputs = [child.communicate(timeout=_CHILD_TIMEOUT_S)[0] for child in children]  # wait for all
    if any(child.returncode != 0 for child in children):
        return None
    per_cpu = [json.loads(out.strip().splitlines()[-1]) for out in outputs]
    dtypes = ("float32", "float64")
    return {"cpus": cpus, "per_cpu": per_cpu,
            "total": {d: sum(row[d]["flops_per_s"] for row in per_cpu) for d in dtypes},
            "one_core": {d: max(row[d]["flops_per_s"] for row in per_cpu) for d in dtypes}}


def measure_peaks(repeats: int = 5) -> dict:
    """Both dtypes' peaks: :func:`peak_flops` in this process (as many threads as XLA:CPU gives the
    loop: its ``cpu_over_wall`` says) and :func:`peak_flops_cores`."""
    return {"in_process": {name: peak_flops(name, repeats) for name in ("float32", "float64")},
            "cores": peak_flops_cores(repeats)}


ONE_THREAD_CPU_OVER_WALL = 1.3  # above this the in-process FMA loop used more than one core


def best_peaks(measurements: list[dict]) -> dict:
    """The best of several :func:`measure_peaks`: ``flops_per_s_<dtype>`` (the machine: all cores)
    and ``flops_per_s_one_core_<dtype>`` for float32 and float64, and ``machine_peak_from``.

    Where no child measured the cores, the machine's peak is the in-process figure
    (``machine_peak_from`` says so): a ceiling that is then too low on a machine of several cores.
    The in-process loop counts as one core's only where it ran on one (CPU time / wall time ≤
    :data:`ONE_THREAD_CPU_OVER_WALL`): some jaxlib builds split the loop over every core (2.0–2.25
    on the 2-core AMD EPYC with AVX-512, where it then read as twice one core's peak).
    """
    best, cores = {}, [m["cores"] for m in measurements if m.get("cores")]
    for name in ("float32", "float64"):
        runs = [m["in_process"][name] for m in measurements]
        one = ([r["flops_per_s"] for r in runs if r["cpu_over_wall"] <= ONE_THREAD_CPU_OVER_WALL]
               + [c["one_core"][name] for c in cores])
        best[f"flops_per_s_one_core_{name}"] = max(one or [r["flops_per_s"] for r in runs])
        # Under other jobs' load the pinned children can sum to less than one unpinned thread
        # reached: the machine can do at least that.
        best[f"flops_per_s_{name}"] = max([c["total"][name] for c in cores] + [r["flops_per_s"] for r in runs])
    best["machine_peak_from"] = (f"{len(cores[0]['cpus'])} pinned child processes at once, summed" if cores
                                 else "the loop in this process (no per-core children)")
    return best


def copy_bandwidth(rounds: int = 7, elements: int = COPY_ELEMENTS) -> dict:
    """Bytes per second (read + written) of numpy ``copyto`` on a 256 MB float32 array, best of
    ``rounds``: on one thread, and split into one contiguous part per usable core, each copied by
    a thread of its own at once (numpy releases the GIL while it copies). The larger is the
    ceiling: XLA:CPU runs an elementwise kernel on every core, and one thread's copy need not
    saturate a machine's memory (on the 2-core AMD EPYC with AVX-512 the two were equal, 33–35
    GB/s).

    Returns ``{"bytes_per_s": the larger best, "one_thread_bytes_per_s", "threads_bytes_per_s",
    "threads", "all_bytes_per_s": [each one-thread round], "all_threads_bytes_per_s": [each
    threaded round], "bytes": bytes per copy}``.
    """
    import threading

    source = np.random.default_rng(0).random(elements, dtype=np.float32)
    target = np.empty_like(source)
    np.copyto(target, source)  # fault the target's pages in before timing
    moved = 2 * source.nbytes
    threads = usable_cores()
    bounds = np.linspace(0, elements, threads + 1).astype(int)
    parts = [(target[a:b], source[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]

    def threaded() -> None:
        workers = [threading.Thread(target=np.copyto, args=part) for part in parts]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()

    rates, threaded_rates = [], []
    for _ in range(max(int(rounds), 1)):
        start = time.perf_counter()
        np.copyto(target, source)
        rates.append(moved / (time.perf_counter() - start))
        start = time.perf_counter()
        threaded()
        threaded_rates.append(moved / (time.perf_counter() - start))
    return {"bytes_per_s": max(max(rates), max(threaded_rates)), "one_thread_bytes_per_s": max(rates),
            "threads_bytes_per_s": max(threaded_rates), "threads": threads, "all_bytes_per_s": rates,
            "all_threads_bytes_per_s": threaded_rates, "bytes": moved}


def roofline(samples_per_s: float, bytes_per_sample: float, flops_per_sample: float,
             bytes_per_s: float, flops_per_s: float) -> dict:
    """Both ceilings of a kernel and the fraction of the binding (smaller) one that it reached.

    Args:
        samples_per_s: the kernel's measured throughput.
        bytes_per_sample: bytes it must move per sample; flops_per_sample: FLOPs of its maths
            per sample (:data:`FLOP_CONVENTION`).
        bytes_per_s: the copy bandwidth; flops_per_s: the peak FLOP rate of its dtype.
    """
    by_bytes = bytes_per_s / bytes_per_sample if bytes_per_sample > 0 else float("inf")
    by_flops = flops_per_s / flops_per_sample
    binding = "bytes" if by_bytes <= by_flops else "arithmetic"
    ceiling = min(by_bytes, by_flops)
    return {
        "bytes_per_sample": bytes_per_sample, "flops_per_sample": flops_per_sample,
        "bytes_samples_per_s": by_bytes, "arithmetic_samples_per_s": by_flops,
        "fraction_of_bytes_roofline": samples_per_s / by_bytes,
        "fraction_of_arithmetic_roofline": samples_per_s / by_flops,
        "binding": binding, "binding_samples_per_s": ceiling, "fraction_of_binding_roofline": samples_per_s / ceiling,
        "achieved_bytes_per_s": samples_per_s * bytes_per_sample, "achieved_flops_per_s": samples_per_s * flops_per_sample,
    }


# ----------------------------------------------------------------------------- what XLA emitted

_FP_TYPE = r"(?:<(\d+) x (float|double)>|\b(float|double)\b)"
_FP_INSTRUCTION = re.compile(r"=\s*(?:fadd|fsub|fmul|fdiv|fneg|fcmp|select)\b[^\n]*?" + _FP_TYPE)
_FP_INTRINSIC = re.compile(r"call[^\n]*@llvm\.(?:fma|fmuladd|minnum|maxnum|minimum|maximum|fabs|round|rint|floor|"
                           r"copysign)\.(v(\d+)(f32|f64)|f32|f64)")


def emitted_fp_ops(dump_dir: str | Path, module: str) -> list[dict]:
    """Static count of floating-point instructions in the optimised LLVM IR that XLA:CPU emitted.

    ``dump_dir`` holds the files of ``XLA_FLAGS=--xla_dump_to=DIR``; ``module`` is part of the
    module's name (``jit_wheel_torques``). One dict per IR file, largest first: ``file``,
    ``vector_ops`` (instructions on LLVM vectors), ``scalar_ops``, ``lanes`` (the widest vector:
    8 float32 lanes = 256-bit). A loop XLA vectorised has most of its work in vector_ops; the
    scalar ones are then its remainder loop (static counts: a remainder runs < one vector's worth
    of iterations per call).
    """
    rows = []
    for path in sorted(Path(dump_dir).glob(f"*{module}*ir-with-opt.ll")):
        text = path.read_text(errors="replace")
        vector = scalar = lanes = 0
        for match in _FP_INSTRUCTION.finditer(text):
            if match.group(1):
                vector, lanes = vector + 1, max(lanes, int(match.group(1)))
            else:
                scalar += 1
        for match in _FP_INTRINSIC.finditer(text):
            if match.group(2):
                vector, lanes = vector + 1, max(lanes, int(match.group(2)))
            else:
                scalar += 1
        rows.append({"file": path.name, "vector_ops": vector, "scalar_ops": scalar, "lanes": lanes})
    return sorted(rows, key=lambda row: row["vector_ops"] + row["scalar_ops"], reverse=True)


def dump_and_count(command: list[str], modules: list[str], env: dict | None = None) -> dict | None:
    """Run ``command`` (a child that compiles kernels) with XLA's IR dump on: :func:`emitted_fp_ops`
    of each of ``modules`` (name -> its IR files' counts, largest first).

    None where the child fails (a jaxlib without the dump flag, say).
    """
    with tempfile.TemporaryDirectory() as folder:
        flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_dump_to={folder}".strip()
        done = subprocess.run(command, capture_output=True, text=True, timeout=_CHILD_TIMEOUT_S,
                              env={**os.environ, **(env or {}), "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"})
        if done.returncode != 0:
            return None
        return {module: emitted_fp_ops(folder, module) for module in modules}
