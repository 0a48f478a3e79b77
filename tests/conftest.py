"""Test set-up: two CPU devices, float64 references, a persistent compilation cache."""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("MPLBACKEND", "Agg")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

from afrjax._jax import enable_compilation_cache  # noqa: E402

os.environ.setdefault("AFRJAX_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))  # notebook kernels too
enable_compilation_cache(os.environ["AFRJAX_CACHE_DIR"])

import warnings  # noqa: E402

from afrjax.errors import AfrjaxWarning  # noqa: E402

warnings.simplefilter("always", AfrjaxWarning)


@pytest.fixture(scope="session")
def paper_cfg():
    from afrjax.config import load_config

    return load_config([])
