"""The disk cache of traced programs (``omnijax.identify.programs``): a program read back from the
cache computes what the traced one does, a different input structure is a different entry, and a
damaged entry falls back to tracing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omnijax.identify import programs


def _impl(data, x):
    """A small program with a pytree input, a static structure and two outputs."""
    residual = data["a"] @ x - data["b"]
    return {"cost": 0.5 * residual @ residual, "gradient": data["a"].T @ residual}


def _fresh_process(monkeypatch):
    """Forget what this process traced and compiled, as a new process would have."""
    for name in ("_MEMORY", "_EXECUTABLES", "_AHEAD", "_PREFETCHED"):
        monkeypatch.setattr(programs, name, {})
    monkeypatch.setattr(programs, "_USED", [])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    _fresh_process(monkeypatch)
    programs.enable(tmp_path / "programs")
    yield tmp_path / "programs"
    programs.disable()


def _inputs(rows=5, seed=0):
    rng = np.random.default_rng(seed)
    return {"a": rng.normal(size=(rows, 3)), "b": rng.normal(size=rows)}, rng.normal(size=3)


def test_off_by_default_and_equal_to_jit_when_on(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    data, x = _inputs()
    programs.disable()
    assert not programs.enabled()
    plain = call(data, x)
    assert not cache.exists() or not any(cache.iterdir())  # nothing written while off
    programs.enable(cache)
    first = call(data, x)
    written = sorted(p.suffix for p in cache.iterdir())
    assert written == ["", ".jaxexport", ".tree", ".xla"]  # "": the recent list (prefetch)
    # a fresh process: nothing in memory, tracing and compiling forbidden, so both entries must be read back
    _fresh_process(monkeypatch)
    monkeypatch.setattr(programs, "_export", lambda *args: pytest.fail("traced again despite the cache"))
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self: pytest.fail("compiled again despite the cache"))
    again = call(data, x)
    for out in (first, again):
        assert out.keys() == plain.keys()
        for key in plain:
            np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(plain[key]))


def test_another_shape_is_another_entry(cache):
    call = programs.cached("test_program", _impl)
    call(*_inputs(rows=5))
    call(*_inputs(rows=7))
    assert len(list(cache.glob("*.jaxexport"))) == 2
    other = programs.cached("other_program", _impl)  # the name is part of the key
    other(*_inputs(rows=5))
    assert len(list(cache.glob("*.jaxexport"))) == 3


def test_a_damaged_entry_is_traced_again(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    data, x = _inputs()
    want = call(data, x)
    (entry,) = cache.glob("*.jaxexport")
    entry.write_bytes(entry.read_bytes()[:40])  # truncated, as by a full disk
    monkeypatch.setattr(programs, "_MEMORY", {})
    got = call(data, x)
    np.testing.assert_array_equal(np.asarray(got["gradient"]), np.asarray(want["gradient"]))
    assert entry.stat().st_size > 40  # rewritten whole


def test_an_executable_is_this_machines_only_and_a_damaged_one_is_compiled_again(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    data, x = _inputs()
    want = call(data, x)
    (mine,) = cache.glob("*.xla")
    assert programs.machine_digest() in mine.name
    # another CPU (or jaxlib) finds no executable of its own: it compiles and stores one beside
    _fresh_process(monkeypatch)
    monkeypatch.setattr(programs, "machine_digest", lambda: "another-machine")
    np.testing.assert_array_equal(np.asarray(call(data, x)["cost"]), np.asarray(want["cost"]))
    assert len(list(cache.glob("*.xla"))) == 2
    monkeypatch.undo()
    programs.enable(cache)
    # truncated, as by a full disk: a miss, compiled again and rewritten whole
    mine.write_bytes(mine.read_bytes()[:100])
    _fresh_process(monkeypatch)
    got = call(data, x)
    np.testing.assert_array_equal(np.asarray(got["gradient"]), np.asarray(want["gradient"]))
    _fresh_process(monkeypatch)
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self: pytest.fail("the rewritten entry was not read"))
    np.testing.assert_array_equal(np.asarray(call(data, x)["gradient"]), np.asarray(want["gradient"]))


def test_ahead_of_a_stored_executable_knows_its_shapes_without_lowering(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    data, x = _inputs(rows=6, seed=2)
    want = call(data, x)
    _fresh_process(monkeypatch)
    monkeypatch.setattr(jax.stages.Traced, "lower", lambda *a, **k: pytest.fail("lowered despite the cache"))
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self: pytest.fail("compiled despite the cache"))
    shapes, load_it = call.ahead(data, jax.ShapeDtypeStruct(x.shape, x.dtype))
    assert shapes["gradient"].shape == (3,) and shapes["cost"].shape == ()
    programs.in_background(load_it).result()
    got = call(data, x)
    for key in want:
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]))


def test_the_cached_program_differentiates_and_jits_like_the_impl(cache):
    call = programs.cached("test_program", _impl)
    data, x = _inputs()
    call(data, x)
    # under an outer jit the call traces through the loaded program
    inside = jax.jit(lambda x: call(data, x)["cost"])(x)
    np.testing.assert_allclose(inside, _impl(data, jnp.asarray(x))["cost"], rtol=1e-15)


@pytest.mark.parametrize("disk", [False, True], ids=["memory", "disk"])
def test_compiled_ahead_in_another_thread_is_the_program_the_call_runs(tmp_path, monkeypatch, disk):
    _fresh_process(monkeypatch)
    if disk:
        programs.enable(tmp_path / "programs")
    try:
        call = programs.cached("test_ahead", _impl)
        data, x = _inputs(rows=6, seed=3)
        # abstract inputs, as a fit has them before the program that produces them has run
        spec = jax.ShapeDtypeStruct(x.shape, x.dtype)
        with jax.enable_x64(True):
            shapes, compile_it = call.ahead(data, spec)
            assert shapes["gradient"].shape == (3,) and shapes["gradient"].dtype == np.float64
            programs.in_background(compile_it).result()  # the thread keeps the caller's 64-bit mode
            assert call.cache_size() == 1
            monkeypatch.setattr(call.jitted, "lower", lambda *a: pytest.fail("compiled again"))
            got = call(data, x)
            assert call.cache_size() == 1  # the call ran the program compiled ahead, not a new one
        want = _impl(data, x)
        np.testing.assert_allclose(np.asarray(got["cost"]), want["cost"], rtol=1e-14)
        np.testing.assert_allclose(np.asarray(got["gradient"]), want["gradient"], rtol=1e-14)
    finally:
        programs.disable()


def test_a_failure_in_the_background_is_handed_to_whoever_waits():
    def broken():
        raise RuntimeError("no")

    with pytest.raises(RuntimeError, match="no"):
        programs.in_background(broken).result()


# A process with JAX's persistent compilation cache on (as `omnijax fit` has it) and the disk
# cache of programs; prints the program's cost. Fusions with named functions (tanh, sin, a
# division) are what a whole re-serialisation needs and a partial one loses.
_PERSISTENT_SCRIPT = """
import sys, jax, numpy as np
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1] + "/jax")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
import jax.numpy as jnp
from omnijax.identify import programs
if len(sys.argv) > 2:  # another version of omnijax's source
    programs.source_digest = lambda: sys.argv[2]
programs.enable(sys.argv[1] + "/programs")
def impl(data, x):
    r = jnp.tanh(data["a"] @ x / (1.0 + data["b"] ** 2)) * jnp.sin(data["b"]) - data["b"] / (2.0 + jnp.cos(x[0]))
    return {"cost": 0.5 * r @ r, "g": data["a"].T @ r}
rng = np.random.default_rng(0)
out = programs.cached("persistent_program", impl)({"a": rng.normal(size=(50, 3)), "b": rng.normal(size=50)},
                                                 rng.normal(size=3))
print(repr(float(out["cost"])))
"""


def test_an_executable_the_persistent_cache_served_is_not_stored(tmp_path):
    # jaxlib cannot serialise a deserialised CPU executable whole: stored, it loaded in the next
    # process and failed when run ("Function ..._fusion not found"). That happened to every
    # program whose lowering was unchanged by an omnijax upgrade (a new source digest, so no
    # executable stored, but a persistent-cache hit).
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(_PERSISTENT_SCRIPT)

    def run(*version):
        done = subprocess.run([sys.executable, str(script), str(tmp_path), *version], capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        return done.stdout.strip()

    want = run()  # compiled: the executable stored, and the persistent cache written
    stored = list((tmp_path / "programs").glob("*.xla"))
    assert len(stored) == 1
    assert run() == want  # the stored executable, loaded
    stored[0].unlink()
    assert run() == want  # compiled by the persistent cache
    assert run() == want  # what that run left runs
    assert not list((tmp_path / "programs").glob("*.xla"))  # it stored no executable
    # Another version of the source with the same lowering: its programs carry their version in
    # their name, so the persistent cache does not serve them; compiled afresh, they are stored.
    assert run("another-version") == want
    assert len(list((tmp_path / "programs").glob("*.xla"))) == 1
    assert run("another-version") == want


def test_the_last_process_executables_are_prefetched_and_run(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    small, large = _inputs(rows=5), _inputs(rows=40, seed=1)
    want = {rows: call(*inputs) for rows, inputs in ((5, small), (40, large))}
    recent = (cache / programs.RECENT_NAME).read_text().split()
    assert len(recent) == 2 and all(any(cache.glob(f"{key}-*.xla")) for key in recent)
    # the next process loads both in a thread before any call, and its calls neither read nor compile
    _fresh_process(monkeypatch)
    loaded = []
    real_load = programs._load_executable
    monkeypatch.setattr(programs, "_load_executable", lambda entry: loaded.append(1) or real_load(entry))
    programs.prefetch().join()
    assert len(loaded) == 2 and set(programs._PREFETCHED) == set(recent)
    monkeypatch.setattr(programs, "_read_stored", lambda key: pytest.fail("read again despite the prefetch"))
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self: pytest.fail("compiled despite the prefetch"))
    for rows, inputs in ((5, small), (40, large)):
        got = call(*inputs)
        np.testing.assert_array_equal(np.asarray(got["gradient"]), np.asarray(want[rows]["gradient"]))
    assert programs._PREFETCHED == {} and len(loaded) == 2
    # this process ran both: its list names them again (in its own order)
    assert sorted((cache / programs.RECENT_NAME).read_text().split()) == sorted(recent)


def test_a_prefetch_of_missing_or_damaged_executables_is_a_miss(cache, monkeypatch):
    call = programs.cached("test_program", _impl)
    data, x = _inputs()
    want = call(data, x)
    assert programs.prefetch() is None  # this process holds them already: nothing to load
    _fresh_process(monkeypatch)
    (entry,) = cache.glob("*.xla")
    entry.write_bytes(entry.read_bytes()[:100])  # truncated: its load fails in the thread
    programs.prefetch().join()
    got = call(data, x)  # compiled again, as without the prefetch
    np.testing.assert_array_equal(np.asarray(got["cost"]), np.asarray(want["cost"]))
    _fresh_process(monkeypatch)
    (cache / programs.RECENT_NAME).write_text("no-such-key\n")
    assert programs.prefetch() is None
    programs.disable()
    assert programs.prefetch() is None  # off: nothing at all
