"""Identification of the event model from logs: DE, polish, identifiability, per data set.

:func:`identify` fits one log; :func:`identify_many` fits many logs in one compiled call
(data sets x seeds as one batch axis, vmapped and sharded over all devices). The steps:

1. data: the settled steady sets (objective ``steady``) or the whole log (``simulate``);
2. DE (evosax) from ``n_seeds`` seeds per data set;
3. Levenberg-Marquardt polish of every seed's best (fitness before and after reported);
4. the best seed per data set; the spread over seeds;
5. identifiability at the optimum (rank, condition number, standard errors, warnings).

The paper's variants: K and c with the sensor known (``fit_sensor=False``, the default),
all ten jointly (``fit_sensor=True``, which needs transient information: the objective
``simulate``), and the sensor alone from a step test (:mod:`afrjax.identify.sensor_step`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from ..data.eventlog import EventLog, check_cylinders
from ..errors import AfrjaxError
from ..plant.airflow import event_period_s
from .datasets import DataInfo, stack_data, steady_data, transient_data
from .evolution import DESettings, batch_keys, repeat_data, run_de
from .identifiability import (Identifiability, ambiguity_warning, analyse, jacobian_batch,
                              seed_disagreement)
from .objective import (ObjectiveSpec, get_objective, steady_fitness_normal_form, steady_normal_form,
                        unit_fitness, unit_residuals)
from .polish import polish_batch
from .sharding import batch_mesh, sharded_call
from .space import Space, SpaceLayout, natural_vector, space_from_config, to_params


@dataclass(frozen=True)
class IdentifySettings:
    """Everything static about an identification run (hashable)."""

    layout: SpaceLayout = SpaceLayout()
    spec: ObjectiveSpec = ObjectiveSpec()
    de: DESettings = DESettings()
    n_seeds: int = 4
    polish: bool = True
    polish_steps: int = 30
    settle_fraction: float = 0.5
    rank_rtol: float = 1e-7
    condition_warn: float = 1e6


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
    n_cyl = cfg.engine.n_cyl
    layout = SpaceLayout(n_cyl, n_taps or len(cfg.mixing.c), bool(idc.fit_sensor))
    spec = ObjectiveSpec(choose_objective(cfg, log), str(cfg.sensor.discretisation),
                         int(cfg.sensor.max_delay_events))
    get_objective(spec.kind)  # fail early if not available
    return IdentifySettings(layout, spec, DESettings.from_config(idc), int(idc.n_seeds),
                            bool(idc.polish), int(idc.polish_steps), float(idc.settle_fraction),
                            float(idc.rank_rtol), float(idc.condition_warn))


def prepare(log: EventLog, settings: IdentifySettings, *, dtype=None):
    """The objective's data for ``log``. **Returns:** ``(data, DataInfo)``."""
    if settings.spec.kind == "steady":
        return steady_data(log, settle_fraction=settings.settle_fraction, dtype=dtype)
    if settings.spec.kind == "simulate":
        return transient_data(log, dtype=dtype)
    obj = get_objective(settings.spec.kind)
    prep = obj.prepare
    if prep is None:
        raise AfrjaxError(f"objective {settings.spec.kind!r} has no data preparation")
    return prep(log, settings, dtype=dtype)


@lru_cache(maxsize=None)
def _fitness_fn(layout: SpaceLayout, spec: ObjectiveSpec):
    """The DE fitness of one candidate on one batch entry ``(space, data)``.

    Steady sets with the sensor known go through the normal form
    (:func:`~afrjax.identify.objective.steady_normal_form`), built once per run by the
    ``prepare`` hook that :func:`~afrjax.identify.evolution.run_de` calls before the
    generations.
    """
    if spec.kind == "steady" and not layout.fit_sensor:
        def f(u, d):
            space, data, form = d
            return steady_fitness_normal_form(to_params(layout, space, u), form, data)

        def prepare(d):
            space, data = d
            fixed = to_params(layout, space, jnp.zeros(layout.dim, space.lower.dtype))
            return space, data, steady_normal_form(fixed, data, spec)

        f.prepare = prepare
        return f

    def f(u, d):
        space, data = d
        return unit_fitness(u, space, data, layout=layout, spec=spec)
    return f


@lru_cache(maxsize=None)
def _residual_fn(layout: SpaceLayout, spec: ObjectiveSpec):
    def r(u, d):
        space, data = d
        return unit_residuals(u, space, data, layout=layout, spec=spec)
    return r


@dataclass
class IdentifyResult:
    """One data set's identification.

    **Fields:** ``params``: the best :class:`EventModelParams` (numpy leaves); ``fitness``:
    eq. 17 after the polish; ``fitness_de``: the DE best before it; ``seed_fitness``: per
    seed after the polish; ``seed_params``: per seed, the natural parameters (names in
    ``names``); ``seed_spread``: name -> standard deviation over seeds; ``identifiability``;
    ``warnings``; ``history``: best fitness per generation of the best seed; ``timings``.
    """

    params: object
    discretisation: str
    objective: str
    fit_sensor: bool
    fitness: float
    fitness_de: float
    seed_fitness: list[float]
    seed_fitness_de: list[float]
    names: tuple[str, ...]
    seed_params: np.ndarray
    seed_spread: dict[str, float]
    identifiability: Identifiability
    history: np.ndarray
    info: DataInfo
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def c(self) -> np.ndarray:
        return np.asarray(self.params.c)

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.params.K)


@partial(jax.jit, static_argnames=("layout",))
def _params_batch(u, space, *, layout: SpaceLayout):
    """Event-model parameters and the natural vector of each batch entry."""
    params = jax.vmap(lambda uu, ss: to_params(layout, ss, uu))(u, space)
    return params, jax.vmap(lambda p: natural_vector(layout, p))(params)


def _np_tree(tree):
    return jax.tree.map(np.asarray, tree)


def identify_data(spaces: list[Space], datas: list, settings: IdentifySettings, key, *,
                  infos: list[DataInfo] | None = None, progress: bool = False, mesh=None
                  ) -> list[IdentifyResult]:
    """Identify several prepared data sets of one kind in one compiled call.

    **Arguments:** ``spaces``/``datas``: one :class:`Space` and one data pytree per data set
    (from :func:`prepare`); ``settings``; ``key``: PRNG key (seed ``s`` of every data set
    uses the same key); ``progress``: a tqdm bar.

    **Returns:** one :class:`IdentifyResult` per data set.
    """
    t0 = time.perf_counter()
    layout, spec = settings.layout, settings.spec
    n_data, n_seeds = len(datas), settings.n_seeds
    if n_seeds < 1:
        raise AfrjaxError(f"n_seeds must be at least 1, got {n_seeds}")
    mesh = batch_mesh(batch_size=n_data * n_seeds) if mesh is None else mesh
    dtype = np.asarray(spaces[0].lower).dtype
    stacked = _np_tree((jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *spaces),
                        stack_data(datas)))
    batch = repeat_data(stacked, n_seeds)
    keys = batch_keys(key, n_data, n_seeds)
    de = run_de(_fitness_fn(layout, spec), keys, batch, layout.dim, settings.de, dtype=dtype,
                progress=progress, desc=f"DE ({spec.kind}, {n_data}x{n_seeds} runs)", mesh=mesh)
    t1 = time.perf_counter()
    obj = get_objective(spec.kind)
    offset = np.asarray(obj.offset(batch[1]))
    n_samples = np.asarray(obj.n_samples(batch[1]))
    if settings.polish and settings.polish_steps > 0:
        rfn = _residual_fn(layout, spec)
        pol = sharded_call(lambda u, d, mesh: polish_batch(rfn, u, d, steps=settings.polish_steps, mesh=mesh),
                           (de.best_u, batch), mesh, pass_mesh=True)
        u_best = pol.u
        fit_pol = 100.0 * np.sqrt((pol.cost[:, -1] + offset) / n_samples)
    else:
        u_best = de.best_u
        fit_pol = np.asarray(de.best_fitness)
    fit_pol = np.where(np.isfinite(fit_pol), fit_pol, np.inf)
    t2 = time.perf_counter()
    params_b, nat = _np_tree(sharded_call(lambda u, sp: _params_batch(u, sp, layout=layout),
                                          (u_best, batch[0]), mesh))
    fit_pol = fit_pol.reshape(n_data, n_seeds)
    fit_de = np.asarray(de.best_fitness).reshape(n_data, n_seeds)
    nat = nat.reshape(n_data, n_seeds, -1)
    best_seed = np.argmin(fit_pol, axis=1)
    flat_best = np.arange(n_data) * n_seeds + best_seed
    best_params = jax.tree.map(lambda x: x[flat_best], params_b)
    r, J = sharded_call(lambda p, d: jacobian_batch(p, d, layout=layout, spec=spec),
                        (best_params, stacked[1]), mesh)
    t3 = time.perf_counter()
    hist = np.asarray(de.history).reshape(n_data, n_seeds, -1)
    names = layout.natural_names
    results = []
    for i in range(n_data):
        d_i = jax.tree.map(lambda x: x[i], stacked[1])
        p_i = jax.tree.map(lambda x: x[i], best_params)
        ident = analyse(r[i], J[i], d_i, layout=layout, spec=spec, rank_rtol=settings.rank_rtol,
                        condition_warn=settings.condition_warn,
                        delay_events=float(p_i.delay_events))
        spread = {nm: float(np.std(nat[i, :, j])) for j, nm in enumerate(names)}
        info = infos[i] if infos is not None else None
        warns = list(info.warnings) if info is not None else []
        warns += ident.warnings
        w = seed_disagreement(names, fit_pol[i], nat[i], ident.std_errors, ident.sigma,
                              float(n_samples[i * n_seeds]), layout.dim)
        if w:
            warns.append(w)
        if layout.fit_sensor:
            w = ambiguity_warning(np.asarray(p_i.c), float(p_i.delay_events))
            if w:
                warns.append(w)
        if not np.isfinite(fit_pol[i, best_seed[i]]):
            warns.append("no finite fitness was found: the result is meaningless")
        results.append(IdentifyResult(
            params=p_i, discretisation=spec.discretisation, objective=spec.kind,
            fit_sensor=layout.fit_sensor, fitness=float(fit_pol[i, best_seed[i]]),
            fitness_de=float(np.min(fit_de[i])), seed_fitness=[float(x) for x in fit_pol[i]],
            seed_fitness_de=[float(x) for x in fit_de[i]], names=names, seed_params=nat[i],
            seed_spread=spread, identifiability=ident, history=hist[i, best_seed[i]], info=info,
            warnings=warns,
            timings={"de_s": t1 - t0, "polish_s": t2 - t1, "identifiability_s": t3 - t2,
                     "n_batch": n_data * n_seeds}))
    return results


def settle_warning(info: DataInfo, time_constant_s: float, delay_events: float, n_taps: int,
                   speed_rpm: float, n_cyl: int) -> str | None:
    """A warning when the skipped part of the sets is too short for the sensor to settle."""
    if info.kind != "steady" or not info.settle_events:
        return None
    ts = float(event_period_s(float(speed_rpm), n_cyl))
    need = delay_events + n_taps + math.log(1e4) * time_constant_s / ts
    have = min(info.settle_events)
    if have < need:
        return (f"the settled part of a set starts {have} events after its start, but the sensor "
                f"(time constant {time_constant_s:g} s, delay {delay_events:g} events) needs about "
                f"{math.ceil(need)} events to settle: raise identify.settle_fraction")
    return None


def _known_sensor(cfg, sensor):
    if sensor is None:
        return float(cfg.sensor.time_constant_s), float(cfg.sensor.delay_events)
    return float(sensor[0]), float(sensor[1])


def identify_many(logs: list[EventLog], cfg, *, key=None, progress: bool | None = None,
                  sensor=None, dtype=None) -> list[IdentifyResult]:
    """Identify the event model from each of ``logs`` (one compiled call for all).

    **Arguments:** ``logs``: event logs of one kind (all with steady sets, or all
    transient); ``cfg``: the config (``identify``, ``sensor``, ``engine``, ``mixing``
    sections); ``key``: PRNG key (default from ``cfg.seed``); ``progress``: default
    ``cfg.identify.progress``; ``sensor``: ``(time_constant_s, delay_events)`` of the known
    sensor (default ``cfg.sensor``).

    **Returns:** one :class:`IdentifyResult` per log.
    """
    t0 = time.perf_counter()
    if not logs:
        raise AfrjaxError("no logs to identify")
    for log in logs:
        check_cylinders(log, cfg.engine.n_cyl)
    settings = settings_from_config(cfg, logs[0])
    T, d = _known_sensor(cfg, sensor)
    space = space_from_config(cfg, settings.layout, time_constant_s=T, delay_events=d, dtype=dtype)
    prepared = [prepare(log, settings, dtype=dtype) for log in logs]
    datas = [p[0] for p in prepared]
    infos = [p[1] for p in prepared]
    for info in infos:
        w = settle_warning(info, T, d, settings.layout.n_taps, cfg.engine.speed_rpm, cfg.engine.n_cyl)
        if w:
            info.warnings.append(w)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    progress = bool(cfg.identify.progress) if progress is None else progress
    t1 = time.perf_counter()
    results = identify_data([space] * len(logs), datas, settings, key, infos=infos,
                            progress=progress)
    for res in results:
        res.timings = {"prepare_s": t1 - t0, **res.timings, "total_s": time.perf_counter() - t0}
    return results


def identify(log: EventLog, cfg, *, key=None, progress: bool | None = None, sensor=None,
             dtype=None) -> IdentifyResult:
    """Identify the event model from one log; see :func:`identify_many`."""
    return identify_many([log], cfg, key=key, progress=progress, sensor=sensor, dtype=dtype)[0]
