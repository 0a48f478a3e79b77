"""``afrjax identify`` as a flow: the config's identification settings, and one log to
PARAMS.json content.

One log's path: :func:`identify_log` picks the variant, then

- ``model``: :func:`settings_from_config` and :func:`space_from_config` give the typed
  settings and the search box; :func:`afrjax.identify.pipeline.identify` runs the search
  (:mod:`afrjax.identify.search`); with ``identify.rls`` and known cylinder A/F the RLS taps
  (:mod:`afrjax.identify.rls`) come too;
- ``sensor-step``: :func:`afrjax.identify.sensor_step.identify_sensor_step` through the same
  search;

and :mod:`afrjax.identify.results` turns the result into
:class:`~afrjax.paramsfile.IdentifiedParams`, which the CLI writes.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .._export import seed_key
from ..data.eventlog import EventLog, check_cylinders
from ..errors import AfrjaxError
from ..fit_check import pattern_fit_warning
from ..identify.evolution import DESettings
from ..identify.identifiability import bound_warnings, taps_warning
from ..identify.objective import ObjectiveSpec, get_objective
from ..identify.pipeline import IdentifyResult, IdentifySettings, identify_many, prepare_many
from ..identify.results import model_params, sensor_step_params
from ..identify.rls import identify_c_phase
from ..identify.sensor_step import SensorStepResult, identify_sensor_step
from ..identify.space import Space, SpaceLayout, make_space
from ..config import config_view, sensor_delay_s
from ..paramsfile import IdentifiedParams
from ..plant.airflow import event_period_s
from ..plant.sensor import event_delay


def choose_objective(cfg, log: EventLog) -> str:
    """``identify.objective``, with ``auto`` resolved: steady sets with a known sensor ->
    ``steady``; a log without sets, or ``fit_sensor`` -> ``simulate``."""
    obj = cfg.identify.objective
    if obj != "auto":
        return obj
    if log.set is not None and not cfg.identify.fit_sensor:
        return "steady"
    return "simulate"


def de_settings_from_config(idc) -> DESettings:
    """:class:`~afrjax.identify.evolution.DESettings` of the ``identify`` section, checked."""
    return DESettings(int(idc.population_size), int(idc.generations), int(idc.chunk_generations),
                      str(idc.strategy), float(idc.differential_weight), float(idc.crossover_rate),
                      str(idc.de_sampler), float(idc.early_stop_rtol), int(idc.check_generations)).check()


def settings_from_config(cfg, log: EventLog, n_taps: int | None = None) -> IdentifySettings:
    """:class:`IdentifySettings` from ``cfg.identify`` for ``log``."""
    cfg = config_view(cfg)
    idc = cfg.identify
    layout = SpaceLayout(cfg.engine.n_cyl, n_taps or len(cfg.mixing.c), bool(idc.fit_sensor))
    kind = choose_objective(cfg, log)
    deviation = str(cfg.mixing.deviation)
    spec = ObjectiveSpec(kind, str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events),
                         str(cfg.mixing.by), "air" if deviation == "auto" else deviation)
    get_objective(spec.kind)  # fail early if not available
    return IdentifySettings(layout, spec, de_settings_from_config(idc), int(idc.n_seeds),
                            bool(idc.polish), int(idc.polish_steps), float(idc.settle_fraction),
                            float(idc.rank_rtol), float(idc.condition_warn))


def log_sampling(log: EventLog) -> tuple[float, float]:
    """``(period_s, sample_phase_deg)``: the event period of the log's mean speed and its
    mean sampling phase, at which an identification sees the sensor's delay in events."""
    return float(event_period_s(np.mean(log.speed_rpm), log.n_cyl)), float(np.mean(log.phase_deg()))


def seen_delay_events(delay_s: float, log: EventLog) -> float:
    """The delay ``delay_s`` [s] in events as the samples of ``log`` see it (:func:`log_sampling`)."""
    period_s, phase = log_sampling(log)
    return float(event_delay(delay_s, period_s, phase, n_cyl=log.n_cyl))


def delay_bounds_from_config(cfg, log: EventLog) -> list[float]:
    """The delay's search bounds in events for ``log``: ``identify.delay_bounds_events``, or
    ``identify.delay_bounds_s`` as the log's samples see them (so they widen with speed),
    within ``[0, sensor.max_delay_events]``."""
    idc = cfg.identify
    if idc.delay_bounds_events is not None:
        return [float(v) for v in idc.delay_bounds_events]
    top = float(cfg.sensor.max_delay_events)
    lo, hi = (min(max(seen_delay_events(float(v), log), 0.0), top) for v in idc.delay_bounds_s)
    return [lo, max(hi, lo)]


def known_sensor(cfg, log: EventLog, sensor=None) -> tuple[float, float]:
    """``(time_constant_s, delay_events)`` of the known sensor as ``log``'s samples see it:
    from ``sensor`` (:class:`~afrjax.paramsfile.IdentifiedParams`, e.g. a sensor-step file)
    or the config's ``sensor.*``."""
    if sensor is None:
        return float(cfg.sensor.time_constant_s), seen_delay_events(sensor_delay_s(cfg), log)
    period_s, phase = log_sampling(log)
    return float(sensor.time_constant_s), float(sensor.delay_events_at(period_s, phase))


def space_from_config(cfg, layout: SpaceLayout, log: EventLog, *, sensor=None, dtype=None) -> Space:
    """:func:`~afrjax.identify.space.make_space` from ``cfg.identify`` bounds and the known
    sensor (:func:`known_sensor`), for ``log``."""
    cfg = config_view(cfg)
    idc = cfg.identify
    T, d = known_sensor(cfg, log, sensor)
    return make_space(
        layout, K_bounds=list(idc.K_bounds), time_constant_bounds_s=list(idc.time_constant_bounds_s),
        delay_bounds_events=delay_bounds_from_config(cfg, log), time_constant_s=T, delay_events=d,
        airflow_coeffs=list(cfg.engine.airflow_coeffs), airflow_speed_rpm=cfg.engine.airflow_speed_rpm,
        dtype=dtype)


def _key(cfg, key):
    return seed_key(cfg.seed) if key is None else key


def _progress(cfg, progress):
    return bool(cfg.identify.progress) if progress is None else bool(progress)


def identify_many_from_config(logs: list[EventLog], cfg, *, key=None, progress: bool | None = None,
                              sensor=None, dtype=None) -> list[IdentifyResult]:
    """:func:`~afrjax.identify.pipeline.identify_many` with the config's settings.

    ``cfg``: the ``identify``, ``sensor``, ``engine`` and ``mixing`` sections; ``key``:
    default from ``cfg.seed``; ``progress``: default ``cfg.identify.progress``; ``sensor``:
    the known sensor (:func:`known_sensor`). The search box and the known sensor's delay in
    events are those of the first log (the logs of one call share their sampling).
    """
    cfg = config_view(cfg)  # read once per config object (one log after another)
    if not logs:
        raise AfrjaxError("no logs to identify")
    for log in logs:
        check_cylinders(log, cfg.engine.n_cyl)
    settings = settings_from_config(cfg, logs[0])
    space = space_from_config(cfg, settings.layout, logs[0], sensor=sensor, dtype=dtype)
    return identify_deviation_sides(logs, settings, space, _key(cfg, key), str(cfg.mixing.deviation),
                                    speed_rpm=float(cfg.engine.speed_rpm), progress=_progress(cfg, progress),
                                    dtype=dtype)


#: ``mixing.deviation=auto`` identifies K on both sides; the fuel side is kept where it fits
#: better by more than this many (A/F)^2 noise variances (the fit's own): a likelihood-ratio
#: threshold for models of the same size (10: about 0.2 % by chance, one degree of freedom).
#: Below it the air side (the paper's K) stays: on data with hardly any deviation the two fit
#: alike, and the choice would be noise
DEVIATION_SIDES = ("air", "fuel")
DEVIATION_CHI2 = 10.0
#: Levenberg-Marquardt steps of the fuel side from the air side's optimum (at least)
DEVIATION_POLISH_STEPS = 60


def fit_evidence(n_samples: float, f_a: float, f_b: float) -> float:
    """How much better fit ``b`` is than fit ``a`` of the same data, in noise variances:
    ``n (f_a^2 - f_b^2) / min(f)^2`` (``f``: eq. 17's fitness, ``n``: the samples fitted;
    twice the log-likelihood ratio of two Gaussian fits of the same size)."""
    f_a, f_b = float(f_a), float(f_b)
    if not np.isfinite(f_b):
        return -math.inf
    if not np.isfinite(f_a):
        return math.inf
    floor = min(f_a, f_b)
    return float(n_samples) * (f_a ** 2 - f_b ** 2) / floor ** 2 if floor > 0 else 0.0


def deviation_evidence(air: IdentifyResult, fuel: IdentifyResult) -> float:
    """How much better the fuel side fits than the air side (:func:`fit_evidence`)."""
    return fit_evidence(float(air.info.n_samples) if air.info is not None else 0.0, air.fitness, fuel.fitness)


def identify_deviation_sides(logs: list[EventLog], settings: IdentifySettings, space, key, deviation: str, *,
                             joint: bool = False, **kw) -> list[IdentifyResult]:
    """:func:`~afrjax.identify.pipeline.identify_many`, with ``deviation`` (``mixing.deviation``)
    the side K is on when mixing by mass: ``"air"`` or ``"fuel"`` as told, or ``"auto"``: both
    identified (the same number of parameters, the same data; the air side by DE and polish,
    the fuel side polished from the air side's optima, each seed from its own), and per log
    the fuel side kept where its evidence (:func:`deviation_evidence`) passes
    :data:`DEVIATION_CHI2`, else the air side (``joint``: one side for all the logs, by their
    summed evidence -- the points of one engine's map). The result says which side, with
    both fitnesses and the evidence
    (:attr:`~afrjax.identify.pipeline.IdentifyResult.deviation_fitness`). Mixing by A/F has
    no sides (``"air"``)."""
    def run(side, **more):
        return identify_many(logs, replace(settings, spec=replace(settings.spec, deviation=side)), space, key,
                             **kw, **more)

    if settings.spec.mixing != "mass" or settings.spec.kind not in ("steady", "simulate"):
        return run("air")
    if deviation != "auto":
        return run(deviation)
    # the sides share the data (the objective's kind decides it, not the side)
    prepared = prepare_many(logs, settings, space, speed_rpm=kw["speed_rpm"], dtype=kw.get("dtype"))
    # both sides' polishes are one compiled program: the side a number in the space, the
    # same seeds, each side its own number of steps in the program of the larger
    steps = max(settings.polish_steps, DEVIATION_POLISH_STEPS)
    settings = replace(settings, either_side_steps=steps if settings.polish else 0)
    air = run("air", prepared=prepared)
    # the two sides agree to first order (the same A/F of every cylinder): the fuel side is
    # polished from the air side's optima (no second DE; each seed from the air side's same
    # seed, so that its seeds' spread and agreement mean what they do on the air side) --
    # DEVIATION_POLISH_STEPS LM steps its fit first, without the Fisher analysis; that follows
    # only where the fuel side is kept
    fuel_settings = replace(settings, spec=replace(settings.spec, deviation="fuel"), polish=True,
                            polish_steps=steps, either_side_steps=steps)
    fuel_kw = dict(start_u=np.stack([r.seed_u for r in air]), prepared=prepared, **kw)
    fuel = identify_many(logs, fuel_settings, space, key, analysis=False, **fuel_kw)
    evidence = [deviation_evidence(a, f) for a, f in zip(air, fuel)]
    if joint:
        pick = ["fuel" if sum(evidence) > DEVIATION_CHI2 else "air"] * len(logs)
    else:
        pick = ["fuel" if e > DEVIATION_CHI2 else "air" for e in evidence]
    if "fuel" in pick:  # the same polish from the same points, now with its analysis
        fuel = identify_many(logs, fuel_settings, space, key, **fuel_kw)
    runs = {"air": air, "fuel": fuel}
    out = []
    for i, side in enumerate(pick):
        res = runs[side][i]
        res.deviation_fitness = {**{s: float(runs[s][i].fitness) for s in DEVIATION_SIDES},
                                 "evidence": float(evidence[i])}
        out.append(res)
    return out


def identify_from_config(log: EventLog, cfg, **kw) -> IdentifyResult:
    """One log; see :func:`identify_many_from_config`."""
    return identify_many_from_config([log], cfg, **kw)[0]


def sensor_step_from_config(log: EventLog, cfg, *, c_assumed=None, key=None,
                            progress: bool | None = None, dtype=None) -> SensorStepResult:
    """:func:`~afrjax.identify.sensor_step.identify_sensor_step` with the config's settings:
    DE, seeds and polish from ``identify``, the search box ``identify.time_constant_bounds_s``
    and the delay's (:func:`delay_bounds_from_config`), ``sensor.discretisation``, the engine's air-flow
    cubic; ``c_assumed``: default ``mixing.c``; ``key``: default from ``cfg.seed``."""
    cfg = config_view(cfg)  # read once per config object (one log after another)
    check_cylinders(log, cfg.engine.n_cyl)
    idc = cfg.identify
    settings = IdentifySettings(
        spec=ObjectiveSpec("sensor-step", str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events),
                           str(cfg.mixing.by)),
        de=de_settings_from_config(idc), n_seeds=int(idc.n_seeds), polish=bool(idc.polish),
        polish_steps=int(idc.polish_steps), rank_rtol=float(idc.rank_rtol),
        condition_warn=float(idc.condition_warn))
    c = np.asarray(cfg.mixing.c if c_assumed is None else c_assumed, dtype=float)
    return identify_sensor_step(
        log, c, settings, _key(cfg, key), time_constant_bounds_s=list(idc.time_constant_bounds_s),
        delay_bounds_events=delay_bounds_from_config(cfg, log), airflow_coeffs=list(cfg.engine.airflow_coeffs),
        airflow_speed_rpm=cfg.engine.airflow_speed_rpm, progress=_progress(cfg, progress), dtype=dtype)


def _variant(log: EventLog, cfg, variant: str | None) -> str:
    variant = variant or cfg.identify.variant
    if variant == "auto":
        variant = "sensor-step" if log.meta.get("scenario") == "sensor-step" else "model"
    return variant


def _with_config(cfg, extra: dict | None) -> dict:
    extra = dict(extra or {})
    extra.setdefault("config", {k: (list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v)
                                for k, v in cfg.identify.items()})
    return extra


def _sensor_bounds(cfg, log: EventLog) -> dict:
    """The sensor's search bounds for ``log`` by parameter name (for :func:`bound_warnings`)."""
    return {"time_constant_s": tuple(cfg.identify.time_constant_bounds_s),
            "delay_events": tuple(delay_bounds_from_config(cfg, log))}


def _model_params(res: IdentifyResult, log: EventLog, cfg, source: str, extra: dict) -> IdentifiedParams:
    """PARAMS.json content of a model identification, with the RLS taps where asked for, the
    log's operating point, the delay in seconds and the plausibility warnings."""
    p = res.params
    rls = None
    if cfg.identify.rls and log.afr_cylinder is not None:
        rls = identify_c_phase(log, float(p.time_constant_s), float(p.delay_events),
                               discretisation=cfg.sensor.discretisation, n_taps=len(p.c),
                               max_delay_events=cfg.sensor.max_delay_events,
                               condition_warn=cfg.identify.condition_warn)
    extra = {**extra, "operating_point": log.operating_point(), "air_path": log.air_path,
             "mixing": str(cfg.mixing.by), "deviation": res.deviation,
             **({"deviation_fitness": res.deviation_fitness} if res.deviation_fitness else {})}
    out = model_params(res, rls=rls, source=source, extra=extra, seen_at=log_sampling(log))
    values = {"K": np.asarray(p.K)}
    if res.fit_sensor:
        values.update(time_constant_s=float(p.time_constant_s), delay_events=float(p.delay_events))
    out.extra["warnings"] += bound_warnings(values, {"K": tuple(cfg.identify.K_bounds), **_sensor_bounds(cfg, log)})
    w = taps_warning(out.c, out.delay_s, log.n_cyl)
    if w:
        out.extra["warnings"].append(w)
    if res.objective == "steady" and res.info is not None:
        w = pattern_fit_warning(res.fitness, res.info.fitness_no_pattern, float(np.nanmean(log.afr_sensor)),
                                _fit_check(cfg, log))
        if w:
            out.extra["warnings"].append(w)
            out.extra["fit_check"] = w  # (a map says it once for all its points: map_warnings)
    return out


def _fit_check(cfg, log: EventLog) -> str:
    """What to check where the model does not fit (:func:`pattern_fit_warning`): the log's
    air path first (the valve-duration cubic, and whether it is the paper's engine's)."""
    from ..paper import PAPER_AIRFLOW_COEFFS

    if log.air_path == "emvt":
        paper = np.allclose(np.asarray(cfg.engine.airflow_coeffs, float), PAPER_AIRFLOW_COEFFS)
        air = ("the air path: the valve-duration cubic is the paper's engine's (engine.airflow_coeffs); fit this "
               "engine's air-flow bench with afrjax fit-airflow and give it with --airflow" if paper else
               "the air path (the valve-duration cubic engine.airflow_coeffs: this engine's?)")
    else:
        air = "the air path (the air_mg column: the ECU's charge estimate)"
    return f"{air}, the fuel column, and the sensor (an offset, its lag and delay)"


def identify_log(log, cfg, *, sensor=None, variant: str | None = None, source: str = "",
                 extra: dict | None = None, c_assumed=None) -> IdentifiedParams:
    """Identify from one log as ``afrjax identify`` does; **returns** PARAMS.json content.

    ``variant``: ``"model"`` (K and c, all ten with ``identify.fit_sensor``) or
    ``"sensor-step"``; default ``identify.variant`` (``auto``: sensor-step if the log's
    metadata says so). ``sensor``: a known sensor's
    :class:`~afrjax.paramsfile.IdentifiedParams` (default ``cfg.sensor``). The file holds
    the physical delay ``delay_s``, from the delay in events the log's samples saw
    (:func:`log_sampling`), and the log's ``operating_point``. ``c_assumed``: the taps a sensor-step fit assumes (default
    ``mixing.c``). With ``identify.rls`` and a log with ``afr_cylinder``, the per-phase RLS
    taps come as ``c_phase``.
    """
    cfg = config_view(cfg)  # read once per config object (one log after another)
    variant = _variant(log, cfg, variant)
    extra = _with_config(cfg, extra)
    bounds = _sensor_bounds(cfg, log)
    if variant == "sensor-step":
        step = sensor_step_from_config(log, cfg, c_assumed=c_assumed)
        out = sensor_step_params(step, source=source, extra={**extra, "operating_point": log.operating_point(),
                                                                    "air_path": log.air_path},
                                 seen_at=log_sampling(log))
        out.extra["warnings"] += bound_warnings(
            {"time_constant_s": step.time_constant_s, "delay_events": step.delay_events}, bounds)
        return out
    res = identify_from_config(log, cfg, sensor=sensor)
    return _model_params(res, log, cfg, source, extra)


def identify_logs(logs: list[EventLog], cfg, *, sensor=None, sources: list[str] | None = None,
                  extra: dict | None = None) -> list[IdentifiedParams | AfrjaxError]:
    """:func:`identify_log` for several logs in one process: the model identifications of
    one objective and one sampling (mean speed and phase, :func:`log_sampling`: the search
    box and the known sensor's delay in events are the same for them) go through
    :func:`identify_many_from_config`, one compiled (vmapped) call for all of them (padded
    to the longest); sensor-step logs one by one.

    A log whose data cannot be identified (wrong cylinders, no settled steady set, ...)
    gets its :class:`~afrjax.errors.AfrjaxError` in its place; the others are still
    identified. Every data set draws the same random numbers as it would alone, so each
    result equals :func:`identify_log`'s on that log up to rounding (a different batch
    shape compiles to a different program).

    **Returns:** per log, its PARAMS.json content or the error.
    """
    cfg = config_view(cfg)  # read once per config object (one log after another)
    from ..identify.pipeline import prepare

    sources = [log.source for log in logs] if sources is None else list(sources)
    extra = _with_config(cfg, extra)
    out: list = [None] * len(logs)
    groups: dict[tuple, list[int]] = {}
    for i, log in enumerate(logs):
        if _variant(log, cfg, None) == "sensor-step":
            try:
                out[i] = identify_log(log, cfg, variant="sensor-step", source=sources[i], extra=extra)
            except AfrjaxError as exc:
                out[i] = exc
            continue
        try:  # the checks identify_many makes, per log, so that one bad log fails alone
            check_cylinders(log, cfg.engine.n_cyl)
            prepare(log, settings_from_config(cfg, log))
        except AfrjaxError as exc:
            out[i] = exc
            continue
        groups.setdefault((choose_objective(cfg, log), log_sampling(log)), []).append(i)
    for idx in groups.values():
        results = identify_many_from_config([logs[i] for i in idx], cfg, sensor=sensor)
        for i, res in zip(idx, results):
            try:
                out[i] = _model_params(res, logs[i], cfg, sources[i], dict(extra))
            except AfrjaxError as exc:
                out[i] = exc
    return out
