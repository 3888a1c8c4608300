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


SPLIT_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import jax
    from omnijax import sharding
    asked = None if sys.argv[1] in ("default", "one item") else int(sys.argv[1])
    count = sharding.split_cpu(asked, at_most=1 if sys.argv[1] == "one item" else None)
    later = sharding.split_cpu(5)  # JAX has started: the count stays
    print(json.dumps({"count": count, "later": later, "devices": len(jax.devices("cpu")),
                      "cores": sharding.usable_cores()}))
    """
)


def _split(argument: str, xla_flags: str = "") -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags)
    done = subprocess.run([sys.executable, "-c", SPLIT_SCRIPT, argument], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_split_cpu_gives_one_device_per_core_unless_the_user_chose():
    default = _split("default")
    assert default["count"] == default["devices"] == default["later"] == default["cores"]
    three = _split("3")
    assert (three["count"], three["later"], three["devices"]) == (3, 3, 3)
    assert _split("one item")["count"] == 1  # the default capped: one item to shard, one device
    # A host device count in XLA_FLAGS is the user's choice: the default keeps it, an explicit count wins.
    assert _split("default", "--xla_force_host_platform_device_count=2")["count"] == 2
    assert _split("3", "--xla_force_host_platform_device_count=2")["count"] == 3


def test_split_cpu_rejects_a_bad_count():
    import pytest

    from omnijax import sharding

    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="count: expected an integer >= 1"):
            sharding.split_cpu(bad)
        with pytest.raises(ValueError, match="at_most: expected an integer >= 1"):
            sharding.split_cpu(at_most=bad)


TAKE_SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    import numpy as np
    from omnijax import sharding
    mesh = sharding.batch_mesh()
    host = {"a": np.arange(8 * 3.0).reshape(8, 3), "b": np.arange(8)}
    placed = sharding.shard_batch(host, mesh)
    index = [7, 0, 3, 3, 4]
    rows = sharding.take_rows(placed, index)
    whole = sharding.take_rows(sharding.replicate(host, mesh), index)
    ok = all(np.array_equal(rows[k], host[k][index]) and np.array_equal(whole[k], host[k][index]) for k in host)
    empty = sharding.take_rows(placed, [])
    print(json.dumps({"devices": len(jax.devices()), "ok": bool(ok), "empty": list(empty["a"].shape)}))
    """
)


def test_take_rows_reads_the_rows_from_their_shards():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", TAKE_SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {"devices": 4, "ok": True, "empty": [0, 3]}


def test_take_rows_indexes_as_numpy_does():
    import jax.numpy as jnp
    import numpy as np
    import pytest

    from omnijax import sharding

    tree = {"a": jnp.arange(12.0).reshape(4, 3), "b": np.arange(4)}
    rows = sharding.take_rows(tree, [-1, 0, 2])
    np.testing.assert_array_equal(rows["a"], np.arange(12.0).reshape(4, 3)[[-1, 0, 2]])
    np.testing.assert_array_equal(rows["b"], [3, 0, 2])
    for bad in ([4], [-5]):
        with pytest.raises(IndexError, match=r"index: expected rows in \[-4, 4\)"):
            sharding.take_rows(tree, bad)


def test_split_cpu_without_a_cpu_backend_reports_no_cpu_devices(monkeypatch):
    # JAX_PLATFORMS naming only an accelerator: jax.devices("cpu") raises; the split is moot.
    import jax

    from omnijax import sharding

    def devices(backend=None):
        raise RuntimeError(f"Unknown backend {backend}")

    monkeypatch.setattr(jax, "devices", devices)
    assert sharding.split_cpu() == 0
