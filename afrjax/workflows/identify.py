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

import jax
import numpy as np

from ..data.eventlog import EventLog, check_cylinders
from ..errors import AfrjaxError
from ..identify.evolution import DESettings
from ..identify.objective import ObjectiveSpec, get_objective
from ..identify.pipeline import IdentifyResult, IdentifySettings, identify_many
from ..identify.results import model_params, sensor_step_params
from ..identify.rls import identify_c_phase
from ..identify.sensor_step import SensorStepResult, identify_sensor_step
from ..identify.space import Space, SpaceLayout, make_space
from ..paramsfile import IdentifiedParams


def choose_objective(cfg, log: EventLog) -> str:
    """``identify.objective``, with ``auto`` resolved: steady sets with a known sensor ->
    ``steady``; a log without sets, or ``fit_sensor`` -> ``simulate``."""
    obj = cfg.identify.objective
    if obj != "auto":
        return obj
    if log.set is not None and not cfg.identify.fit_sensor:
        return "steady"
    return "simulate"


def settings_from_config(cfg, log: EventLog, n_taps: int | None = None) -> IdentifySettings:
    """:class:`IdentifySettings` from ``cfg.identify`` for ``log``."""
    idc = cfg.identify
    layout = SpaceLayout(cfg.engine.n_cyl, n_taps or len(cfg.mixing.c), bool(idc.fit_sensor))
    spec = ObjectiveSpec(choose_objective(cfg, log), str(cfg.sensor.discretisation),
                         int(cfg.sensor.max_delay_events))
    get_objective(spec.kind)  # fail early if not available
    return IdentifySettings(layout, spec, DESettings.from_config(idc), int(idc.n_seeds),
                            bool(idc.polish), int(idc.polish_steps), float(idc.settle_fraction),
                            float(idc.rank_rtol), float(idc.condition_warn))


def space_from_config(cfg, layout: SpaceLayout, *, time_constant_s=None, delay_events=None,
                      dtype=None) -> Space:
    """:func:`~afrjax.identify.space.make_space` from ``cfg.identify`` bounds and the known
    sensor ``cfg.sensor``."""
    idc = cfg.identify
    return make_space(
        layout, K_bounds=list(idc.K_bounds), time_constant_bounds_s=list(idc.time_constant_bounds_s),
        delay_bounds_events=list(idc.delay_bounds_events),
        time_constant_s=cfg.sensor.time_constant_s if time_constant_s is None else time_constant_s,
        delay_events=cfg.sensor.delay_events if delay_events is None else delay_events,
        airflow_coeffs=list(cfg.engine.airflow_coeffs), airflow_speed_rpm=cfg.engine.airflow_speed_rpm,
        dtype=dtype)


def _key(cfg, key):
    return jax.random.PRNGKey(cfg.seed) if key is None else key


def _progress(cfg, progress):
    return bool(cfg.identify.progress) if progress is None else bool(progress)


def identify_many_from_config(logs: list[EventLog], cfg, *, key=None, progress: bool | None = None,
                              sensor=None, dtype=None) -> list[IdentifyResult]:
    """:func:`~afrjax.identify.pipeline.identify_many` with the config's settings.

    ``cfg``: the ``identify``, ``sensor``, ``engine`` and ``mixing`` sections; ``key``:
    default from ``cfg.seed``; ``progress``: default ``cfg.identify.progress``; ``sensor``:
    ``(time_constant_s, delay_events)`` of the known sensor (default ``cfg.sensor``).
    """
    if not logs:
        raise AfrjaxError("no logs to identify")
    for log in logs:
        check_cylinders(log, cfg.engine.n_cyl)
    settings = settings_from_config(cfg, logs[0])
    T, d = (cfg.sensor.time_constant_s, cfg.sensor.delay_events) if sensor is None else sensor
    space = space_from_config(cfg, settings.layout, time_constant_s=float(T), delay_events=float(d),
                              dtype=dtype)
    return identify_many(logs, settings, space, _key(cfg, key), speed_rpm=float(cfg.engine.speed_rpm),
                         progress=_progress(cfg, progress), dtype=dtype)


def identify_from_config(log: EventLog, cfg, **kw) -> IdentifyResult:
    """One log; see :func:`identify_many_from_config`."""
    return identify_many_from_config([log], cfg, **kw)[0]


def sensor_step_from_config(log: EventLog, cfg, *, c_assumed=None, key=None,
                            progress: bool | None = None, dtype=None) -> SensorStepResult:
    """:func:`~afrjax.identify.sensor_step.identify_sensor_step` with the config's settings:
    DE, seeds and polish from ``identify``, the search box ``identify.time_constant_bounds_s``
    and ``identify.delay_bounds_events``, ``sensor.discretisation``, the engine's air-flow
    cubic; ``c_assumed``: default ``mixing.c``; ``key``: default from ``cfg.seed``."""
    check_cylinders(log, cfg.engine.n_cyl)
    idc = cfg.identify
    settings = IdentifySettings(
        spec=ObjectiveSpec("sensor-step", str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events)),
        de=DESettings.from_config(idc), n_seeds=int(idc.n_seeds), polish=bool(idc.polish),
        polish_steps=int(idc.polish_steps), rank_rtol=float(idc.rank_rtol),
        condition_warn=float(idc.condition_warn))
    c = np.asarray(cfg.mixing.c if c_assumed is None else c_assumed, dtype=float)
    return identify_sensor_step(
        log, c, settings, _key(cfg, key), time_constant_bounds_s=list(idc.time_constant_bounds_s),
        delay_bounds_events=list(idc.delay_bounds_events), airflow_coeffs=list(cfg.engine.airflow_coeffs),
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


def _model_params(res: IdentifyResult, log: EventLog, cfg, source: str, extra: dict) -> IdentifiedParams:
    """PARAMS.json content of a model identification, with the RLS taps where asked for."""
    rls = None
    if cfg.identify.rls and log.afr_cylinder is not None:
        p = res.params
        rls = identify_c_phase(log, float(p.time_constant_s), float(p.delay_events),
                               discretisation=cfg.sensor.discretisation, n_taps=len(p.c),
                               max_delay_events=cfg.sensor.max_delay_events,
                               condition_warn=cfg.identify.condition_warn)
    return model_params(res, rls=rls, source=source, extra=extra)


def identify_log(log, cfg, *, sensor=None, variant: str | None = None, source: str = "",
                 extra: dict | None = None, c_assumed=None) -> IdentifiedParams:
    """Identify from one log as ``afrjax identify`` does; **returns** PARAMS.json content.

    ``variant``: ``"model"`` (K and c, all ten with ``identify.fit_sensor``) or
    ``"sensor-step"``; default ``identify.variant`` (``auto``: sensor-step if the log's
    metadata says so). ``sensor``: ``(time_constant_s, delay_events)`` of a known sensor
    (default ``cfg.sensor``). ``c_assumed``: the taps a sensor-step fit assumes (default
    ``mixing.c``). With ``identify.rls`` and a log with ``afr_cylinder``, the per-phase RLS
    taps come as ``c_phase``.
    """
    variant = _variant(log, cfg, variant)
    extra = _with_config(cfg, extra)
    if variant == "sensor-step":
        return sensor_step_params(sensor_step_from_config(log, cfg, c_assumed=c_assumed), source=source,
                                  extra=extra)
    res = identify_from_config(log, cfg, sensor=sensor)
    return _model_params(res, log, cfg, source, extra)


def identify_logs(logs: list[EventLog], cfg, *, sensor=None, sources: list[str] | None = None,
                  extra: dict | None = None) -> list[IdentifiedParams | AfrjaxError]:
    """:func:`identify_log` for several logs in one process: the model identifications of
    one objective go through :func:`identify_many_from_config`, one compiled (vmapped) call
    for all of them (padded to the longest); sensor-step logs one by one.

    A log whose data cannot be identified (wrong cylinders, no settled steady set, ...)
    gets its :class:`~afrjax.errors.AfrjaxError` in its place; the others are still
    identified. Every data set draws the same random numbers as it would alone, so each
    result equals :func:`identify_log`'s on that log up to rounding (a different batch
    shape compiles to a different program).

    **Returns:** per log, its PARAMS.json content or the error.
    """
    from ..identify.pipeline import prepare

    sources = [log.source for log in logs] if sources is None else list(sources)
    extra = _with_config(cfg, extra)
    out: list = [None] * len(logs)
    groups: dict[str, list[int]] = {}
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
        groups.setdefault(choose_objective(cfg, log), []).append(i)
    for idx in groups.values():
        results = identify_many_from_config([logs[i] for i in idx], cfg, sensor=sensor)
        for i, res in zip(idx, results):
            try:
                out[i] = _model_params(res, logs[i], cfg, sources[i], dict(extra))
            except AfrjaxError as exc:
                out[i] = exc
    return out
