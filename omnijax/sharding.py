"""Batch-axis sharding across devices and hosts, and chunking helpers (sweeps, fleet fits).

Every batched computation in omnijax has one *batch axis* (robots in a sweep, logs in a fleet
fit). These helpers lay that axis across a 1-D device :class:`jax.sharding.Mesh` and leave the
rest to ``jax.jit``: a function jitted over arrays whose batch axis is sharded runs each shard on
its own device (computation follows data), and its per-item outputs come back sharded the same
way. Nothing here changes global JAX configuration.

One CPU, several GPUs, many hosts: the same code.

- One process, one device: ``batch_mesh()`` is a 1-device mesh and sharding is a no-op.
- One process, several devices (GPUs, or a CPU split with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` set *before* JAX is imported): the mesh
  spans ``jax.devices()``.
- One CPU, all its cores: XLA:CPU runs one device's fused loops on one core, so a batch gains
  the other cores only as several host devices. :func:`split_cpu` (called by ``omnijax sweep``
  and ``omnijax fit LOG1 LOG2 …``, before any JAX work) sets ``jax_num_cpu_devices`` to the
  number of usable cores; measured on this project's 2-core machine, a sweep runs
  1.35–1.67× faster on 2 host devices (``benchmarks/bench_sweep.py``).
- Many hosts: call ``jax.distributed.initialize()`` (coordinator address, process count and id;
  on SLURM/TPU pods it reads them from the environment) in every process *before* any other JAX
  call, then run the same program in every process. ``jax.devices()`` then lists every device
  of every host, ``batch_mesh()`` spans them all, :func:`shard_batch` builds each global array
  from the process's own copy of the host data (every process must hold the same host array,
  e.g. built from the same spec and seed), and :func:`gather` brings results back to every
  process with ``multihost_utils.process_allgather``. CPU-only hosts need CPU collectives:
  ``jax.config.update("jax_cpu_collectives_implementation", "gloo")`` before ``initialize``.
  ``tests/test_distributed.py`` runs a sweep and a fleet fit this way in two processes on one
  machine and checks them against one process.

>>> import numpy as np
>>> mesh = batch_mesh()
>>> padded, n = pad_to_multiple({"x": np.arange(5.0)}, len(mesh.devices.flat))
>>> print(gather(shard_batch(padded, mesh))["x"][:n])
[0. 1. 2. 3. 4.]
"""

from __future__ import annotations

import os
from typing import Any, Iterator, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "BATCH_AXIS",
    "split_cpu",
    "usable_cores",
    "batch_mesh",
    "batch_sharding",
    "replicated_sharding",
    "mesh_size",
    "pad_to_multiple",
    "shard_batch",
    "replicate",
    "gather",
    "take_rows",
    "chunk_slices",
]

BATCH_AXIS = "batch"  # the name of the one mesh axis the batch is laid along


def usable_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def split_cpu(count: int | None = None, at_most: int | None = None) -> int:
    """Split the CPU into ``count`` JAX host devices (default: :func:`usable_cores`); returns the CPU
    device count in effect.

    An application's choice, made once, before any JAX computation (JAX fixes the device count
    when its backends start); a library never calls it at import. Without ``count`` it leaves
    the count alone where the user already chose one (``--xla_force_host_platform_device_count``
    in ``XLA_FLAGS``, or ``jax_num_cpu_devices`` already set); where JAX has already started, the
    count is what JAX has. It changes only the CPU platform: on a machine with GPUs the default
    devices stay the GPUs.

    Args:
        count: ≥ 1 host devices (default: one per usable core, unless the user chose).
        at_most: a cap on the default count (e.g. the number of items in the batch: a device
            with nothing to do would only hold padding).
    """
    for name, value in (("count", count), ("at_most", at_most)):
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
            raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    # The user's own choice stands unless a count is asked for here.
    chosen = ("xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
              or jax.config.jax_num_cpu_devices not in (-1, None))
    if count is not None or not chosen:
        if count is None:
            count = usable_cores() if at_most is None else min(usable_cores(), at_most)
        try:
            jax.config.update("jax_num_cpu_devices", count)
        except RuntimeError:  # backends already started: keep their devices
            pass
    try:
        return len(jax.devices("cpu"))
    except RuntimeError:  # JAX_PLATFORMS without cpu (an accelerator only): no CPU devices
        return 0


def batch_mesh(devices: Sequence[jax.Device] | None = None, axis_name: str = BATCH_AXIS) -> Mesh:
    """A 1-D mesh over ``devices`` (default: ``jax.devices()``, every device of every process).

    Args:
        devices: the devices to spread the batch over, in order.
        axis_name: the mesh axis' name.
    """
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices: expected at least one device, got none")
    return Mesh(np.asarray(devices, dtype=object), (axis_name,))


def mesh_size(mesh: Mesh) -> int:
    """The number of devices in ``mesh``."""
    return int(mesh.devices.size)


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Sharding of an array whose axis ``axis`` is the batch, split over the mesh's first axis."""
    spec = (None,) * axis + (mesh.axis_names[0],)
    return NamedSharding(mesh, PartitionSpec(*spec))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """Sharding of an array held whole on every device of ``mesh`` (shared inputs)."""
    return NamedSharding(mesh, PartitionSpec())


def pad_to_multiple(tree: Any, multiple: int, axis: int = 0) -> tuple[Any, int]:
    """Pad every leaf's batch axis to a multiple of ``multiple`` by repeating its last item.

    Repeating a real item (not zeros) keeps padded rows valid inputs: a padded robot is a real
    robot, so nothing divides by zero; drop the padding from the results with ``[:n]``.

    Args:
        tree: pytree of arrays sharing the size n of axis ``axis``.
        multiple: ≥ 1, typically the mesh size.
        axis: the batch axis.

    Returns:
        (padded tree, n).
    """
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return tree, 0
    sizes = {np.shape(leaf)[axis] for leaf in leaves}
    if len(sizes) != 1:
        raise ValueError(f"tree: expected one batch size along axis {axis}, got {sorted(sizes)}")
    n = sizes.pop()
    if n == 0:
        raise ValueError("tree: expected a non-empty batch, got size 0")
    extra = (-n) % int(multiple)
    if extra == 0:
        return tree, n

    def pad(leaf):
        leaf = np.asarray(leaf)
        last = np.take(leaf, [n - 1], axis=axis)
        return np.concatenate([leaf, np.repeat(last, extra, axis=axis)], axis=axis)

    return jax.tree.map(pad, tree), n


def shard_batch(tree: Any, mesh: Mesh | None = None, axis: int = 0) -> Any:
    """Global arrays of ``tree``'s host leaves with axis ``axis`` split across ``mesh``.

    Each process builds only the shards of its own devices from its copy of the host data
    (``jax.make_array_from_callback``), so this works unchanged on many hosts. The batch size
    must be a multiple of the mesh size (see :func:`pad_to_multiple`).

    Args:
        tree: pytree of host arrays (numpy or jax), all with the same size along ``axis``.
        mesh: from :func:`batch_mesh` (default: over ``jax.devices()``).
        axis: the batch axis.
    """
    mesh = batch_mesh() if mesh is None else mesh
    sharding = batch_sharding(mesh, axis)
    size = mesh_size(mesh)

    def put(leaf):
        leaf = np.asarray(leaf)
        if leaf.shape[axis] % size:
            raise ValueError(
                f"shard_batch: batch size {leaf.shape[axis]} (axis {axis}) is not a multiple of the "
                f"{size} devices of the mesh; pad it first with pad_to_multiple"
            )
        return jax.make_array_from_callback(leaf.shape, sharding, lambda index: leaf[index])

    return jax.tree.map(put, tree)


def replicate(tree: Any, mesh: Mesh | None = None) -> Any:
    """Global arrays of ``tree``'s host leaves held whole on every device of ``mesh``."""
    mesh = batch_mesh() if mesh is None else mesh
    sharding = replicated_sharding(mesh)

    def put(leaf):
        leaf = np.asarray(leaf)
        return jax.make_array_from_callback(leaf.shape, sharding, lambda index: leaf[index])

    return jax.tree.map(put, tree)


def gather(tree: Any) -> Any:
    """Numpy copies of (possibly sharded, possibly multi-host) arrays, whole on every process."""
    if jax.process_count() > 1:  # pragma: no cover - needs several processes
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def take_rows(tree: Any, index) -> Any:
    """Numpy copies of the rows ``index`` (along axis 0) of (possibly sharded) arrays.

    Only the shards that hold those rows are read, and only those rows copied: a few rows of a
    large batched output cost what they weigh, where :func:`gather` would first assemble the
    whole array on the host (measured: 15–100 ms for a 54 MB array split over 2 CPU devices,
    0.2 ms for its shards). With several processes it gathers (every process gets the rows).

    Args:
        tree: pytree of arrays sharing their axis-0 size n.
        index: (k,) int row indices in [-n, n) (negative ones count from the end, as in numpy).

    Raises:
        IndexError: an index outside [-n, n).
    """
    index = np.asarray(index, dtype=int).reshape(-1)
    sizes = {np.shape(leaf)[0] for leaf in jax.tree.leaves(tree)}
    if len(sizes) > 1:
        raise ValueError(f"tree: expected one size along axis 0, got {sorted(sizes)}")
    size = sizes.pop() if sizes else 0
    if np.any((index < -size) | (index >= size)):
        raise IndexError(f"index: expected rows in [-{size}, {size}), got {index.min()} … {index.max()}")
    index = index % max(size, 1)  # numpy's negative indices
    if jax.process_count() > 1:  # pragma: no cover - needs several processes
        return jax.tree.map(lambda a: np.asarray(a)[index], gather(tree))

    def take(a):
        if not isinstance(a, jax.Array):
            return np.asarray(a)[index]
        out, filled = None, np.zeros(len(index), bool)
        for shard in a.addressable_shards:
            start, stop, _ = (shard.index[0] if shard.index else slice(None)).indices(a.shape[0])
            inside = (index >= start) & (index < stop) & ~filled  # replicas: each row read once
            if not inside.any():
                continue
            # A CPU shard converts without a copy; indexing on the device would compile a
            # gather for every distinct number of rows.
            rows = np.asarray(shard.data)[index[inside] - start]
            if out is None:
                out = np.empty((len(index),) + rows.shape[1:], rows.dtype)
            out[inside] = rows
            filled |= inside
        if out is None:  # no rows asked for
            return np.asarray(a[:0])
        if not filled.all():  # pragma: no cover - every row lives in some addressable shard
            raise RuntimeError("take_rows: some rows are in no addressable shard")
        return out

    return jax.tree.map(take, tree)


def chunk_slices(n: int, size: int) -> Iterator[slice]:
    """Consecutive slices of ``range(n)`` with at most ``size`` items each.

    >>> list(chunk_slices(5, 2))
    [slice(0, 2, None), slice(2, 4, None), slice(4, 5, None)]
    """
    if size < 1:
        raise ValueError(f"size: expected an integer >= 1, got {size!r}")
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
