"""A disk cache of the fit's traced programs, so that a later process skips Python tracing.

JAX's persistent compilation cache (which ``omnijax fit`` switches on) stores compiled code,
but finds it by the *lowered* program: every process still traces the fit's Python into a
jaxpr and lowers it to StableHLO before the cache can answer — for the stage program of a
10-minute log 2–3 s on this project's 2-core machine, more than running it. This cache keeps
the lowered program itself (``jax.export``, serialised) under a key of everything it was traced
from: the stage's name, the abstract inputs (pytree structure with the static fit config,
shapes, dtypes), the backend, the versions of JAX and omnijax and a digest of omnijax's own
source. A later process deserialises it (milliseconds), and its compilation is then a hit of
the persistent compilation cache.

It is off unless :func:`enable` is called (``omnijax fit`` does, beside the compilation cache;
nothing happens at import). The keys whose executables a process ran are kept in the folder's
``recent`` list, and :func:`prefetch` loads those executables in a thread at the next process's
start, while the log is still being read: loading a 10-minute log's stage executable (2.7 MB)
takes 0.3–0.5 s, which otherwise waited until the problem was built and its key known. Only
unbatched programs on one device go through it; a fleet fit
traces once for all its logs anyway. Any failure to read or write an entry falls back to
tracing: the cache can make a fit faster, never different.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import functools
import hashlib
import os
import pickle
import platform
import threading
from pathlib import Path

import jax
import numpy as np

__all__ = ["enable", "disable", "enabled", "cached", "source_digest", "machine_digest", "in_background", "prefetch",
           "RECENT_NAME", "MAX_PREFETCH"]

_STATE = {"directory": None}
_MEMORY: dict = {}
_AHEAD: dict = {}  # key -> Future of a program compiled ahead of its call (see ``ahead``)
_EXECUTABLES: dict = {}  # key -> the compiled executable a call runs (loaded from disk or compiled here)
_PREFETCHED: dict = {}  # key -> Future of (stored entry, output shapes, loaded executable) or None (``prefetch``)
_USED: list = []  # the keys whose executables this process ran, in order (the folder's ``recent`` list)
_USED_LOCK = threading.Lock()
RECENT_NAME = "recent"  # the list of keys the last process ran, in the programs folder
MAX_PREFETCH = 8  # executables ``prefetch`` loads at most (a fit runs six)
EXIT_WAIT_S = 10.0  # s an ending process waits for the prefetch thread (its loads take ~1 s)


def enable(directory) -> Path:
    """Keep traced programs in ``directory`` (created) from now on in this process; returns it."""
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    _STATE["directory"] = path
    return path


def disable() -> None:
    """Stop using the disk cache in this process (programs traced here stay in memory)."""
    _STATE["directory"] = None


def enabled() -> bool:
    """Whether :func:`enable` was called (and :func:`disable` not since)."""
    return _STATE["directory"] is not None


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """A digest of omnijax's Python source: a program traced from other code is another program."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for file in sorted(root.rglob("*.py")):
        digest.update(str(file.relative_to(root)).encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()[:24]


@functools.lru_cache(maxsize=1)
def machine_digest() -> str:
    """A digest of what compiled code depends on beyond the program: jaxlib's version, the
    architecture and (Linux) the CPU's model and every instruction-set flag the kernel lists."""
    parts = [platform.machine(), platform.system()]
    try:
        import jaxlib

        parts.append(getattr(jaxlib, "__version__", "") or getattr(getattr(jaxlib, "version", None), "__version__", ""))
    except ImportError:  # pragma: no cover - jax always comes with jaxlib
        pass
    try:
        seen = set()
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            field = line.split(":", 1)[0].strip()
            if field in ("model name", "flags", "Features", "CPU implementer", "CPU part") and field not in seen:
                seen.add(field)
                parts.append(line)
    except OSError:  # not Linux: the processor's name is what the platform says
        parts.append(platform.processor())
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]


@functools.lru_cache(maxsize=256)
def _static_key(name: str, tree) -> bytes:
    """The digest of what a key shares across calls (the tree's repr, with the static fit config,
    is long: hashed once per structure, not per call)."""
    from omnijax import __version__

    digest = hashlib.sha256()
    parts = (name, repr(tree), jax.__version__, __version__, source_digest(), jax.default_backend())
    for part in parts:
        digest.update(str(part).encode())
    return digest.digest()


@functools.lru_cache(maxsize=64)
def _dtype_name(dtype) -> str:
    return str(dtype)  # numpy's dtype names are Python code: 10 µs a leaf, hundreds of leaves a call


def _key(name: str, leaves, tree) -> str:
    digest = hashlib.sha256(_static_key(name, tree))
    digest.update(repr([(tuple(leaf.shape), _dtype_name(leaf.dtype)) for leaf in leaves]).encode())
    return digest.hexdigest()[:32]


def cached(name: str, impl, compiler_options=None):
    """A callable equal to ``jax.jit(impl, compiler_options=...)`` that loads its lowered program from
    the disk cache when :func:`enable` was called (``name`` identifies the program in the key)."""
    jitted = jax.jit(impl, compiler_options=compiler_options)
    keys: set = set()

    def resolve(args):
        """(key, committed leaves, (function of the leaves, out tree) or None); None under a trace."""
        leaves, tree = jax.tree.flatten(args)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return None  # inside someone's trace (jit, grad, vmap): compose as a jit does
        # Every input committed to one device: host arrays and committed device arrays lower to
        # different argument mappings, so a mix would compile the same program twice.
        device = jax.devices()[0]
        placed = [isinstance(leaf, (jax.Array, jax.ShapeDtypeStruct)) and getattr(leaf, "committed", True)
                  for leaf in leaves]
        moved = iter(jax.device_put([leaf for leaf, done in zip(leaves, placed) if not done], device))  # one call
        leaves = [leaf if done else next(moved) for leaf, done in zip(leaves, placed)]
        key = _key(name, leaves, tree)
        keys.add(key)
        if not enabled():
            return key, leaves, None
        program = _MEMORY.get(key) or _load(key, compiler_options) or _export(key, impl, leaves, tree, compiler_options)
        if program is not None:
            _MEMORY[key] = program
        return key, leaves, program

    def call(*args):
        resolved = resolve(args)
        if resolved is None:
            return jitted(*args)
        key, leaves, program = resolved
        ahead = _AHEAD.get(key)
        compiled = ahead.result() if ahead is not None else None  # waits for a compilation under way
        if compiled is not None:
            try:
                return compiled(args, leaves)
            except (TypeError, ValueError):  # an input the ahead-of-time program was not made for
                pass
        if program is None:
            return jitted(*args)
        function, out_tree = program
        executable = _EXECUTABLES.get(key)
        if executable is None:
            executable = _EXECUTABLES[key] = _stored_or_compiled(key, lambda: function.lower(*leaves),
                                                                 _read_executable(key))
        try:
            return jax.tree.unflatten(out_tree, executable(*leaves))
        except (TypeError, ValueError):  # an input the stored executable was not made for
            return jax.tree.unflatten(out_tree, function(*leaves))

    def ahead(*args):
        """Trace and lower now for inputs like ``args`` (arrays or ``jax.ShapeDtypeStruct``s).

        Returns (the outputs' ``ShapeDtypeStruct``s, ``compile``): ``compile()`` compiles the
        program (any thread: XLA releases the GIL while it compiles), and the next call with such
        inputs runs that executable, waiting for it if it is still being compiled. None under a
        trace. Two threads can thus compile two of the fit's programs at once.
        """
        resolved = resolve(args)
        if resolved is None:
            return None
        key, leaves, program = resolved
        stored = None
        if program is None:
            lowered = jitted.lower(*args)
            out_shapes = lowered.out_info
            run = lambda args, leaves, compiled=None: compiled(*args)  # noqa: E731
        else:
            function, out_tree = program
            run = lambda args, leaves, compiled=None: jax.tree.unflatten(out_tree, compiled(*leaves))  # noqa: E731
            stored = _read_executable(key) if key not in _AHEAD else None
            if stored is not None:  # compiled by an earlier process: its output shapes are stored with it
                lowered = None
                out_shapes = jax.tree.unflatten(out_tree, stored[1])
            else:
                lowered = function.lower(*leaves)
                out_shapes = jax.tree.unflatten(out_tree, jax.tree.leaves(lowered.out_info))
        if key in _AHEAD:  # compiled (or being compiled) already
            return out_shapes, lambda: None
        future = concurrent.futures.Future()
        _AHEAD[key] = future

        def compile_it() -> None:
            try:
                if program is not None:
                    # lowered above unless an executable was stored (lowered then only if it fails to load)
                    def lower():
                        return lowered if lowered is not None else function.lower(*leaves)

                    executable = _stored_or_compiled(key, lower, stored)
                else:
                    executable, _ = _compile(lowered)
            except Exception:  # noqa: BLE001 — the call then compiles as it would have
                future.set_result(None)
                return
            future.set_result(functools.partial(run, compiled=executable))

        return out_shapes, compile_it

    def cache_size() -> int:
        """How many programs this callable has compiled: one per distinct key of its inputs (pytree
        structure with the static config, shapes, dtypes), by ``jax.jit`` or ahead of time."""
        return len(keys)

    call.jitted = jitted
    call.ahead = ahead
    call.cache_size = cache_size
    call.__name__ = name
    call.__doc__ = impl.__doc__
    return call


def _paths(key: str) -> tuple[Path, Path]:
    directory = _STATE["directory"]
    return directory / f"{key}.jaxexport", directory / f"{key}.tree"


def _executable_path(key: str) -> Path:
    return _STATE["directory"] / f"{key}-{machine_digest()}.xla"


def _read_executable(key: str):
    """(the stored entry, its outputs' ``ShapeDtypeStruct``s[, the loaded executable where
    :func:`prefetch` loaded it]) of the executable for ``key`` on this machine, or None (none
    stored, or unreadable)."""
    future = _PREFETCHED.pop(key, None)
    prefetched = future.result() if future is not None else None  # waits for a load under way
    return prefetched if prefetched is not None else _read_stored(key)


def _read_stored(key: str):
    try:
        entry = pickle.loads(_executable_path(key).read_bytes())
        shapes = [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype)) for shape, dtype in entry["out_info"]]
    except Exception:  # noqa: BLE001 — a damaged or foreign entry is a miss
        return None
    return entry, shapes


def _load_executable(entry):
    """The ``jax.stages.Compiled`` of a stored entry on this process's first device, or None."""
    from jax.experimental.serialize_executable import deserialize_and_load

    try:
        return deserialize_and_load(entry["payload"], entry["in_tree"], entry["out_tree"],
                                    execution_devices=[jax.devices()[0]])
    except Exception:  # noqa: BLE001 — an executable this jaxlib cannot load is compiled again
        return None


def _stored_or_compiled(key: str, lower, stored):
    """The executable of ``stored`` (:func:`_read_executable`'s entry, or None), else ``lower()``
    (the lowered program) compiled, and stored for the next process unless JAX's persistent
    cache served it (:func:`_compile`)."""
    executable = None
    if stored is not None:
        executable = stored[2] if len(stored) > 2 else _load_executable(stored[0])
    if executable is None:
        executable, from_cache = _compile(lower())
        if not from_cache:
            _write_executable(key, executable)
    _record_use(key)
    return executable


def _record_use(key: str) -> None:
    """Add ``key`` to this process's ``recent`` list (written at once: a process may end any time)."""
    with _USED_LOCK:
        if key in _USED or _STATE["directory"] is None:
            return
        _USED.append(key)
        _write_atomic(_STATE["directory"] / RECENT_NAME, "\n".join(_USED).encode())


def prefetch(limit: int = MAX_PREFETCH):
    """Load the executables the last process ran (its ``recent`` list) in a background thread,
    largest first; a later call or ``ahead`` with such a key takes it from there (waiting for a
    load under way) instead of reading it. Returns the thread, or None (nothing to load).

    A key names the program, its input shapes and omnijax's source, so an executable another
    log's fit needs is never taken by mistake: it is merely not used (its load was wasted work
    in a thread that ran while the main one read the log).
    """
    if not enabled():
        return None
    try:
        keys = (_STATE["directory"] / RECENT_NAME).read_text().split()
    except OSError:
        return None
    sizes = {}
    for key in keys:
        if key not in _PREFETCHED and key not in _EXECUTABLES:
            try:
                sizes[key] = _executable_path(key).stat().st_size
            except OSError:
                continue
    chosen = sorted(sizes, key=lambda k: -sizes[k])[:limit]  # the stage program's, needed first, is the largest
    if not chosen:
        return None
    futures = {key: concurrent.futures.Future() for key in chosen}
    _PREFETCHED.update(futures)

    def load_all() -> None:
        for key, future in futures.items():
            try:
                stored = _read_stored(key)
                executable = _load_executable(stored[0]) if stored is not None else None
                future.set_result(None if executable is None else (*stored, executable))
            except BaseException:  # noqa: BLE001 — a load that fails is a miss: the call reads or compiles
                future.set_result(None)

    thread = threading.Thread(target=load_all, daemon=True, name="omnijax-prefetch")
    thread.start()
    # A process that ends early (a bad log) waits for the loads: a daemon thread still inside
    # XLA while the interpreter tears jaxlib down could crash the exit.
    atexit.register(thread.join, EXIT_WAIT_S)
    return thread


_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_THREAD = threading.local()  # .hits: persistent-cache hits recorded in this thread
_LISTENING = threading.Lock()  # guards _STATE["listening"]


def _count_cache_hit(event: str, **kwargs) -> None:
    if event == _CACHE_HIT_EVENT:
        _THREAD.hits = getattr(_THREAD, "hits", 0) + 1


def _compile(lowered):
    """(``lowered`` compiled, whether JAX's persistent compilation cache served it).

    An executable the persistent cache deserialised cannot be serialised again whole (jaxlib
    0.10.2 on CPU: the copy loads, then fails when run with "Function add_divide_fusion not
    found"), so such an executable is never stored. JAX records a hit as a monitoring event in
    the compiling thread, counted here per thread.
    """
    with _LISTENING:
        if not _STATE.get("listening"):
            jax.monitoring.register_event_listener(_count_cache_hit)
            _STATE["listening"] = True
    before = getattr(_THREAD, "hits", 0)
    executable = lowered.compile()
    return executable, getattr(_THREAD, "hits", 0) != before


def _write_executable(key: str, compiled) -> None:
    """Store ``compiled`` for a later process (nothing where it cannot be serialised or written)."""
    try:
        from jax.experimental.serialize_executable import serialize

        payload, in_tree, out_tree = serialize(compiled)
        out_info = [(tuple(leaf.shape), str(leaf.dtype)) for leaf in jax.tree.leaves(compiled.out_info)]
        data = pickle.dumps({"payload": payload, "in_tree": in_tree, "out_tree": out_tree, "out_info": out_info})
    except Exception:  # noqa: BLE001 — e.g. a program with closed-over constants: not stored
        return
    _write_atomic(_executable_path(key), data)


def _write_atomic(path: Path, data: bytes) -> None:
    """Write under a temporary name and rename: a reader never sees half an entry."""
    try:
        # the process and thread in the name: two writers of one entry never share a temporary
        temporary = path.with_suffix(path.suffix + f".{os.getpid()}.{threading.get_ident()}.tmp")
        temporary.write_bytes(data)
        os.replace(temporary, path)
    except OSError:
        pass


def _load(key: str, compiler_options):
    program_path, tree_path = _paths(key)
    try:
        exported = jax.export.deserialize(bytearray(program_path.read_bytes()))
        out_tree = pickle.loads(tree_path.read_bytes())
    except Exception:  # noqa: BLE001 — a damaged entry (flatbuffers raises struct.error, IndexError, ...) is a miss
        return None
    return _runnable(exported, compiler_options), out_tree


def _runnable(exported, compiler_options):
    """``exported`` as a jitted function whose name carries omnijax's source digest.

    The name is the lowered module's, which JAX's persistent compilation cache puts in its key:
    this version's programs are then never served by that cache from an earlier version's
    entries (same lowering, other source), whose executables could not be stored whole
    (:func:`_compile`); compiled afresh, they are stored and later loaded without lowering.
    """
    def program(*leaves):
        return exported.call(*leaves)

    program.__name__ = program.__qualname__ = f"omnijax_{source_digest()[:16]}"
    return jax.jit(program, compiler_options=compiler_options)


def _export(key: str, impl, leaves, tree, compiler_options):
    structure = []

    def flat(*flat_leaves):
        out = impl(*jax.tree.unflatten(tree, flat_leaves))
        structure.append(jax.tree.structure(out))  # recorded while tracing: no second trace
        return jax.tree.leaves(out)

    try:
        specs = [jax.ShapeDtypeStruct(leaf.shape, leaf.dtype) for leaf in leaves]
        exported = jax.export.export(jax.jit(flat, compiler_options=compiler_options))(*specs)
        out_tree = structure[0]
        blob = exported.serialize()
    except ImportError:  # no flatbuffers: trace as usual
        return None
    program_path, tree_path = _paths(key)
    for path, data in ((program_path, bytes(blob)), (tree_path, pickle.dumps(out_tree))):
        _write_atomic(path, data)
    return _runnable(exported, compiler_options), out_tree


def in_background(work) -> concurrent.futures.Future:
    """Run ``work()`` in a daemon thread with this thread's 64-bit mode; its Future.

    JAX's ``enable_x64`` is thread-local: a thread started inside ``jax.enable_x64(True)`` would
    trace in 32 bits, so the mode is carried over.
    """
    future: concurrent.futures.Future = concurrent.futures.Future()
    x64 = bool(jax.config.jax_enable_x64)

    def target() -> None:
        try:
            with jax.enable_x64(x64):
                future.set_result(work())
        except BaseException as error:  # noqa: BLE001 — handed to whoever waits
            future.set_exception(error)

    threading.Thread(target=target, daemon=True, name="omnijax-compile").start()
    return future
