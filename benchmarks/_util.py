"""Timing helpers shared by the benchmarks (time after compilation, first call, peak memory)."""
from __future__ import annotations

import resource
import time
import tracemalloc
from collections.abc import Callable

import jax


def block(x):
    return jax.tree.map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def time_call(fn: Callable, *args, repeat: int = 3, min_total_s: float = 0.0,
              **kwargs) -> tuple[float, float, object]:
    """``(first_call_s, best_s, result)``: the first call includes compilation; ``best_s``
    is the fastest of at least ``repeat`` calls, repeated until they took ``min_total_s``
    in all (as ``timeit``'s autorange: short calls are timed often enough for the minimum
    to mean something)."""
    t0 = time.perf_counter()
    out = block(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    best, total, n = float("inf"), 0.0, 0
    while n < repeat or total < min_total_s:
        t0 = time.perf_counter()
        out = block(fn(*args, **kwargs))
        dt = time.perf_counter() - t0
        best, total, n = min(best, dt), total + dt, n + 1
    return first, best, out


def time_python(fn: Callable, *args, repeat: int = 1, **kwargs) -> tuple[float, float, object]:
    """``(best_s, peak_python_mb, result)`` for a plain Python/numpy peer."""
    best, out = float("inf"), None
    tracemalloc.start()
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return best, peak / 2**20, out


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MiB] (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def record(job: str, afrjax_s: float, peer_s: float | None, **extra) -> dict:
    ratio = (peer_s / afrjax_s) if (peer_s is not None and afrjax_s > 0) else None
    return {"job": job, "afrjax_s": afrjax_s, "peer_s": peer_s, "ratio": ratio, **extra}
