"""A simulated air-flow bench test (the paper's Figs. 3-4) on the reference engine.

At each intake-valve duration (all cylinders equal, constant fuel) the engine runs
``experiment.airflow_cycles`` cycles. Two measurements of the engine's air mass flow:

- ``meter``: the trapped air of every cylinder and cycle (with its cycle-to-cycle scatter),
  averaged over the second half of the point, times a relative meter noise;
- ``lambda``: indirect, as on an engine without a meter: the settled sensor A/F times the
  fuel mass per injection gives the air per cylinder and cycle.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

from .scenarios import Scenario
from ..plant import airflow
from ..workflows.models import engine_params_from_config, fuel_mg_from_config, simulate_engine_plant_from_config
from ..plant.engine_model import make_cycle_inputs


def bench_points(cfg: DictConfig, key: jax.Array) -> dict[str, np.ndarray]:
    """**Returns:** ``durations_deg`` (n,), ``meter_kg_h`` (n,), ``lambda_kg_h`` (n,),
    ``true_kg_h`` (n,): the cubic at the config's mean charge deviation."""
    e, x = cfg.engine, cfg.experiment
    fo = np.asarray(e.firing_order)
    n_cyl, cycles = e.n_cyl, x.airflow_cycles
    d = np.asarray(x.airflow_points_deg, dtype=float)
    ivo_cycles = np.repeat(d, cycles)[:, None] * np.ones((1, n_cyl))
    fuel = fuel_mg_from_config(cfg)
    fuel_cycles = np.full_like(ivo_cycles, fuel)
    speed = float(e.speed_rpm)
    k_scatter, k_meter, k_plant = jax.random.split(key, 3)
    params = engine_params_from_config(cfg)
    inputs = make_cycle_inputs(params, jnp.asarray(ivo_cycles), jnp.asarray(fuel_cycles),
                               jnp.full(ivo_cycles.shape[0], speed), key=k_scatter,
                               firing_order=tuple(int(c) for c in fo))
    kbar = float(airflow.kbar_mg_per_kg_h(speed, n_cyl))
    air = np.asarray(inputs.air_mg).reshape(len(d), cycles, n_cyl)[:, cycles // 2:]
    meter = air.sum(axis=2).mean(axis=1) / n_cyl / kbar
    meter = meter * (1.0 + x.airflow_meter_noise * np.asarray(jax.random.normal(k_meter, meter.shape)))
    sc = Scenario("airflow-bench", np.tile(fo, len(d) * cycles), ivo_cycles.reshape(-1),
                  fuel_cycles.reshape(-1), np.full(ivo_cycles.size, speed), None)
    _, sensor = simulate_engine_plant_from_config(cfg, sc, k_plant)
    settled = sensor.reshape(len(d), cycles * n_cyl)[:, cycles * n_cyl // 2:]
    lam = np.nanmean(settled, axis=1) * fuel / kbar
    true = np.asarray(airflow.airflow_kg_h(d, e.airflow_coeffs, speed, e.airflow_speed_rpm)) * (1 + np.mean(e.K))
    return {"durations_deg": d, "meter_kg_h": meter, "lambda_kg_h": lam, "true_kg_h": true}
