"""Programs that survive the process untraced: ``jax.export`` beside the compilation cache.

JAX's persistent compilation cache keeps the *compiled* programs, but a new process still
traces and lowers every function to find their keys: seconds per ``afrjax identify`` for
the DE chunk and the polish. :func:`exported_jit` is ``jax.jit`` plus a second cache: the
first call with a new key exports the function (:func:`jax.export.export`) and writes the
serialised program; a later process with the same key reads it and calls it, and its
compilation then comes from the persistent cache. Nothing is traced again.

**The key** (a SHA-256) is everything the traced program can depend on: the function's
name, the static arguments (described by :func:`static_key`: numbers, strings, tuples,
named tuples, dataclasses, dtypes, meshes, and functions by module, name, line and closure
contents; anything else -- an object with an address for a name -- makes the call an
ordinary ``jax.jit`` call), the shape, dtype, weak type and sharding of every array
argument, the tree of the arguments, ``jax_enable_x64``, the backend and its devices, the
versions of jax, jaxlib and evosax, and a hash of afrjax's own source files (so an edit of
any module makes new keys).

**Compiled executables beside the programs.** Reading a program back still leaves JAX to
lower it and look its compilation up in the persistent cache (tens of ms per program in a
fresh process). So each program's compiled executable is kept as well
(:mod:`jax.experimental.serialize_executable`, ``*.afrexe``), keyed by the program's key, the
devices its arguments are on and the machine (processor and its features, backend version,
``XLA_FLAGS``): a later process loads it and calls it, with no lowering and no cache lookup.
Its first call is waited for: an executable that does not load, is refused by its arguments
or fails to run is a miss, and the program is compiled from its exported form again (and the
file replaced). Two things this needs: an executable to keep is compiled with JAX's
persistent cache off for that compile (one JAX read back from its cache serialises without
its kernels: :func:`_fresh_compile`), and an executable with LAPACK calls loads after JAX's
LAPACK pointers are set (lowering would set them).

**Where:** ``<the compilation cache folder>/afrjax-export/`` (JAX's cache reads only its own
``*-cache`` files there). With the compilation cache off (``AFRJAX_CACHE=0``, or no folder
set) or ``AFRJAX_EXPORT=0``, :func:`exported_jit` is ``jax.jit``. An unreadable or
mismatching file is a miss: the function is exported again and the file replaced
(written to a temporary name and renamed, so a reader never sees half a file). The folder
is trusted as JAX's own cache is (both hold programs that run; the file's header is a
pickle). It is kept under ``AFRJAX_EXPORT_MAX_MB`` (default 2048 MB): past it, the files
used longest ago go.
"""
from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import inspect
import os
import pickle
import types
from pathlib import Path

import jax
import numpy as np

from ._jax import put_cache_file, source_hash

#: values of ``AFRJAX_EXPORT`` that turn the exported-program cache off
EXPORT_OFF = ("0", "false", "no", "off")
SUFFIX = ".afrexp"
EXE_SUFFIX = ".afrexe"
#: part of every executable's key: files of an earlier layout are never read
EXE_FORMAT = 3

#: calls answered from memory / from a file / by exporting, and calls left to ``jax.jit``
STATS = {"memory": 0, "file": 0, "exported": 0, "plain": 0, "executable": 0, "compiled": 0}


#: modules whose functions are keyed by name: afrjax (its source hash is in every key) and
#: the libraries whose versions are; a function from anywhere else (a user's script or
#: notebook) may change between processes without its name changing, so it is not keyable
LIBRARY_MODULES = ("afrjax", "jax", "jaxlib", "numpy", "optax", "evosax", "flax", "chex", "math",
                   "_operator", "operator", "builtins", "functools")

#: functions returning global state that traced programs read (e.g. a registry of objectives
#: looked up by name): their values are part of every key
KEY_SOURCES: list = []


class Unkeyable(TypeError):
    """A static argument has no stable description across processes."""


def _library(module) -> bool:
    return isinstance(module, str) and module.split(".")[0] in LIBRARY_MODULES


def _code_key(code):
    """A function body by value: bytecode, names and constants (nested code included)."""
    consts = tuple(_code_key(c) if isinstance(c, types.CodeType) else repr(c) for c in code.co_consts)
    return (code.co_code.hex(), code.co_names, code.co_varnames, consts)


def export_dir() -> Path | None:
    """The folder of exported programs, or None (compilation cache off, ``AFRJAX_EXPORT=0``)."""
    return _export_dir(os.environ.get("AFRJAX_EXPORT", "1"), _compilation_cache_dir())


@functools.lru_cache(maxsize=8)
def _export_dir(switch: str, folder) -> Path | None:  # per call: a lookup, not a Path built
    if switch.strip().lower() in EXPORT_OFF or not _can_serialise():
        return None
    return Path(folder) / "afrjax-export" if folder else None


def _compilation_cache_dir():
    return jax.config.jax_compilation_cache_dir


@functools.lru_cache(maxsize=1)
def _can_serialise() -> bool:
    """JAX serialises exported programs with ``flatbuffers`` (a dependency of afrjax; without
    it every call is a plain ``jax.jit`` call)."""
    from importlib.util import find_spec

    return find_spec("flatbuffers") is not None


@functools.lru_cache(maxsize=1)
def _versions() -> tuple:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for name in ("jax", "jaxlib", "evosax", "optax", "flax", "numpy"):
        try:
            out.append((name, version(name)))
        except PackageNotFoundError:
            out.append((name, None))
    return tuple(out)


def static_key(x):
    """A description of a static argument that is the same in every process for equal
    values (nested tuples of strings); raises :class:`Unkeyable` where there is none."""
    if x is None or isinstance(x, (bool, int, float, complex, str, bytes)):
        return (type(x).__name__, repr(x))
    if isinstance(x, np.dtype):
        return ("dtype", str(x))
    if isinstance(x, type) and issubclass(x, np.generic):
        return ("dtype", str(np.dtype(x)))
    kind = x if isinstance(x, type) else type(x)
    if (isinstance(x, (type, enum.Enum)) or dataclasses.is_dataclass(x) or hasattr(x, "_fields")) \
            and not _library(kind.__module__):
        raise Unkeyable(f"{kind.__module__}.{kind.__qualname__} is not afrjax's or a library's")
    if isinstance(x, enum.Enum):
        return ("enum", type(x).__module__, type(x).__qualname__, x.name)
    if isinstance(x, type):
        return ("type", x.__module__, x.__qualname__)
    if isinstance(x, tuple) and hasattr(x, "_fields"):  # a named tuple
        return ("namedtuple", type(x).__module__, type(x).__qualname__,
                tuple(static_key(v) for v in x))
    if isinstance(x, (tuple, list)):
        return (type(x).__name__, tuple(static_key(v) for v in x))
    if isinstance(x, (dict, types.MappingProxyType)):
        return ("dict", tuple(sorted((repr(k), static_key(v)) for k, v in x.items())))
    if isinstance(x, frozenset):
        return ("frozenset", tuple(sorted(repr(static_key(v)) for v in x)))
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return ("dataclass", type(x).__module__, type(x).__qualname__,
                tuple((f.name, static_key(getattr(x, f.name))) for f in dataclasses.fields(x)))
    if isinstance(x, functools.partial):
        return ("partial", static_key(x.func), static_key(x.args), static_key(x.keywords or {}))
    if isinstance(x, types.FunctionType):
        if not _library(x.__module__):
            raise Unkeyable(f"{x.__module__}.{x.__qualname__} is not afrjax's or a library's")
        cells = tuple(static_key(c.cell_contents) for c in (x.__closure__ or ()))
        return ("function", x.__module__, x.__qualname__, x.__code__.co_firstlineno,
                static_key(x.__defaults__), static_key(x.__kwdefaults__), cells)
    if isinstance(x, types.BuiltinFunctionType) or type(x).__name__ == "PjitFunction":
        # a builtin or jitted library function (math.sqrt, jnp.sin)
        module, qualname = getattr(x, "__module__", None), getattr(x, "__qualname__", None)
        if not _library(module) or not isinstance(qualname, str):
            raise Unkeyable(f"no stable key for {x!r}")
        return ("callable", module, qualname)
    if isinstance(x, jax.sharding.Mesh):
        return ("mesh", tuple(x.axis_names), tuple(x.devices.shape),
                tuple((d.platform, d.id) for d in x.devices.flat))
    raise Unkeyable(f"no stable key for a static argument of type {type(x).__qualname__}")


def _fast_aval(x):
    """What jit keys an argument on, hashable: shape, dtype, weak type and placement (a
    Python scalar is weakly typed; numpy values have no placement)."""
    if isinstance(x, jax.Array):  # typed PRNG keys too (they have no weak_type of their own)
        aval = x.aval
        return (aval.shape, aval.dtype, getattr(aval, "weak_type", False), getattr(x, "sharding", None))
    if isinstance(x, (np.ndarray, np.generic)):
        return (x.shape, x.dtype, False, None)
    return (np.shape(x), np.asarray(x).dtype, isinstance(x, (bool, int, float, complex)), None)


def _aval_key(x):
    """:func:`_fast_aval` as a description that is the same in every process."""
    shape, dtype, weak, sharding = _fast_aval(x)
    if sharding is not None and len(sharding.device_set) == 1:
        sharding = None  # on one device every sharding is the same placement
    spec = (type(sharding).__name__, str(getattr(sharding, "spec", None)),
            static_key(sharding.mesh) if isinstance(getattr(sharding, "mesh", None), jax.sharding.Mesh)
            else None) if sharding is not None else None
    return (tuple(shape), str(dtype), bool(weak), spec)


def max_folder_bytes() -> int:
    """The folder's size limit [bytes]: ``AFRJAX_EXPORT_MAX_MB`` (default 2048; 0: none).
    Past it, the files used longest ago are removed (:func:`_evict`)."""
    try:
        return int(float(os.environ.get("AFRJAX_EXPORT_MAX_MB", "2048")) * 2 ** 20)
    except ValueError:
        return 2048 * 2 ** 20


def _evict(folder: Path, keep: Path) -> None:
    """Remove the least recently used programs and executables (by modification time, which
    every read renews: :func:`_touch`) until the folder is under 80 % of its limit; ``keep``
    (the file just written) stays. A file another process is about to read is then a miss."""
    limit = max_folder_bytes()
    if limit <= 0:
        return
    entries = []
    for e in os.scandir(folder):
        if e.name.endswith((SUFFIX, EXE_SUFFIX)) and e.path != str(keep):
            try:
                st = e.stat()
            except OSError:
                continue
            entries.append((st.st_mtime, st.st_size, e.path))
    total = sum(size for _, size, _ in entries) + keep.stat().st_size
    if total <= limit:
        return
    for _, size, p in sorted(entries):
        try:
            os.remove(p)
            total -= size
        except OSError:
            pass
        if total <= 0.8 * limit:
            break


def _touch(path: Path) -> None:
    try:
        os.utime(path)
    except OSError:
        pass


def _put(path: Path, blob: bytes) -> None:
    """Write ``blob`` to ``path`` through a temporary name (a reader never sees half a file),
    then keep the folder within its limit; a read-only folder only costs later processes
    their tracing or compiling."""
    if put_cache_file(path, blob):
        try:
            _evict(path.parent, path)
        except OSError:
            pass


def _read(path: Path):
    """``(exported, out_tree)`` from ``path``, or None where it is missing or unreadable."""
    try:
        blob = path.read_bytes()
        head, body = pickle.loads(blob)
        exp = jax.export.deserialize(bytearray(body))
    except Exception:  # any damage: a miss, the program is exported again
        return None
    _touch(path)
    return exp, head["out_tree"]


def _write(path: Path, exp, out_tree):
    """Write ``exp`` to ``path``; returns the program as a later process reads it back
    (deserialised: its output types are then those of every later process)."""
    body = bytes(exp.serialize())
    _put(path, pickle.dumps(({"out_tree": out_tree}, body)))
    return jax.export.deserialize(bytearray(body))


@functools.lru_cache(maxsize=1)
def machine_key() -> tuple:
    """What a compiled executable depends on beyond its program: the processor (its
    architecture and, on Linux, the feature flags XLA compiles for), the backend and its
    version, and ``XLA_FLAGS`` (compiler options)."""
    import platform

    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    d = jax.devices()[0]
    return (platform.machine(), platform.processor(), hashlib.sha256(flags.encode()).hexdigest(),
            d.platform, d.device_kind, str(getattr(d.client, "platform_version", "")),
            os.environ.get("XLA_FLAGS", ""))


def _placement(x):
    """The devices an argument is committed to (ids), or None (numpy values, and arrays JAX
    may place where the executable runs)."""
    if isinstance(x, jax.Array) and getattr(x, "committed", True):
        return tuple(sorted(d.id for d in x.sharding.device_set))
    return None


def _read_executable(path: Path):
    """``(compiled, out_tree)`` from ``path``, or None where it is missing or does not load."""
    try:
        from jax.experimental.serialize_executable import deserialize_and_load

        head, payload = pickle.loads(path.read_bytes())
        if head.get("lapack"):  # its LAPACK calls need the library's pointers, which lowering would set
            from jax._src.lax.linalg import initialize_lapack

            initialize_lapack()
        by_id = {d.id: d for d in jax.devices()}
        devices = [by_id[i] for i in head["devices"]]  # where it was compiled to run
        compiled = deserialize_and_load(payload, head["in_tree"], head["out_tree"], execution_devices=devices)
    except Exception:  # missing, damaged or from another build: compiled again
        return None
    _touch(path)
    return compiled, head["result_tree"]


def _write_executable(path: Path, compiled, out_tree) -> None:
    """Keep ``compiled`` (a :class:`jax.stages.Compiled`) at ``path``; an executable JAX cannot
    serialise, or a read-only folder, only costs the next process its compilation."""
    try:
        from jax.experimental.serialize_executable import serialize

        payload, in_tree, exe_out_tree = serialize(compiled)
        lapack = "lapack_" in compiled.as_text()
        devices = [d.id for d in compiled._executable.xla_executable.local_devices()]
        blob = pickle.dumps(({"in_tree": in_tree, "out_tree": exe_out_tree, "result_tree": out_tree,
                              "lapack": lapack, "devices": devices}, payload))
    except Exception:  # not serialisable: the next process compiles it
        return
    _put(path, blob)


@contextlib.contextmanager
def _fresh_compile():
    """JAX's persistent compilation cache off for the compiles inside; yields whether it could
    be turned off. An executable JAX read back from its cache serialises without its kernels
    (a later process that loads it fails: 'Function ... not found'), so an executable to keep
    is compiled afresh. Uses JAX's private switch (``compilation_cache._cache_used``); where it
    is not there the compile takes the cache and nothing is kept."""
    try:
        from jax._src import compilation_cache as cc

        cc.is_cache_used(jax.devices()[0].client)  # settles the process's choice first
        saved = cc._cache_used
    except Exception:
        yield False
        return
    cc._cache_used = False
    try:
        yield True
    finally:
        cc._cache_used = saved


#: XLA options for the identification's programs: many small ops on small arrays (DE, the
#: polish, the Jacobian, the regressions). Without its MLIR fusion emitters XLA's CPU backend
#: compiles them 35-40 % faster and runs them as fast or faster (measured 2026-12-24 on this
#: project's 2-core CPU, ``python -m benchmarks --only identify observer`` and a cold
#: ``afrjax identify``, alternating: the eight programs of a cold identify 4.55 -> 2.87 s to
#: compile; DE alone 1.95-2.24 -> 1.66-1.68 ms). The filters keep the emitters: without
#: them the batched filter of 1024 logs ran 40-60 % slower. (XLA's debug option of jax
#: 0.10; other backends ignore it.)
SMALL_PROGRAM_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
#: options left out where the environment puts XLA at optimisation level 0 (as the test
#: suite does): there the CPU backend without its fusion emitters miscompiled the polish's
#: while loop (jax 0.10.2: its first cost came out wrong and the polish went uphill; at
#: levels 1-3 it is right)
NOT_AT_LEVEL_0 = ("xla_cpu_use_fusion_emitters",)


def compile_options(options: dict | None) -> dict | None:
    """``options`` for XLA's compiler, less those the environment's ``XLA_FLAGS`` already set
    (the environment decides: e.g. the test suite's quickest compiler settings), and less
    :data:`NOT_AT_LEVEL_0` where the environment sets optimisation level 0."""
    if not options:
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    kept = {k: v for k, v in options.items() if f"--{k}=" not in flags}
    if "--xla_backend_optimization_level=0" in flags.split():
        kept = {k: v for k, v in kept.items() if k not in NOT_AT_LEVEL_0}
    return kept or None


def _compile(exp, leaves, path: Path, out_tree, options: dict | None = None):
    """The executable of ``exp`` for these arguments (XLA compiler ``options``), compiled
    afresh and kept at ``path`` for later processes (:func:`_write_executable`);
    ``jax.jit(exp.call)`` where it does not compile ahead."""
    call = jax.jit(exp.call, compiler_options=options)
    try:
        with _fresh_compile() as fresh:
            compiled = call.lower(*leaves).compile(compiler_options=options)
    except Exception:
        return call
    STATS["compiled"] += 1
    if fresh:
        _write_executable(path, compiled, out_tree)
    return compiled


def exported_jit(fun=None, *, static_argnames=(), compiler_options: dict | None = None):
    """``jax.jit(fun, static_argnames=..., compiler_options=...)`` whose traced program is
    kept across processes (see the module's docstring); the same results, the same call
    signature. ``compiler_options``: XLA's, for this function's executables (those the
    environment's ``XLA_FLAGS`` set are left to it: :func:`compile_options`).

    Use it as a decorator (``@exported_jit(static_argnames=(...))``). ``fun.lower`` and the
    plain jitted function are at ``.jitted``.
    """
    if fun is None:
        return functools.partial(exported_jit, static_argnames=static_argnames, compiler_options=compiler_options)
    static_argnames = tuple(static_argnames)
    options = compile_options(compiler_options)
    jitted = jax.jit(fun, static_argnames=static_argnames, compiler_options=options)
    # what is exported: the options go to the compile, not into the program (a nested jit
    # may not carry them)
    inner = jitted if options is None else jax.jit(fun, static_argnames=static_argnames)
    signature = inspect.signature(fun)
    if any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in signature.parameters.values()):
        raise TypeError(f"exported_jit needs named parameters only: {fun.__qualname__}")
    name = f"{fun.__module__}.{fun.__qualname__}"
    if not fun.__module__.startswith("afrjax"):  # outside the source hash: its body by value
        name = (name, _code_key(fun.__code__))
    memo: dict[str, tuple | None] = {}  # key -> (exported, out_tree), or None: not exportable
    fast_memo: dict[tuple, tuple | None] = {}  # the same by jit's own cache keys
    names = tuple(signature.parameters)
    defaults = {k: p.default for k, p in signature.parameters.items() if p.default is not p.empty}
    static_names = tuple(k for k in names if k in static_argnames)
    dynamic_names = tuple(k for k in names if k not in static_argnames)

    kinds = [p.kind for p in signature.parameters.values()]
    n_positional = sum(k in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
                       for k in kinds)
    by_keyword = frozenset(k for k, p in signature.parameters.items() if p.kind != p.POSITIONAL_ONLY)

    def arguments_of(args, kwargs) -> dict:
        """Every parameter's value by name (``signature.bind`` with its defaults, without its
        cost on every call; a call it would refuse goes to it for its error)."""
        if (len(args) <= n_positional and by_keyword.issuperset(kwargs)
                and not kwargs.keys() & set(names[:len(args)])):
            arguments = {**defaults, **dict(zip(names, args)), **kwargs}
            if len(arguments) == len(names):
                return arguments
        bound = signature.bind(*args, **kwargs)  # raises the TypeError a wrong call gets
        bound.apply_defaults()
        return dict(bound.arguments)

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        def plain():  # the call as plain jax.jit makes it
            STATS["plain"] += 1
            return jitted(*args, **kwargs)

        folder = export_dir()
        arguments = arguments_of(args, kwargs)
        static = {k: arguments[k] for k in static_names}
        try:
            hash(tuple(static.values()))
        except TypeError:  # e.g. a list for a static tuple: the function as written, op by op
            STATS["plain"] += 1
            return fun(*args, **kwargs)
        leaves, in_tree = jax.tree.flatten({k: arguments[k] for k in dynamic_names})
        if folder is None or any(isinstance(x, jax.core.Tracer) for x in leaves):  # off, or inside a trace
            return plain()
        avals = [_fast_aval(x) for x in leaves]
        # this process's programs by the values jit itself keys on (hashable statics, avals,
        # placements; like jit, not by later changes of global state): the stable key below
        # is computed once per program, not per call
        fast = (tuple(static.items()), in_tree, bool(jax.config.jax_enable_x64), tuple(avals))
        hit = fast_memo.get(fast, False)
        if hit is not False:
            if hit is None:
                return plain()
            STATS["memory"] += 1
            call, out_tree = hit
            return jax.tree.unflatten(out_tree, call(*leaves))
        try:
            devices = jax.devices()
            key_parts = (name, source_hash(), _versions(), bool(jax.config.jax_enable_x64),
                         devices[0].platform, len(devices), static_key(static), str(in_tree),
                         tuple(_aval_key(x) for x in leaves), tuple(static_key(f()) for f in KEY_SOURCES))
        except Unkeyable:
            fast_memo[fast] = None
            return plain()
        key = hashlib.sha256(repr(key_parts).encode()).hexdigest()
        entry = memo.get(key, False)
        if entry is None:  # this process found it cannot be exported
            fast_memo[fast] = None
            return plain()
        stem = fun.__name__.strip('<>')
        exe_key = hashlib.sha256(repr((EXE_FORMAT, key, sorted((options or {}).items()), tuple(_placement(x) for x in leaves),
                                       machine_key())).encode())
        exe_path = folder / f"{stem}-{exe_key.hexdigest()[:32]}{EXE_SUFFIX}"
        path = folder / f"{stem}-{key[:32]}{SUFFIX}"
        # new to this process for these arguments: its kept executable, else its program
        loaded = _read_executable(exe_path)
        if loaded is not None:
            compiled, out_tree = loaded
            try:  # waited for: an executable that cannot run says so here, not later
                result = jax.block_until_ready(compiled(*leaves))
            except Exception:  # refused by its arguments or its runtime: compiled again
                pass
            else:
                STATS["executable"] += 1
                _touch(path)  # its program is in use too (the fallback): kept as long
                fast_memo[fast] = (compiled, out_tree)
                return jax.tree.unflatten(out_tree, result)
        if entry is False:
            entry = _read(path)
            if entry is not None:
                STATS["file"] += 1
            else:
                traced = {}

                def flat(*xs):
                    out, traced["out_tree"] = jax.tree.flatten(
                        inner(**jax.tree.unflatten(in_tree, xs), **static))
                    return out

                flat.__name__ = flat.__qualname__ = fun.__name__  # its name in JAX's logs
                try:
                    exp = jax.export.export(jax.jit(flat))(*leaves)
                    entry = (_write(path, exp, traced["out_tree"]), traced["out_tree"])
                except Exception:  # a program jax.export cannot serialise: plain jit, as before
                    memo[key] = fast_memo[fast] = None
                    return plain()
                STATS["exported"] += 1
            memo[key] = entry
        else:
            STATS["memory"] += 1
        exp, out_tree = entry
        call = _compile(exp, leaves, exe_path, out_tree, options)
        fast_memo[fast] = (call, out_tree)
        return jax.tree.unflatten(out_tree, call(*leaves))

    wrapper.jitted = jitted
    wrapper.lower = jitted.lower
    wrapper.cache_clear = lambda: (memo.clear(), fast_memo.clear())  # forget this process's programs
    return wrapper


@exported_jit(compiler_options=SMALL_PROGRAM_OPTIONS)
def _seed_key(seed):
    return jax.random.PRNGKey(seed)


def seed_key(seed: int):
    """``jax.random.PRNGKey(seed)``, the key of a config's ``seed``, as one program kept across
    processes (:func:`exported_jit`): the same key, without the eager ops a new
    process would lower one by one."""
    return _seed_key(int(seed))
