"""The exported-program cache (:mod:`afrjax._export`): the same results as ``jax.jit``, no
tracing once a program is on disk, keys that tell different programs apart and stay the
same across processes, and damage or an unkeyable argument handled by tracing again."""
from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax import _export
from afrjax._export import Unkeyable, exported_jit, static_key
from afrjax.identify.evolution import DESettings, clip_unit
from afrjax.identify.objective import ObjectiveSpec
from afrjax.identify.pipeline import problem
from afrjax.identify.space import SpaceLayout

TRACES = {"n": 0}


def _scaled_cumsum(x, scale, *, n_repeat: int, fn):
    TRACES["n"] += 1  # runs only while JAX traces the function

    def body(c, xi):
        c = c + fn(xi) * scale
        return c, c
    out = x
    for _ in range(n_repeat):
        out = jax.lax.scan(body, jnp.zeros((), x.dtype), out)[1]
    return {"out": out, "last": out[-1]}


cached = exported_jit(_scaled_cumsum, static_argnames=("n_repeat", "fn"))
plain = jax.jit(_scaled_cumsum, static_argnames=("n_repeat", "fn"))


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(_export, "export_dir", lambda: tmp_path)
    cached.cache_clear()
    yield tmp_path
    cached.cache_clear()


def _stats():
    return dict(_export.STATS)


def test_a_program_read_back_equals_jit_and_is_not_traced_again(folder):
    x = jnp.linspace(-1.0, 2.0, 37)
    want = plain(x, 0.5, n_repeat=2, fn=jnp.sin)
    before = _stats()
    got = cached(x, 0.5, n_repeat=2, fn=jnp.sin)
    assert _stats()["exported"] == before["exported"] + 1
    files = list(folder.glob(f"*{_export.SUFFIX}"))
    assert len(files) == 1
    np.testing.assert_array_equal(got["out"], want["out"])
    np.testing.assert_array_equal(got["last"], want["last"])

    cached.cache_clear()  # as a new process: only the program's file is left
    for exe in folder.glob(f"*{_export.EXE_SUFFIX}"):
        exe.unlink()
    traces = TRACES["n"]
    again = cached(x, 0.5, n_repeat=2, fn=jnp.sin)
    assert TRACES["n"] == traces  # nothing traced: the program came from the file
    assert _stats()["file"] == before["file"] + 1
    np.testing.assert_array_equal(again["out"], want["out"])
    # other values of the same shapes: the same program, the right answer
    y = jnp.cos(jnp.arange(37.0))
    np.testing.assert_allclose(cached(y, -2.0, n_repeat=2, fn=jnp.sin)["out"],
                               plain(y, -2.0, n_repeat=2, fn=jnp.sin)["out"], rtol=0, atol=0)
    assert TRACES["n"] == traces


def test_a_compiled_executable_is_kept_and_loaded_without_tracing_or_lowering(folder):
    """The first call keeps the program's executable beside it; a new process (here: the
    memory cleared) loads it and neither traces, nor reads the program, nor compiles."""
    x = jnp.linspace(0.0, 1.0, 11)
    want = plain(x, 3.0, n_repeat=1, fn=jnp.cos)
    before = _stats()
    cached(x, 3.0, n_repeat=1, fn=jnp.cos)
    assert _stats()["compiled"] == before["compiled"] + 1
    assert len(list(folder.glob(f"*{_export.EXE_SUFFIX}"))) == 1
    cached.cache_clear()
    traces, before = TRACES["n"], _stats()
    got = cached(x, 3.0, n_repeat=1, fn=jnp.cos)
    after = _stats()
    assert after["executable"] == before["executable"] + 1
    assert (after["file"], after["exported"], after["compiled"]) == (before["file"], before["exported"],
                                                                     before["compiled"])
    assert TRACES["n"] == traces
    np.testing.assert_array_equal(got["out"], want["out"])
    np.testing.assert_array_equal(cached(x + 1.0, 3.0, n_repeat=1, fn=jnp.cos)["last"],
                                  plain(x + 1.0, 3.0, n_repeat=1, fn=jnp.cos)["last"])


def test_a_damaged_executable_is_compiled_again_from_the_program(folder):
    x = jnp.arange(9.0)
    cached(x, 2.0, n_repeat=1, fn=jnp.sin)
    (exe,) = folder.glob(f"*{_export.EXE_SUFFIX}")
    exe.write_bytes(b"not an executable")
    cached.cache_clear()
    before = _stats()
    got = cached(x, 2.0, n_repeat=1, fn=jnp.sin)
    after = _stats()
    assert after["file"] == before["file"] + 1 and after["compiled"] == before["compiled"] + 1
    np.testing.assert_array_equal(got["out"], plain(x, 2.0, n_repeat=1, fn=jnp.sin)["out"])
    assert _export._read_executable(exe) is not None  # replaced by a good one


def test_compiler_options_reach_the_compile_and_key_the_executable(folder, monkeypatch):
    """``exported_jit(compiler_options=...)``: the options go to the executable's compile
    (not into the exported program), the executable is kept under a key of its own beside
    the same program without them, the results are jit's; an option the environment's
    ``XLA_FLAGS`` sets is left to it."""
    opts = {"xla_backend_optimization_level": 1}
    assert _export.compile_options(None) is None
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0")
    assert _export.compile_options(opts) is None  # the environment decides
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert _export.compile_options(opts) == opts
    seen = []
    compile_ = _export._compile
    monkeypatch.setattr(_export, "_compile", lambda *a: seen.append(a[-1]) or compile_(*a))
    with_opts = exported_jit(_scaled_cumsum, static_argnames=("n_repeat", "fn"), compiler_options=opts)
    x = jnp.linspace(-1.0, 1.0, 13)
    got = with_opts(x, 0.5, n_repeat=1, fn=jnp.sin)
    np.testing.assert_array_equal(got["out"], plain(x, 0.5, n_repeat=1, fn=jnp.sin)["out"])
    cached(x, 0.5, n_repeat=1, fn=jnp.sin)
    assert seen == [opts, None]
    assert len(list(folder.glob(f"*{_export.SUFFIX}"))) == 1  # one program (options are not in it)
    assert len(list(folder.glob(f"*{_export.EXE_SUFFIX}"))) == 2  # two executables


def test_executables_are_kept_per_device(folder):
    """The same program with its arguments on another device is another executable (an
    executable runs where it was compiled); each gives jit's answer, also when loaded."""
    devices = jax.devices()
    assert len(devices) >= 2  # the suite's two CPU devices
    xs = [jax.device_put(jnp.linspace(-1.0, 1.0, 5) * (i + 1), d) for i, d in enumerate(devices[:2])]
    for x in xs:
        np.testing.assert_array_equal(cached(x, 1.5, n_repeat=1, fn=jnp.sin)["out"],
                                      plain(x, 1.5, n_repeat=1, fn=jnp.sin)["out"])
    assert len(list(folder.glob(f"*{_export.EXE_SUFFIX}"))) == 2
    cached.cache_clear()
    before = _stats()
    for x, d in zip(xs, devices[:2]):
        got = cached(x, 1.5, n_repeat=1, fn=jnp.sin)
        assert got["out"].devices() == {d}
        np.testing.assert_array_equal(got["out"], plain(x, 1.5, n_repeat=1, fn=jnp.sin)["out"])
    assert _stats()["executable"] == before["executable"] + 2
    # the program already in memory for one device: the other device's kept executable is
    # still loaded, not compiled again
    import pickle

    exes = list(folder.glob(f"*{_export.EXE_SUFFIX}"))
    assert len(exes) == 2
    for exe in exes:  # the first device's: its call reads the program, the second's then finds it in memory
        if pickle.loads(exe.read_bytes())[0]["devices"] == [devices[0].id]:
            exe.unlink()
    cached.cache_clear()
    before = _stats()
    for x in xs:
        cached(x, 1.5, n_repeat=1, fn=jnp.sin)
    after = _stats()
    assert after["compiled"] == before["compiled"] + 1 and after["executable"] == before["executable"] + 1


def test_the_folder_keeps_within_its_limit_by_dropping_the_least_recently_used(folder, monkeypatch):
    """Past ``AFRJAX_EXPORT_MAX_MB`` the files used longest ago go (a read renews a file);
    the program just written stays, and a dropped one is traced again when called."""
    import time

    x = jnp.arange(4.0)
    cached(x, 1.0, n_repeat=1, fn=jnp.sin)
    one = sum(p.stat().st_size for p in folder.iterdir())  # one program and its executable
    # room for two and a bit (it trims to 80 % of the limit: two fit there)
    monkeypatch.setenv("AFRJAX_EXPORT_MAX_MB", str(2.9 * one / 2 ** 20))
    old = {p.name for p in folder.iterdir()}
    time.sleep(0.02)
    cached(jnp.arange(5.0), 1.0, n_repeat=1, fn=jnp.sin)
    cached.cache_clear()
    time.sleep(0.02)
    cached(x, 1.0, n_repeat=1, fn=jnp.sin)  # read back: renewed, now the most recent
    time.sleep(0.02)
    cached(jnp.arange(6.0), 1.0, n_repeat=1, fn=jnp.sin)  # a third: the folder is over its limit
    names = {p.name for p in folder.iterdir()}
    assert old <= names  # the renewed first program stays
    assert sum(p.stat().st_size for p in folder.iterdir()) <= 2.9 * one
    assert len(names) == 4  # the second program and its executable went
    cached.cache_clear()
    before = _stats()
    np.testing.assert_array_equal(cached(jnp.arange(5.0), 1.0, n_repeat=1, fn=jnp.sin)["out"],
                                  plain(jnp.arange(5.0), 1.0, n_repeat=1, fn=jnp.sin)["out"])
    assert _stats()["exported"] == before["exported"] + 1


def _sharded_cumsum(x, *, mesh):
    from afrjax.identify.sharding import per_device

    return per_device(jax.vmap(lambda a: jnp.cumsum(jnp.sin(a))), mesh)(x)


sharded_cumsum = exported_jit(_sharded_cumsum, static_argnames=("mesh",))


def test_an_executable_sharded_over_both_devices_is_loaded_with_its_sharding(folder):
    from afrjax.identify.sharding import batch_mesh, shard_batch

    mesh = batch_mesh(batch_size=4)
    assert mesh.devices.size == 2
    x = shard_batch(np.arange(12.0).reshape(4, 3), mesh)
    want = np.cumsum(np.sin(np.arange(12.0).reshape(4, 3)), axis=1)
    sharded_cumsum.cache_clear()
    np.testing.assert_array_equal(np.asarray(sharded_cumsum(x, mesh=mesh)), want)
    sharded_cumsum.cache_clear()
    before = _stats()
    out = sharded_cumsum(x, mesh=mesh)
    assert _stats()["executable"] == before["executable"] + 1
    assert out.sharding.is_equivalent_to(x.sharding, 2)
    np.testing.assert_array_equal(np.asarray(out), want)


def test_keys_tell_programs_apart(folder):
    x = jnp.arange(5.0)
    cached(x, 1.0, n_repeat=1, fn=jnp.sin)
    cached(x, 1.0, n_repeat=2, fn=jnp.sin)  # another static value
    cached(x, 1.0, n_repeat=1, fn=clip_unit)  # another function
    cached(jnp.arange(6.0), 1.0, n_repeat=1, fn=jnp.sin)  # another shape
    cached(x.astype(jnp.float32), 1.0, n_repeat=1, fn=jnp.sin)  # another dtype
    assert len(list(folder.glob(f"*{_export.SUFFIX}"))) == 5
    np.testing.assert_array_equal(cached(x, 1.0, n_repeat=1, fn=clip_unit)["out"],
                                  plain(x, 1.0, n_repeat=1, fn=clip_unit)["out"])


def test_a_damaged_file_is_exported_again(folder):
    x = jnp.arange(7.0)
    cached(x, 2.0, n_repeat=1, fn=jnp.sin)
    (path,) = folder.glob(f"*{_export.SUFFIX}")
    path.write_bytes(b"not a program")
    for exe in folder.glob(f"*{_export.EXE_SUFFIX}"):  # no executable to fall back on either
        exe.unlink()
    cached.cache_clear()
    before = _stats()
    got = cached(x, 2.0, n_repeat=1, fn=jnp.sin)
    assert _stats()["exported"] == before["exported"] + 1
    np.testing.assert_array_equal(got["out"], plain(x, 2.0, n_repeat=1, fn=jnp.sin)["out"])
    assert _export._read(path) is not None  # replaced by a good one


def test_an_unkeyable_static_argument_is_a_plain_jit_call(folder):
    class Opaque:  # hashable by identity only: no description that survives the process
        def __call__(self, x):
            return x + 1.0

    op = Opaque()
    before = _stats()
    got = cached(jnp.arange(3.0), 1.0, n_repeat=1, fn=op)
    assert _stats()["plain"] == before["plain"] + 1
    assert not list(folder.glob(f"*{_export.SUFFIX}"))
    np.testing.assert_array_equal(got["out"], plain(jnp.arange(3.0), 1.0, n_repeat=1, fn=op)["out"])


def _with_host_callback(x):
    return jax.pure_callback(lambda a: np.asarray(a) * 2.0, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1.0


with_host_callback = exported_jit(_with_host_callback)


def test_a_program_jax_export_refuses_runs_as_plain_jit(folder):
    """A host callback has no serialised form: the call is a plain jit call, and stays one."""
    with_host_callback.cache_clear()
    before = _stats()
    for _ in range(2):
        np.testing.assert_array_equal(with_host_callback(jnp.arange(3.0)), [1.0, 3.0, 5.0])
    assert _stats()["plain"] == before["plain"] + 2 and _stats()["exported"] == before["exported"]
    assert not list(folder.glob(f"*{_export.SUFFIX}"))


def test_an_objective_registered_from_outside_afrjax_turns_exporting_off(folder, monkeypatch):
    """Programs look objectives up by name: the registry is part of every key, and a user's
    objective (code afrjax cannot key) makes every call a plain jit call."""
    from afrjax.identify.objective import OBJECTIVES, Objective

    x = jnp.arange(4.0)
    cached(x, 1.0, n_repeat=1, fn=jnp.sin)
    assert len(list(folder.glob(f"*{_export.SUFFIX}"))) == 1
    monkeypatch.setitem(OBJECTIVES, "mine", Objective("mine", lambda p, d, s: d, lambda d: 0.0,
                                                      lambda d: 1))
    cached.cache_clear()
    before = _stats()
    cached(x, 1.0, n_repeat=1, fn=jnp.sin)
    assert _stats()["plain"] == before["plain"] + 1
    assert len(list(folder.glob(f"*{_export.SUFFIX}"))) == 1


def test_the_cache_is_off_without_a_compilation_cache_or_with_AFRJAX_EXPORT_0(monkeypatch):
    assert jax.config.jax_compilation_cache_dir  # the suite's cache (conftest)
    assert _export.export_dir() == Path(jax.config.jax_compilation_cache_dir) / "afrjax-export"
    monkeypatch.setenv("AFRJAX_EXPORT", "0")
    assert _export.export_dir() is None
    monkeypatch.delenv("AFRJAX_EXPORT")
    monkeypatch.setattr(_export, "_compilation_cache_dir", lambda: None)
    assert _export.export_dir() is None


class _Point(NamedTuple):  # a type of this module: not afrjax's, so not keyable
    a: float


def _closure(scale):
    def f(x):
        return x * scale
    return f


def test_static_keys_are_values_not_identities():
    # equal values built apart: equal keys; any difference: another key
    assert static_key(DESettings(population_size=32)) == static_key(DESettings(population_size=32))
    assert static_key(DESettings(population_size=32)) != static_key(DESettings(population_size=64))
    assert static_key(ObjectiveSpec("steady", "zoh")) != static_key(ObjectiveSpec("steady", "tustin"))
    assert static_key(functools.partial(clip_unit)) != static_key(functools.partial(jnp.sin))
    assert static_key((1, "a", None)) == static_key((1, "a", None)) != static_key([1, "a", None])
    assert static_key(jnp.dtype("float32")) != static_key(jnp.dtype("float64"))
    assert static_key(1) != static_key(1.0) and static_key(True) != static_key(1)
    # the identification's own problems: closures over their layout and objective
    spec = ObjectiveSpec("steady", "zoh")
    a = problem(SpaceLayout(), spec)
    problem.cache_clear()
    b = problem(SpaceLayout(), spec)
    assert a is not b and static_key(a) == static_key(b)
    assert static_key(a) != static_key(problem(SpaceLayout(fit_sensor=True), spec))
    assert static_key(a) != static_key(problem(SpaceLayout(), ObjectiveSpec("steady", "tustin")))
    # code and types from outside afrjax and its libraries (a script, a notebook) can change
    # between processes without changing their names: not keyable, so never exported
    for x in (object(), _closure(2.0), lambda u: u, _Point(1.0), _Point, functools.partial(_closure, 1.0),
              (1, _closure(1.0))):
        with pytest.raises(Unkeyable):
            static_key(x)


@pytest.fixture(scope="module")
def small_log_path(tmp_path_factory):
    from afrjax.cli import main

    out = tmp_path_factory.mktemp("log") / "ident.csv"
    assert main(["simulate", "--out", str(out), "scenarios.identification.n_sets=6", "seed=5"]) == 0
    return out


def _identify(tmp_path, log, name, extra_env=None):
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFRJAX_") and k != "JAX_LOG_COMPILES"}
    env.update(JAX_PLATFORMS="cpu", AFRJAX_CACHE_DIR=str(tmp_path / "cache"), JAX_LOG_COMPILES="1",
               **(extra_env or {}))
    out = tmp_path / f"{name}.json"
    p = subprocess.run([str(Path(sys.executable).with_name("afrjax")), "identify", str(log), "--out",
                        str(out), "--no-progress"], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(out.read_text()), p.stderr


def test_a_second_identify_reads_its_programs_and_writes_the_same_file(tmp_path, small_log_path):
    """Two processes with one cache: the second traces neither the DE nor the polish, and
    its parameters file equals the first's and that of a run with the cache off."""
    first, log1 = _identify(tmp_path, small_log_path, "first")
    second, log2 = _identify(tmp_path, small_log_path, "second")
    assert "jit(_de_chunk)" in log1 and "jit(polish_batch)" in log1
    assert "jit(_de_chunk)" not in log2 and "jit(polish_batch)" not in log2
    folder = tmp_path / "cache" / "afrjax-export"
    assert len(list(folder.glob(f"*{_export.SUFFIX}"))) >= 3
    assert first == second
    # executables kept where JAX's cache already held the compiled program (the first process
    # after an upgrade): one JAX read back serialises without its kernels, and a process that
    # loads it fails; these are compiled afresh, and a fourth process runs them
    exes = list(folder.glob(f"*{_export.EXE_SUFFIX}"))
    assert len(exes) >= 3
    for exe in exes:
        exe.unlink()
    third, _ = _identify(tmp_path, small_log_path, "third")
    assert len(list(folder.glob(f"*{_export.EXE_SUFFIX}"))) == len(exes)
    fourth, _ = _identify(tmp_path, small_log_path, "fourth")
    assert third == first and fourth == first
    # the plain jit programs (cache off) in this process: the same identification
    from afrjax.cli import main

    os.environ["AFRJAX_EXPORT"] = "0"
    try:
        assert main(["identify", str(small_log_path), "--out", str(tmp_path / "off.json"), "--no-progress"]) == 0
    finally:
        del os.environ["AFRJAX_EXPORT"]
    off = json.loads((tmp_path / "off.json").read_text())
    for k in ("c", "K", "fitness", "delay_s", "time_constant_s"):
        np.testing.assert_allclose(first[k], off[k], rtol=1e-9, atol=1e-12)


def _with_defaults(a, b=2.0, /, c=3.0, *, k: int, m: int = 1):
    return a * b + c * (k + m)


def test_calls_are_bound_as_python_binds_them(folder):
    """The wrapper's own argument binding (faster than ``inspect``) accepts the calls Python
    accepts, with the same values, and refuses the calls Python refuses with a TypeError."""
    wrapped = exported_jit(_with_defaults, static_argnames=("k", "m"))
    x = jnp.arange(3.0)
    good = [((x,), {"k": 2}), ((x, 4.0), {"k": 2}), ((x, 4.0, 5.0), {"k": 2, "m": 3}),
            ((x,), {"c": 5.0, "k": 1}), ((x, 4.0), {"c": 5.0, "k": 1, "m": 0})]
    for args, kwargs in good:
        np.testing.assert_array_equal(wrapped(*args, **kwargs), _with_defaults(*args, **kwargs))
    bad = [((x,), {}),  # k missing
           ((x, 4.0, 5.0, 2), {}),  # a fourth positional into keyword-only k
           ((x,), {"b": 4.0, "k": 2}),  # positional-only b by keyword
           ((x, 4.0, 5.0), {"c": 5.0, "k": 2}),  # c twice
           ((x,), {"k": 2, "z": 1})]  # no parameter z
    for args, kwargs in bad:
        with pytest.raises(TypeError):
            _with_defaults(*args, **kwargs)
        with pytest.raises(TypeError):
            wrapped(*args, **kwargs)


def _noise(key, x, *, scale: float):
    return x + scale * jax.random.normal(key, x.shape, x.dtype)


def test_typed_prng_keys_are_arguments_like_any_other(folder):
    """A new-style key (``jax.random.key``: a typed key array, no weak type of its own) keys
    the program by its shape and key type, as jit does."""
    wrapped = exported_jit(_noise, static_argnames=("scale",))
    x = jnp.zeros(5)
    for seed in (0, 1):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(wrapped(key, x, scale=2.0), _noise(key, x, scale=2.0))
