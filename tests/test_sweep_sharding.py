"""Sharded sweeps: 4 CPU devices give the single-device result (in a subprocess, since
``--xla_force_host_platform_device_count`` must be set before JAX is imported)."""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from omnijax import omni, mecanum
    from omnijax import sharding
    from omnijax.sweep import evaluate, sines, Limits

    assert len(jax.devices()) == 4, jax.devices()
    robots = [omni(n, r, 0.2, 10.0, rolling_friction=0.01) for n in (3, 4, 5) for r in (0.04, 0.06)]
    robots.append(mecanum(0.2, 0.15, 0.05, 8.0))  # 7 robots: the last chunk needs padding
    traj = sines(5, 1.0, 0.02, seed=3)
    limits = Limits(max_wheel_speed=20.0, max_torque=1.0)
    four = sharding.batch_mesh()
    one = sharding.batch_mesh(jax.devices()[:1])
    split = evaluate(robots, traj, limits=limits, mesh=four, chunk_robots=4, per_trajectory=True)
    single = evaluate(robots, traj, limits=limits, mesh=one, per_trajectory=True)
    # The batch really is laid over four devices.
    placed = sharding.shard_batch(np.arange(8.0), four)
    print(json.dumps({
        "devices": [split.devices, single.devices],
        "shards": len({s.device for s in placed.addressable_shards}),
        "metrics": {k: [split.metrics[k].tolist(), single.metrics[k].tolist()] for k in split.metrics},
        "per_trajectory": {k: [split.per_trajectory[k].tolist(), single.per_trajectory[k].tolist()]
                           for k in split.per_trajectory},
    }))
    """
)

# Each device runs the same fused kernel on its own robots; only the XLA thread split differs,
# so results agree to rounding of float64 sums.
RTOL = 1e-12


def test_sharded_sweep_equals_single_device():
    import numpy as np

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == [4, 1]
    assert out["shards"] == 4
    for name, (split, single) in {**out["metrics"], **out["per_trajectory"]}.items():
        np.testing.assert_allclose(np.asarray(split, float), np.asarray(single, float), rtol=RTOL, err_msg=name)
