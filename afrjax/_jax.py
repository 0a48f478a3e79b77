"""JAX set-up shared by the CLI, the experiments, the tests and the Python API.

``import afrjax`` turns on JAX's persistent compilation cache (:func:`use_default_cache`), so
compiled programs survive the process in the API as in the CLI; ``AFRJAX_CACHE=0`` in the
environment before the import turns that off (also for the CLI), ``AFRJAX_CACHE_DIR`` moves
it. This module imports JAX only inside its functions: ``import afrjax`` stays light.
"""
from __future__ import annotations

import functools
import hashlib
import os
import sys
from pathlib import Path

#: values of ``AFRJAX_CACHE`` that turn the persistent compilation cache off
CACHE_OFF = ("0", "false", "no", "off")


def array_module(*xs):
    """``numpy`` where every leaf of ``xs`` is a host value (numpy, Python numbers), else
    ``jax.numpy`` (a JAX array or a tracer among them).

    The one owner of "host values stay on the host": a small parameter computation on
    host values then runs in numpy instead of as JAX programs, each of which costs a new
    process its lowering and a compilation-cache lookup (tens of ms), while the same function
    still traces inside a JAX program."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jnp if any(isinstance(x, jax.Array) for x in jax.tree.leaves(xs)) else np


@functools.lru_cache(maxsize=1)
def _host_is_the_device() -> bool:
    import jax

    return all(d.platform == "cpu" for d in jax.devices())


def host_arrays(tree):
    """Every leaf of ``tree`` as a numpy array (the host values of a compiled call's
    outputs). Where every device is the CPU, each leaf is read where it is (``np.asarray``);
    elsewhere one ``jax.device_get`` starts every transfer before waiting for the first.
    On this project's CPU ``jax.device_get`` of seven small arrays took 55 us, their
    ``np.asarray`` 7 us (measured 2026-12-22)."""
    import jax
    import numpy as np

    if not _host_is_the_device():
        tree = jax.device_get(tree)
    return jax.tree.map(np.asarray, tree)


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 of afrjax's own ``.py`` files (paths and contents): part of the key of
    everything kept across processes that afrjax's code makes (exported programs, the
    config's defaults)."""
    package = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def put_cache_file(path: Path, blob: bytes) -> bool:
    """Write ``blob`` to ``path`` in a cache folder through a temporary name and a rename, so a
    reader never sees half a file. **Returns:** whether it was written (a read-only cache
    only costs later processes the work again). The one owner of writing cache files (the
    exported programs and executables, the config's defaults)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
        return True
    except OSError:
        return False


def default_cache_dir() -> Path:
    env = os.environ.get("AFRJAX_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "afrjax" / "xla"


def cache_wanted() -> bool:
    """Whether the default persistent compilation cache is wanted (``AFRJAX_CACHE`` not off)."""
    return os.environ.get("AFRJAX_CACHE", "1").strip().lower() not in CACHE_OFF


def _configure(folder: str) -> None:
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache (compiled programs survive the process).

    **Arguments:** ``path``: cache folder; default ``$AFRJAX_CACHE_DIR`` or
    ``~/.cache/afrjax/xla``, and none at all with ``AFRJAX_CACHE=0``.

    **Returns:** the folder used (``None``: the cache stays off).
    """
    if path is None and not cache_wanted():
        return None
    folder = Path(path) if path is not None else default_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    _configure(str(folder))
    return folder


def use_default_cache() -> None:
    """The Python API's default (run by ``import afrjax``): the persistent cache in
    :func:`default_cache_dir`, unless ``AFRJAX_CACHE=0`` or the cache is set already.

    If JAX is not imported yet, this sets JAX's own environment variables
    (``JAX_COMPILATION_CACHE_DIR`` and the two thresholds, each only if unset), which JAX
    reads when it is imported, so ``import afrjax`` does not import JAX; processes started
    from this one inherit them. If JAX is imported already, its config is set, unless it
    has a cache folder of its own.
    """
    if not cache_wanted():
        return
    folder = str(default_cache_dir())
    if "jax" in sys.modules:
        import jax

        if not jax.config.jax_compilation_cache_dir:
            _configure(folder)
        return
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", folder)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def set_precision(precision: str) -> None:
    """``"float64"`` enables x64 (the default for the CLI); ``"float32"`` keeps JAX's default."""
    import jax

    jax.config.update("jax_enable_x64", precision == "float64")
