"""Scenarios: the per-event inputs of the paper's experiments, and their simulation.

- ``identification`` -- the paper's steady-state sets: per set, random per-cylinder
  intake-valve durations held for ``set_s`` seconds (``set_cycles`` cycles where set), constant fuel (a ``set`` column).
- ``ivct-steps`` -- the paper's Fig. 5: constant fuel and speed, per-cylinder steps in the
  valve duration (valve closing), with sensor noise.
- ``sensor-step`` -- equal cylinders and a fuel step (low, high, low) on all of them, for
  the sensor's lag and delay.
- ``speed-sweep`` -- several steady speeds, fixed per-cylinder durations; one ``set`` per
  speed, for operating-point work.
- ``speed-ramp`` -- a linear speed ramp, event by event, with the valve steps of
  ``ivct-steps`` on top (constant fuel): a speed transient that is not an input step.
- ``drive-cycle`` -- speed and load together: steady holds joined by ramps, tip-ins and
  tip-outs (:func:`drive_cycle_plan`); the holds are sets 0, 1, ..., the transitions
  sets -1, -2, ... (not steady windows).
- ``operating-grid`` -- a speed x load grid (``scenarios.operating_grid``): per point a
  sensor step and that point's ``identification`` sets, each simulated at the point
  (:func:`grid_point_config`) and joined into one log with a ``grid_point`` column
  (:func:`simulate_grid_log`).

The operating point is ``engine.speed_rpm`` and ``engine.ivo_base_deg``: every scenario's
durations are the base plus its offsets (or the absolute values set in its section, see
:func:`afrjax.config.ivct_steps_deg` and its siblings), the fuel is
:func:`afrjax.workflows.models.fuel_mg_from_config` (stoichiometric at the base duration),
and the scenarios at one speed run at ``engine.speed_rpm``.

**Conventional engines** (``engine.air_path=charge``): the load is the air charge, common
to all cylinders. ``identification`` draws one duration per set for every cylinder (the
set's load) and per-cylinder fuel trims (``scenarios.identification.fuel_trim``) around the
set's stoichiometric fuel. In the other scenarios each cycle's valve duration is the mean of
the scenario's per-cylinder durations for every cylinder, and the per-cylinder differences
move into the fuel (the fuel scaled by ``m_dot(d_mean) / m_dot(d_i)``), so the cylinders' A/F
pattern is the EMVT scenario's (:func:`charge_path_commands`). Both plants keep their physics (the charge is what
their air model gives); the log's ``air_mg`` is the ECU's estimate, each cycle's mean charge
over the cylinders (by ``engine.ecu_charge``: without the reference engine's cycle scatter,
``nominal``, or with it, ``cycle_mean``), times ``1 + engine.air_error_std * N(0, 1)`` per
cycle (:func:`simulated_ecu_air_mg`), and the log has no ``ivo_duration_deg``.

Events are numbered from 0; event ``k`` is exhausted by ``firing_order[k % n_cyl]``.
Durations are rounded to 1e-6 deg CA so a written log reproduces from its own columns.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

from .._export import exported_jit, seed_key
from ..plant import airflow
from ..plant.event_model import EventInputs, EventModelParams, make_params, simulate
from ..plant.mixing import fuel_is_common
from ..data.eventlog import EventLog, format_firing_order
from ..errors import AfrjaxError
from ..config import (identification_range_deg, identification_set_cycles, ivct_steps_deg, sensor_delay_s, sensor_step_ivo_deg,
                      speed_ramp_step_cycles, speed_sweep_ivo_deg)
from ..plant.sensor import event_delay
from .models import (engine_nominal_air_mg, engine_sample_phase_deg_from_config, engine_sensor_delay_at_speed_s, flow_reference_mg_per_s_from_config, fuel_mg_from_config,
                     sample_phase_deg_from_config, sensor_delay_s_from_config, simulate_engine_plant_from_config)


class Scenario(NamedTuple):
    """Per-event inputs of a scenario (numpy, each shape (n_events,)).

    ``cylinder`` holds cylinder numbers (1-based); ``set`` the steady-set id or None.
    """

    name: str
    cylinder: np.ndarray
    ivo_duration_deg: np.ndarray
    fuel_mg: np.ndarray
    speed_rpm: np.ndarray
    set: np.ndarray | None

    def inputs(self, dtype=None) -> EventInputs:
        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        return EventInputs(jnp.asarray(self.cylinder - 1, jnp.int32), f(self.ivo_duration_deg),
                           f(self.fuel_mg), f(self.speed_rpm))


def _per_event(cfg: DictConfig, per_cycle_ivo: np.ndarray, per_cycle_fuel: np.ndarray):
    """Expand per-cycle, per-cylinder (cylinder-number order) arrays to events."""
    fo = np.asarray(cfg.engine.firing_order)
    n_cycles, n_cyl = per_cycle_ivo.shape
    cylinder = np.tile(fo, n_cycles)
    cyc = np.repeat(np.arange(n_cycles), n_cyl)
    ivo = per_cycle_ivo[cyc, cylinder - 1]
    fuel = per_cycle_fuel[cyc, cylinder - 1]
    return cylinder, np.round(ivo, 6), np.round(fuel, 9)


def make_scenario(cfg: DictConfig, key: jax.Array) -> Scenario:
    """The inputs of ``cfg.scenario`` for the engine of ``cfg`` (randomness from ``key``)."""
    e = cfg.engine
    n_cyl = e.n_cyl
    sc = cfg.scenarios
    fuel_mg = fuel_mg_from_config(cfg)
    set_ids = None
    speed = None
    charge = cfg.engine.air_path == "charge"
    if cfg.scenario == "identification":
        s = sc.identification
        set_cycles = identification_set_cycles(cfg)
        lo, hi = identification_range_deg(cfg)
        d = np.asarray(jax.random.uniform(key, (s.n_sets, n_cyl), minval=lo,
                                          maxval=hi, dtype=jnp.float32), dtype=float)
        ivo = np.repeat(d, set_cycles, axis=0)
        fuel = np.full_like(ivo, fuel_mg)
        if charge:  # one load per set, per-cylinder fuel trims at the set's stoichiometric fuel
            load = np.repeat(d[:, :1], n_cyl, axis=1)
            trim = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (s.n_sets, n_cyl), minval=-s.fuel_trim,
                                                 maxval=s.fuel_trim, dtype=jnp.float32), dtype=float)
            base = np.asarray(airflow.airflow_kg_h(load, np.asarray(e.airflow_coeffs, float)), float) / float(
                airflow.airflow_kg_h(float(e.ivo_base_deg), np.asarray(e.airflow_coeffs, float)))
            ivo = np.repeat(load, set_cycles, axis=0)
            fuel = np.repeat(fuel_mg * base * (1.0 + trim), set_cycles, axis=0)
        set_ids = np.repeat(np.arange(s.n_sets), set_cycles * n_cyl)
    elif cfg.scenario == "ivct-steps":
        s = sc.ivct_steps
        ivo = np.repeat(np.asarray(ivct_steps_deg(cfg), dtype=float), s.step_cycles, axis=0)
        fuel = np.full_like(ivo, fuel_mg)
    elif cfg.scenario == "sensor-step":
        s = sc.sensor_step
        levels = np.array([1.0, 1.0 + s.fuel_step, 1.0])
        fuel = np.repeat(levels, s.segment_cycles)[:, None] * fuel_mg * np.ones((1, n_cyl))
        ivo = np.full_like(fuel, sensor_step_ivo_deg(cfg))
    elif cfg.scenario == "speed-sweep":
        s = sc.speed_sweep
        n_cycles = s.cycles_per_speed * len(s.speeds_rpm)
        ivo = np.tile(np.asarray(speed_sweep_ivo_deg(cfg), dtype=float), (n_cycles, 1))
        fuel = np.full_like(ivo, fuel_mg)
        speed = np.repeat(np.asarray(s.speeds_rpm, dtype=float), s.cycles_per_speed * n_cyl)
        set_ids = np.repeat(np.arange(len(s.speeds_rpm)), s.cycles_per_speed * n_cyl)
    elif cfg.scenario == "speed-ramp":
        s = sc.speed_ramp
        rows = np.asarray(ivct_steps_deg(cfg), dtype=float)
        step = np.arange(s.ramp_cycles) // speed_ramp_step_cycles(cfg) % len(rows)
        ivo = rows[step]
        fuel = np.full_like(ivo, fuel_mg)
        speed = np.round(np.linspace(s.speed_start_rpm, s.speed_end_rpm, s.ramp_cycles * n_cyl), 6)
    elif cfg.scenario == "drive-cycle":
        plan = drive_cycle_plan(cfg)
        ivo = plan.load_deg[:, None] + np.asarray(sc.drive_cycle.ivo_offsets_deg, dtype=float)[None, :]
        fuel = np.repeat(plan.fuel_mg[:, None], n_cyl, axis=1)
        speed, set_ids = plan.speed_rpm, np.repeat(plan.set_id, n_cyl)
    elif cfg.scenario == "operating-grid":
        raise AfrjaxError("scenario=operating-grid is simulated point by point: use simulate_log")
    else:  # validated by the config
        raise ValueError(cfg.scenario)
    if charge and cfg.scenario != "identification":
        ivo, fuel = charge_path_commands(ivo, fuel, np.asarray(e.airflow_coeffs, float))
    cylinder, ivo_e, fuel_e = _per_event(cfg, ivo, fuel)
    if speed is None:
        speed = np.full(len(cylinder), float(e.speed_rpm))
    return Scenario(cfg.scenario, cylinder, ivo_e, fuel_e, speed, set_ids)


def charge_path_commands(ivo_duration_deg, fuel_mg, airflow_coeffs) -> tuple[np.ndarray, np.ndarray]:
    """A scenario's commands for a conventional engine (module docstring): every cylinder at
    its cycle's mean valve duration, and the fuel scaled by ``m_dot(d_mean) / m_dot(d_i)`` so
    the nominal A/F of each cylinder stays the EMVT scenario's.

    **Arguments:** ``ivo_duration_deg``, ``fuel_mg``: shape (n_cycles, n_cyl);
    ``airflow_coeffs``: shape (4,), the cubic. **Returns:** ``(ivo, fuel)``, the same shapes."""
    d = np.asarray(ivo_duration_deg, float)
    mean = np.repeat(d.mean(axis=1, keepdims=True), d.shape[1], axis=1)
    flow = lambda x: np.asarray(airflow.airflow_kg_h(x, airflow_coeffs), float)  # the speed factor cancels
    return mean, np.asarray(fuel_mg, float) * flow(mean) / flow(d)


def ecu_air_mg(true_air_mg, n_cyl: int, error_std: float = 0.0, key: jax.Array | None = None) -> np.ndarray:
    """The ECU's air-charge estimate per event [mg per cylinder and cycle]: the mean over
    each cycle's cylinders of ``true_air_mg`` (events ``n_cyl c .. n_cyl c + n_cyl - 1``
    form cycle ``c``), times ``1 + error_std * N(0, 1)`` per cycle (drawn from ``key``).

    **Arguments:** ``true_air_mg``: shape (n_events,), the charges the ECU's estimate
    averages (see :func:`log_true_air_mg` and ``engine.ecu_charge``). **Returns:** shape
    (n_events,)."""
    true_air = np.asarray(true_air_mg, float)
    cycle = np.arange(len(true_air)) // n_cyl
    mean = (np.bincount(cycle, weights=true_air) / np.bincount(cycle))[cycle]
    if error_std > 0:
        eps = np.asarray(jax.random.normal(key, (int(cycle[-1]) + 1,), dtype=jnp.float32), float)
        mean = mean * (1.0 + error_std * eps[cycle])
    return np.round(mean, 9)


def log_true_air_mg(afr_cylinder, fuel_mg, cylinder, injector_deviation) -> np.ndarray:
    """Each event's true trapped air [mg]: ``afr_cylinder * fuel_mg * (1 + injector
    deviation)`` (the commanded fuel times the injector's deviation is the delivered fuel).

    **Arguments:** ``afr_cylinder``, ``fuel_mg`` (commanded), ``cylinder`` (numbers): shape
    (n_events,); ``injector_deviation``: shape (n_cyl,). **Returns:** shape (n_events,)."""
    cyl = np.asarray(cylinder) - 1
    return np.asarray(afr_cylinder, float) * np.asarray(fuel_mg, float) * (1.0 + np.asarray(injector_deviation, float)[cyl])


def simulated_ecu_air_mg(cfg: DictConfig, scenario, afr_cylinder, key: jax.Array) -> np.ndarray:
    """The ``air_mg`` column of a simulated charge-path log (``engine.ecu_charge``):
    ``nominal`` averages the charges without the reference engine's cycle scatter (the
    event plant has none), ``cycle_mean`` the true ones; :func:`ecu_air_mg` then adds
    ``engine.air_error_std``. **Returns:** shape (n_events,)."""
    e = cfg.engine
    if e.ecu_charge == "nominal" and cfg.plant == "engine":
        air = engine_nominal_air_mg(cfg, scenario.ivo_duration_deg, scenario.speed_rpm)
    else:
        air = log_true_air_mg(afr_cylinder, scenario.fuel_mg, scenario.cylinder, e.injector_deviation)
    return ecu_air_mg(air, int(e.n_cyl), float(e.air_error_std), key)


def charge_path_K(cfg: DictConfig) -> np.ndarray:
    """The charge deviations a charge-path log of ``cfg`` holds, cylinder order: the true
    ``(1 + K_i) / (1 + mean K) / (1 + injector_deviation_i) - 1`` (the ECU's charge is the
    cylinders' mean; exact where the ECU's charge has no cycle scatter, ``engine.ecu_charge``)."""
    e = cfg.engine
    K = np.asarray(e.K, float)
    return (1.0 + K) / (1.0 + np.mean(K)) / (1.0 + np.asarray(e.injector_deviation, float)) - 1.0


class DriveCyclePlan(NamedTuple):
    """The ``drive-cycle`` scenario's schedule: ``load_deg`` (n_cycles,), the base valve
    duration of each cycle [deg CA]; ``fuel_mg`` (n_cycles,); ``set_id`` (n_cycles,), the
    hold (0, 1, ...) or transition (-1, -2, ...) of each cycle; ``speed_rpm``
    (n_cycles * n_cyl,), per event."""

    load_deg: np.ndarray
    fuel_mg: np.ndarray
    set_id: np.ndarray
    speed_rpm: np.ndarray


def drive_cycle_plan(cfg: DictConfig) -> DriveCyclePlan:
    """The holds and transitions of ``scenarios.drive_cycle`` (see its docstring in
    :class:`afrjax.config.DriveCycleScenario`): in a transition of ``m`` cycles the load
    moves linearly cycle by cycle and the speed linearly event by event from one hold's
    values to the next's; the fuel is stoichiometric for each cycle's nominal air, lagged."""
    dc, n_cyl = cfg.scenarios.drive_cycle, int(cfg.engine.n_cyl)
    points = np.asarray(dc.points, dtype=float)
    load, set_id, speed = [], [], []
    for h, (s_rpm, l_deg) in enumerate(points):
        load.append(np.full(dc.hold_cycles, l_deg))
        set_id.append(np.full(dc.hold_cycles, h))
        speed.append(np.full(dc.hold_cycles * n_cyl, s_rpm))
        if h + 1 < len(points):
            m = int(dc.ramp_cycles[h])
            (s1, l1) = points[h + 1]
            t_cyc = np.arange(1, m + 1) / (m + 1)
            t_ev = np.arange(1, m * n_cyl + 1) / (m * n_cyl + 1)
            load.append(l_deg + (l1 - l_deg) * t_cyc)
            set_id.append(np.full(m, -(h + 1)))
            speed.append(s_rpm + (s1 - s_rpm) * t_ev)
    load = np.round(np.concatenate(load), 6)
    e = cfg.engine
    if e.fuel_mg is not None:
        target = np.full(load.shape, float(e.fuel_mg))
    else:  # stoichiometric for the nominal air (K = 0) of each cycle's duration
        target = np.array(airflow.air_charge_mg(load, 0.0, np.asarray(e.airflow_coeffs, float), 1.0,
                                                  1.0, n_cyl), dtype=float)
        target *= fuel_mg_from_config(cfg) / float(airflow.air_charge_mg(
            float(e.ivo_base_deg), 0.0, np.asarray(e.airflow_coeffs, float), 1.0, 1.0, n_cyl))
    fuel = target.copy()
    set_id = np.concatenate(set_id)
    if dc.fuel_lag_cycles > 0:  # first order per cycle in the transitions; each hold at its own
        a = float(np.exp(-1.0 / dc.fuel_lag_cycles))
        for k in np.nonzero(set_id < 0)[0]:
            fuel[k] = a * fuel[k - 1] + (1.0 - a) * target[k]
    return DriveCyclePlan(load, fuel, set_id, np.round(np.concatenate(speed), 6))


def drive_cycle_speed_rpm(cfg: DictConfig) -> np.ndarray:
    """The ``drive-cycle`` scenario's speed per event [rpm] (:func:`drive_cycle_plan`)."""
    return drive_cycle_plan(cfg).speed_rpm


def true_params(cfg: DictConfig) -> EventModelParams:
    """The event-model parameters of ``cfg`` (injector deviations folded into K) at
    ``engine.speed_rpm``: the delay in events as sampled there (:func:`sample_phase_deg_from_config`)."""
    e = cfg.engine
    K = np.asarray(e.K, dtype=float)
    dev = np.asarray(e.injector_deviation, dtype=float)
    K_eff = np.where(dev == 0.0, K, (1.0 + K) / (1.0 + dev) - 1.0)
    ts = airflow.event_period_s(float(e.speed_rpm), e.n_cyl)
    delay = event_delay(sensor_delay_s(cfg), ts, sample_phase_deg_from_config(cfg, e.speed_rpm), n_cyl=e.n_cyl)
    return make_params(K_eff, list(cfg.mixing.c), cfg.sensor.time_constant_s,
                       float(delay), list(e.airflow_coeffs), e.airflow_speed_rpm)


def event_times_s(speed_rpm: np.ndarray, n_cyl: int) -> np.ndarray:
    """Time of each event from the event periods, starting at 0 [s]."""
    ts = airflow.event_period_s(speed_rpm, n_cyl)
    return np.concatenate([[0.0], np.cumsum(ts)[:-1]])


_simulate_jit = exported_jit(simulate, static_argnames=("discretisation", "max_delay_events", "mixing", "deviation"))


def simulate_event_plant(cfg: DictConfig, scenario: Scenario, key: jax.Array, *,
                         extra_phases_deg=()) -> tuple[np.ndarray, np.ndarray]:
    """Run the event model on a scenario. **Returns:** ``(afr_cylinder, afr_sensor)``; with
    ``extra_phases_deg`` (m - 1 phases), ``afr_sensor`` has shape (n_events, m): the reading
    at the sampling phase first, then one per extra phase, each with its own noise."""
    n_cyl = int(cfg.engine.n_cyl)
    ts = airflow.event_period_s(scenario.speed_rpm, n_cyl)
    phases = [sample_phase_deg_from_config(cfg, scenario.speed_rpm)]
    phases += [np.full(len(scenario.speed_rpm), float(p)) for p in extra_phases_deg]
    params = true_params(cfg)
    # mixing by mass is mixing by A/F where every pulse carries the same fuel: that form then
    # (the same model; the logs of constant fuel stay what they were to the bit)
    mixing = "afr" if fuel_is_common(scenario.fuel_mg) else str(cfg.mixing.by)
    sensors = []
    for phase in phases:  # per event: the delay in seconds at each event's speed, less the phase
        delay = event_delay(sensor_delay_s(cfg), ts, phase, n_cyl=n_cyl)
        trace = _simulate_jit(params._replace(delay_events=jnp.asarray(delay, params.K.dtype)), scenario.inputs(),
                    discretisation=cfg.sensor.discretisation, max_delay_events=cfg.sensor.max_delay_events,
                    mixing=mixing)
        sensors.append(np.asarray(trace.afr_sensor, dtype=float))
    if cfg.sensor.noise_std > 0:  # the first reading's noise as with one reading per event
        keys = [key] + [jax.random.fold_in(key, j) for j in range(1, len(sensors))]
        sensors = [y + cfg.sensor.noise_std * np.asarray(jax.random.normal(k, y.shape, dtype=jnp.float32), dtype=float)
                   for y, k in zip(sensors, keys)]
    sensor = np.stack(sensors, axis=1)
    return np.asarray(trace.afr_cylinder, dtype=float), sensor if extra_phases_deg else sensor[:, 0]


def grid_point_config(cfg: DictConfig, speed_rpm: float, ivo_base_deg: float, scenario: str) -> DictConfig:
    """``cfg`` at one operating point (``engine.speed_rpm``, ``engine.ivo_base_deg``) with
    ``scenario``; the identification sets ``scenarios.operating_grid.n_sets``, each of the
    length they have at ``cfg``'s own speed (one length at every point), and with
    ``scenarios.operating_grid.equal_air_range`` on the EMVT air path their durations
    widened to span the air range they span at ``cfg``'s own base duration
    (:func:`afrjax.plant.airflow.widen_to_air_range`, set as absolute bounds)."""
    from ..config import load_config, to_container

    d = to_container(cfg)
    d["scenario"] = scenario
    d["engine"].update(speed_rpm=float(speed_rpm), ivo_base_deg=float(ivo_base_deg))
    ident = d["scenarios"]["identification"]
    ident["n_sets"] = int(cfg.scenarios.operating_grid.n_sets)
    ident["set_cycles"] = identification_set_cycles(cfg)
    s = cfg.scenarios.identification
    if (cfg.scenarios.operating_grid.equal_air_range and cfg.engine.air_path != "charge"
            and s.ivo_min_deg is None and s.ivo_max_deg is None):
        coeffs, span = list(cfg.engine.airflow_coeffs), float(s.ivo_span_deg)
        target = airflow.air_range(coeffs, *identification_range_deg(cfg), float(cfg.engine.ivo_base_deg))
        base = float(ivo_base_deg)
        ident["ivo_min_deg"], ident["ivo_max_deg"] = airflow.widen_to_air_range(
            coeffs, base - span, base + span, base, target, tuple(float(v) for v in cfg.engine.airflow_range_deg))
    return load_config([], base=d)


def _join_logs(parts: list[EventLog], grid_point: list[int], meta: dict) -> EventLog:
    """Consecutive logs (each whole cycles from ``firing_order[0]``) as one, events
    renumbered, set ids made unique, time continuous, the ``grid_point`` of each part."""
    cat = lambda f: None if f(parts[0]) is None else np.concatenate([np.asarray(f(p)) for p in parts])
    n = [p.n_events for p in parts]
    sets, base = [], 0
    for p in parts:  # a part without sets (the sensor step) is one set
        ids = np.zeros(p.n_events, dtype=int) if p.set is None else np.asarray(p.set) - np.min(p.set)
        sets.append(ids + base)
        base += int(ids.max()) + 1
    t, t0 = [], 0.0
    for p in parts:
        t.append(np.asarray(p.time_s) + t0)
        t0 = t[-1][-1] + float(airflow.event_period_s(float(p.speed_rpm[-1]), p.n_cyl))
    return EventLog(event=np.arange(sum(n)), cylinder=cat(lambda p: p.cylinder), speed_rpm=cat(lambda p: p.speed_rpm),
                    ivo_duration_deg=cat(lambda p: p.ivo_duration_deg), air_mg=cat(lambda p: p.air_mg),
                    fuel_mg=cat(lambda p: p.fuel_mg),
                    afr_sensor=cat(lambda p: p.afr_sensor), firing_order=parts[0].firing_order,
                    set=np.concatenate(sets), time_s=np.concatenate(t), afr_cylinder=cat(lambda p: p.afr_cylinder),
                    sample_phase_deg=cat(lambda p: p.sample_phase_deg),
                    extra_afr_sensor=cat(lambda p: p.extra_afr_sensor), extra_phase_deg=cat(lambda p: p.extra_phase_deg),
                    meta=meta, grid_point=np.repeat(np.asarray(grid_point), n))


def simulate_grid_log(cfg: DictConfig, key: jax.Array | None = None) -> EventLog:
    """``scenario=operating-grid``: at each (speed, base duration) of
    ``scenarios.operating_grid`` (speed-major, point ``i * n_load + j``), a sensor step
    (with ``sensor_step``) then the point's identification sets, simulated on ``cfg.plant``
    at that point (its fuel, sampling phase and, on the reference engine, flow-dependent
    sensor) and joined; each point starts from the periodic steady state of its first
    cycle. The metadata ``grid_speeds_rpm`` and ``grid_ivo_base_deg`` give the axes."""
    g = cfg.scenarios.operating_grid
    key = seed_key(cfg.seed) if key is None else key
    parts, points, meta = [], [], None
    for i, speed in enumerate(g.speeds_rpm):
        for j, ivo in enumerate(g.ivo_base_deg):
            p = i * len(g.ivo_base_deg) + j
            k = jax.random.fold_in(key, p)
            for n, sc in enumerate(["sensor-step"] * bool(g.sensor_step) + ["identification"]):
                log = simulate_log(grid_point_config(cfg, speed, ivo, sc), key=jax.random.fold_in(k, n))
                meta = meta or dict(log.meta)
                parts.append(log)
                points.append(p)
    meta.update({"scenario": "operating-grid", "seed": str(cfg.seed),
                 "grid_speeds_rpm": " ".join(repr(float(v)) for v in g.speeds_rpm),
                 "grid_ivo_base_deg": " ".join(repr(float(v)) for v in g.ivo_base_deg),
                 "initial_state": "each grid point: the periodic steady state of its first cycle's inputs"})
    return _join_logs(parts, points, meta)


def simulate_log(cfg: DictConfig, key: jax.Array | None = None) -> EventLog:
    """Simulate ``cfg.scenario`` on ``cfg.plant`` into an :class:`EventLog` (seeded by
    ``cfg.seed``, or by ``key``)."""
    key = seed_key(cfg.seed) if key is None else key
    if cfg.scenario == "operating-grid":
        return simulate_grid_log(cfg, key)
    key_scenario, key_plant = jax.random.split(key)
    scenario = make_scenario(cfg, key_scenario)
    extra = [float(v) for v in cfg.sensor.extra_sample_phases_deg]
    extra_y = extra_ph = None
    if cfg.plant == "event":
        afr_cyl, sensor = simulate_event_plant(cfg, scenario, key_plant, extra_phases_deg=extra)
    else:
        afr_cyl, sensor = simulate_engine_plant_from_config(cfg, scenario, key_plant, extra_phases_deg=extra)
    if extra:
        sensor, extra_y = sensor[:, 0], sensor[:, 1:]
        extra_ph = np.tile(np.asarray(extra), (len(sensor), 1))
    charge = cfg.engine.air_path == "charge"
    air = None
    if charge:
        air = simulated_ecu_air_mg(cfg, scenario, afr_cyl, jax.random.fold_in(key_plant, 17))
    meta = {
        "afrjax": "event log",
        **({"air_path": "charge"} if charge else {}),
        "plant": cfg.plant,
        "scenario": cfg.scenario,
        "seed": str(cfg.seed),
        "firing_order": format_firing_order(cfg.engine.firing_order),
        "initial_state": "periodic steady state of the first cycle's inputs",
    }
    if cfg.plant == "event":
        meta.update({
            "discretisation": cfg.sensor.discretisation,
            "time_constant_s": repr(float(cfg.sensor.time_constant_s)),
            "delay_s": repr(float(sensor_delay_s(cfg))),
            "c": " ".join(repr(float(v)) for v in cfg.mixing.c),
            "K": " ".join(repr(float(v)) for v in (charge_path_K(cfg) if charge else true_params(cfg).K)),
            "noise_std": repr(float(cfg.sensor.noise_std)),
        })
    else:

        r = cfg.reference
        meta.update({
            "sensor_time_constant_s": repr(float(r.sensor_time_constant_s if r.sensor_time_constant_s is not None
                                                 else cfg.sensor.time_constant_s)),
            "sensor_delay_s": repr(float(sensor_delay_s_from_config(cfg))),
            "junction_time_constant_s": repr(float(r.junction_time_constant_s)),
            # the two above hold at the reference flow; elsewhere they scale as (Q_ref / Q)^e
            "flow_exponent": repr(float(r.flow_exponent)),
            "flow_reference_mg_per_s": repr(float(flow_reference_mg_per_s_from_config(cfg))),
            "charge_scatter_std": repr(float(r.charge_scatter_std)),
            "noise_std": repr(float(cfg.sensor.noise_std)),
        })
    n = len(scenario.cylinder)
    sensor_delay = sensor_delay_s(cfg) if cfg.plant == "event" else engine_sensor_delay_at_speed_s(cfg)
    if cfg.plant == "event":
        phase = sample_phase_deg_from_config(cfg, scenario.speed_rpm, delay_s=sensor_delay)
    else:  # the reference engine samples at one phase, that of engine.speed_rpm (drive-cycle: of its holds)
        phase = np.full(n, engine_sample_phase_deg_from_config(cfg))
    return EventLog(event=np.arange(n), cylinder=scenario.cylinder, speed_rpm=scenario.speed_rpm,
                    ivo_duration_deg=None if charge else scenario.ivo_duration_deg, air_mg=air, fuel_mg=scenario.fuel_mg,
                    afr_sensor=sensor, firing_order=tuple(cfg.engine.firing_order),
                    set=scenario.set, time_s=event_times_s(scenario.speed_rpm, cfg.engine.n_cyl),
                    afr_cylinder=afr_cyl, sample_phase_deg=phase, extra_afr_sensor=extra_y,
                    extra_phase_deg=extra_ph, meta=meta)
