"""Test set-up: two CPU devices, float64 references, a persistent compilation cache, and
XLA's quickest compiler settings."""
import os

#: the suite compiles far more than it runs (small shapes, many programs): XLA's CPU backend
#: at its lowest LLVM optimisation compiles about a third faster; results agree to rounding
FAST_COMPILE_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
TEST_XLA_FLAGS = f"--xla_force_host_platform_device_count=2 {FAST_COMPILE_XLA_FLAGS}"
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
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
