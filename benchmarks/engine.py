"""Speed of the crank-angle reference engine against a plain-numpy loop of the same physics.

Jobs: one scenario and a batch of 64 scenarios (different random per-cycle valve
durations and speeds per scenario), ``n_cycles`` cycles at 1 deg CA, the paper engine's
defaults. ``afrjax_s`` is the jitted (vmapped) simulation after compilation, the best of
``repeats``; ``peak_mem_mb`` is XLA's memory analysis of the compiled call (arguments,
outputs, temporaries); ``peer_peak_rss_growth_mb`` the growth of the process's peak RSS
during the peer (0 when it stays below an earlier peak). ``peer_s`` is :func:`tests._engine_reference.simulate_numpy` on the same
inputs (loops over steps, vectorised over the batch). Both run float64 and must agree.

    python -m benchmarks.engine          # 1 x 1000 and 64 x 1000 cycles
    python -m benchmarks.engine --quick  # 1 x 100 and 64 x 100 cycles
"""
from __future__ import annotations

import os
import sys
import time
import resource

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from afrjax.config import load_config  # noqa: E402
from afrjax.plant.engine import make_cycle_inputs, simulate_engine  # noqa: E402
from afrjax.workflows.models import engine_grid_from_config, engine_params_from_config  # noqa: E402

from tests._engine_reference import simulate_numpy  # noqa: E402  (the test reference is the peer)


def _inputs(params, grid, batch: int, n_cycles: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    ivo = jnp.asarray(rng.uniform(205.0, 235.0, (batch, n_cycles, grid.n_cyl)))
    fuel = jnp.full((batch, n_cycles, grid.n_cyl), 23.96, jnp.float64)
    speed = jnp.asarray(np.repeat(rng.uniform(1500.0, 1700.0, (batch, 1)), n_cycles, axis=1))
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    make = jax.vmap(lambda i, f, s, k: make_cycle_inputs(params, i, f, s, key=k, firing_order=grid.firing_order))
    return make(ivo, fuel, speed, keys), keys


def _job(cfg, batch: int, n_cycles: int, repeats: int) -> dict:
    params = engine_params_from_config(cfg)
    grid = engine_grid_from_config(cfg, max_speed_rpm=1700.0)
    inputs, keys = _inputs(params, grid, batch, n_cycles)
    fn = jax.jit(jax.vmap(lambda i, k: simulate_engine(params, i, key=k, grid=grid).afr_sensor_clean))
    t0 = time.perf_counter()
    compiled = fn.lower(inputs, keys).compile()
    out = compiled(inputs, keys).block_until_ready()
    first_call_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(inputs, keys).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    mem = compiled.memory_analysis()
    afrjax_mb = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**20 \
        if mem is not None else float("nan")
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    y_np, _ = simulate_numpy(
        np.asarray(inputs.air_mg), np.asarray(inputs.fuel_mg), np.asarray(inputs.speed_rpm),
        firing_order=grid.firing_order, crank_step_deg=grid.crank_step_deg,
        runner_delay_deg=np.asarray(params.runner_delay_deg), pulse=tuple(float(v) for v in params.pulse),
        junction_time_constant_s=float(params.junction_time_constant_s),
        sensor_time_constant_s=float(params.sensor_time_constant_s),
        sensor_delay_s=float(params.sensor_delay_s), sample_phase_deg=float(params.sample_phase_deg),
        warmup_cycles=grid.warmup_cycles, flow_reference_mg_per_s=float(params.flow_reference_mg_per_s),
        flow_exponent=float(params.flow_exponent))
    peer_s = time.perf_counter() - t0
    peer_rss_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024.0
    steps = batch * (n_cycles + grid.warmup_cycles) * grid.steps_per_cycle
    return {
        "job": f"engine {batch} x {n_cycles} cycles, {grid.crank_step_deg:g} deg CA",
        "afrjax_s": best, "peer_s": peer_s, "ratio": peer_s / best, "first_call_s": first_call_s,
        "peak_mem_mb": afrjax_mb, "peer_peak_rss_growth_mb": peer_rss_mb,
        "steps_per_s": steps / best, "peer_steps_per_s": steps / peer_s,
        "max_abs_diff": float(np.max(np.abs(np.asarray(out) - y_np))),
        "devices": f"{jax.devices()[0].platform} x{os.cpu_count()} cores",
    }


def run(quick: bool = False) -> list[dict]:
    """One record per job (see the module docstring)."""
    cfg = load_config(["plant=engine"])
    smoke = quick == "smoke"  # the harness's own check: smallest sizes
    n_cycles = 20 if smoke else 100 if quick else 1000
    return [_job(cfg, 1, n_cycles, repeats=1 if smoke else 3), _job(cfg, 64, n_cycles, repeats=2 if quick else 1)]


def _table(records: list[dict]) -> str:
    keys = ["job", "afrjax_s", "peer_s", "ratio", "first_call_s", "steps_per_s", "peer_steps_per_s",
            "peak_mem_mb", "peer_peak_rss_growth_mb", "max_abs_diff"]
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    rows = [keys] + [[fmt(r[k]) for k in keys] for r in records]
    widths = [max(len(row[i]) for row in rows) for i in range(len(keys))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv[1:])))
