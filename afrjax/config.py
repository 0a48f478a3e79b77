"""Structured configs with ``key=value`` overrides (OmegaConf).

The schema is a tree of dataclasses; :func:`load_config` merges a preset and dotlist
overrides into it, so an unknown key or a value of the wrong type is rejected, and
:func:`validate` checks ranges and consistency. Every failure is an
:class:`~afrjax.errors.AfrjaxError` with a one-line message naming the key.

The default (preset ``paper``) is the engine of the paper: Table 1, eq. 8, 1600 rpm.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .errors import AfrjaxError
from .plant.airflow import PAPER_AIRFLOW_COEFFS, PAPER_AIRFLOW_RANGE_DEG

PLANTS = ("event", "engine")
SCENARIOS = ("identification", "ivct-steps", "sensor-step", "speed-sweep")
PRECISIONS = ("float64", "float32")


def _list(*values):
    return field(default_factory=lambda: list(values))


@dataclass
class EngineConfig:
    """The engine (paper Table 1) and its cylinder-to-cylinder deviations."""

    name: str = "EMVT 1.8 L I4 (paper Table 1)"
    displacement_l: float = 1.8
    bore_mm: float = 80.0
    stroke_mm: float = 89.0
    compression_ratio: float = 10.5
    n_cyl: int = 4
    firing_order: list[int] = _list(1, 3, 4, 2)
    speed_rpm: float = 1600.0
    #: true charge deviations K_i for simulation, cylinder-number order
    K: list[float] = _list(0.02, -0.03, 0.04, -0.01)
    #: relative injector deviations (fuel delivered = fuel_mg * (1 + dev)), cylinder order
    injector_deviation: list[float] = _list(0.0, 0.0, 0.0, 0.0)
    #: air-flow cubic [kg/h] in the valve duration [deg CA], highest power first (eq. 8)
    airflow_coeffs: list[float] = _list(*PAPER_AIRFLOW_COEFFS)
    airflow_speed_rpm: float = 1600.0
    #: the durations over which the cubic is valid [deg CA]
    airflow_range_deg: list[float] = _list(*PAPER_AIRFLOW_RANGE_DEG)
    #: nominal fuel per injection [mg] (stoichiometric at 220 deg CA, 1600 rpm)
    fuel_mg: float = 23.96
    stoich_afr: float = 14.7


@dataclass
class MixingConfig:
    #: junction mixing taps c_1..c_n (sum 1); default: the paper's Table 2 (DE)
    c: list[float] = _list(0.516, 0.278, 0.132, 0.074)


@dataclass
class SensorConfig:
    time_constant_s: float = 0.05
    delay_events: float = 2.0
    #: "zoh" (default) or "tustin" (the paper's eq. 12, sign corrected)
    discretisation: str = "zoh"
    #: white sensor noise, standard deviation [A/F]
    noise_std: float = 0.02
    #: static bound of the delay line [events]
    max_delay_events: int = 12
    #: physical range of the reading; outside it a sample counts as missing [A/F]
    afr_min: float = 5.0
    afr_max: float = 30.0


@dataclass
class IdentificationScenario:
    """The paper's identification data: steady sets of random per-cylinder durations."""

    n_sets: int = 40
    set_cycles: int = 30
    ivo_min_deg: float = 205.0
    ivo_max_deg: float = 235.0


@dataclass
class IvctStepsScenario:
    """The paper's Fig. 5: constant fuel, per-cylinder steps in valve closing."""

    #: one row per step: the durations of cylinders 1..n [deg CA]
    ivo_steps_deg: list[list[float]] = field(default_factory=lambda: [
        [220.0, 220.0, 220.0, 220.0],
        [210.0, 220.0, 228.0, 220.0],
        [210.0, 232.0, 228.0, 214.0],
        [224.0, 216.0, 212.0, 230.0],
    ])
    step_cycles: int = 60


@dataclass
class SensorStepScenario:
    """A fuel step on all cylinders (low, high, low) to identify the sensor lag and delay."""

    ivo_duration_deg: float = 220.0
    #: relative fuel step
    fuel_step: float = 0.1
    segment_cycles: int = 30


@dataclass
class SpeedSweepScenario:
    """Several steady speeds, each held with fixed per-cylinder durations."""

    speeds_rpm: list[float] = _list(1200.0, 1600.0, 2000.0, 2800.0)
    cycles_per_speed: int = 40
    #: durations of cylinders 1..n [deg CA], held at every speed
    ivo_duration_deg: list[float] = _list(214.0, 226.0, 218.0, 222.0)


@dataclass
class ScenariosConfig:
    identification: IdentificationScenario = field(default_factory=IdentificationScenario)
    ivct_steps: IvctStepsScenario = field(default_factory=IvctStepsScenario)
    sensor_step: SensorStepScenario = field(default_factory=SensorStepScenario)
    speed_sweep: SpeedSweepScenario = field(default_factory=SpeedSweepScenario)


# --- Sections owned by later issues: each grows its own dataclass. --------------------

@dataclass
class ReferenceEngineConfig:
    """The crank-angle reference engine (``plant=engine``), see docs/reference_engine.md.

    Angles are deg CA after the exhausting cylinder's exhaust BDC, at the junction.
    """

    #: crank-angle step of the simulation [deg CA]; must divide 720 / engine.n_cyl (180)
    crank_step_deg: float = 1.0
    #: residence time of the well-stirred junction volume [s] (outflow = contents / tau)
    junction_time_constant_s: float = 0.023
    #: blowdown pulse: from exhaust-valve opening to its end [deg CA after BDC]
    blowdown_start_deg: float = -40.0
    blowdown_end_deg: float = 10.0
    #: displacement phase (piston pushing the rest out) [deg CA after BDC]
    displacement_start_deg: float = 0.0
    displacement_end_deg: float = 180.0
    #: fraction of each cycle's exhaust mass that leaves in the blowdown pulse
    blowdown_fraction: float = 0.8
    #: runner transport delay to the junction per cylinder (cylinder order) [deg CA];
    #: equal entries = symmetric manifold, unequal = asymmetric
    runner_delay_deg: list[float] = _list(30.0, 30.0, 30.0, 30.0)
    #: sample instant after each exhaust BDC [deg CA], within (-720/n_cyl, 720/n_cyl)
    sample_phase_deg: float = 0.0
    #: relative cycle-to-cycle scatter of the trapped air (standard deviation)
    charge_scatter_std: float = 0.005
    #: sensor lag [s]; null: sensor.time_constant_s
    sensor_time_constant_s: Optional[float] = None
    #: transport delay junction -> sensor [s]; null: sensor.delay_events * Ts at engine.speed_rpm
    sensor_delay_s: Optional[float] = None
    #: constant offset of the reading [A/F]
    sensor_offset_afr: float = 0.0
    #: linear drift of the reading from the first sample [A/F per s]
    sensor_drift_afr_per_s: float = 0.0
    #: unlogged cycles on the first cycle's inputs before the log (periodic steady start)
    warmup_cycles: int = 10
    #: unrolling of the crank-angle step scan (speed only)
    unroll: int = 4


def _validate_reference(cfg) -> None:
    r = cfg.reference
    n = cfg.engine.n_cyl
    ev = 720.0 / n
    step = _finite("reference.crank_step_deg", r.crank_step_deg)
    if not step > 0:
        raise _err("reference.crank_step_deg", f"must be positive, got {step}")
    if abs(ev / step - round(ev / step)) > 1e-9:
        raise _err("reference.crank_step_deg", f"must divide {ev:g} deg CA (720 / engine.n_cyl), got {step}")
    if not _finite("reference.junction_time_constant_s", r.junction_time_constant_s) > 0:
        raise _err("reference.junction_time_constant_s", f"must be positive, got {r.junction_time_constant_s}")
    T = r.sensor_time_constant_s
    if T is not None and not _finite("reference.sensor_time_constant_s", T) > 0:
        raise _err("reference.sensor_time_constant_s", f"must be positive (or null), got {T}")
    D = r.sensor_delay_s
    if D is not None and not _finite("reference.sensor_delay_s", D) >= 0:
        raise _err("reference.sensor_delay_s", f"must be non-negative (or null), got {D}")
    for start, end in (("blowdown_start_deg", "blowdown_end_deg"),
                       ("displacement_start_deg", "displacement_end_deg")):
        lo, hi = _finite(f"reference.{start}", r[start]), _finite(f"reference.{end}", r[end])
        if not -180.0 <= lo < hi <= 360.0:
            raise _err(f"reference.{start}/{end}", f"must satisfy -180 <= start < end <= 360 deg CA, got [{lo}, {hi}]")
    if not 0.0 <= _finite("reference.blowdown_fraction", r.blowdown_fraction) <= 1.0:
        raise _err("reference.blowdown_fraction", f"must lie in [0, 1], got {r.blowdown_fraction}")
    delays = list(r.runner_delay_deg)
    if len(delays) != n:
        raise _err("reference.runner_delay_deg", f"must have {n} entries (engine.n_cyl), got {len(delays)}")
    if any(not 0.0 <= _finite("reference.runner_delay_deg", v) <= 180.0 for v in delays):
        raise _err("reference.runner_delay_deg", f"entries must lie in [0, 180] deg CA, got {delays}")
    if not -ev < _finite("reference.sample_phase_deg", r.sample_phase_deg) < ev:
        raise _err("reference.sample_phase_deg", f"must lie in ({-ev:g}, {ev:g}) deg CA, got {r.sample_phase_deg}")
    if not 0.0 <= _finite("reference.charge_scatter_std", r.charge_scatter_std) < 0.2:
        raise _err("reference.charge_scatter_std", f"must lie in [0, 0.2), got {r.charge_scatter_std}")
    _finite("reference.sensor_offset_afr", r.sensor_offset_afr)
    _finite("reference.sensor_drift_afr_per_s", r.sensor_drift_afr_per_s)
    if r.warmup_cycles < 1:
        raise _err("reference.warmup_cycles", f"must be at least 1, got {r.warmup_cycles}")
    if r.unroll < 1:
        raise _err("reference.unroll", f"must be at least 1, got {r.unroll}")
    if cfg.plant == "engine":
        delay_s = r.sensor_delay_s if r.sensor_delay_s is not None else (
            cfg.sensor.delay_events * 120.0 / (cfg.engine.speed_rpm * n))
        log_s = _scenario_duration_s(cfg)
        if delay_s >= log_s:
            raise _err("reference.sensor_delay_s",
                       f"(the sensor delay, {delay_s:.4g} s) must be shorter than the log ({log_s:.4g} s)")


def _scenario_duration_s(cfg) -> float:
    """Duration of ``cfg.scenario``'s log [s] (the engine's speed, per set for the sweep)."""
    sc, cycle_s = cfg.scenarios, 120.0 / cfg.engine.speed_rpm
    if cfg.scenario == "identification":
        return sc.identification.n_sets * sc.identification.set_cycles * cycle_s
    if cfg.scenario == "ivct-steps":
        return len(sc.ivct_steps.ivo_steps_deg) * sc.ivct_steps.step_cycles * cycle_s
    if cfg.scenario == "sensor-step":
        return 3 * sc.sensor_step.segment_cycles * cycle_s
    sw = sc.speed_sweep
    return sum(sw.cycles_per_speed * 120.0 / v for v in sw.speeds_rpm)


@dataclass
class ObserverConfig:
    """The Kalman observer (``afrjax estimate``). Variances are in (A/F)^2."""

    #: "augmented" (default: sensor lag and delay in the model), "paper" (eqs. 13-16,
    #: sensor ignored), "periodic" (one row of taps per exhausting cylinder, c_phase) or
    #: "known-input" (the identified model and air-flow cubic predict each charge from the
    #: logged inputs, the sensor corrects: afrjax.observer.known_input_log)
    model: str = "augmented"
    #: process-noise variance of each cylinder's A/F [(A/F)^2 per event]
    q: float = 1e-6
    #: extra variance of a cylinder's A/F at an event where its inputs (valve duration,
    #: fuel, speed) differ from its previous cycle's [(A/F)^2]; 0 = off
    q_step: float = 1.0
    #: sensor-noise variance [(A/F)^2]; 4e-4 = (0.02 A/F)^2
    r: float = 4e-4
    #: process-noise variance of the sensor state [(A/F)^2 per event]
    q_sensor: float = 0.0
    #: initial variance of every state [(A/F)^2]
    p0: float = 1.0
    #: the initial cylinder A/F is the mean of this many first valid samples
    init_samples: int = 4
    #: chi-square (1 dof) innovation gate; 0 = off, 16 = reject beyond 4 sigma
    gate_chi2: float = 0.0
    #: after this many rejections in one burst (ended by a cycle of accepted samples) the
    #: next failing sample counts as a real change: accepted, with an inflated covariance
    gate_reset_events: int = 4
    #: fixed steady-state gains (cheap, for long steady logs at one speed) instead of the
    #: full filter; ignores q_step and the gate's covariance inflation
    steady_state: bool = False
    #: relative error under which an estimate counts as settled (scores only)
    settle_tol: float = 0.01


def _validate_observer(cfg) -> None:
    o = cfg.observer
    if o.model not in ("augmented", "paper", "periodic", "known-input"):
        raise _err("observer.model", f"must be 'augmented', 'paper', 'periodic' or 'known-input', got {o.model!r}")
    if not _finite("observer.q", o.q) >= 0:
        raise _err("observer.q", f"must be non-negative, got {o.q}")
    if not _finite("observer.q_step", o.q_step) >= 0:
        raise _err("observer.q_step", f"must be non-negative, got {o.q_step}")
    if not _finite("observer.q_sensor", o.q_sensor) >= 0:
        raise _err("observer.q_sensor", f"must be non-negative, got {o.q_sensor}")
    for key in ("r", "p0"):
        if not _finite(f"observer.{key}", o[key]) > 0:
            raise _err(f"observer.{key}", f"must be positive, got {o[key]}")
    if o.init_samples < 1:
        raise _err("observer.init_samples", f"must be at least 1, got {o.init_samples}")
    if not _finite("observer.gate_chi2", o.gate_chi2) >= 0:
        raise _err("observer.gate_chi2", f"must be non-negative (0 = off), got {o.gate_chi2}")
    if o.gate_reset_events < 1:
        raise _err("observer.gate_reset_events", f"must be at least 1, got {o.gate_reset_events}")
    if not 0 < _finite("observer.settle_tol", o.settle_tol) < 1:
        raise _err("observer.settle_tol", f"must lie in (0, 1), got {o.settle_tol}")


@dataclass
class ChannelMapConfig:
    """Which channels of a time-based measurement (MDF4/MDF3 or CSV) mean what."""

    #: time column of a time-based CSV [s]
    time: str = "time_s"
    #: engine speed [rpm]
    speed: str = "speed_rpm"
    #: crank angle [deg CA], 0..720 wrapping; gives the event instants when set
    crank_angle: str = ""
    #: crank angle of the exhaust BDC of cylinder engine.firing_order[0] [deg CA]
    exhaust_bdc_deg: float = 180.0
    #: trigger channel with a rising edge at every exhaust BDC (used when no crank angle)
    trigger: str = ""
    trigger_threshold: float = 0.5
    #: with a trigger or speed only: events after the first are exhausted by
    #: firing_order[(phase_offset + i) % n_cyl]
    phase_offset: int = 0
    #: speed only: time of an exhaust BDC of firing_order[phase_offset] [s]
    reference_time_s: float = 0.0
    #: the sensor: an A/F channel, or a lambda channel (converted with engine.stoich_afr)
    afr_sensor: str = ""
    lambda_sensor: str = "lambda"
    #: fuel per injection [mg], or a pulse width [ms] with the injector's flow
    fuel_mg: str = "fuel_mg"
    pulse_width_ms: str = ""
    injector_flow_mg_per_ms: float = 0.0
    injector_dead_time_ms: float = 0.0
    #: intake-valve open duration: one channel per cylinder (cylinder-number order) ...
    ivo_duration: list[str] = _list("ivo_duration_1", "ivo_duration_2", "ivo_duration_3", "ivo_duration_4")
    #: ... or one channel holding the current cylinder's value (used when set)
    ivo_duration_current: str = ""
    #: optional true A/F per cylinder (simulations, per-runner sensors), cylinder order
    afr_cylinder: list[str] = _list()
    #: commanded inputs (fuel, valve duration) are read this far before the event [deg CA];
    #: 450 = the middle of the cylinder's intake stroke (intake TDC is 540 before exhaust BDC)
    input_lead_deg: float = 450.0
    #: a sensor sample farther than this from its neighbours is missing [s]; 0 = 3x the
    #: channel's median sample interval
    max_gap_s: float = 0.0


def _validate_channels(cfg) -> None:
    ch = cfg.channels
    if not (ch.afr_sensor or ch.lambda_sensor):
        raise _err("channels.afr_sensor/lambda_sensor", "one sensor channel must be named")
    if ch.pulse_width_ms and not ch.injector_flow_mg_per_ms > 0:
        raise _err("channels.injector_flow_mg_per_ms", "must be positive when channels.pulse_width_ms is used")
    if not ch.ivo_duration_current and len(ch.ivo_duration) != cfg.engine.n_cyl:
        raise _err("channels.ivo_duration", f"must name {cfg.engine.n_cyl} channels (engine.n_cyl), got {len(ch.ivo_duration)}")
    if ch.afr_cylinder and len(ch.afr_cylinder) != cfg.engine.n_cyl:
        raise _err("channels.afr_cylinder", f"must name {cfg.engine.n_cyl} channels or none, got {len(ch.afr_cylinder)}")
    for key in ("input_lead_deg", "max_gap_s", "injector_dead_time_ms"):
        if not _finite(f"channels.{key}", ch[key]) >= 0:
            raise _err(f"channels.{key}", f"must be non-negative, got {ch[key]}")


@dataclass
class ExperimentConfig:
    """Settings of the experiment scripts (experiments/*.py) beyond the model's own."""

    #: noise_sweep: sensor noise levels [A/F] and sensor time constants [s], crossed
    noise_stds: list[float] = _list(0.0, 0.01, 0.02, 0.05, 0.1)
    time_constants_s: list[float] = _list(0.01, 0.03, 0.05, 0.1, 0.2)
    #: fig4_airflow_fit: valve durations of the bench points [deg CA], cycles per point,
    #: relative noise of the bench's air-mass measurement (std)
    airflow_points_deg: list[float] = _list(*[120.0 + 10.0 * i for i in range(15)])
    airflow_cycles: int = 40
    airflow_meter_noise: float = 0.01
    #: number of identification data sets / engines where an experiment repeats a run
    n_repeats: int = 4


def _validate_experiment(cfg) -> None:
    x = cfg.experiment
    for key in ("noise_stds", "time_constants_s", "airflow_points_deg"):
        if not x[key]:
            raise _err(f"experiment.{key}", "must not be empty")
    if any(not _finite("experiment.noise_stds", v) >= 0 for v in x.noise_stds):
        raise _err("experiment.noise_stds", f"must be non-negative, got {list(x.noise_stds)}")
    if any(not _finite("experiment.time_constants_s", v) > 0 for v in x.time_constants_s):
        raise _err("experiment.time_constants_s", f"must be positive, got {list(x.time_constants_s)}")
    lo, hi = _range(cfg.engine.airflow_range_deg, "engine.airflow_range_deg")
    _within(x.airflow_points_deg, lo, hi, "experiment.airflow_points_deg")
    if len(set(x.airflow_points_deg)) < 4:
        raise _err("experiment.airflow_points_deg", "needs at least 4 distinct durations for a cubic")
    if x.airflow_cycles < 4:
        raise _err("experiment.airflow_cycles", f"must be at least 4, got {x.airflow_cycles}")
    if not _finite("experiment.airflow_meter_noise", x.airflow_meter_noise) >= 0:
        raise _err("experiment.airflow_meter_noise", f"must be non-negative, got {x.airflow_meter_noise}")
    if x.n_repeats < 1:
        raise _err("experiment.n_repeats", f"must be at least 1, got {x.n_repeats}")


IDENTIFY_OBJECTIVES = ("auto", "steady", "simulate", "observer")
IDENTIFY_STRATEGIES = ("rand1", "best1")
IDENTIFY_VARIANTS = ("auto", "model", "sensor-step")
IDENTIFY_SAMPLERS = ("fast", "evosax")


@dataclass
class IdentifyConfig:
    """Parameter identification (paper section 3.2): DE through evosax, then a polish."""

    #: "auto" (sensor-step if the log's metadata says so, else model), "model" (K and c,
    #: with fit_sensor also the sensor) or "sensor-step" (the sensor's lag and delay)
    variant: str = "auto"
    #: also fit the sensor's time constant and delay (all 10 parameters jointly)
    fit_sensor: bool = False
    #: "auto" (steady if the log has sets and the sensor is known, else simulate),
    #: "steady" (closed-form periodic steady state of the settled sets), "simulate" (the
    #: whole log through the event model) or "observer" (the filter's prediction error)
    objective: str = "auto"
    #: fraction of each steady set skipped at its start while the sensor settles
    settle_fraction: float = 0.5
    #: DE population size (at least 4)
    population_size: int = 64
    #: DE generations
    generations: int = 300
    #: generations per compiled chunk (the progress bar moves once per chunk)
    chunk_generations: int = 50
    #: "rand1" (DE/rand/1, the paper's eq. 18) or "best1" (DE/best/1)
    strategy: str = "rand1"
    #: DE differential weight F
    differential_weight: float = 0.7
    #: DE crossover rate CR
    crossover_rate: float = 0.9
    #: "fast" (evosax's DE with an O(P) ask) or "evosax" (evosax's own ask, O(P^2))
    de_sampler: str = "fast"
    #: independent DE runs (seeds); the spread across them is reported
    n_seeds: int = 4
    #: Levenberg-Marquardt polish from the DE best
    polish: bool = True
    polish_steps: int = 30
    #: search bounds
    K_bounds: list[float] = _list(-0.2, 0.2)
    time_constant_bounds_s: list[float] = _list(0.005, 0.3)
    delay_bounds_events: list[float] = _list(0.0, 6.0)
    #: per-phase RLS taps (c_phase) when the log has afr_cylinder
    rls: bool = True
    #: relative singular value below which a direction counts as not determined
    rank_rtol: float = 1e-7
    #: condition number above which the problem counts as badly conditioned
    condition_warn: float = 1e6
    #: show a progress bar
    progress: bool = True


def _validate_identify(cfg) -> None:
    i = cfg.identify
    for key, value, allowed in (("objective", i.objective, IDENTIFY_OBJECTIVES),
                                ("strategy", i.strategy, IDENTIFY_STRATEGIES),
                                ("variant", i.variant, IDENTIFY_VARIANTS),
                                ("de_sampler", i.de_sampler, IDENTIFY_SAMPLERS)):
        if value not in allowed:
            raise _err(f"identify.{key}", f"must be one of {', '.join(allowed)}, got {value!r}")
    if i.population_size < 4:
        raise _err("identify.population_size", f"must be at least 4 (DE), got {i.population_size}")
    for key in ("generations", "chunk_generations", "n_seeds"):
        if i[key] < 1:
            raise _err(f"identify.{key}", f"must be at least 1, got {i[key]}")
    if i.polish_steps < 0:
        raise _err("identify.polish_steps", f"must be non-negative, got {i.polish_steps}")
    if not 0.0 <= _finite("identify.settle_fraction", i.settle_fraction) < 1.0:
        raise _err("identify.settle_fraction", f"must lie in [0, 1), got {i.settle_fraction}")
    if not 0.0 < _finite("identify.differential_weight", i.differential_weight) <= 2.0:
        raise _err("identify.differential_weight", f"must lie in (0, 2], got {i.differential_weight}")
    if not 0.0 <= _finite("identify.crossover_rate", i.crossover_rate) <= 1.0:
        raise _err("identify.crossover_rate", f"must lie in [0, 1], got {i.crossover_rate}")
    lo, _ = _range(i.K_bounds, "identify.K_bounds")
    if lo <= -1.0:
        raise _err("identify.K_bounds", f"must lie above -1 (no air), got {list(i.K_bounds)}")
    lo, _ = _range(i.time_constant_bounds_s, "identify.time_constant_bounds_s")
    if lo <= 0:
        raise _err("identify.time_constant_bounds_s", f"must be positive, got {list(i.time_constant_bounds_s)}")
    lo, hi = _range(i.delay_bounds_events, "identify.delay_bounds_events")
    if lo < 0 or hi > cfg.sensor.max_delay_events:
        raise _err("identify.delay_bounds_events",
                   f"must lie in [0, sensor.max_delay_events={cfg.sensor.max_delay_events}], "
                   f"got {list(i.delay_bounds_events)}")
    if not 0 < _finite("identify.rank_rtol", i.rank_rtol) < 1:
        raise _err("identify.rank_rtol", f"must lie in (0, 1), got {i.rank_rtol}")
    if not _finite("identify.condition_warn", i.condition_warn) > 1:
        raise _err("identify.condition_warn", f"must be above 1, got {i.condition_warn}")


@dataclass
class DiagnosisConfig:
    """The cylinder-imbalance monitor study (``afrjax.control.diagnosis``)."""

    #: engines per group: healthy, and one group per fault size
    n_engines: int = 200
    #: healthy engines' spread: standard deviation of K_i and of the injector deviations
    k_spread: float = 0.02
    injector_spread: float = 0.01
    #: single-injector faults: relative fuel offset of one random cylinder, random sign
    fault_sizes: list[float] = _list(0.2, 0.3)
    #: cycles per engine; the index averages the estimates of the last window_cycles
    n_cycles: int = 40
    window_cycles: int = 20
    #: share of each group's engines (by seed) that chooses the threshold; the rest is held back
    train_fraction: float = 0.5
    #: fixed threshold on the engine index (fraction, e.g. 0.1 = 10 %); null: chosen on the
    #: training engines
    threshold: Optional[float] = None
    #: run the monitor with the balancing on (the index reads the base-command estimates)
    balancing: bool = False


@dataclass
class ControlConfig:
    """Closed-loop cylinder balancing (``afrjax balance``), see ``afrjax.control``."""

    #: "fuel" (per-cylinder fuel trims) or "valve" (intake-valve open durations)
    actuator: str = "fuel"
    #: target A/F of every cylinder; null: engine.stoich_afr
    target_afr: Optional[float] = None
    #: base intake-valve open durations, cylinder order [deg CA]
    ivo_duration_deg: list[float] = _list(220.0, 220.0, 220.0, 220.0)
    #: base fuel per injection [mg]; null: the fuel that makes each base duration's nominal
    #: air (K = 0) the target A/F
    fuel_mg: Optional[float] = None
    #: balancing integral gain [per cycle], proportional gain, global lambda loop gain
    ki: float = 0.3
    kp: float = 0.0
    k_lambda: float = 0.05
    #: bound of each cylinder's correction (relative air or fuel) and of the global one
    limit: float = 0.25
    lambda_limit: float = 0.25
    #: the valve controller keeps every duration this far from the air-flow peak [deg CA]
    peak_margin_deg: float = 5.0
    #: Newton steps of the valve's inversion of the air-flow cubic
    newton_steps: int = 4
    n_cycles: int = 150
    #: the first cycle whose readings update the controller (the observer converges first)
    start_cycle: int = 6
    #: relative deviation from the target under which a cylinder counts as settled
    settle_tol: float = 0.005
    #: the known-input observer: process noise of each cylinder's base A/F and of the
    #: sensor state [(A/F)^2 per event] (r and p0 from observer.*)
    observer_q: float = 1e-8
    observer_q_sensor: float = 1e-4
    #: reference engine without PARAMS.json: effective taps from this many cycles
    tap_cycles: int = 150
    #: gradient tuning of the gains (optax Adam on their logarithms)
    tune_steps: int = 20
    tune_learning_rate: float = 0.1
    tune_cycles: int = 60
    tune_engines: int = 4
    #: experiments/balancing.py: seeds of the settling-time statistics
    n_seeds: int = 32
    diagnosis: DiagnosisConfig = field(default_factory=DiagnosisConfig)


def _validate_control(cfg) -> None:
    if cfg.control.n_seeds < 1:
        raise _err("control.n_seeds", f"must be at least 1, got {cfg.control.n_seeds}")
    k = cfg.control
    n = cfg.engine.n_cyl
    if k.actuator not in ("fuel", "valve"):
        raise _err("control.actuator", f"must be 'fuel' or 'valve', got {k.actuator!r}")
    if k.target_afr is not None and not _finite("control.target_afr", k.target_afr) > 0:
        raise _err("control.target_afr", f"must be positive (or null), got {k.target_afr}")
    if len(k.ivo_duration_deg) != n:
        raise _err("control.ivo_duration_deg", f"must have {n} durations (engine.n_cyl), got {len(k.ivo_duration_deg)}")
    lo, hi = _range(cfg.engine.airflow_range_deg, "engine.airflow_range_deg")
    _within(k.ivo_duration_deg, lo, hi, "control.ivo_duration_deg")
    if k.fuel_mg is not None and not _finite("control.fuel_mg", k.fuel_mg) > 0:
        raise _err("control.fuel_mg", f"must be positive (or null), got {k.fuel_mg}")
    for key in ("ki", "kp", "k_lambda", "observer_q", "observer_q_sensor"):
        if not _finite(f"control.{key}", k[key]) >= 0:
            raise _err(f"control.{key}", f"must be non-negative, got {k[key]}")
    for key in ("limit", "lambda_limit"):
        if not 0 < _finite(f"control.{key}", k[key]) < 1:
            raise _err(f"control.{key}", f"must lie in (0, 1), got {k[key]}")
    if not _finite("control.peak_margin_deg", k.peak_margin_deg) > 0:
        raise _err("control.peak_margin_deg", f"must be positive, got {k.peak_margin_deg}")
    for key in ("newton_steps", "n_cycles", "tune_cycles", "tune_engines"):
        if k[key] < 1:
            raise _err(f"control.{key}", f"must be at least 1, got {k[key]}")
    if k.tap_cycles < 20:
        raise _err("control.tap_cycles", f"must be at least 20, got {k.tap_cycles}")
    if not 0 <= k.start_cycle < k.n_cycles:
        raise _err("control.start_cycle", f"must lie in [0, control.n_cycles={k.n_cycles}), got {k.start_cycle}")
    if not 0 < _finite("control.settle_tol", k.settle_tol) < 1:
        raise _err("control.settle_tol", f"must lie in (0, 1), got {k.settle_tol}")
    if k.tune_steps < 0:
        raise _err("control.tune_steps", f"must be non-negative, got {k.tune_steps}")
    if not _finite("control.tune_learning_rate", k.tune_learning_rate) > 0:
        raise _err("control.tune_learning_rate", f"must be positive, got {k.tune_learning_rate}")
    d = k.diagnosis
    if d.n_engines < 2:
        raise _err("control.diagnosis.n_engines", f"must be at least 2 (training and held-back), got {d.n_engines}")
    for key in ("k_spread", "injector_spread"):
        if not 0 <= _finite(f"control.diagnosis.{key}", d[key]) < 0.15:
            raise _err(f"control.diagnosis.{key}", f"must lie in [0, 0.15), got {d[key]}")
    if not d.fault_sizes or any(not 0 < _finite("control.diagnosis.fault_sizes", v) < 0.45 for v in d.fault_sizes):
        raise _err("control.diagnosis.fault_sizes", f"must be sizes in (0, 0.45), got {list(d.fault_sizes)}")
    if d.n_cycles < 2:
        raise _err("control.diagnosis.n_cycles", f"must be at least 2, got {d.n_cycles}")
    if not 1 <= d.window_cycles <= d.n_cycles:
        raise _err("control.diagnosis.window_cycles", f"must lie in [1, control.diagnosis.n_cycles={d.n_cycles}], got {d.window_cycles}")
    if not 0 < _finite("control.diagnosis.train_fraction", d.train_fraction) < 1:
        raise _err("control.diagnosis.train_fraction", f"must lie in (0, 1), got {d.train_fraction}")
    if d.threshold is not None and not 0 < _finite("control.diagnosis.threshold", d.threshold) < 1:
        raise _err("control.diagnosis.threshold", f"must lie in (0, 1) (or null), got {d.threshold}")


@dataclass
class Config:
    #: "event" (the event model) or "engine" (the crank-angle reference engine)
    plant: str = "event"
    #: "identification", "ivct-steps" or "sensor-step"
    scenario: str = "identification"
    seed: int = 0
    #: "float64" or "float32"
    precision: str = "float64"
    engine: EngineConfig = field(default_factory=EngineConfig)
    mixing: MixingConfig = field(default_factory=MixingConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    scenarios: ScenariosConfig = field(default_factory=ScenariosConfig)
    reference: ReferenceEngineConfig = field(default_factory=ReferenceEngineConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    channels: ChannelMapConfig = field(default_factory=ChannelMapConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)


#: Named presets, merged over the schema defaults before the overrides.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
}


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def parse_overrides(overrides: Sequence[str]) -> tuple[str, list[str]]:
    """Split ``preset=NAME`` from the other ``key=value`` overrides and check their form."""
    preset = "paper"
    rest: list[str] = []
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise AfrjaxError(f"override {item!r} is not of the form key=value")
        key, value = item.split("=", 1)
        if key == "preset":
            if value not in PRESETS:
                raise AfrjaxError(f"unknown preset {value!r}; known: {', '.join(PRESETS)}")
            preset = value
        else:
            rest.append(item)
    return preset, rest


def load_config(overrides: Sequence[str] = (), base: Mapping | DictConfig | None = None
                ) -> DictConfig:
    """The validated config: schema defaults <- preset <- ``base`` <- ``overrides``.

    **Arguments:** ``overrides``: ``key=value`` strings (OmegaConf dotlist; lists as
    ``[1,2,3]``; ``preset=NAME`` picks a preset); ``base``: an optional mapping merged
    before the overrides (e.g. a saved run config, or an experiment's own defaults).

    **Returns:** a read-only ``DictConfig`` of :class:`Config`.
    """
    preset, dotlist = parse_overrides(overrides)
    cfg = OmegaConf.structured(Config)
    try:
        cfg = OmegaConf.merge(cfg, PRESETS[preset])
        if base is not None:
            cfg = OmegaConf.merge(cfg, base)
    except OmegaConfBaseException as exc:
        raise AfrjaxError(f"bad config: {_one_line(exc)}") from None
    for item in dotlist:
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([item]))
        except (OmegaConfBaseException, yaml.YAMLError) as exc:
            raise AfrjaxError(f"bad override {item!r}: {_one_line(exc)}") from None
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def _err(key: str, msg: str) -> AfrjaxError:
    return AfrjaxError(f"bad config: {key} {msg}")


def _finite(key: str, value: float) -> float:
    if not math.isfinite(value):
        raise _err(key, f"must be finite, got {value}")
    return value


def validate(cfg: DictConfig) -> None:
    """Check ranges and consistency; raise a one-line :class:`AfrjaxError` naming the key."""
    if cfg.plant not in PLANTS:
        raise _err("plant", f"must be one of {', '.join(PLANTS)}, got {cfg.plant!r}")
    if cfg.scenario not in SCENARIOS:
        raise _err("scenario", f"must be one of {', '.join(SCENARIOS)}, got {cfg.scenario!r}")
    if cfg.precision not in PRECISIONS:
        raise _err("precision", f"must be one of {', '.join(PRECISIONS)}, got {cfg.precision!r}")
    e = cfg.engine
    n = e.n_cyl
    if n < 2:
        raise _err("engine.n_cyl", f"must be at least 2, got {n}")
    if sorted(e.firing_order) != list(range(1, n + 1)):
        raise _err("engine.firing_order",
                   f"must be a permutation of 1..{n}, got {list(e.firing_order)}")
    for key in ("K", "injector_deviation"):
        vals = list(e[key])
        if len(vals) != n:
            raise _err(f"engine.{key}", f"must have {n} entries (engine.n_cyl), got {len(vals)}")
        for v in vals:
            _finite(f"engine.{key}", v)
            if not -0.5 < v < 0.5:
                raise _err(f"engine.{key}", f"entries must lie in (-0.5, 0.5), got {v}")
    for key in ("speed_rpm", "airflow_speed_rpm", "fuel_mg", "stoich_afr"):
        if not _finite(f"engine.{key}", e[key]) > 0:
            raise _err(f"engine.{key}", f"must be positive, got {e[key]}")
    if len(e.airflow_coeffs) != 4:
        raise _err("engine.airflow_coeffs", f"must have 4 entries (a cubic), got {len(e.airflow_coeffs)}")
    lo, hi = _range(cfg.engine.airflow_range_deg, "engine.airflow_range_deg")
    c = list(cfg.mixing.c)
    if not c:
        raise _err("mixing.c", "must have at least one tap")
    if any(not math.isfinite(v) or v < 0 for v in c):
        raise _err("mixing.c", f"taps must be finite and non-negative, got {c}")
    if abs(sum(c) - 1.0) > 1e-6:
        raise _err("mixing.c", f"must sum to 1 (mass conservation), got sum {sum(c):.6g}")
    s = cfg.sensor
    if not _finite("sensor.time_constant_s", s.time_constant_s) > 0:
        raise _err("sensor.time_constant_s", f"must be positive, got {s.time_constant_s}")
    if s.max_delay_events < 0:
        raise _err("sensor.max_delay_events", f"must be non-negative, got {s.max_delay_events}")
    if not 0 <= _finite("sensor.delay_events", s.delay_events) <= s.max_delay_events:
        raise _err("sensor.delay_events",
                   f"must lie in [0, sensor.max_delay_events={s.max_delay_events}], got {s.delay_events}")
    if s.discretisation not in ("zoh", "tustin"):
        raise _err("sensor.discretisation", f"must be 'zoh' or 'tustin', got {s.discretisation!r}")
    if not _finite("sensor.noise_std", s.noise_std) >= 0:
        raise _err("sensor.noise_std", f"must be non-negative, got {s.noise_std}")
    _range([s.afr_min, s.afr_max], "sensor.afr_min/afr_max")
    sc = cfg.scenarios
    ident = sc.identification
    if ident.n_sets < 1:
        raise _err("scenarios.identification.n_sets", f"must be at least 1, got {ident.n_sets}")
    if ident.set_cycles < 2:
        raise _err("scenarios.identification.set_cycles", f"must be at least 2, got {ident.set_cycles}")
    _within([ident.ivo_min_deg, ident.ivo_max_deg], lo, hi, "scenarios.identification.ivo_min_deg/ivo_max_deg")
    _range([ident.ivo_min_deg, ident.ivo_max_deg], "scenarios.identification.ivo_min_deg/ivo_max_deg",
           strict=False)
    steps = sc.ivct_steps
    if not steps.ivo_steps_deg:
        raise _err("scenarios.ivct_steps.ivo_steps_deg", "must have at least one step")
    for row in steps.ivo_steps_deg:
        if len(row) != n:
            raise _err("scenarios.ivct_steps.ivo_steps_deg",
                       f"rows must have {n} durations (engine.n_cyl), got {len(row)}")
        _within(row, lo, hi, "scenarios.ivct_steps.ivo_steps_deg")
    if steps.step_cycles < 1:
        raise _err("scenarios.ivct_steps.step_cycles", f"must be at least 1, got {steps.step_cycles}")
    sw = sc.speed_sweep
    if not sw.speeds_rpm or any(not _finite("scenarios.speed_sweep.speeds_rpm", v) > 0 for v in sw.speeds_rpm):
        raise _err("scenarios.speed_sweep.speeds_rpm", f"must be positive speeds, got {list(sw.speeds_rpm)}")
    if len(sw.ivo_duration_deg) != n:
        raise _err("scenarios.speed_sweep.ivo_duration_deg", f"must have {n} durations (engine.n_cyl), got {len(sw.ivo_duration_deg)}")
    _within(sw.ivo_duration_deg, lo, hi, "scenarios.speed_sweep.ivo_duration_deg")
    if sw.cycles_per_speed < 2:
        raise _err("scenarios.speed_sweep.cycles_per_speed", f"must be at least 2, got {sw.cycles_per_speed}")
    _validate_reference(cfg)
    _validate_observer(cfg)
    _validate_identify(cfg)
    _validate_channels(cfg)
    _validate_control(cfg)
    _validate_experiment(cfg)
    ss = sc.sensor_step
    _within([ss.ivo_duration_deg], lo, hi, "scenarios.sensor_step.ivo_duration_deg")
    if not -0.5 < _finite("scenarios.sensor_step.fuel_step", ss.fuel_step) < 0.5 or ss.fuel_step == 0:
        raise _err("scenarios.sensor_step.fuel_step", f"must be non-zero within (-0.5, 0.5), got {ss.fuel_step}")
    if ss.segment_cycles < 2:
        raise _err("scenarios.sensor_step.segment_cycles", f"must be at least 2, got {ss.segment_cycles}")


def _range(pair, key: str, strict: bool = True) -> tuple[float, float]:
    if len(pair) != 2:
        raise _err(key, f"must be two numbers [low, high], got {list(pair)}")
    lo, hi = (_finite(key, float(v)) for v in pair)
    if lo > hi or (strict and lo == hi):
        raise _err(key, f"low must be below high, got [{lo}, {hi}]")
    return lo, hi


def _within(values, lo: float, hi: float, key: str) -> None:
    for v in values:
        if not lo <= _finite(key, float(v)) <= hi:
            raise _err(key, f"{v} lies outside the air-flow fit's range [{lo:g}, {hi:g}] deg CA")


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


def to_container(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
