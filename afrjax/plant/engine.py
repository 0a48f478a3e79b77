"""The reference engine as ``plant=engine`` uses it: from a scenario's events to a log.

:func:`scenario_cycles` turns a scenario's per-event inputs into per-cycle arrays;
:func:`simulate_plant` runs the engine on per-cycle commands; :func:`simulate_engine_plant`
runs it on a scenario (what :func:`afrjax.workflows.scenarios.simulate_log` calls, through
:mod:`afrjax.workflows.models`, which also reads :class:`EngineParams` and
:class:`EngineGrid` from the config). The physics is in :mod:`afrjax.plant.engine_model`;
the effective event-level taps in :mod:`afrjax.plant.effective_taps`.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._export import exported_jit
from ..errors import AfrjaxError
from .engine_model import (CycleInputs, EngineCyclePlant, EngineGrid, EngineParams, EngineState,
                           EngineTrace, StepTrace, WindowOutput, cycle_air_fuel, engine_init,
                           engine_step, flow_ratio, history_cycles_for, history_cycles_needed,
                           make_cycle_inputs, pulse_tables, sensor_reading, simulate_engine, window_rows)
from .firing_order import FiringOrder

__all__ = [
    "CycleInputs", "EngineCyclePlant", "EngineGrid", "EngineParams", "EngineState", "EngineTrace",
    "StepTrace", "WindowOutput", "cycle_air_fuel", "engine_init",
    "engine_step", "flow_ratio", "history_cycles_for", "history_cycles_needed", "make_cycle_inputs", "pulse_tables",
    "scenario_cycles", "sensor_reading", "simulate_engine",
    "simulate_engine_plant", "simulate_plant", "window_rows",
]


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


@exported_jit(static_argnames=("grid",))
def simulate_plant(params: EngineParams, ivo, fuel, speed, key, *, grid: EngineGrid) -> EngineTrace:
    """The reference engine on per-cycle commands (jit-compiled, ``grid`` static).

    **Arguments:** ``ivo``, ``fuel``: shape (n_cycles, n_cyl), phase order [deg CA], [mg];
    ``speed``: shape (n_cycles,) [rpm]; ``key``: PRNG key, split into the charge scatter's
    and the sensor noise's. **Returns:** :class:`~afrjax.plant.engine_model.EngineTrace`.
    """
    key_scatter, key_noise = jax.random.split(key)
    inputs = make_cycle_inputs(params, ivo, fuel, speed, key=key_scatter, firing_order=grid.firing_order)
    return simulate_engine(params, inputs, key=key_noise, grid=grid)


def simulate_engine_plant(params: EngineParams, grid: EngineGrid, scenario,
                          key: jax.Array, *, extra_phases_deg=()) -> tuple[np.ndarray, np.ndarray]:
    """Run the reference engine on a scenario's events.

    **Arguments:** ``params``: :class:`~afrjax.plant.engine_model.EngineParams`; ``grid``:
    its :class:`~afrjax.plant.engine_model.EngineGrid` (firing order, step, warm-up; the
    delay history is sized here for the scenario's highest speed); ``scenario``: an object
    with per-event ``cylinder`` (numbers), ``ivo_duration_deg``, ``fuel_mg`` and
    ``speed_rpm`` (e.g. :class:`afrjax.workflows.scenarios.Scenario`); ``key``: PRNG key
    (charge scatter and noise). :func:`afrjax.workflows.models.simulate_engine_plant_from_config`
    reads ``params`` and ``grid`` from a config.

    ``extra_phases_deg``: further readings of every event at these phases after its exhaust
    BDC [deg CA] (m - 1 of them): the same engine run (the same charges, the same
    continuous trace) sampled there, each reading with its own noise.

    **Returns:** ``(afr_cylinder, afr_sensor)``, numpy float arrays of shape (n_events,):
    the true A/F of each event's exhausting cylinder and the sensor reading; with
    ``extra_phases_deg``, ``afr_sensor`` has shape (n_events, m): the reading at
    ``params.sample_phase_deg`` first, then one per extra phase.
    """
    fo, ivo, fuel, speed = scenario_cycles(grid.firing_order, scenario.cylinder,
                                           scenario.ivo_duration_deg, scenario.fuel_mg,
                                           scenario.speed_rpm)
    n = len(np.asarray(scenario.cylinder))
    if not np.all(np.isfinite(speed)) or np.any(speed <= 0):
        raise AfrjaxError("the reference engine needs finite, positive speeds")
    dtype = jnp.result_type(float)
    # the flow-scaled delay (:func:`~afrjax.plant.engine_model.flow_ratio`) of the nominal charges
    nominal = cycle_air_fuel(params, jnp.asarray(ivo, dtype), jnp.asarray(fuel, dtype), jnp.asarray(speed, dtype),
                             jnp.zeros(ivo.shape, dtype), firing_order=fo)
    total = np.asarray(nominal.air_mg + nominal.fuel_mg)
    delay = float(params.sensor_delay_s) / float(flow_ratio(params, total[0], float(speed[0])))
    log_s = float(np.sum(120.0 / speed))
    if delay >= log_s:
        raise AfrjaxError(f"bad config: the sensor delay ({delay:.4g} s) must be shorter than the log ({log_s:.4g} s)")
    grid = dataclasses.replace(grid, firing_order=fo,
                               history_cycles=history_cycles_needed(params, total, speed))
    run = lambda p: simulate_plant(p, jnp.asarray(ivo, dtype), jnp.asarray(fuel, dtype), jnp.asarray(speed, dtype),
                                   key, grid=grid)  # one key: the same charge scatter at every phase
    trace = run(params)
    readings = [np.asarray(trace.afr_sensor, dtype=float)[:n]]
    noise_keys = jax.random.split(jax.random.fold_in(key, 0x5A3F), max(len(extra_phases_deg), 1))  # not the run's
    for j, phase in enumerate(extra_phases_deg):
        p = params._replace(sample_phase_deg=jnp.asarray(float(phase), dtype))
        tr = run(p)
        noise = jax.random.normal(noise_keys[j], tr.afr_sensor_clean.shape, dtype=jnp.float32)
        readings.append(np.asarray(sensor_reading(p, tr.afr_sensor_clean, tr.time_s, noise), dtype=float)[:n])
    sensor = np.stack(readings, axis=1) if len(readings) > 1 else readings[0]
    return np.asarray(trace.afr_cylinder, dtype=float)[:n], sensor
