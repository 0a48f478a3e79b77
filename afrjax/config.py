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
from typing import Any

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
    """The crank-angle reference engine (``plant=engine``)."""

    #: crank-angle step of the simulation [deg CA]; must divide 180
    crank_step_deg: float = 1.0


def _validate_reference(cfg) -> None:
    r = cfg.reference
    if not _finite("reference.crank_step_deg", r.crank_step_deg) > 0:
        raise _err("reference.crank_step_deg", f"must be positive, got {r.crank_step_deg}")


@dataclass
class ObserverConfig:
    """The Kalman observer."""

    #: "augmented" (default), "paper" or "periodic"
    model: str = "augmented"


def _validate_observer(cfg) -> None:
    if cfg.observer.model not in ("augmented", "paper", "periodic"):
        raise _err("observer.model", f"must be 'augmented', 'paper' or 'periodic', got {cfg.observer.model!r}")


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
        except OmegaConfBaseException as exc:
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
