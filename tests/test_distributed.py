"""Many hosts through ``jax.distributed``: two processes on this machine (one CPU device each,
CPU collectives over gloo) run a sweep and a fleet fit over their global device mesh, and get
what one process gets.

The processes start as the module starts, so that they overlap the in-process references.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from omnijax import omni, synthetic
from omnijax.identify import fit, load_spec
from omnijax.sweep import Limits, evaluate, sines
from tests.test_fleet import ROBOT_GUESS, SECONDS, SEEDS, sim_spec

PROCESSES = 2

WORKER = textwrap.dedent("""
    import json, sys
    import jax
    process, count, port = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=count, process_id=process)
    from omnijax import synthetic
    from omnijax.identify import load_spec
    from omnijax.identify.fleet import FleetInfo, fit_many
    from tests.test_distributed import sweep_inputs
    from tests.test_fleet import ROBOT_GUESS, SECONDS, SEEDS, sim_spec
    from omnijax.sweep import evaluate
    robots, traj, limits = sweep_inputs()
    swept = evaluate(robots, traj, limits=limits, chunk_robots=4)
    logs = [log for log, _ in synthetic.make_logs(sim_spec(SECONDS), SEEDS)]
    info = FleetInfo()
    results = fit_many(logs, load_spec({"robot": ROBOT_GUESS}), info=info)
    out = {"process": process, "processes": jax.process_count(), "devices": len(jax.devices()),
           "local_devices": len(jax.local_devices()), "sweep_devices": swept.devices,
           "sweep": {k: v.tolist() for k, v in swept.metrics.items()},
           "fleet_devices": info.devices, "groups": info.groups, "results": [r.to_dict() for r in results]}
    print(json.dumps(out))
""")

# Each process runs the one-device kernels on its share of the batch; sums are reassociated
# only across the devices' shares: float64 agreement to rounding.
SWEEP_RTOL = 1e-12
# The fleet's batch against fit() one log at a time: tests/test_fleet.py's tolerances for a fit
# that may stop one iteration apart (a tie in the last stopping test).
VALUE_RTOL, SE_RTOL = 2e-6, 1e-4


def sweep_inputs():
    """The robots (5: padded to the 2 processes' devices), trajectories and limits of the sweep."""
    robots = [omni(n, r, 0.2, 10.0, rolling_friction=0.01) for n in (3, 4) for r in (0.04, 0.06)]
    robots.append(omni(5, 0.05, 0.2, 10.0, rolling_friction=0.01))
    return robots, sines(4, 1.0, 0.02, seed=3), Limits(max_wheel_speed=20.0, max_torque=1.0)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module", autouse=True)
def processes():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, str(i), str(PROCESSES), port], env=env, cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(PROCESSES)]
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def outputs(processes):
    outs = []
    for proc in processes:
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-3000:]
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    return outs


def test_the_processes_share_one_mesh(outputs):
    for i, out in enumerate(outputs):
        assert (out["process"], out["processes"], out["devices"], out["local_devices"]) == (i, 2, 2, 1)
        assert out["sweep_devices"] == out["fleet_devices"] == 2


def test_sweep_over_two_processes_equals_one_process(outputs):
    robots, traj, limits = sweep_inputs()
    local = evaluate(robots, traj, limits=limits)
    for out in outputs:  # every process holds every robot's results
        for name, values in out["sweep"].items():
            np.testing.assert_allclose(values, local.metrics[name], rtol=SWEEP_RTOL, err_msg=name)


def test_fleet_over_two_processes_equals_fit(outputs):
    logs = [log for log, _ in synthetic.make_logs(sim_spec(SECONDS), SEEDS)]
    spec = load_spec({"robot": ROBOT_GUESS})
    singles = [fit(log, spec).to_dict() for log in logs]
    for out in outputs:
        assert out["groups"] == [[0, 1, 2]]  # 3 logs padded to 4 rows, 2 on each process' device
        for many, single in zip(out["results"], singles, strict=True):
            assert many["converged"] and single["converged"]
            for a, b in zip(many["parameters"], single["parameters"], strict=True):
                assert a["name"] == b["name"]
                assert a["value"] == pytest.approx(b["value"], rel=VALUE_RTOL), a["name"]
                if b["standard_error"] is not None:
                    assert a["standard_error"] == pytest.approx(b["standard_error"], rel=SE_RTOL), a["name"]
