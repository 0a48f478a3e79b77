"""Config -> typed settings for the plant, observer and control packages.

Each ``*_from_config`` reads the validated config (:func:`afrjax.config.load_config`) and
calls or builds what the library takes: :class:`~afrjax.plant.engine_model.EngineParams`
and :class:`~afrjax.plant.engine_model.EngineGrid` of the reference engine, a scenario's
engine run, the engine's effective taps, the observer's
:class:`~afrjax.observer.estimate.ObserverSettings`, the closed loop's
:class:`~afrjax.control.problem.BalanceProblem` and the monitor's
:class:`~afrjax.control.diagnosis.DiagnosisSettings`.

Defaults: the engine's sensor lag is ``sensor.time_constant_s`` and its transport delay at
the reference flow the sensor's (``sensor.delay_s``); with ``reference.flow_exponent > 0``
the flow law (:func:`~afrjax.plant.engine_model.flow_ratio`) scales it with the exhaust
flow. So the event model with the config's sensor settings is the natural approximation of
the engine at the reference point.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

from ..control.balance import fuel_limits, make_gains, valve_limits, valve_sides
from ..control.diagnosis import DiagnosisSettings
from ..control.problem import BalanceProblem, check_balance_observable
from ..control.closed_loop import LoopInputs, LoopSettings
from ..config import control_ivo_deg, identification_range_deg, sensor_delay_s
from ..errors import AfrjaxError
from ..observer.estimate import ObserverSettings
from ..observer.known_inputs import KnownInputObserver
from ..plant.airflow import air_charge_mg, event_period_s
from ..plant.effective_taps import TapFit, effective_taps
from ..plant.engine import simulate_engine_plant
from ..plant.engine_model import EngineCyclePlant, EngineGrid, EngineParams, cycle_air_fuel, flow_ratio, history_cycles_for
from ..plant.event_model import make_params
from ..plant.event_step import EventCyclePlant, EventPlant
from ..plant.pulses import PulseShape


def fuel_mg_from_config(cfg: DictConfig) -> float:
    """The scenarios' fuel per injection [mg]: ``engine.fuel_mg``, or (null) the fuel that
    makes the nominal air charge (K = 0) of ``engine.ivo_base_deg`` at ``engine.speed_rpm``
    stoichiometric (``engine.stoich_afr``).

    **Raises:** :class:`~afrjax.errors.AfrjaxError` where the air-flow cubic gives no air
    at the base duration."""
    e = cfg.engine
    if e.fuel_mg is not None:
        return float(e.fuel_mg)
    air = float(air_charge_mg(float(e.ivo_base_deg), 0.0, np.asarray(e.airflow_coeffs, float), float(e.speed_rpm),
                              float(e.airflow_speed_rpm), int(e.n_cyl)))
    if not air > 0:
        raise AfrjaxError(f"bad config: engine.ivo_base_deg={e.ivo_base_deg:g} gives no air through the air-flow "
                          f"cubic ({air:.4g} mg); set engine.fuel_mg or another base duration")
    return air / float(e.stoich_afr)


def sensor_delay_s_from_config(cfg: DictConfig) -> float:
    """The reference engine's transport delay to the sensor at the reference flow [s]:
    ``reference.sensor_delay_s``, else the sensor's (:func:`afrjax.config.sensor_delay_s`)."""
    r = cfg.reference
    if r.sensor_delay_s is not None:
        return float(r.sensor_delay_s)
    return sensor_delay_s(cfg)


def engine_sensor_delay_at_speed_s(cfg: DictConfig) -> float:
    """The engine's transport delay at ``engine.speed_rpm`` and the reference duration [s]
    (:func:`sensor_delay_s_from_config` scaled by the flow law)."""
    r = cfg.reference
    return sensor_delay_s_from_config(cfg) * (float(r.flow_reference_speed_rpm) / float(cfg.engine.speed_rpm)) ** float(r.flow_exponent)


def sample_phase_deg_from_config(cfg: DictConfig, speed_rpm, *, delay_s: float | None = None) -> np.ndarray:
    """The sampling instant of each event [deg CA after its exhaust BDC]: ``sensor.sample_phase_deg``,
    or where it is null the phase at which the sensor (``sensor.time_constant_s``, the delay
    ``delay_s``, default the config's, and the taps ``mixing.c``) sees the cylinder pattern
    best at each event's speed (:func:`~afrjax.observer.observability.best_sample_phase_deg`).

    **Arguments:** ``speed_rpm``: scalar or shape (n_events,). **Returns:** its shape.
    """
    speed = np.asarray(speed_rpm, dtype=float)
    if cfg.sensor.sample_phase_deg is not None:
        return np.full(speed.shape, float(cfg.sensor.sample_phase_deg))
    from ..observer.observability import best_sample_phase_deg

    n_cyl = int(cfg.engine.n_cyl)
    values, where = np.unique(speed, return_inverse=True)  # a few distinct speeds in most logs
    phase, _ = best_sample_phase_deg(np.asarray(cfg.mixing.c, float), float(cfg.sensor.time_constant_s),
                                     sensor_delay_s(cfg) if delay_s is None else float(delay_s),
                                     event_period_s(values, n_cyl), n_cyl=n_cyl,
                                     discretisation=str(cfg.sensor.discretisation))
    return np.asarray(phase, dtype=float)[where].reshape(speed.shape)


def engine_sample_phase_deg_from_config(cfg: DictConfig) -> float:
    """The reference engine's sampling phase [deg CA], one for the whole log (it samples at
    one crank angle): :func:`sample_phase_deg_from_config` at ``engine.speed_rpm``; for the
    ``drive-cycle`` scenario (holds at several speeds; ``sensor.sample_phase_deg`` null) the
    phase whose smallest pattern margin over the holds' speeds is largest, so that no hold
    sits where the delay's fraction hides the cylinder pattern."""
    delay_s = engine_sensor_delay_at_speed_s(cfg)
    if cfg.sensor.sample_phase_deg is not None or cfg.scenario != "drive-cycle":
        return float(sample_phase_deg_from_config(cfg, cfg.engine.speed_rpm, delay_s=delay_s))
    return common_sample_phase_deg(cfg, np.asarray(cfg.scenarios.drive_cycle.points, dtype=float)[:, 0], delay_s)


def common_sample_phase_deg(cfg: DictConfig, speeds_rpm, delay_s: float) -> float:
    """One sampling phase for several speeds [deg CA]: the one (of 72 in an event) whose
    smallest pattern margin over ``speeds_rpm`` is largest (the sensor ``sensor.*``, the taps
    ``mixing.c``, the delay ``delay_s`` [s])."""
    from ..observer.observability import pattern_margin
    from ..plant.sensor import event_angle_deg, event_delay

    n_cyl = int(cfg.engine.n_cyl)
    ts = event_period_s(np.unique(np.asarray(speeds_rpm, dtype=float)), n_cyl)
    phases = np.arange(72) * event_angle_deg(n_cyl) / 72  # (72,)
    seen = np.asarray(event_delay(delay_s, ts[None, :], phases[:, None], n_cyl=n_cyl))
    margin = np.asarray(pattern_margin(jnp.asarray(np.asarray(cfg.mixing.c, float)), float(cfg.sensor.time_constant_s),
                                       jnp.asarray(seen), jnp.asarray(np.broadcast_to(ts, seen.shape)), n_cyl=n_cyl,
                                       discretisation=str(cfg.sensor.discretisation)))
    worst = np.where(seen >= 0, margin, -1.0).min(axis=1)
    return float(phases[int(np.argmax(worst))])


def flow_reference_mg_per_s_from_config(cfg: DictConfig) -> float:
    """The engine's exhaust mass flow at the reference point [mg/s]: every cylinder at
    ``reference.flow_reference_ivo_deg`` and ``flow_reference_speed_rpm`` (its ``K_i``),
    the fuel stoichiometric for the nominal air (K = 0) times ``1 + injector_deviation_i``."""
    e, r = cfg.engine, cfg.reference
    coeffs = np.asarray(e.airflow_coeffs, float)
    args = (float(r.flow_reference_ivo_deg),)
    nominal = float(air_charge_mg(*args, 0.0, coeffs, r.flow_reference_speed_rpm, e.airflow_speed_rpm, e.n_cyl))
    air = np.asarray(air_charge_mg(*args, np.asarray(e.K, float), coeffs, r.flow_reference_speed_rpm,
                                   e.airflow_speed_rpm, e.n_cyl))
    fuel = nominal / float(e.stoich_afr) * (1.0 + np.asarray(e.injector_deviation, float))
    if not nominal > 0:
        raise AfrjaxError(f"bad config: reference.flow_reference_ivo_deg={r.flow_reference_ivo_deg:g} gives no "
                          f"air through the air-flow cubic ({nominal:.4g} mg)")
    return float(np.sum(air + fuel) * r.flow_reference_speed_rpm / 120.0)


def engine_nominal_air_mg(cfg: DictConfig, ivo_duration_deg, speed_rpm) -> np.ndarray:
    """The reference engine's trapped air per event without its cycle scatter [mg]:
    ``Kbar (1 + K_i) m_dot(d)`` (eqs. 8-9) at each event's duration and speed, as
    :func:`afrjax.plant.engine_model.cycle_air_fuel` gives it with the scatter draws zero.

    **Arguments:** ``ivo_duration_deg``, ``speed_rpm``: shape (n_events,), events in firing
    order from the first cylinder of ``engine.firing_order`` (whole cycles). **Returns:**
    shape (n_events,)."""
    n_cyl = int(cfg.engine.n_cyl)
    ivo = np.asarray(ivo_duration_deg, float).reshape(-1, n_cyl)
    speed = np.asarray(speed_rpm, float).reshape(-1, n_cyl)[:, 0]
    params = engine_params_from_config(cfg)
    cyc = cycle_air_fuel(params, ivo, np.zeros_like(ivo), speed, np.zeros_like(ivo),
                         firing_order=tuple(int(c) for c in cfg.engine.firing_order))
    return np.asarray(cyc.air_mg, float).reshape(-1)


def engine_params_from_config(cfg: DictConfig, dtype=None) -> EngineParams:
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
        sensor_time_constant_s=f(T), sensor_delay_s=f(sensor_delay_s_from_config(cfg)),
        sample_phase_deg=f(engine_sample_phase_deg_from_config(cfg)), noise_std=f(s.noise_std),
        offset_afr=f(r.sensor_offset_afr), drift_afr_per_s=f(r.sensor_drift_afr_per_s),
        flow_reference_mg_per_s=f(flow_reference_mg_per_s_from_config(cfg)), flow_exponent=f(r.flow_exponent))


def engine_grid_from_config(cfg: DictConfig, max_speed_rpm: float | None = None,
                max_delay_s: float | None = None) -> EngineGrid:
    """The static :class:`~afrjax.plant.engine_model.EngineGrid` of ``cfg``.

    The delay history covers ``max_delay_s`` (default the config's delay at the reference
    flow) at ``max_speed_rpm`` (default ``engine.speed_rpm``), scaled to the flow of the
    operating point (base duration, fuel :func:`fuel_mg_from_config`) with a 25 % margin for
    the scenarios' spread around it; pass the batch's maxima when vmapping.
    (:func:`~afrjax.plant.engine.simulate_engine_plant` resizes it to its inputs.)
    """
    speed = max_speed_rpm if max_speed_rpm is not None else cfg.engine.speed_rpm
    delay = max_delay_s if max_delay_s is not None else sensor_delay_s_from_config(cfg)
    e = cfg.engine
    params = engine_params_from_config(cfg)
    air = air_charge_mg(float(e.ivo_base_deg), np.asarray(e.K, float), np.asarray(e.airflow_coeffs, float),
                        float(speed), e.airflow_speed_rpm, e.n_cyl)
    total = np.asarray(air) + fuel_mg_from_config(cfg) * (1.0 + np.asarray(e.injector_deviation, float))
    delay = 1.25 * delay / float(flow_ratio(params, total, float(speed)))
    return EngineGrid(firing_order=tuple(int(c) for c in cfg.engine.firing_order),
                      crank_step_deg=float(cfg.reference.crank_step_deg),
                      history_cycles=history_cycles_for(delay, speed),
                      warmup_cycles=int(cfg.reference.warmup_cycles),
                      unroll=int(cfg.reference.unroll))


def simulate_engine_plant_from_config(cfg: DictConfig, scenario, key: jax.Array, *, extra_phases_deg=()):
    """:func:`afrjax.plant.engine.simulate_engine_plant` with the engine of ``cfg``."""
    dtype = jnp.result_type(float)
    return simulate_engine_plant(engine_params_from_config(cfg, dtype), engine_grid_from_config(cfg),
                                 scenario, key, extra_phases_deg=extra_phases_deg)


def effective_taps_from_config(cfg: DictConfig, *, n_taps: int = 6, n_cycles: int = 300,
                               speed_rpm: float | None = None, per_phase: bool = False,
                               key: jax.Array | None = None) -> TapFit:
    """:func:`afrjax.plant.effective_taps.effective_taps` of the reference engine of ``cfg``:
    durations from the identification scenario's range
    (:func:`afrjax.config.identification_range_deg`), fuel :func:`fuel_mg_from_config`,
    speed default ``engine.speed_rpm`` (the delay in seconds stays the config's)."""
    speed = float(speed_rpm if speed_rpm is not None else cfg.engine.speed_rpm)
    return effective_taps(engine_params_from_config(cfg), engine_grid_from_config(cfg),
                          ivo_range_deg=identification_range_deg(cfg),
                          fuel_mg=fuel_mg_from_config(cfg), speed_rpm=speed, n_taps=n_taps,
                          n_cycles=n_cycles, per_phase=per_phase, key=key)


def observer_settings_from_config(cfg: DictConfig) -> ObserverSettings:
    """The ``observer`` section as :class:`~afrjax.observer.estimate.ObserverSettings`."""
    o = cfg.observer
    return ObserverSettings(str(o.model), float(o.q), float(o.q_step), float(o.r), float(o.q_sensor),
                            float(o.p0), int(o.init_samples), float(o.gate_chi2),
                            int(o.gate_reset_events), bool(o.steady_state), str(o.common_steps))


def diagnosis_settings_from_config(cfg: DictConfig) -> DiagnosisSettings:
    """The ``control.diagnosis`` section as :class:`~afrjax.control.diagnosis.DiagnosisSettings`."""
    d = cfg.control.diagnosis
    return DiagnosisSettings(int(d.n_engines), float(d.k_spread), float(d.injector_spread),
                             tuple(float(s) for s in d.fault_sizes), int(d.n_cycles),
                             int(d.window_cycles), float(d.train_fraction),
                             None if d.threshold is None else float(d.threshold), bool(d.balancing))


def target_afr_from_config(cfg: DictConfig) -> float:
    k = cfg.control
    return float(k.target_afr if k.target_afr is not None else cfg.engine.stoich_afr)


def base_fuel_mg_from_config(cfg: DictConfig) -> np.ndarray:
    """``control.fuel_mg``, or per cylinder the fuel that makes its nominal air the target."""
    e, k = cfg.engine, cfg.control
    if k.fuel_mg is not None:
        return np.full(e.n_cyl, float(k.fuel_mg))
    air = np.asarray(air_charge_mg(np.asarray(control_ivo_deg(cfg), float), 0.0, np.asarray(e.airflow_coeffs, float),
                                   e.speed_rpm, e.airflow_speed_rpm, e.n_cyl))
    return air / target_afr_from_config(cfg)


def observer_params_from_config(cfg: DictConfig, params=None):
    """The observer's model: ``(EventModelParams, discretisation, source)``.

    From ``params`` (:class:`~afrjax.paramsfile.IdentifiedParams`) when given, else the
    event model's true parameters (``plant=event``) or the reference engine's effective
    taps (``plant=engine``; ``control.tap_cycles`` cycles, a few seconds).
    """
    e = cfg.engine
    period_s = float(event_period_s(float(e.speed_rpm), int(e.n_cyl)))
    phase = float(sample_phase_deg_from_config(cfg, e.speed_rpm, delay_s=(
        sensor_delay_s(cfg) if cfg.plant == "event" else engine_sensor_delay_at_speed_s(cfg))))
    if params is not None:
        c = np.asarray(params.c, float)
        return (make_params(np.zeros(e.n_cyl), c, params.time_constant_s,
                            float(params.delay_events_at(period_s, phase)),
                            list(e.airflow_coeffs), e.airflow_speed_rpm),
                params.discretisation, "identified parameters")
    if cfg.plant == "event":
        from .scenarios import true_params

        return (true_params(cfg)._replace(K=jnp.zeros(e.n_cyl, jnp.result_type(float))),
                cfg.sensor.discretisation, "the event model's true parameters")
    fit = effective_taps_from_config(cfg, n_cycles=int(cfg.control.tap_cycles))
    c = np.clip(fit.c, 0.0, None)
    c = c / c.sum()
    return (make_params(np.zeros(e.n_cyl), c, fit.time_constant_s, fit.delay_events,
                        list(e.airflow_coeffs), e.airflow_speed_rpm),
            "zoh", f"the reference engine's effective taps ({cfg.control.tap_cycles} cycles)")


def balance_problem_from_config(cfg: DictConfig, params=None, *, n_cycles: int | None = None,
                    observer=None) -> BalanceProblem:
    """Build the closed loop of ``cfg``.

    **Arguments:** ``cfg``: validated config; ``params``: optional
    :class:`~afrjax.paramsfile.IdentifiedParams` for the observer; ``n_cycles``: default
    ``control.n_cycles``; ``observer``: a result of :func:`observer_params_from_config` to reuse
    (instead of ``params``).

    **Returns:** :class:`BalanceProblem`. **Raises:** :class:`~afrjax.errors.AfrjaxError`
    for a valve base duration at the air-flow peak, or a speed the engine cannot hold.
    """
    e, k = cfg.engine, cfg.control
    n_cyl = e.n_cyl
    if params is not None and len(params.K) != n_cyl:
        raise AfrjaxError(f"the parameters have {len(params.K)} cylinders, the engine {n_cyl}")
    dtype = jnp.result_type(float)
    f = lambda x: jnp.asarray(x, dtype)
    base_ivo = np.asarray(control_ivo_deg(cfg), float)
    sides = None
    if k.actuator == "valve":
        sides = valve_sides(base_ivo, e.airflow_coeffs, e.airflow_range_deg, k.peak_margin_deg)
        limits = valve_limits(base_ivo, sides, e.airflow_coeffs, k.limit, k.lambda_limit, dtype)
        min_deg, max_deg = sides.min_deg, sides.max_deg
    else:
        limits = fuel_limits(n_cyl, k.limit, k.lambda_limit, dtype)
        min_deg, max_deg = np.full(n_cyl, e.airflow_range_deg[0]), np.full(n_cyl, e.airflow_range_deg[1])
    ep, disc, source = observer if observer is not None else observer_params_from_config(cfg, params)
    check_balance_observable(ep, disc, e.firing_order, e.speed_rpm)
    o = cfg.observer
    observer = KnownInputObserver(ep, f(k.observer_q), f(o.r), f(k.observer_q_sensor), f(o.p0))
    inputs = LoopInputs(f(base_ivo), f(base_fuel_mg_from_config(cfg)), f(e.speed_rpm), f(target_afr_from_config(cfg)),
                        f(min_deg), f(max_deg), f(list(e.airflow_coeffs)))
    fo = tuple(int(c) for c in e.firing_order)
    if cfg.plant == "engine":
        plant = engine_params_from_config(cfg, dtype)
        cycle_plant = EngineCyclePlant(engine_grid_from_config(cfg))
    else:
        from .scenarios import true_params

        plant = EventPlant(true_params(cfg), f(cfg.sensor.noise_std))
        cycle_plant = EventCyclePlant(fo, cfg.sensor.discretisation, int(cfg.sensor.max_delay_events))
    settings = LoopSettings(plant=cycle_plant, actuator=k.actuator, firing_order=fo,
                            n_cycles=int(n_cycles or k.n_cycles), start_cycle=int(k.start_cycle),
                            observer_discretisation=disc,
                            max_delay_events=int(cfg.sensor.max_delay_events),
                            newton_steps=int(k.newton_steps))
    gains = make_gains(k.ki, k.kp, k.k_lambda, dtype)
    return BalanceProblem(plant, observer, gains, limits, inputs, settings, sides, source)
