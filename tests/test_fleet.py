"""fit_many: each log's result equals the single fit's (equal and unequal lengths: padded, not
refitted), logs of another structure get their own batch, a bad log is named before anything is
fitted, and the log axis sharded over 4 CPU devices gives the single-device result (in a
subprocess: the device count is fixed when JAX starts).

The oracle is ``fit(log, spec)``, run log by log: fit_many must reproduce its estimates,
standard errors, covariance, diagnostics and validation. Logs: short simulated ones from
``omnijax.synthetic`` sharing one drive (one rollout), 8 s and 6 s at 100 Hz. The batch of three
is compiled once for both batched tests (the unequal batch pads to the 8 s shape).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from omnijax import synthetic
from omnijax.errors import InputError
from omnijax.identify import fit, load_spec
from omnijax.identify.fleet import FleetInfo, fit_many

# The batch runs the single fit's programs vmapped: the same arithmetic, but for the order of a
# few reductions that XLA may reassociate for a batch and for padded rows (which add exact
# zeros). Iterates agree to ~1e-13 relative, the estimates to < 1e-9, a standard error (a
# derivative of them) to < 1e-7.
VALUE_RTOL = 1e-8
SE_RTOL = 1e-6
# At the optimum a last step changes the cost by ~1e-13 of itself: whether it counts as a
# decrease can go either way between two summation orders, and one fit then stops one
# iteration apart. Both are converged within the solver's own step test (1e-6 of each entry's
# scale), so the estimates agree to that, the standard errors to ~1e-4.
TIE_VALUE_RTOL = 2e-6
TIE_SE_RTOL = 1e-4
# The sharded batch runs one log per device where the local batch ran three on one device: XLA
# may vectorise the batched reductions differently, so sums are reassociated (agreement to
# rounding in the estimates, 1e-9 in the standard errors, measured 6e-10).
# Along a weakly determined direction the optimum itself is fixed by the gradient only to
# rounding times the information's condition number (~1e9 here for J_w against M): a padded
# log's other summation order moved J_w by 7e-8 of itself, 4e-7 of its standard error. So a
# value must also agree to this fraction of its standard error, far below any statistical
# meaning, whichever of the two bounds is wider.
SE_FRACTION = 1e-5
SHARDED_RTOL = 1e-10
SHARDED_SE_RTOL = 1e-8
SECONDS, SHORT_SECONDS = 8.0, 6.0
SEEDS = (1, 2, 3)
SIM_ROBOT = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": [0.05, 0.0504, 0.0497],
             "mass": 12.0, "inertia": 0.215, "rolling_friction": 1e-3, "wheel_inertia": 2e-4}
ROBOT_GUESS = {"layout": "omni", "n_wheels": 3, "wheel_distance": 0.2, "wheel_radius": 0.05, "mass": 11.0,
               "inertia": 0.25, "rolling_friction": 0.002, "wheel_inertia": 1e-4}


def sim_spec(seconds: float, **robot) -> dict:
    # one drive for every seed: make_logs rolls it out once
    return {"duration_s": seconds, "robot": dict(SIM_ROBOT, **robot), "clock": {"offset_s": 0.004},
            "drive": {"seed": 11, "spin_rate_rad_s": 1.0}}


@pytest.fixture(scope="module")
def spec():
    return load_spec({"robot": ROBOT_GUESS})


@pytest.fixture(scope="module")
def logs():
    return [log for log, _ in synthetic.make_logs(sim_spec(SECONDS), SEEDS)]


@pytest.fixture(scope="module")
def short_log():
    """The first SHORT_SECONDS of another seed's log (one rollout for every log of the module)."""
    log = synthetic.make_logs(sim_spec(SECONDS), [4])[0][0]
    j, p = log.joints, log.pose
    nj, npose = np.searchsorted(j.time, SHORT_SECONDS), np.searchsorted(p.time, SHORT_SECONDS)
    return dataclasses.replace(
        log, joints=dataclasses.replace(j, time=j.time[:nj], position=j.position[:nj], velocity=j.velocity[:nj],
                                        effort=j.effort[:nj]),
        pose=dataclasses.replace(p, time=p.time[:npose], pose=p.pose[:npose]))


@pytest.fixture(scope="module")
def singles(logs, short_log, spec):
    """The oracle: fit() of every log, one by one."""
    return [fit(log, spec) for log in logs], fit(short_log, spec)


@pytest.fixture(scope="module")
def fleet(logs, spec):
    info = FleetInfo()
    calls = []
    results = fit_many(logs, spec, info=info, progress=lambda *args: calls.append(args))
    return results, info, calls


def assert_same(batched, single):
    """Every number of a FitResult the fleet must reproduce, at the tolerances above."""
    assert batched.converged == single.converged
    if batched.message == single.message and batched.iterations == single.iterations:
        value_rtol, se_rtol = VALUE_RTOL, SE_RTOL
    else:
        # a tie in the last stopping test (see TIE_VALUE_RTOL): both must still have converged
        assert batched.converged and single.converged, (batched.message, single.message)
        assert abs(batched.iterations - single.iterations) <= 1
        value_rtol, se_rtol = TIE_VALUE_RTOL, TIE_SE_RTOL
    assert [p.name for p in batched.parameters] == [p.name for p in single.parameters]
    for b, s in zip(batched.parameters, single.parameters):
        assert (b.free, b.identifiable, b.unit, b.initial) == (s.free, s.identifiable, s.unit, s.initial), b.name
        weak = SE_FRACTION * (s.standard_error or 0.0)
        assert b.value == pytest.approx(s.value, rel=value_rtol, abs=max(1e-15, weak)), b.name
        if s.standard_error is None:
            assert b.standard_error is None and b.interval_95 is None and b.degrees_of_freedom is None, b.name
        else:
            assert b.standard_error == pytest.approx(s.standard_error, rel=se_rtol), b.name
            assert b.degrees_of_freedom == pytest.approx(s.degrees_of_freedom, rel=se_rtol), b.name
            assert b.interval_95 == pytest.approx(s.interval_95, rel=value_rtol, abs=max(1e-15, 3 * weak)), b.name
    assert batched.free_names == single.free_names
    assert batched.covariance.shape == single.covariance.shape
    scale = np.max(np.abs(single.covariance), initial=0.0)
    np.testing.assert_allclose(batched.covariance, single.covariance, rtol=0, atol=se_rtol * scale)
    np.testing.assert_allclose(batched.correlation, single.correlation, rtol=0, atol=se_rtol)
    assert batched.covariance_method == single.covariance_method
    assert batched.cost == pytest.approx(single.cost, rel=value_rtol)
    bi, si = batched.identifiability, single.identifiability
    assert (bi.rank, bi.n_free, bi.warnings, bi.dependencies) == (si.rank, si.n_free, si.warnings, si.dependencies)
    assert len(bi.unidentified) == len(si.unidentified)
    for b, s in zip(bi.unidentified, si.unidentified):  # eigen-directions: to the rounding of their algebra
        assert b["direction"].keys() == s["direction"].keys()
        assert b["eigenvalue"] == pytest.approx(s["eigenvalue"], rel=se_rtol, abs=1e-12)
        for name, weight in s["direction"].items():
            assert b["direction"][name] == pytest.approx(weight, rel=se_rtol, abs=1e-9), name
    assert bi.condition_number == pytest.approx(si.condition_number, rel=se_rtol)
    for b, s in zip(batched.residuals, single.residuals, strict=True):
        assert (b.name, b.unit, b.count, b.noise_assumed) == (s.name, s.unit, s.count, s.noise_assumed)
        for key in ("rms", "noise_estimate", "lag1_autocorrelation"):
            assert getattr(b, key) == pytest.approx(getattr(s, key), rel=se_rtol, abs=1e-12), (b.name, key)
        # a mean near 0 is a cancellation of residuals of size rms: compare it on that scale
        assert b.mean == pytest.approx(s.mean, abs=se_rtol * s.rms), b.name
    assert (batched.validation is None) == (single.validation is None)
    if single.validation is not None:
        np.testing.assert_allclose(batched.validation["fit_span_s"], single.validation["fit_span_s"], rtol=1e-12)
        assert batched.validation["streams"].keys() == single.validation["streams"].keys()
        for name, stream in single.validation["streams"].items():
            for key in ("rms", "noise_floor"):
                assert batched.validation["streams"][name][key] == pytest.approx(stream[key], rel=se_rtol), (name, key)
    assert batched.series.keys() == single.series.keys()
    for key, values in single.series.items():
        # A residual moves with the estimates (by their ~1e-9 relative difference times its
        # sensitivity), not in proportion to itself: near-zero elements get the series' scale.
        scale = float(np.nanmax(np.abs(values))) if np.size(values) and np.any(np.isfinite(values)) else 0.0
        np.testing.assert_allclose(batched.series[key], values, rtol=se_rtol, atol=se_rtol * scale + 1e-12,
                                   err_msg=key)
    runs = [[a for a in result.adequacy if a["check"] == "free_run"] for result in (batched, single)]
    assert [a["subject"] for a in runs[0]] == [a["subject"] for a in runs[1]]
    for b, s in zip(*runs):  # the fleet's rollouts run stacked: the same arithmetic, vmapped
        assert (b["passed"], b["starts"]) == (s["passed"], s["starts"]), s["subject"]
        for key in ("value", "rms", "floor", "without_worst"):
            assert b[key] == pytest.approx(s[key], rel=se_rtol), (s["subject"], key)
    assert batched.to_dict().keys() == single.to_dict().keys()


def test_fit_many_equals_the_single_fits(fleet, singles):
    results, info, calls = fleet
    assert len(results) == len(SEEDS)
    assert info.groups == [[0, 1, 2]] and info.chunks == [3]  # one compiled batch, one call
    for batched, single in zip(results, singles[0]):
        assert single.converged
        assert any(a["check"] == "free_run" for a in single.adequacy)  # compared by assert_same
        assert_same(batched, single)
    # progress as fit reports it: (stage, step, total, cost) from the host, every stage
    stages = {c[0] for c in calls}
    assert {"kinematic", "dynamic", "joint", "validation", "covariance"} <= stages, stages
    assert all(isinstance(c[1], int) and (c[3] is None or np.isfinite(c[3])) for c in calls)


def test_a_log_without_pose_gets_a_batch_of_its_own(logs, spec, fleet):
    # No pose track: another structure (no kinematic stream), so another compiled batch.
    no_pose = dataclasses.replace(logs[0], pose=None)
    info = FleetInfo()
    results = fit_many([logs[0], no_pose, logs[1], logs[2]], spec, info=info)
    assert info.groups == [[0, 2, 3], [1]]
    alone = results[1]
    assert not alone.parameter("mass").identifiable
    assert any("r–M–J" in w for w in alone.identifiability.warnings)
    assert_same(alone, fit(no_pose, spec))
    for batched, previous in zip([results[0], results[2], results[3]], fleet[0]):
        assert_same(batched, previous)  # the same batch of three as the fixture's, in order


def test_unequal_lengths_are_padded_not_refitted(logs, short_log, singles, spec):
    # the short log in the middle: padded to the others' rows and chunks, masked
    info = FleetInfo()
    results = fit_many([logs[0], short_log, logs[2]], [spec, spec, spec], info=info)
    assert info.groups == [[0, 1, 2]]
    for batched, single in zip(results, [singles[0][0], singles[1], singles[0][2]]):
        assert_same(batched, single)
    # the short log really is shorter (its statistics count fewer residuals than the others')
    assert results[1].residuals[0].count < results[0].residuals[0].count


def test_a_large_group_is_fitted_in_chunks_of_one_compiled_size(logs, singles, spec, monkeypatch):
    # On a CPU one call takes at most CPU_ROWS_PER_DEVICE stream rows a device: with room for
    # three of these logs, five are two calls of three (the last filled with a copy of its last
    # log), both the fixture's compiled batch.
    from omnijax.identify import fleet
    from omnijax.identify.problem import build_problem

    rows = sum(len(data["valid"]) for data in build_problem(logs[0], spec).problem.streams.values())
    monkeypatch.setattr(fleet, "CPU_ROWS_PER_DEVICE", 3 * rows + 1)
    info, told = FleetInfo(), []
    results = fit_many(logs + logs[:2], spec, info=info, progress=lambda stage, *rest: told.append(stage))
    assert info.groups == [[0, 1, 2, 3, 4]] and info.chunks == [3]
    # each call's stage reports name their call, in order
    calls = [stage.rsplit(" (", 1)[1] for stage in told]
    assert calls[0] == "batch 1/2, 3 logs)" and calls[-1] == "batch 2/2, 2 logs)", calls
    assert calls == sorted(calls) and {stage.split(" (")[0] for stage in told} >= {"kinematic", "joint"}
    for batched, single in zip(results, singles[0] + singles[0][:2], strict=True):
        assert_same(batched, single)


def test_huber_loss_priors_and_bounds_follow_the_single_fit(logs):
    # Huber's loss and the bounds are data of the problem; a prior adds a stream (another batch).
    spec = load_spec({"robot": ROBOT_GUESS, "method": {"loss": "huber", "huber_threshold": 1.5},
                      "parameters": {"mass": {"prior_mean": 12.0, "prior_sd": 0.5},
                                     "inertia": {"lower": 0.1, "upper": 0.3}}})
    results = fit_many(logs, spec)
    for batched, log in zip(results, logs):
        assert_same(batched, fit(log, spec))


def test_a_bad_log_is_named_before_anything_is_fitted(logs, spec):
    # a log of another robot in the fleet: two wheels' joint states where the spec has three
    j = logs[2].joints
    two = dataclasses.replace(logs[2], source="robot7.mcap", joints=dataclasses.replace(
        j, position=j.position[:, :2], velocity=j.velocity[:, :2], effort=j.effort[:, :2], names=j.names[:2]))
    info = FleetInfo()
    with pytest.raises(InputError, match=r"logs\[1\] \(robot7.mcap\).*2 wheels.*has 3") as error:
        fit_many([logs[0], two, logs[1]], spec, info=info)
    assert "\n" not in str(error.value)
    assert info.groups == []  # raised while preparing: nothing was fitted
    with pytest.raises(InputError, match=r"spec_or_specs: expected one FitSpec or 2 .* got 3"):
        fit_many(logs[:2], [spec] * 3)
    with pytest.raises(InputError, match=r"logs: expected at least one log"):
        fit_many([], spec)


SHARDED = textwrap.dedent("""
    import json, sys
    import jax
    from omnijax import synthetic
    from omnijax.identify import load_spec
    from omnijax.identify.fleet import FleetInfo, fit_many
    from tests.test_fleet import ROBOT_GUESS, SECONDS, SEEDS, sim_spec
    assert len(jax.devices()) == 4, jax.devices()
    logs = [log for log, _ in synthetic.make_logs(sim_spec(SECONDS), SEEDS)]
    info = FleetInfo()
    results = fit_many(logs, load_spec({"robot": ROBOT_GUESS}), info=info)
    json.dump({"devices": info.devices, "groups": info.groups,
               "results": [r.to_dict() for r in results]}, sys.stdout)
""")


@pytest.fixture(scope="module", autouse=True)
def sharded_run():
    """The 4-device fit, started as the module starts so that it overlaps the in-process fits."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", SHARDED], env=env, cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


def test_sharded_over_four_devices_equals_one_device(fleet, sharded_run):
    stdout, stderr = sharded_run.communicate(timeout=300)
    assert sharded_run.returncode == 0, stderr[-3000:]
    out = json.loads(stdout)
    assert out["devices"] == 4 and out["groups"] == [[0, 1, 2]]  # 3 logs padded to 4, one a device
    for sharded, local in zip(out["results"], fleet[0], strict=True):
        local = local.to_dict()
        for a, b in zip(sharded["parameters"], local["parameters"], strict=True):
            assert a["name"] == b["name"]
            weak = SE_FRACTION * (b["standard_error"] or 0.0)  # as in assert_same
            assert a["value"] == pytest.approx(b["value"], rel=SHARDED_RTOL, abs=weak), a["name"]
            if b["standard_error"] is not None:
                assert a["standard_error"] == pytest.approx(b["standard_error"], rel=SHARDED_SE_RTOL), a["name"]
        scale = np.max(np.abs(local["covariance"]))
        np.testing.assert_allclose(sharded["covariance"], local["covariance"], rtol=0, atol=SHARDED_SE_RTOL * scale)
        # a tie in the last stopping test (see TIE_VALUE_RTOL) may stop one a step apart: on an
        # AVX-512 machine the sharded fits took 5 iterations against 6, their values equal to 1e-10
        assert sharded["converged"] == local["converged"]
        assert abs(sharded["iterations"] - local["iterations"]) <= 1
