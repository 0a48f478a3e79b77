"""Speed of identifying an operating grid: one vmapped call against one point at a time.

Jobs (one run, same process, the same grid log: ``scenario=operating-grid`` on the event
plant, 5 speeds x 3 loads, per point a sensor step and 16 steady sets, noise 0.02 A/F;
identification defaults, ``identify.rls=false``):

- ``grid 15 points, 4 taps`` -- :func:`afrjax.workflows.grid.identify_grid` with
  ``identify.grid_n_taps=[4]``: every point's sensor step in one compiled call, then every
  point's K and c in another. The peer: the same 15 points one after the other as
  ``afrjax identify`` does a single point (:func:`afrjax.workflows.identify.identify_log`
  on the point's step, variant sensor-step, then on its steady sets with that sensor).
- ``grid 15 points, taps by BIC`` -- the default ``identify.grid_n_taps`` (2, 3, 4:
  three model identifications of the grid); the same peer (one identification per point).

Times after compilation (each side run once before it is timed; ``first_call_s``: the
first run, with compilation), best of ``repeats``. ``ratio`` = peer / afrjax: above 1 the
grid costs less than the points one by one (the target: at least 1).

    python -m benchmarks.grid [--quick]
"""
from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from afrjax.config import load_config  # noqa: E402
from afrjax.workflows.grid import grid_n_taps_from_config, identify_grid, split_grid_log  # noqa: E402
from afrjax.workflows.identify import identify_log  # noqa: E402
from afrjax.workflows.scenarios import simulate_log  # noqa: E402

from ._util import peak_rss_mb, record  # noqa: E402


def _best(fn, repeats: int) -> tuple[float, float]:
    """``(first_s, best_s)``: the first call (with compilation), then the best of ``repeats``."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return first, best


def run(quick: bool = False) -> list[dict]:
    base = ["plant=event", "identify.progress=false", "identify.rls=false"]
    if quick:
        base += ["identify.generations=100", "identify.n_seeds=2"]
    sim = load_config(base + ["scenario=operating-grid"] + (["scenarios.operating_grid.n_sets=8"] if quick else []))
    log = simulate_log(sim)
    grid = split_grid_log(log)
    repeats = 1 if quick else 2
    cfg4 = load_config(base + ["identify.grid_n_taps=[4]"])
    cfg = load_config(base)

    def singles():
        for p in grid.points:
            sensor = identify_log(p.step, cfg4, variant="sensor-step")
            identify_log(p.steady, cfg4, sensor=sensor)

    peer_first, peer = _best(singles, repeats)
    out = []
    for job, c in (("grid 15 points, 4 taps", cfg4), ("grid 15 points, taps by BIC", cfg)):
        first, best = _best(lambda: identify_grid(log, c), repeats)
        out.append(record(job, best, peer, first_call_s=first, peer_first_call_s=peer_first,
                          n_points=len(grid.points), n_events=log.n_events, peak_mem_mb=peak_rss_mb(),
                          grid_n_taps=grid_n_taps_from_config(c)))
        print(f"{job}: grid {best:.2f} s (first {first:.2f} s), points one by one {peer:.2f} s "
              f"(first {peer_first:.2f} s), ratio {peer / best:.2f}", file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
