"""The benchmarks' shared helpers (benchmarks/_roofline.py) and their numpy baselines, on tiny inputs.

Nothing here asserts a timing: the rooflines and peaks are checked on hand-computed figures, the
FMA loop against its closed form, the LLVM IR counter on a hand-written IR file, each tuned numpy
baseline against the baseline it replaces (a separately written formulation of the same maths),
and the core-model sweeps against the numpy one. Both benchmarks also check
every baseline against omnijax in each run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import _roofline  # noqa: E402
import bench_models  # noqa: E402
import bench_sweep  # noqa: E402

import omnijax as oj  # noqa: E402

# float32 results of formulations that round differently (a matmul against ufunc terms), on
# values of order 1–100 (wheel speeds of unit twists, torques): a few float32 ulps of the largest.
FLOAT32_ABS = 1e-4
# The sweep's reductions sum 4 wheels × T samples in float32: relative to each column's scale.
SWEEP_REL = 1e-4


def test_roofline_picks_the_smaller_ceiling():
    # 40 B and 100 FLOPs per sample on 20 GB/s and 100 GFLOP/s: ceilings 5e8 (bytes) and 1e9 samples/s.
    result = _roofline.roofline(1e8, 40.0, 100.0, 20e9, 100e9)
    assert result["bytes_samples_per_s"] == pytest.approx(5e8)
    assert result["arithmetic_samples_per_s"] == pytest.approx(1e9)
    assert result["binding"] == "bytes"
    assert result["fraction_of_binding_roofline"] == pytest.approx(0.2)
    # 4 B per sample (features shared by robots) makes the arithmetic ceiling bind.
    shared = _roofline.roofline(1e8, 4.0, 100.0, 20e9, 100e9)
    assert shared["binding"] == "arithmetic"
    assert shared["fraction_of_binding_roofline"] == pytest.approx(0.1)
    assert shared["achieved_flops_per_s"] == pytest.approx(1e10)


def test_emitted_fp_ops_counts_vector_and_scalar_instructions(tmp_path):
    ir = """
  %1 = fmul <8 x float> %a, %b
  %2 = fadd <8 x float> %1, %c
  %3 = call <8 x float> @llvm.fma.v8f32(<8 x float> %1, <8 x float> %2, <8 x float> %2)
  %4 = fmul float %x, %y
  %5 = call float @llvm.fabs.f32(float %4)
  %6 = fcmp olt <4 x double> %p, %q
  %7 = add i64 %i, 1
"""
    (tmp_path / "module_0001.jit_kernel.part_00.ir-with-opt.ll").write_text(ir)
    (tmp_path / "module_0002.jit_other.part_00.ir-with-opt.ll").write_text(ir * 3)
    (row,) = _roofline.emitted_fp_ops(tmp_path, "jit_kernel")
    assert (row["vector_ops"], row["scalar_ops"], row["lanes"]) == (4, 2, 8)


def test_sweep_bytes_count_shared_features_once_per_call():
    # 9 float32 features per trajectory-sample shared by 10 robots, 7 results per 1000 samples.
    assert bench_sweep.bytes_per_sample(4, 10, 1000) == pytest.approx(4 * (0.9 + 0.007))
    assert bench_sweep.bytes_per_sample(4, 1, 1000) == pytest.approx(4 * 9.007)


@pytest.fixture(scope="module")
def model_case():
    robot = oj.omni(4, 0.05, 0.2, 12.0, rolling_friction=1e-3, wheel_inertia=2e-4, viscous_friction=2e-3,
                    dtype=jnp.float32)
    pose, rate, accel = bench_models.make_inputs(3, 700)  # 2100 samples: several chunks and a partial one
    return robot, pose, rate, accel


@pytest.mark.parametrize("threads", [1, 2])
def test_chunked_numpy_models_match_stacked(model_case, threads):
    robot, pose, rate, accel = model_case
    constants = bench_models.numpy_constants(robot)
    stacked_speeds, stacked_torques = bench_models.numpy_stacked(constants)
    chunked = bench_models.ChunkedNumpy(constants, chunk=512, threads=threads)
    speeds, torques = chunked.speeds(pose, rate), chunked.torques(pose, rate, accel)
    np.testing.assert_allclose(speeds, stacked_speeds(pose, rate), atol=FLOAT32_ABS)
    np.testing.assert_allclose(torques, stacked_torques(pose, rate, accel), atol=FLOAT32_ABS)


def test_chunked_matmul_sweep_matches_broadcast():
    robot, _ = bench_sweep.make_robots(3, np.float32)
    # Any features do (both formulations take them as given); the trapezoid weights are positive.
    features = np.random.default_rng(0).normal(size=(5, 9, 200)).astype(np.float32)
    features[:, 8] = np.abs(features[:, 8])
    coefficients = bench_sweep.numpy_coefficients(robot)
    reference = bench_sweep.numpy_sweep(coefficients, features)
    scale = np.max(np.abs(reference), axis=(0, 1))
    # Budgets of 2 and 8 (robot, trajectory) pairs: chunks of robots, then of trajectories.
    pair_bytes = 200 * 4 * bench_sweep.N_WHEELS * 4
    for budget, threads in ((2 * pair_bytes, 1), (8 * pair_bytes, 2)):
        result = bench_sweep.ChunkedMatmulSweep(coefficients, features, budget, threads)()
        assert np.max(np.abs(result - reference) / scale) < SWEEP_REL


def test_fma_loop_computes_its_counted_multiply_adds():
    # x <- a x + b applied `depth` times is a^d x + b (1 - a^d) / (1 - a) (a geometric series):
    # the loop does the depth FMAs per chain that peak_flops counts, no fewer.
    chains, depth = 3, 7
    x = np.linspace(-1.0, 1.0, 5)
    result = np.asarray(_roofline._fma_loop(chains, depth, np.float64)(x))
    a, b = 0.999, 1e-3
    expected = sum(a**depth * (x + j) + b * (1 - a**depth) / (1 - a) for j in range(chains))
    np.testing.assert_allclose(result, expected, rtol=1e-13)


def test_best_peaks_sums_cores_and_never_falls_below_one_thread():
    def measurement(thread32, cores32, cpu_over_wall=1.0):
        in_process = {"float32": {"flops_per_s": thread32, "cpu_over_wall": cpu_over_wall},
                      "float64": {"flops_per_s": thread32 / 2, "cpu_over_wall": cpu_over_wall}}
        cores = None if cores32 is None else {
            "cpus": [0, 1], "total": {"float32": sum(cores32), "float64": sum(cores32) / 2},
            "one_core": {"float32": max(cores32), "float64": max(cores32) / 2}}
        return {"in_process": in_process, "cores": cores}

    best = _roofline.best_peaks([measurement(70e9, (72e9, 68e9)), measurement(60e9, (40e9, 30e9))])
    assert best["flops_per_s_float32"] == pytest.approx(140e9)  # the better pair of pinned children
    assert best["flops_per_s_one_core_float32"] == pytest.approx(72e9)
    assert best["flops_per_s_float64"] == pytest.approx(70e9)
    # Children starved by other load (sum 50e9) below one unpinned thread (70e9): the latter holds.
    starved = _roofline.best_peaks([measurement(70e9, (25e9, 25e9))])
    assert starved["flops_per_s_float32"] == pytest.approx(70e9)
    alone = _roofline.best_peaks([measurement(70e9, None)])
    assert alone["flops_per_s_float32"] == pytest.approx(70e9) and "in this process" in alone["machine_peak_from"]
    # An in-process loop that XLA split over both cores (CPU time / wall 2) is the machine's, not one core's.
    split = _roofline.best_peaks([measurement(140e9, (72e9, 68e9), cpu_over_wall=2.0)])
    assert split["flops_per_s_one_core_float32"] == pytest.approx(72e9)
    assert split["flops_per_s_float32"] == pytest.approx(140e9)


def test_copy_bandwidth_counts_read_and_written_bytes():
    result = _roofline.copy_bandwidth(rounds=3, elements=2**12)
    assert result["bytes"] == 2 * 4 * 2**12
    assert result["one_thread_bytes_per_s"] == max(result["all_bytes_per_s"]) and len(result["all_bytes_per_s"]) == 3
    assert result["threads_bytes_per_s"] == max(result["all_threads_bytes_per_s"])
    assert result["bytes_per_s"] == max(result["one_thread_bytes_per_s"], result["threads_bytes_per_s"])


@pytest.mark.parametrize("name", ["wheel_speeds_world", "wheel_torques"])
def test_chunk_candidates_fill_the_stated_fractions_of_l2(name):
    l2 = 512 * 2**10
    per_sample = bench_models.chunk_bytes_per_sample(name, 4)
    candidates, source = bench_models.chunk_candidates(name, 4, l2)
    assert source == "detected L2"
    for chunk, fraction in zip(candidates, bench_models.CHUNK_L2_FRACTIONS):
        assert chunk % 256 == 0
        # the largest multiple of 256 samples whose working set fits the fraction of the L2
        assert chunk * per_sample <= fraction * l2 < (chunk + 256) * per_sample


def test_core_model_sweeps_match_numpy():
    # Both core-model forms of the sweep (world-frame models + jnp reductions, body-frame models
    # + the variadic reduce) against the numpy broadcast baseline, written apart from both.
    robot, _ = bench_sweep.make_robots(3, np.float32)
    trajectories = bench_sweep.make_trajectories(4, 150, np.float32)
    features = bench_sweep.make_features(4, 150, np.float32)
    reference = bench_sweep.numpy_sweep(bench_sweep.numpy_coefficients(robot), features)
    scale = np.max(np.abs(reference), axis=(0, 1))
    body = np.asarray(jax.jit(bench_sweep._core_model_body_pairs)(robot, features))
    world = np.asarray(jax.jit(bench_sweep._core_model_pairs)(robot, trajectories.pose, trajectories.rate,
                                                     trajectories.accel, features[0, 8]))
    for pairs in (body, world):
        assert pairs.shape == reference.shape
        assert np.max(np.abs(pairs - reference) / scale) < SWEEP_REL
