"""The reference engine as ``plant=engine`` uses it: from the config and a scenario to a log.

:func:`engine_params` and :func:`engine_grid` read the ``engine``, ``sensor`` and
``reference`` config sections; :func:`scenario_cycles` turns a scenario's per-event inputs
into per-cycle arrays; :func:`simulate_engine_plant` is what
:func:`afrjax.data.scenarios.simulate_log` calls. The physics is in
:mod:`afrjax.plant.engine_model`; the effective event-level taps in
:mod:`afrjax.plant.effective_taps`.

Defaults: the sensor's lag is ``sensor.time_constant_s`` and its transport delay
``sensor.delay_events * Ts`` at ``engine.speed_rpm``, so the event model with the config's
sensor settings is the natural approximation of the engine at that speed.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

from ..errors import AfrjaxError
from .airflow import event_period_s
from .engine_model import (CycleInputs, EngineCyclePlant, EngineGrid, EngineParams, EngineState,
                           EngineTrace, StepTrace, WindowOutput, cycle_air_fuel, engine_init,
                           engine_step, history_cycles_for, make_cycle_inputs, pulse_tables,
                           sensor_reading, simulate_engine, window_rows)
from .firing_order import FiringOrder
from .pulses import PulseShape

__all__ = [
    "CycleInputs", "EngineCyclePlant", "EngineGrid", "EngineParams", "EngineState", "EngineTrace",
    "StepTrace", "WindowOutput", "cycle_air_fuel", "engine_grid", "engine_init", "engine_params",
    "engine_step", "history_cycles_for", "make_cycle_inputs", "pulse_tables",
    "scenario_cycles", "sensor_delay_s", "sensor_reading", "simulate_engine",
    "simulate_engine_plant", "simulate_plant", "window_rows",
]


def sensor_delay_s(cfg: DictConfig) -> float:
    """The sensor's transport delay [s]: ``reference.sensor_delay_s`` or ``delay_events * Ts``."""
    r = cfg.reference
    if r.sensor_delay_s is not None:
        return float(r.sensor_delay_s)
    return float(cfg.sensor.delay_events * event_period_s(cfg.engine.speed_rpm, cfg.engine.n_cyl))


def engine_params(cfg: DictConfig, dtype=None) -> EngineParams:
    """:class:`~afrjax.plant.engine_model.EngineParams` of ``cfg`` (noise ``sensor.noise_std``)."""
    e, r, s = cfg.engine, cfg.reference, cfg.sensor
    f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
    T = r.sensor_time_constant_s if r.sensor_time_constant_s is not None else s.time_constant_s
    pulse = PulseShape(f(r.blowdown_start_deg), f(r.blowdown_end_deg), f(r.displacement_start_deg),
                       f(r.displacement_end_deg), f(r.blowdown_fraction))
    return EngineParams(
        K=f(list(e.K)), injector_deviation=f(list(e.injector_deviation)),
        airflow_coeffs=f(list(e.airflow_coeffs)), airflow_speed_rpm=f(e.airflow_speed_rpm),
        charge_scatter_std=f(r.charge_scatter_std), runner_delay_deg=f(list(r.runner_delay_deg)),
        pulse=pulse, junction_time_constant_s=f(r.junction_time_constant_s),
        sensor_time_constant_s=f(T), sensor_delay_s=f(sensor_delay_s(cfg)),
        sample_phase_deg=f(r.sample_phase_deg), noise_std=f(s.noise_std),
        offset_afr=f(r.sensor_offset_afr), drift_afr_per_s=f(r.sensor_drift_afr_per_s))


def engine_grid(cfg: DictConfig, max_speed_rpm: float | None = None,
                max_delay_s: float | None = None) -> EngineGrid:
    """The static :class:`~afrjax.plant.engine_model.EngineGrid` of ``cfg``.

    The delay history covers ``max_delay_s`` (default the config's delay) at
    ``max_speed_rpm`` (default ``engine.speed_rpm``); pass the batch's maxima when vmapping.
    """
    speed = max_speed_rpm if max_speed_rpm is not None else cfg.engine.speed_rpm
    delay = max_delay_s if max_delay_s is not None else sensor_delay_s(cfg)
    return EngineGrid(firing_order=tuple(int(c) for c in cfg.engine.firing_order),
                      crank_step_deg=float(cfg.reference.crank_step_deg),
                      history_cycles=history_cycles_for(delay, speed),
                      warmup_cycles=int(cfg.reference.warmup_cycles),
                      unroll=int(cfg.reference.unroll))


def scenario_cycles(firing_order, cylinder, ivo_duration_deg, fuel_mg, speed_rpm):
    """Per-event inputs -> per-cycle arrays in exhaust-phase order (numpy).

    Events must follow the firing order (from any cylinder: the firing order is rotated
    to start at the first event's cylinder); a last, incomplete cycle is completed by
    repeating its last events' cylinders from the cycle before (and cut off again by the
    caller). Speed is held per cycle (the mean of the cycle's events).

    **Returns:** ``(firing_order, ivo (n_cycles, n_cyl), fuel (n_cycles, n_cyl),
    speed (n_cycles,))`` with the possibly rotated firing order.
    """
    fo = [int(c) for c in firing_order]
    n_cyl = len(fo)
    cylinder = np.asarray(cylinder)
    n = len(cylinder)
    if n < 1:
        raise AfrjaxError("the reference engine needs at least one event")
    if int(cylinder[0]) not in fo:
        raise AfrjaxError(f"event 0: cylinder {cylinder[0]} is not in the firing order {fo}")
    fo = list(FiringOrder(fo).starting_at(int(cylinder[0])).cylinders)
    expected = FiringOrder(fo).cylinder_at(np.arange(n))
    bad = np.flatnonzero(cylinder != expected)
    if bad.size:
        k = int(bad[0])
        raise AfrjaxError(f"event {k}: cylinder {cylinder[k]} breaks the firing order {fo} (expected {expected[k]})")
    n_cycles = -(-n // n_cyl)
    pad = n_cycles * n_cyl - n

    def cycles(x):
        x = np.asarray(x, dtype=float)
        if pad:  # the missing phases from the cycle before (or the last event)
            fill = x[n - n_cyl + np.arange(pad)] if n > n_cyl else np.repeat(x[-1:], pad)
            x = np.concatenate([x, fill])
        return x.reshape(n_cycles, n_cyl)

    speed = cycles(speed_rpm).mean(axis=1)
    return tuple(fo), cycles(ivo_duration_deg), cycles(fuel_mg), speed


@functools.partial(jax.jit, static_argnames=("grid",))
def simulate_plant(params: EngineParams, ivo, fuel, speed, key, *, grid: EngineGrid) -> EngineTrace:
    """The reference engine on per-cycle commands (jit-compiled, ``grid`` static).

    **Arguments:** ``ivo``, ``fuel``: shape (n_cycles, n_cyl), phase order [deg CA], [mg];
    ``speed``: shape (n_cycles,) [rpm]; ``key``: PRNG key, split into the charge scatter's
    and the sensor noise's. **Returns:** :class:`~afrjax.plant.engine_model.EngineTrace`.
    """
    key_scatter, key_noise = jax.random.split(key)
    inputs = make_cycle_inputs(params, ivo, fuel, speed, key=key_scatter, firing_order=grid.firing_order)
    return simulate_engine(params, inputs, key=key_noise, grid=grid)


def simulate_engine_plant(cfg: DictConfig, scenario, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """Run the reference engine on a scenario's events.

    **Arguments:** ``cfg``: validated config; ``scenario``: an object with per-event
    ``cylinder`` (numbers), ``ivo_duration_deg``, ``fuel_mg`` and ``speed_rpm`` (e.g.
    :class:`afrjax.data.scenarios.Scenario`); ``key``: PRNG key (charge scatter and noise).

    **Returns:** ``(afr_cylinder, afr_sensor)``, numpy float arrays of shape (n_events,):
    the true A/F of each event's exhausting cylinder and the sensor reading.
    """
    fo, ivo, fuel, speed = scenario_cycles(cfg.engine.firing_order, scenario.cylinder,
                                           scenario.ivo_duration_deg, scenario.fuel_mg,
                                           scenario.speed_rpm)
    n = len(np.asarray(scenario.cylinder))
    if not np.all(np.isfinite(speed)) or np.any(speed <= 0):
        raise AfrjaxError("the reference engine needs finite, positive speeds")
    delay = sensor_delay_s(cfg)
    log_s = float(np.sum(120.0 / speed))
    if delay >= log_s:
        raise AfrjaxError(f"bad config: the sensor delay ({delay:.4g} s) must be shorter than the log ({log_s:.4g} s)")
    grid = engine_grid(cfg, max_speed_rpm=float(speed.max()))
    if fo != grid.firing_order:
        grid = EngineGrid(fo, grid.crank_step_deg, grid.history_cycles, grid.warmup_cycles, grid.unroll)
    dtype = jnp.result_type(float)
    trace = simulate_plant(engine_params(cfg, dtype), jnp.asarray(ivo, dtype), jnp.asarray(fuel, dtype),
                            jnp.asarray(speed, dtype), key, grid=grid)
    return (np.asarray(trace.afr_cylinder, dtype=float)[:n], np.asarray(trace.afr_sensor, dtype=float)[:n])
