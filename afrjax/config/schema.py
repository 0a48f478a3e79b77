"""The config's schema: a tree of dataclasses, each field's default and range together.

A field's range sits next to its definition (``_f(default, gt=0)``: a :class:`Rule` in the
field's metadata); :mod:`afrjax.config.rules` checks every field by one walk of this table.
The default (preset ``paper``) is the engine of the paper: Table 1, eq. 8, 1600 rpm.
"""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Optional

from ..paper import PAPER_AIRFLOW_COEFFS, PAPER_AIRFLOW_RANGE_DEG, PAPER_AIRFLOW_SPEED_RPM

PLANTS = ("event", "engine")
SCENARIOS = ("identification", "ivct-steps", "sensor-step", "speed-sweep", "speed-ramp", "drive-cycle",
             "operating-grid")
PRECISIONS = ("float64", "float32")
IDENTIFY_OBJECTIVES = ("auto", "steady", "simulate")
IDENTIFY_STRATEGIES = ("rand1", "best1")
IDENTIFY_VARIANTS = ("auto", "model", "sensor-step")
IDENTIFY_SAMPLERS = ("fast", "evosax")

#: every integer of the config lies in this range (an index, a count or a seed)
INT_RANGE = (-(2 ** 31), 2 ** 31 - 1)


@dataclass(frozen=True)
class Rule:
    """A field's own range. Bounds are numbers or the dotted key of another field
    (``le="sensor.max_delay_events"``); on a list they apply to every entry.

    ``choices``: the allowed strings; ``null``: ``None`` allowed; ``length``: the list's
    length (a number or a key, e.g. ``"engine.n_cyl"``); ``nonempty``: a list must have an
    entry; ``note``: said after the range in the message (e.g. ``"0 = off"``).
    """

    gt: float | str | None = None
    ge: float | str | None = None
    lt: float | str | None = None
    le: float | str | None = None
    choices: tuple[str, ...] | None = None
    null: bool = False
    length: int | str | None = None
    nonempty: bool = False
    note: str = ""


def _f(default, **rule):
    """A schema field with its :class:`Rule` (lists get a fresh copy per instance)."""
    meta = {"rule": Rule(**rule)}
    if isinstance(default, list):
        return field(default_factory=lambda: [list(v) if isinstance(v, list) else v for v in default],
                     metadata=meta)
    return field(default=default, metadata=meta)


def _list(*values):
    return field(default_factory=lambda: list(values))


@dataclass
class EngineConfig:
    """The engine (paper Table 1) and its cylinder-to-cylinder deviations."""

    name: str = "EMVT 1.8 L I4 (paper Table 1)"
    displacement_l: float = _f(1.8, gt=0)
    bore_mm: float = _f(80.0, gt=0)
    stroke_mm: float = _f(89.0, gt=0)
    compression_ratio: float = _f(10.5, gt=1)
    n_cyl: int = _f(4, ge=2, le=64)
    firing_order: list[int] = _list(1, 3, 4, 2)
    speed_rpm: float = _f(1600.0, gt=0)
    #: base intake-valve open duration [deg CA]: the operating point's load (the EMVT
    #: engine's throttle). With engine.speed_rpm it is the one setting of the operating
    #: point: every scenario's durations and the default fuel follow it (the paper: 220)
    ivo_base_deg: float = 220.0
    #: true charge deviations K_i for simulation, cylinder-number order
    K: list[float] = _f([0.02, -0.03, 0.04, -0.01], gt=-0.5, lt=0.5, length="engine.n_cyl")
    #: relative injector deviations (fuel delivered = fuel_mg * (1 + dev)), cylinder order
    injector_deviation: list[float] = _f([0.0, 0.0, 0.0, 0.0], gt=-0.5, lt=0.5, length="engine.n_cyl")
    #: air-flow cubic [kg/h] in the valve duration [deg CA], highest power first (eq. 8)
    airflow_coeffs: list[float] = _f(list(PAPER_AIRFLOW_COEFFS), length=4, note="a cubic")
    airflow_speed_rpm: float = _f(PAPER_AIRFLOW_SPEED_RPM, gt=0)
    #: the durations over which the cubic is valid [deg CA]
    airflow_range_deg: list[float] = _list(*PAPER_AIRFLOW_RANGE_DEG)
    #: nominal fuel per injection [mg]; null: the fuel that makes the nominal air charge
    #: (K = 0) of engine.ivo_base_deg at engine.speed_rpm stoichiometric (engine.stoich_afr;
    #: 23.96 mg at the paper's 220 deg CA), see afrjax.workflows.models.fuel_mg_from_config
    fuel_mg: Optional[float] = _f(None, gt=0, null=True)
    stoich_afr: float = _f(14.7, gt=0)
    #: where the air charge comes from: "emvt" (the valve durations through the air-flow
    #: cubic, a log's ivo_duration_deg column), "charge" (a conventional engine: the ECU's
    #: air-charge estimate common to all cylinders, a log's air_mg column [mg per cylinder
    #: and cycle]; the cylinder's charge is air_mg (1 + K_i)), or "auto": by the log's
    #: columns (ivo_duration_deg where present). Simulated logs: "charge" writes air_mg
    #: (the cycle's mean true charge) instead of the valve durations
    air_path: str = _f("auto", choices=("auto", "emvt", "charge"))
    #: the simulated ECU air-charge estimate's relative error per cycle (std; charge path)
    air_error_std: float = _f(0.0, ge=0)
    #: what the simulated ECU's air charge knows (charge path): "nominal" (the charge of
    #: the cycle's load and speed, the cylinders' mean without the trapped charges' cycle
    #: scatter, which no manifold-pressure or air-flow signal sees) or "cycle_mean" (each
    #: cycle's mean true charge over the cylinders, scatter included: an ECU that knows
    #: more than a real one)
    ecu_charge: str = _f("nominal", choices=("nominal", "cycle_mean"))


@dataclass
class MixingConfig:
    #: junction mixing taps c_1..c_n (sum 1); default: the paper's Table 2 (DE)
    c: list[float] = _f([0.516, 0.278, 0.132, 0.074], ge=0, nonempty=True, length=None)
    #: what the junction mixes: "mass" (the mixture's A/F is sum c_j air_j / sum c_j fuel_j,
    #: each pulse's A/F weighted by its logged fuel) or "afr" (sum c_j L_j, the paper's
    #: eqs. 1-2). The same model where the cylinders' fuel is equal (the EMVT logs); they differ
    #: where it is not (per-cylinder fuel trims, the charge air path). Used by the event plant,
    #: the identification (written into the params file) and, from the params file, the observer
    by: str = _f("mass", choices=("mass", "afr"))
    #: mixing by mass: where the cylinders' deviation K sits, "air" (charge deviations:
    #: valves, ports; the paper's K), "fuel" (injector deviations: the logged fuel is the
    #: commanded one, the delivered fuel / (1 + K)) or "auto": both identified (the fuel side
    #: polished from the air side's optimum), the fuel side kept where it fits better by more
    #: than 10 noise variances (per log; one side per map). The cylinder's A/F is the same
    #: either way; the weight of its pulse in the mixture follows its fuel
    deviation: str = _f("auto", choices=("auto", "air", "fuel"))


@dataclass
class SensorConfig:
    #: the lag's time constant [s]
    time_constant_s: float = _f(0.05, gt=0)
    #: the transport delay [s], the same at every speed; null: from sensor.delay_events,
    #: else 0.0375 s (the paper's 2 events at 1600 rpm)
    delay_s: Optional[float] = _f(None, ge=0, null=True)
    #: shorthand at one speed: the delay in events at engine.speed_rpm (delay_s = this x Ts);
    #: set one of delay_s and delay_events
    delay_events: Optional[float] = _f(None, ge=0, le="sensor.max_delay_events", null=True)
    #: sampling instant after each exhaust BDC [deg CA], within (-720/n_cyl, 720/n_cyl);
    #: null: chosen per event where the alternating cylinder pattern is best observable
    #: (afrjax.observer.observability.best_sample_phase_deg); simulated logs carry it as
    #: their sample_phase_deg column
    sample_phase_deg: Optional[float] = _f(None, null=True)
    #: further readings of every event, at these phases after the exhaust BDC [deg CA]:
    #: the log's afr_sensor_2, sample_phase_deg_2, ... (a multi-rate log,
    #: afrjax.observer.multirate); each with its own noise (on the reference engine: the
    #: same run's trace sampled there)
    extra_sample_phases_deg: list[float] = _list()
    #: "zoh" (default) or "tustin" (the paper's eq. 12, sign corrected)
    discretisation: str = _f("zoh", choices=("zoh", "tustin"))
    #: white sensor noise, standard deviation [A/F]
    noise_std: float = _f(0.02, ge=0)
    #: static bound of the delay line [events]
    max_delay_events: int = _f(12, ge=0, le=4096)
    #: physical range of the reading; outside it a sample counts as missing [A/F]
    afr_min: float = 5.0
    afr_max: float = 30.0


@dataclass
class IdentificationScenario:
    """The paper's identification data: steady sets of random per-cylinder durations."""

    n_sets: int = _f(40, ge=1)
    #: how long each set is held [s] (as a test bench holds a point: the sensor's lag and
    #: delay are in seconds, so a set in seconds settles alike at every speed); 2.25 s is
    #: the paper's 30 cycles at 1600 rpm, 75 cycles at 4000 rpm
    set_s: float = _f(2.25, gt=0)
    #: cycles per set; null: set_s at engine.speed_rpm (rounded, at least 2)
    set_cycles: Optional[int] = _f(None, ge=2, null=True)
    #: durations drawn uniformly from engine.ivo_base_deg -/+ this [deg CA] (205..235)
    ivo_span_deg: float = _f(15.0, ge=0)
    #: absolute bounds [deg CA]; null: engine.ivo_base_deg -/+ ivo_span_deg (a value set
    #: here holds whatever the base)
    ivo_min_deg: Optional[float] = _f(None, null=True)
    ivo_max_deg: Optional[float] = _f(None, null=True)
    #: engine.air_path=charge (a conventional engine): per set, one duration for every
    #: cylinder (the load) and per-cylinder fuel trims drawn uniformly from -/+ this
    #: (relative). The reference engine mixes masses: at one air charge its junction reads
    #: the harmonic mean of the cylinders' A/F, the event model the arithmetic mean, a
    #: bias that grows as the trims squared (README, "Conventional engines")
    fuel_trim: float = _f(0.1, ge=0, lt=0.5)


@dataclass
class IvctStepsScenario:
    """The paper's Fig. 5: constant fuel, per-cylinder steps in valve closing."""

    #: one row per step: the durations of cylinders 1..n relative to engine.ivo_base_deg
    #: [deg CA] (the paper's steps around 220)
    ivo_step_offsets_deg: list[list[float]] = _f([
        [0.0, 0.0, 0.0, 0.0],
        [-10.0, 0.0, 8.0, 0.0],
        [-10.0, 12.0, 8.0, -6.0],
        [4.0, -4.0, -8.0, 10.0],
    ], nonempty=True, note="at least one step")
    #: absolute rows [deg CA]; null: engine.ivo_base_deg + ivo_step_offsets_deg
    ivo_steps_deg: Optional[list[list[float]]] = _f(None, nonempty=True, null=True, note="at least one step")
    step_cycles: int = _f(60, ge=1)


@dataclass
class SensorStepScenario:
    """A fuel step on all cylinders (low, high, low) to identify the sensor lag and delay."""

    #: the duration of every cylinder [deg CA]; null: engine.ivo_base_deg
    ivo_duration_deg: Optional[float] = _f(None, null=True)
    #: relative fuel step, non-zero
    fuel_step: float = _f(0.1, gt=-0.5, lt=0.5)
    segment_cycles: int = _f(30, ge=2)


@dataclass
class SpeedSweepScenario:
    """Several steady speeds, each held with fixed per-cylinder durations."""

    speeds_rpm: list[float] = _f([1200.0, 1600.0, 2000.0, 2800.0], gt=0, nonempty=True)
    cycles_per_speed: int = _f(40, ge=2)
    #: durations of cylinders 1..n relative to engine.ivo_base_deg [deg CA], held at every speed
    ivo_offsets_deg: list[float] = _f([-6.0, 6.0, -2.0, 2.0], length="engine.n_cyl")
    #: absolute durations [deg CA]; null: engine.ivo_base_deg + ivo_offsets_deg
    ivo_duration_deg: Optional[list[float]] = _f(None, length="engine.n_cyl", null=True)


@dataclass
class SpeedRampScenario:
    """A linear speed ramp with the valve steps of ``ivct-steps`` on top (constant fuel).

    The speed goes linearly, event by event, from ``speed_start_rpm`` (first event) to
    ``speed_end_rpm`` (last event) over ``ramp_cycles`` cycles; the durations are the rows
    of ``scenarios.ivct_steps`` in turn, each held ``step_cycles`` cycles (cyclically).
    """

    speed_start_rpm: float = _f(1200.0, gt=0)
    speed_end_rpm: float = _f(3000.0, gt=0)
    ramp_cycles: int = _f(300, ge=2)
    #: cycles per valve step; null: scenarios.ivct_steps.step_cycles
    step_cycles: Optional[int] = _f(None, ge=1, null=True)


@dataclass
class DriveCycleScenario:
    """Speed and load changing together: steady holds joined by ramps, tip-ins and tip-outs,
    the cylinders' imbalance fixed (``engine.K``, ``ivo_offsets_deg``).

    The cycle visits ``points`` in turn (``[speed_rpm, ivo_base_deg]`` each, the load as the
    base valve duration), holding each ``hold_cycles`` cycles; from one hold to the next the
    speed moves linearly event by event and the load cycle by cycle over ``ramp_cycles[i]``
    cycles (a few cycles: a tip-in or tip-out). The fuel is stoichiometric for the nominal
    air of each cycle's duration; in the transitions it follows through a first-order lag of
    ``fuel_lag_cycles`` (a wall film: tip-ins run lean, tip-outs rich; on the EMVT engine
    above the air-flow peak, about 171 deg CA, a longer duration is less air). The log's ``set``
    column numbers the holds 0, 1, ... and the transitions -1, -2, ...: only the holds are
    steady windows for the scores (:func:`afrjax.observer.estimate.constant_segments`).
    """

    points: list[list[float]] = _f([[1200.0, 200.0], [1200.0, 230.0], [2000.0, 225.0], [2800.0, 230.0],
                                    [2800.0, 200.0], [3500.0, 220.0], [1800.0, 210.0]], nonempty=True,
                                   note="[speed_rpm, ivo_base_deg] each")
    hold_cycles: int = _f(60, ge=2)
    #: cycles of each transition (len(points) - 1 of them), at least 1
    ramp_cycles: list[int] = _f([3, 60, 60, 3, 60, 90], ge=1)
    #: durations of cylinders 1..n relative to the load [deg CA], the whole cycle long
    ivo_offsets_deg: list[float] = _f([0.0, 0.0, 0.0, 0.0], length="engine.n_cyl")
    #: time constant of the fuel's lag behind the load [cycles]; 0 = none
    fuel_lag_cycles: float = _f(1.0, ge=0)


@dataclass
class OperatingGridScenario:
    """A speed x load grid (issue 17): at every point its steady identification sets
    (``scenarios.identification`` around the point's base duration, ``n_sets`` of them) and,
    with ``sensor_step``, a sensor step (``scenarios.sensor_step``) first; the log's
    ``grid_point`` column says which point a row belongs to (speed-major:
    ``i * len(ivo_base_deg) + j``)."""

    speeds_rpm: list[float] = _f([1000.0, 1750.0, 2500.0, 3250.0, 4000.0], gt=0, nonempty=True)
    #: the loads: base valve durations [deg CA] (engine.ivo_base_deg per point)
    ivo_base_deg: list[float] = _f([190.0, 215.0, 240.0], nonempty=True)
    #: steady sets per point, each of the identification sets' length at engine.speed_rpm
    #: (operating_point.identification_set_cycles; one length at every point)
    n_sets: int = _f(16, ge=1)
    #: a sensor step per point, for its sensor lag and delay
    sensor_step: bool = True
    #: the EMVT air path: each point's set durations (engine.ivo_base_deg of the point -/+
    #: scenarios.identification.ivo_span_deg) widened equally on both sides until the
    #: nominal air over them spans as much as the sets span at the config's own
    #: engine.ivo_base_deg (0.34 of the charge at 220 deg: the valve moves the air least near
    #: the cubic's peak, about 171 deg, so each set there says least about K and c); each
    #: side stops at the cubic's turning point and engine.airflow_range_deg. false: the same
    #: span at every point. Absolute bounds (ivo_min_deg / ivo_max_deg) are never widened
    #: (afrjax.workflows.scenarios.grid_point_config)
    equal_air_range: bool = True


@dataclass
class ScenariosConfig:
    identification: IdentificationScenario = field(default_factory=IdentificationScenario)
    ivct_steps: IvctStepsScenario = field(default_factory=IvctStepsScenario)
    sensor_step: SensorStepScenario = field(default_factory=SensorStepScenario)
    speed_sweep: SpeedSweepScenario = field(default_factory=SpeedSweepScenario)
    speed_ramp: SpeedRampScenario = field(default_factory=SpeedRampScenario)
    drive_cycle: DriveCycleScenario = field(default_factory=DriveCycleScenario)
    operating_grid: OperatingGridScenario = field(default_factory=OperatingGridScenario)


@dataclass
class ReferenceEngineConfig:
    """The crank-angle reference engine (``plant=engine``), see docs/reference_engine.md.

    Angles are deg CA after the exhausting cylinder's exhaust BDC, at the junction.
    """

    #: crank-angle step of the simulation [deg CA]; must divide 720 / engine.n_cyl (180)
    crank_step_deg: float = _f(1.0, gt=0)
    #: residence time of the well-stirred junction volume [s] (outflow = contents / tau)
    #: at the reference flow (flow_reference_*); elsewhere volume / flow (flow_exponent)
    junction_time_constant_s: float = _f(0.023, gt=0)
    #: blowdown pulse: from exhaust-valve opening to its end [deg CA after BDC]
    blowdown_start_deg: float = -40.0
    blowdown_end_deg: float = 10.0
    #: displacement phase (piston pushing the rest out) [deg CA after BDC]
    displacement_start_deg: float = 0.0
    displacement_end_deg: float = 180.0
    #: fraction of each cycle's exhaust mass that leaves in the blowdown pulse
    blowdown_fraction: float = _f(0.8, ge=0, le=1)
    #: runner transport delay to the junction per cylinder (cylinder order) [deg CA];
    #: equal entries = symmetric manifold, unequal = asymmetric
    runner_delay_deg: list[float] = _f([30.0, 30.0, 30.0, 30.0], ge=0, le=180, length="engine.n_cyl")
    #: relative cycle-to-cycle scatter of the trapped air (standard deviation)
    charge_scatter_std: float = _f(0.005, ge=0, lt=0.2)
    #: sensor lag [s]; null: sensor.time_constant_s
    sensor_time_constant_s: Optional[float] = _f(None, gt=0, null=True)
    #: transport delay junction -> sensor at the reference flow [s]; elsewhere the pipe's
    #: volume / flow (plug flow, with flow_exponent); null: the sensor's (sensor.delay_s)
    sensor_delay_s: Optional[float] = _f(None, ge=0, null=True)
    #: the junction's residence time and the sensor delay scale as (Q_ref / Q)^flow_exponent
    #: with the exhaust volume flow Q (exhaust mass per cycle * cycles per second, constant
    #: density); 1 = volume / flow, 0 (default) = constant in seconds. With 1 the delay and
    #: taps follow the load within one log (+-17 % flow over 205-235 deg CA), which one
    #: parameter set cannot fit: the paper point's error rises from 0.7 % to 1.8 %
    flow_exponent: float = _f(0.0, ge=0, le=4)
    #: the reference flow: every cylinder at this speed and duration, fuel stoichiometric
    #: for the nominal air (the paper's point, where the defaults above were calibrated)
    flow_reference_speed_rpm: float = _f(PAPER_AIRFLOW_SPEED_RPM, gt=0)
    flow_reference_ivo_deg: float = 220.0
    #: constant offset of the reading [A/F]
    sensor_offset_afr: float = 0.0
    #: linear drift of the reading from the first sample [A/F per s]
    sensor_drift_afr_per_s: float = 0.0
    #: unlogged cycles on the first cycle's inputs before the log (periodic steady start)
    warmup_cycles: int = _f(10, ge=1)
    #: unrolling of the crank-angle step scan (speed only)
    unroll: int = _f(4, ge=1)


@dataclass
class ObserverConfig:
    """The Kalman observer (``afrjax estimate``). Variances are in (A/F)^2."""

    #: "auto" (default): "known-input" on a log of the EMVT air path with one reading per
    #: event, the full filter and the gate off (one point or a map), else "augmented"
    #: (afrjax.observer.estimate.observer_kind); "augmented" (sensor lag and delay in the model, the sensor
    #: alone finds the pattern), "paper" (eqs. 13-16, sensor ignored), "periodic" (one row
    #: of taps per exhausting cylinder, c_phase) or "known-input" (the identified model and
    #: air-flow cubic predict each charge from the logged inputs, the sensor corrects:
    #: afrjax.observer.known_input_log)
    model: str = _f("auto", choices=("auto", "augmented", "paper", "periodic", "known-input"))
    #: process-noise variance of each cylinder's A/F [(A/F)^2 per event]
    q: float = _f(1e-6, ge=0)
    #: extra variance of a cylinder's A/F at an event where its inputs (valve duration,
    #: fuel; not speed, which leaves the charge per cycle) differ from its previous
    #: cycle's [(A/F)^2]; 0 = off
    q_step: float = _f(1.0, ge=0)
    #: a step that moves every cylinder's inputs alike (a load change of the whole engine:
    #: a drive cycle's ramps and tips) is "common": one jump q_step of the common level,
    #: shared by all cylinders, the pattern between them kept; or "cylinders": each
    #: cylinder gets q_step as for its own step (an engine whose imbalance moves with load)
    common_steps: str = _f("common", choices=("common", "cylinders"))
    #: sensor-noise variance [(A/F)^2]; 4e-4 = (0.02 A/F)^2
    r: float = _f(4e-4, gt=0)
    #: process-noise variance of the sensor state [(A/F)^2 per event]
    q_sensor: float = _f(0.0, ge=0)
    #: initial variance of every state [(A/F)^2]
    p0: float = _f(1.0, gt=0)
    #: the initial cylinder A/F is the mean of this many first valid samples
    init_samples: int = _f(4, ge=1)
    #: chi-square (1 dof) innovation gate; 0 = off, 16 = reject beyond 4 sigma
    gate_chi2: float = _f(0.0, ge=0, note="0 = off")
    #: after this many rejections in one burst (ended by a cycle of accepted samples) the
    #: next failing sample counts as a real change: accepted, with an inflated covariance
    gate_reset_events: int = _f(4, ge=1)
    #: fixed steady-state gains (cheap, for long steady logs at one speed) instead of the
    #: full filter; ignores q_step and the gate's covariance inflation (estimate warns where
    #: they settle slower than the log's windows of constant inputs)
    steady_state: bool = False
    #: relative error under which an estimate counts as settled (scores only)
    settle_tol: float = _f(0.01, gt=0, lt=1)


@dataclass
class IdentifyConfig:
    """Parameter identification (paper section 3.2): DE through evosax, then a polish."""

    #: "auto" (sensor-step if the log's metadata says so, else model), "model" (K and c,
    #: with fit_sensor also the sensor) or "sensor-step" (the sensor's lag and delay)
    variant: str = _f("auto", choices=IDENTIFY_VARIANTS)
    #: also fit the sensor's time constant and delay (all 10 parameters jointly)
    fit_sensor: bool = False
    #: "auto" (steady if the log has sets and the sensor is known, else simulate),
    #: "steady" (closed-form periodic steady state of the settled sets) or "simulate" (the
    #: whole log through the event model)
    objective: str = _f("auto", choices=IDENTIFY_OBJECTIVES)
    #: fraction of each steady set skipped at its start while the sensor settles
    settle_fraction: float = _f(0.5, ge=0, lt=1)
    #: DE population size (at least 4)
    population_size: int = _f(64, ge=4, note="DE")
    #: DE generations
    generations: int = _f(300, ge=1)
    #: generations per compiled chunk (the progress bar moves, and the early stop checks,
    #: once per chunk)
    chunk_generations: int = _f(25, ge=1)
    #: "rand1" (DE/rand/1, the paper's eq. 18) or "best1" (DE/best/1)
    strategy: str = _f("rand1", choices=IDENTIFY_STRATEGIES)
    #: DE differential weight F
    differential_weight: float = _f(0.7, gt=0, le=2)
    #: DE crossover rate CR
    crossover_rate: float = _f(0.9, ge=0, le=1)
    #: "fast" (evosax's DE with an O(P) ask) or "evosax" (evosax's own ask, O(P^2))
    de_sampler: str = _f("fast", choices=IDENTIFY_SAMPLERS)
    #: independent DE runs (seeds); the spread across them is reported
    n_seeds: int = _f(4, ge=1)
    #: Levenberg-Marquardt polish from the DE best
    polish: bool = True
    polish_steps: int = _f(30, ge=0)
    #: DE stops at the end of a chunk once every data set's seeds, each polished from its
    #: best so far, reach one optimum: their fitness within this relative tolerance, their
    #: points within its square root of the search box (the independent runs agree: more
    #: generations would polish to the same optimum), or all polish to within it of what
    #: they polished check_generations before (each run stayed in its basin: a point with
    #: several optima); 0: every generation runs. Needs n_seeds >= 3 and the polish; at
    #: least 64 ulp of the search's dtype (7.6e-6 in float32, where polished seeds differ by
    #: about 1e-6)
    early_stop_rtol: float = _f(1e-9, ge=0, lt=1)
    #: the early stop checks after the first chunk, then after each chunk that reaches a
    #: multiple of this many generations; its second rule compares each seed's polish with
    #: the check at least this many generations before
    check_generations: int = _f(50, ge=1)
    #: search bounds
    K_bounds: list[float] = _list(-0.2, 0.2)
    time_constant_bounds_s: list[float] = _list(0.005, 0.3)
    #: the sensor delay's search bounds [s]; in events they follow the log's speed (clipped
    #: to sensor.max_delay_events)
    delay_bounds_s: list[float] = _list(0.0, 0.1)
    #: the same in events at the log's speed, instead of delay_bounds_s; null: from it
    delay_bounds_events: Optional[list[float]] = _f(None, null=True)
    #: per-phase RLS taps (c_phase) when the log has afr_cylinder
    rls: bool = True
    #: relative singular value below which a direction counts as not determined
    rank_rtol: float = _f(1e-7, gt=0, lt=1)
    #: condition number above which the problem counts as badly conditioned
    condition_warn: float = _f(1e6, gt=1)
    #: show a progress bar
    progress: bool = True
    #: a log over several operating points (a grid_point column) gives a map: "auto" (K
    #: "pooled" where one K fits every point within its standard errors, a chi-square test at
    #: 99 %, else "K"; afrjax.workflows.grid.one_K_fits), "K" (each point's charge deviations
    #: averaged with its grid neighbours', weighted by inverse variance: its standard error
    #: squared, theirs plus the point-to-point variation estimated from the map itself; a
    #: point whose sets say little about K moves to its neighbours, one with a small error
    #: keeps its own), "pooled" (K one value over the map: every point gets the
    #: precision-weighted mean of all points' K, a property of the cylinder;
    #: afrjax.workflows.grid.pool_grid), "neighbours" (the neighbour average for every
    #: parameter: taps, lag and delay too) or "none" (afrjax.workflows.grid.smooth_map_as)
    grid_smoothing: str = _f("auto", choices=("none", "auto", "K", "pooled", "neighbours"))
    #: the numbers of taps a map may have; several: the one with the lowest BIC over all
    #: points (afrjax.workflows.grid.choose_n_taps); null: 2 .. engine.n_cyl (steady sets
    #: cannot tell more: in a periodic steady state tap j + n_cyl acts as tap j)
    grid_n_taps: Optional[list[int]] = _f(None, ge=1, null=True)
    #: a map point whose largest tap is third or later gets its taps rotated and its delay
    #: moved by whole events (the same steady-state fit; afrjax.workflows.grid.rotate_taps)
    grid_rotate_taps: bool = True
    #: a map point whose taps are implausible (implausible_taps: a gap, or the peak third or
    #: later), have one on its bound (taps_on_bound: zero) or dip after their peak (taps_dip)
    #: is identified again with the median sensor of its other grid neighbours, and
    #: that fit is kept where it fits the point's own steady sets better (a sensor step can go
    #: wrong at one point; the steady sets decide; afrjax.workflows.grid.check_point_sensors)
    grid_neighbour_sensors: bool = True
    #: where the cylinders' fuel differs within the sets and the model mixes by mass (the
    #: charge air path), the steady sets see the fractional part of the sensor's delay (the
    #: fuel-weighted mixtures do not interpolate as their A/F does): true profiles each map
    #: point's delay over +-0.5 events around its step's in steps of 1/8 event (K and c
    #: polished at each) and keeps the best where it fits better by more than 10 noise
    #: variances (afrjax.workflows.grid.profile_point_delays). Off by default: exact on the
    #: event plant, but on the reference engine the event model's linear interpolation of a
    #: fractional delay damps the steady pattern most at half an event, so the profile partly
    #: follows that artefact (README, Operating-range maps: better on one grid seed of three,
    #: worse at one point of another)
    grid_delay_profile: bool = False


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
    injector_dead_time_ms: float = _f(0.0, ge=0)
    #: intake-valve open duration: one channel per cylinder (cylinder-number order) ...
    ivo_duration: list[str] = _list("ivo_duration_1", "ivo_duration_2", "ivo_duration_3", "ivo_duration_4")
    #: ... or one channel holding the current cylinder's value (used when set)
    ivo_duration_current: str = ""
    #: the ECU's air charge [mg per cylinder and cycle], common to all cylinders: the
    #: log's air_mg (the charge air path; the valve-duration channels are then not read) ...
    air_mg: str = ""
    #: ... or a mass air flow channel, converted to mg per cylinder and cycle at each
    #: event's speed (unit channels.maf_unit)
    maf: str = ""
    maf_unit: str = _f("kg/h", choices=("kg/h", "g/s"))
    #: optional true A/F per cylinder (simulations, per-runner sensors), cylinder order
    afr_cylinder: list[str] = _list()
    #: commanded inputs (fuel, valve duration) are read this far before the event [deg CA];
    #: 450 = the middle of the cylinder's intake stroke (intake TDC is 540 before exhaust BDC)
    input_lead_deg: float = _f(450.0, ge=0)
    #: a sensor sample farther than this from its neighbours is missing [s]; 0 = 3x the
    #: channel's median sample interval
    max_gap_s: float = _f(0.0, ge=0)
    #: read the sensor this far after each exhaust BDC [deg CA], within (-720/n_cyl,
    #: 720/n_cyl), e.g. where the cylinder pattern is best seen (see README, "Every
    #: speed"); the log's sample_phase_deg column says so
    sample_phase_deg: float = 0.0
    #: further readings of each event from the same trace, at these phases [deg CA]: the
    #: log's afr_sensor_2, sample_phase_deg_2, ... (the multi-rate observer uses them all)
    extra_sample_phases_deg: list[float] = _list()


@dataclass
class ExperimentConfig:
    """Settings of the experiment scripts (experiments/*.py) beyond the model's own."""

    #: every_speed: cycles after each valve step left out of the speed ramp's error
    ramp_skip_cycles: int = _f(4, ge=0)
    #: noise_sweep: sensor noise levels [A/F] and sensor time constants [s], crossed
    noise_stds: list[float] = _f([0.0, 0.01, 0.02, 0.05, 0.1], ge=0, nonempty=True)
    time_constants_s: list[float] = _f([0.01, 0.03, 0.05, 0.1, 0.2], gt=0, nonempty=True)
    #: fig4_airflow_fit: valve durations of the bench points [deg CA], cycles per point,
    #: relative noise of the bench's air-mass measurement (std)
    airflow_points_deg: list[float] = _f([120.0 + 10.0 * i for i in range(15)], nonempty=True)
    airflow_cycles: int = _f(40, ge=4)
    airflow_meter_noise: float = _f(0.01, ge=0)
    #: number of identification data sets / engines where an experiment repeats a run
    n_repeats: int = _f(4, ge=1)
    #: drive_cycle: the map's grid (speeds [rpm] x base valve durations [deg CA]), each point
    #: identified on its own; a map file to reuse instead (null: identify); the one point the
    #: single-point parameters come from; the ivct-steps points between the grid points
    map_speeds_rpm: list[float] = _f([1000.0, 1600.0, 2500.0, 4000.0], gt=0, nonempty=True)
    map_loads_deg: list[float] = _f([190.0, 215.0, 240.0], nonempty=True)
    params_map: Optional[str] = _f(None, null=True)
    one_point: list[float] = _f([1600.0, 215.0], length=2, note="[speed_rpm, ivo_base_deg]")
    between_points: list[list[float]] = _f([[2800.0, 230.0], [1300.0, 200.0], [2000.0, 225.0], [3300.0, 205.0]],
                                           nonempty=True, note="[speed_rpm, ivo_base_deg] each")


@dataclass
class DiagnosisConfig:
    """The cylinder-imbalance monitor study (``afrjax.control.diagnosis``)."""

    #: engines per group: healthy, and one group per fault size
    n_engines: int = _f(200, ge=2, note="training and held-back")
    #: healthy engines' spread: standard deviation of K_i and of the injector deviations
    k_spread: float = _f(0.02, ge=0, lt=0.15)
    injector_spread: float = _f(0.01, ge=0, lt=0.15)
    #: single-injector faults: relative fuel offset of one random cylinder, random sign
    fault_sizes: list[float] = _f([0.2, 0.3], gt=0, lt=0.45, nonempty=True)
    #: cycles per engine; the index averages the estimates of the last window_cycles
    n_cycles: int = _f(40, ge=2)
    window_cycles: int = _f(20, ge=1, le="control.diagnosis.n_cycles")
    #: share of each group's engines (by seed) that chooses the threshold; the rest is held back
    train_fraction: float = _f(0.5, gt=0, lt=1)
    #: fixed threshold on the engine index (fraction, e.g. 0.1 = 10 %); null: chosen on the
    #: training engines
    threshold: Optional[float] = _f(None, gt=0, lt=1, null=True)
    #: run the monitor with the balancing on (the index reads the base-command estimates)
    balancing: bool = False


@dataclass
class ControlConfig:
    """Closed-loop cylinder balancing (``afrjax balance``), see ``afrjax.control``."""

    #: "fuel" (per-cylinder fuel trims) or "valve" (intake-valve open durations)
    actuator: str = _f("fuel", choices=("fuel", "valve"))
    #: target A/F of every cylinder; null: engine.stoich_afr
    target_afr: Optional[float] = _f(None, gt=0, null=True)
    #: base intake-valve open durations, cylinder order [deg CA]; null: engine.ivo_base_deg
    #: for every cylinder
    ivo_duration_deg: Optional[list[float]] = _f(None, length="engine.n_cyl", null=True)
    #: base fuel per injection [mg]; null: the fuel that makes each base duration's nominal
    #: air (K = 0) the target A/F
    fuel_mg: Optional[float] = _f(None, gt=0, null=True)
    #: balancing integral gain [per cycle], proportional gain, global lambda loop gain
    ki: float = _f(0.3, ge=0)
    kp: float = _f(0.0, ge=0)
    k_lambda: float = _f(0.05, ge=0)
    #: bound of each cylinder's correction (relative air or fuel) and of the global one
    limit: float = _f(0.25, gt=0, lt=1)
    lambda_limit: float = _f(0.25, gt=0, lt=1)
    #: the valve controller keeps every duration this far from the air-flow peak [deg CA]
    peak_margin_deg: float = _f(5.0, gt=0)
    #: Newton steps of the valve's inversion of the air-flow cubic
    newton_steps: int = _f(4, ge=1)
    n_cycles: int = _f(150, ge=1)
    #: the first cycle whose readings update the controller (the observer converges first)
    start_cycle: int = _f(6, ge=0, lt="control.n_cycles")
    #: relative deviation from the target under which a cylinder counts as settled
    settle_tol: float = _f(0.005, gt=0, lt=1)
    #: the known-input observer: process noise of each cylinder's base A/F and of the
    #: sensor state [(A/F)^2 per event] (r and p0 from observer.*)
    observer_q: float = _f(1e-8, ge=0)
    observer_q_sensor: float = _f(1e-4, ge=0)
    #: reference engine without PARAMS.json: effective taps from this many cycles
    tap_cycles: int = _f(150, ge=20)
    #: gradient tuning of the gains (optax Adam on their logarithms)
    tune_steps: int = _f(20, ge=0)
    tune_learning_rate: float = _f(0.1, gt=0)
    tune_cycles: int = _f(60, ge=1)
    tune_engines: int = _f(4, ge=1)
    #: experiments/balancing.py: seeds of the settling-time statistics
    n_seeds: int = _f(32, ge=1)
    diagnosis: DiagnosisConfig = field(default_factory=DiagnosisConfig)


@dataclass
class Config:
    #: "event" (the event model) or "engine" (the crank-angle reference engine)
    plant: str = _f("event", choices=PLANTS)
    #: "identification", "ivct-steps", "sensor-step", "speed-sweep", "speed-ramp", "drive-cycle" or
    #: "operating-grid"
    scenario: str = _f("identification", choices=SCENARIOS)
    seed: int = 0
    #: "float64" or "float32"
    precision: str = _f("float64", choices=PRECISIONS)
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


def defaults(section: type) -> dict[str, Any]:
    """A schema section's defaults, by field name (e.g. ``defaults(IdentifyConfig)``)."""
    out = {}
    for f in fields(section):
        out[f.name] = f.default if f.default is not MISSING else f.default_factory()
    return out

