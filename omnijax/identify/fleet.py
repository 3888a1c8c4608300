"""Fleet fits: ``fit_many(logs, spec)`` is the fit mapped over a stack of logs.

Every stage of a fit is a pure function of its :class:`FitProblem` (``fitting.fit_core``), so a
fleet fit is the same stages with each one ``vmap``-ped over a *log axis*:

1. each log becomes its problem on the host (``build_problem``: the clock-offset search, the
   streams' arrays padded to bucket sizes), every log checked before any is fitted;
2. logs whose problems share a static structure (parameter layout, streams present, options)
   form a group; within it every array is padded to the group's largest (masked rows: zero
   residuals and zero Jacobian rows, so padding changes neither estimates nor errors), and the
   problems are stacked;
3. ``fit_core`` runs on the stack with batched stages: ``shard_map`` of ``vmap`` over a 1-D
   device mesh (``omnijax.sharding``), so each device fits its share of the logs, each log's
   solver loop on the device that holds it. On a CPU a large group is fitted in chunks of one
   compiled size (:data:`CPU_ROWS_PER_DEVICE`): a batch runs fastest while each device's share
   stays in its caches;
4. each log's slice of the outputs becomes its :class:`FitResult` (``assemble``), as in ``fit``;
   the free-run rollouts of the report (``freerun``) are stacked too, one sharded call for all
   logs with the same horizons.

So ``fit_many`` returns, for every log, what ``fit`` returns (the tests compare them field by
field): the same arithmetic, batched. Logs of different lengths share a compiled batch (padded to
the longest), logs of another structure (wheel count, a missing stream) get a batch of their own.

Bad input: by default the first log that cannot be fitted raises
:class:`~omnijax.errors.InputError` naming its index and source, before any fitting (a fleet
run that silently drops a robot is worse than one that stops), and a fit that fails
numerically raises :class:`~omnijax.errors.FitError`. With ``errors="return"`` each log's
failure is its own: its slot of the results holds the exception, the others are fitted. A
fit that does not converge says so in its result. Fitted in several calls, each call's stage
reports to ``progress`` name it ("joint (batch 2/13, 8 logs)").

>>> from omnijax.identify.fleet import fit_many              # doctest: +SKIP
>>> results = fit_many([log_a, log_b], load_spec("fitting/omni3.toml"))   # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Sequence

import jax
import numpy as np
from jax.sharding import PartitionSpec

from omnijax import sharding
from omnijax.errors import FitError, InputError
from omnijax.identify import fitting, freerun
from omnijax.identify.assemble import assemble, free_run_request
from omnijax.identify.problem import build_problem, pad_problem
from omnijax.identify.spec import FitSpec

__all__ = ["fit_many", "FleetInfo", "batched_stages", "CPU_ROWS_PER_DEVICE"]

# On a CPU a group is fitted in chunks of at most this many rows a device (a log's rows: the sum
# of its streams' padded rows), every chunk padded to one size (one compile). A batch's time per
# log grows once a device's share outgrows the caches: measured on a 2-core EPYC (32 MB L3), 100 Hz
# logs, chunk after chunk against one batch: 25 s logs (3328 rows) were fastest at 4-6 logs a
# device (0.065-0.074 s a log; 0.10 s in one batch of 48 a device), 10 s logs (1216 rows) at 12-16
# (0.038-0.043 s): both ~15-20 thousand rows. An accelerator takes the group whole.
CPU_ROWS_PER_DEVICE = 16384


@dataclasses.dataclass
class FleetInfo:
    """How a fleet fit went (``fit_many(..., info=FleetInfo())`` fills it), for benchmarks and tests.

    Attributes:
        groups: the log indices of each batch (one compiled structure each), in order.
        chunks: per group, the logs fitted in one call (its compiled batch size, padding included).
        devices: the number of devices the log axis was sharded over.
        timings: s per stage of the whole fleet fit (prepare, fit, assemble, total).
    """

    groups: list = dataclasses.field(default_factory=list)
    chunks: list = dataclasses.field(default_factory=list)
    devices: int = 1
    timings: dict = dataclasses.field(default_factory=dict)


def _batched(mesh, fn, batched_args):
    """``fn`` vmapped over the leading axis of the arguments flagged in ``batched_args`` (the others
    shared), that axis sharded over ``mesh``: jitted ``shard_map`` of ``vmap``."""
    axis = PartitionSpec(sharding.BATCH_AXIS)
    local = jax.vmap(fn, in_axes=tuple(0 if b else None for b in batched_args))
    specs = tuple(axis if b else PartitionSpec() for b in batched_args)
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=axis, check_vma=False),
                   compiler_options=fitting.COMPILER_OPTIONS)


@functools.lru_cache(maxsize=32)
def _free_run_kernel(mesh, steps: tuple, arguments: int):
    return _batched(mesh, freerun.kernel(steps), (True,) * arguments)


def _free_runs(requests: dict, mesh) -> dict:
    """{log index: its free-run rows} for ``requests`` {index: ``free_run_request`` (not None)}: the
    rollouts of logs with the same horizons and shapes stacked into one batched, sharded call,
    where log by log each was a call of its own (most of a short log's report time)."""
    rollouts = {i: freerun.prepare(*request[1:]) for i, request in requests.items()}
    runs = {i: [] for i, r in rollouts.items() if r is None}  # too few starts: no rows, as in fit
    groups: dict = {}
    for i, r in rollouts.items():
        if r is not None:
            inputs = (requests[i][0], *r.args)
            shapes = tuple((np.shape(a), np.result_type(a)) for a in jax.tree.leaves(inputs))
            groups.setdefault((r.steps, jax.tree.structure(inputs), shapes), []).append((i, inputs))
    for (steps, _, _), members in groups.items():
        stacked = jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]),
                               *[inputs for _, inputs in members])
        stacked, _ = sharding.pad_to_multiple(stacked, sharding.mesh_size(mesh))
        kernel = _free_run_kernel(mesh, steps, len(stacked))
        out, cov = sharding.gather(kernel(*sharding.shard_batch(stacked, mesh)))
        for row, (i, _) in enumerate(members):
            try:
                runs[i] = freerun.records(rollouts[i], requests[i][1], out[row], cov[row])
            except (np.linalg.LinAlgError, FloatingPointError):
                runs[i] = None  # assemble runs it again alone and reports the failure as fit does
    return runs


@functools.lru_cache(maxsize=8)
def batched_stages(mesh) -> fitting.Stages:
    """The fit's stages mapped over a leading log axis sharded over ``mesh``: shard_map of vmap
    (made once per mesh, so a second fleet fit reuses the compiled batches)."""
    batched = functools.partial(_batched, mesh)
    return fitting.Stages(
        stage_program=batched(fitting.stage_program_impl, (True, True, False, True, True, False, False)),
        finish_program=batched(fitting.finish_program_impl, (True, True, True, False, True)),
        validation_weights=batched(fitting.validation_weights_impl, (True, False, False)),
        prediction_program=batched(fitting.prediction_program_impl, (True, True, True)),
        batched=True,
    )


def _specs(spec_or_specs, n: int) -> list[FitSpec]:
    if isinstance(spec_or_specs, FitSpec):
        return [spec_or_specs] * n
    specs = list(spec_or_specs)
    if len(specs) != n or not all(isinstance(s, FitSpec) for s in specs):
        raise InputError(f"spec_or_specs: expected one FitSpec or {n} (one per log), got {len(specs)}")
    return specs


def _stack(problems, target):
    """The problems padded to ``target``'s row counts and stacked along a new leading axis."""
    padded = [pad_problem(problem, target) for problem in problems]
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *padded)


def _chunk_size(target, count: int, devices: int, platform: str) -> int:
    """How many logs one batched call fits: the group (rounded up to the devices), on a CPU at
    most :data:`CPU_ROWS_PER_DEVICE` rows a device (at least one log a device)."""
    per_device = -(-count // devices)
    if platform == "cpu":
        rows = sum(int(data["valid"]) for data in target.streams.values())
        per_device = min(per_device, max(1, CPU_ROWS_PER_DEVICE // max(rows, 1)))
    return per_device * devices


def _labelled(progress, label: str, stage: str, *rest) -> None:
    progress(f"{stage} ({label})", *rest)


def fit_many(logs: Sequence, spec_or_specs, *, devices=None, progress=None, info: FleetInfo | None = None,
             errors: str = "raise"):
    """Fit many logs at once; returns one :class:`FitResult` per log, in order (module docstring).

    Arguments:
        logs: ``omnijax.logs.Log`` objects (wheel joint states, and a pose track and torques as
            for :func:`~omnijax.identify.fit`).
        spec_or_specs: one ``FitSpec`` for every log, or a sequence of one per log.
        devices: the devices to shard the log axis over (default ``jax.devices()``).
        progress: optional callable progress(stage, step, total, cost), called between the
            batched stages (step: the most iterations any log of the batch took).
        info: optional :class:`FleetInfo` to fill.
        errors: "raise" (the first log that cannot be fitted raises) or "return" (its slot of
            the results holds its InputError or FitError; the others are fitted).

    Raises:
        InputError: naming the index and source of the first log that cannot be fitted, before
            any fitting; or a spec list of the wrong length.
        FitError: a log's fit failed numerically (with ``errors="raise"``).
    """
    if errors not in ("raise", "return"):
        raise InputError(f"errors: expected 'raise' or 'return', got {errors!r}")
    logs = list(logs)
    if not logs:
        raise InputError("logs: expected at least one log, got none")
    specs = _specs(spec_or_specs, len(logs))
    info = FleetInfo() if info is None else info
    t_start = time.perf_counter()
    mesh = sharding.batch_mesh(devices)
    info.devices = sharding.mesh_size(mesh)
    results = [None] * len(logs)
    with jax.enable_x64(True):
        prepared = {}
        for i, (log, spec) in enumerate(zip(logs, specs)):
            try:
                prepared[i] = build_problem(log, spec)
            except InputError as error:
                error = InputError(f"logs[{i}] ({log.source or 'in memory'}): {error}")
                if errors == "raise":
                    raise error from None
                results[i] = error
        info.timings["prepare"] = time.perf_counter() - t_start
        groups: dict = {}
        for i, p in prepared.items():  # one group per static structure
            groups.setdefault((p.problem.config, jax.tree.structure(p.problem)), []).append(i)
        t0 = time.perf_counter()
        platform = mesh.devices.flat[0].platform
        plan = []  # (logs, batch size, row targets) of each batched call
        for members in groups.values():
            info.groups.append(list(members))
            target = jax.tree.map(lambda *leaves: max(np.shape(leaf)[0] if np.ndim(leaf) else 0 for leaf in leaves),
                                  *[prepared[i].problem for i in members])  # the largest rows of each array
            info.chunks.append(size := _chunk_size(target, len(members), info.devices, platform))
            plan += [(members[start:start + size], size, target) for start in range(0, len(members), size)]
        for k, (members, size, target) in enumerate(plan):
            # Several calls: each one's stage reports say which call they belong to.
            told = progress if progress is None or len(plan) == 1 else functools.partial(
                _labelled, progress, f"batch {k + 1}/{len(plan)}, {len(members)} logs")
            _fit_chunk(members, size, target, prepared, logs, specs, batched_stages(mesh), mesh, told, results,
                       errors)
        info.timings["fit"] = time.perf_counter() - t0
    info.timings["total"] = time.perf_counter() - t_start
    return results


def _fit_chunk(members, size, target, prepared, logs, specs, stages, mesh, progress, results, errors) -> None:
    """Fit the logs ``members`` in one batched call of ``size`` logs (the last repeated to fill
    it) and put each one's :class:`FitResult` (or, with ``errors="return"``, its FitError) into ``results``."""
    stacked, _ = sharding.pad_to_multiple(_stack([prepared[i].problem for i in members], target), size)
    run = dataclasses.replace(stages, host_free=np.asarray(stacked.free))
    outputs = fitting.fit_core(sharding.shard_batch(stacked, mesh), progress, stages=run,
                               put=lambda a: sharding.shard_batch(a, mesh))
    outputs = jax.tree.map(np.asarray, sharding.gather(outputs))
    rows = {i: jax.tree.map(lambda a, row=row: np.asarray(a)[row], outputs) for row, i in enumerate(members)}
    requests = {i: free_run_request(prepared[i], rows[i], logs[i], specs[i]) for i in members}
    runs = _free_runs({i: r for i, r in requests.items() if r is not None}, mesh)
    for i in members:
        try:
            results[i] = assemble(prepared[i], rows[i], logs[i], specs[i],
                                  {"prepare": 0.0, "batch": len(members)}, time.perf_counter(), runs.get(i))
        except FitError as error:
            if errors == "raise":
                raise
            results[i] = error
