"""JAX set-up shared by the CLI, the experiments and the tests."""
from __future__ import annotations

import os
from pathlib import Path

import jax


def default_cache_dir() -> Path:
    env = os.environ.get("AFRJAX_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "afrjax" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (compiled programs survive the process).

    **Arguments:** ``path``: cache folder; default ``$AFRJAX_CACHE_DIR`` or
    ``~/.cache/afrjax/xla``.

    **Returns:** the folder used.
    """
    folder = Path(path) if path is not None else default_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def set_precision(precision: str) -> None:
    """``"float64"`` enables x64 (the default for the CLI); ``"float32"`` keeps JAX's default."""
    jax.config.update("jax_enable_x64", precision == "float64")
