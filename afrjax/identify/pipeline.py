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
from dataclasses import dataclass, field, replace
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from ..data.eventlog import EventLog, check_cylinders
from ..errors import AfrjaxError
from ..plant.airflow import event_period_s
from ..plant.mixing import check_deviation
from .datasets import DataInfo, stack_data, steady_data, transient_data
from .evolution import DESettings, repeat_data
from .identifiability import (Identifiability, ambiguity_warning, analyse, jacobian_batch,
                              seed_disagreement)
from .objective import (SIDE_FROM_SPACE, ObjectiveSpec, data_spec, get_objective, steady_fitness_normal_form,
                        steady_normal_form, unit_fitness, unit_residuals)
from .search import Problem, search, seed_spread
from .sharding import batch_mesh, sharded_call
from .space import Space, SpaceLayout, from_params, natural_vector, to_params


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
    #: > 0, mixing by mass: the polish fits the side of ``spec.deviation`` through the
    #: objective that reads the side from the space
    #: (:data:`~afrjax.identify.objective.SIDE_FROM_SPACE`), in the program of this many steps
    #: (at least ``polish_steps``, of which it takes ``polish_steps``), so that the polishes of
    #: both sides are one compiled program (``mixing.deviation=auto``: about 1.3 s of a cold
    #: cache); DE and the analysis keep ``spec``'s own objective. 0: ``spec``'s polish
    either_side_steps: int = 0


def polish_problem(layout: SpaceLayout, spec: ObjectiveSpec, de_problem: Problem) -> Problem:
    """``de_problem`` with the residuals of mixing by mass with the side from the space
    (:data:`~afrjax.identify.objective.SIDE_FROM_SPACE`): the polish of either side of
    ``spec`` in one compiled program. Equal to the residuals of ``spec`` (to rounding where
    ``spec`` mixes by A/F: :func:`~afrjax.identify.objective.data_spec` chose that where the
    two are one model)."""
    either = problem(layout, replace(spec, mixing="mass", deviation=SIDE_FROM_SPACE))
    return de_problem._replace(residuals=either.residuals)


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
def problem(layout: SpaceLayout, spec: ObjectiveSpec) -> Problem:
    """The event model's search problem on one batch entry ``(space, data)``.

    Steady sets with the sensor known go through the normal form
    (:func:`~afrjax.identify.objective.steady_normal_form`), built once per run by the
    problem's ``prepare`` before DE's generations; mixing by mass on sets whose cylinders'
    fuel differs is not bilinear in ``(c, 1 + K)``, and DE evaluates its exact residuals.
    """
    def res(u, d):
        space, data = d
        return unit_residuals(u, space, data, layout=layout, spec=spec)

    if spec.kind == "steady" and not layout.fit_sensor and spec.mixing == "afr":
        def fit(u, d):
            space, data, form = d
            return steady_fitness_normal_form(to_params(layout, space, u), form, data)

        def prepare(d):
            space, data = d
            fixed = to_params(layout, space, jnp.zeros(layout.dim, space.lower.dtype))
            return space, data, steady_normal_form(fixed, data, spec)

        return Problem(fit, res, prepare)

    def fit(u, d):
        space, data = d
        return unit_fitness(u, space, data, layout=layout, spec=spec)
    return Problem(fit, res)


@dataclass
class IdentifyResult:
    """One data set's identification.

    **Fields:** ``params``: the best :class:`EventModelParams` (numpy leaves); ``fitness``:
    eq. 17 after the polish; ``fitness_de``: the DE best before it; ``seed_fitness``: per
    seed after the polish; ``seed_params``: per seed, the natural parameters (names in
    ``names``); ``seed_u``: per seed, the same point in the search's unit cube, shape
    (n_seeds, D) (where another search of the same layout and box can start each seed:
    ``start_u`` of :func:`identify_data`); ``seed_spread``: name -> standard deviation over
    seeds; ``identifiability``;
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
    identifiability: Identifiability | None  # None: identified with analysis=False
    history: np.ndarray
    info: DataInfo
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    seed_u: np.ndarray | None = None
    #: mixing by mass: the side K is on (the objective's, :class:`ObjectiveSpec`); and, where
    #: both were identified (``mixing.deviation=auto``), the fitness of each and the evidence
    deviation: str = "air"
    deviation_fitness: dict[str, float] = field(default_factory=dict)

    @property
    def c(self) -> np.ndarray:
        return np.asarray(self.params.c)

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.params.K)


def _params_batch(u, space, *, layout: SpaceLayout):
    """Event-model parameters and the natural vector of each batch entry (``u`` shape (B, D),
    ``space`` batched), in numpy on the host: a compiled program was 0.19 ms a call (two per
    identification) and 0.3 s to compile on a cold cache."""
    params = to_params(layout, space, np.asarray(u))
    return params, natural_vector(layout, params)


def _np_tree(tree):
    return jax.tree.map(np.asarray, tree)


def identify_data(spaces: list[Space], datas: list, settings: IdentifySettings, key, *,
                  infos: list[DataInfo] | None = None, progress: bool = False, mesh=None, start_params=None,
                  start_u=None, analysis: bool = True) -> list[IdentifyResult]:
    """Identify several prepared data sets of one kind in one compiled call.

    **Arguments:** ``spaces``/``datas``: one :class:`Space` and one data pytree per data set
    (from :func:`prepare`); ``settings``; ``key``: PRNG key (seed ``s`` of every data set
    uses the same key); ``progress``: a tqdm bar; ``start_params``: one
    :class:`EventModelParams` per data set, or ``None``: no DE, the polish from these (e.g.
    the optimum of a neighbouring model on the same data); ``start_u``: or the starts in the
    unit cube, shape (n_data, n_seeds, D), each seed from its own (e.g. the other deviation
    side's seeds, :attr:`IdentifyResult.seed_u`); ``analysis``: ``False`` leaves
    out the Fisher analysis and the warnings drawn from it (``identifiability`` is None):
    the fit alone, for a comparison of models whose loser is dropped.

    **Returns:** one :class:`IdentifyResult` per data set.
    """
    layout, spec = settings.layout, data_spec(settings.spec, datas)
    n_data, n_seeds = len(datas), settings.n_seeds
    mesh = batch_mesh(batch_size=n_data * n_seeds) if mesh is None else mesh
    dtype = np.asarray(spaces[0].lower).dtype
    prob = problem(layout, spec)
    if settings.either_side_steps > 0:
        check_deviation(settings.spec.deviation)
        prob = polish_problem(layout, spec, prob)
        share = np.asarray(1.0 if settings.spec.deviation == "fuel" else 0.0, dtype)
        spaces = [sp._replace(fuel_share=share) for sp in spaces]
    stacked = _np_tree((jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *spaces),
                        stack_data(datas)))
    obj = get_objective(spec.kind)
    n_samples = np.asarray(obj.n_samples(stacked[1]))
    if start_params is not None:
        if start_u is not None:
            raise AfrjaxError("identify_data takes start_params or start_u, not both")
        start_u = np.stack([np.asarray(from_params(layout, sp, p)) for sp, p in zip(spaces, start_params)])
    found = search(prob, stacked, key, dim=layout.dim, de=settings.de, n_seeds=n_seeds,
                   polish_steps=settings.polish_steps if settings.polish else 0, n_samples=n_samples,
                   offset=np.asarray(obj.offset(stacked[1])), dtype=dtype, mesh=mesh, progress=progress,
                   desc=f"DE ({spec.kind}, {n_data}x{n_seeds} runs)", start_u=start_u,
                   polish_size=settings.either_side_steps or None)
    t2 = time.perf_counter()
    fit_pol, fit_de, best_seed = found.fitness, found.fitness_de, found.best_seed
    params_b, nat = _params_batch(found.u.reshape(n_data * n_seeds, -1), repeat_data(stacked[0], n_seeds),
                                  layout=layout)
    nat = nat.reshape(n_data, n_seeds, -1)
    flat_best = np.arange(n_data) * n_seeds + best_seed
    best_params = jax.tree.map(lambda x: x[flat_best], params_b)
    if analysis:
        r, J = sharded_call(lambda p, d: jacobian_batch(p, d, layout=layout, spec=spec),
                            (best_params, stacked[1]), mesh)
    t3 = time.perf_counter()
    hist = found.history
    names = layout.natural_names
    results = []
    for i in range(n_data):
        d_i = jax.tree.map(lambda x: x[i], stacked[1])
        p_i = jax.tree.map(lambda x: x[i], best_params)
        spread = seed_spread(names, nat[i])
        info = infos[i] if infos is not None else None
        warns = list(info.warnings) if info is not None else []
        ident = None
        if analysis:
            ident = analyse(r[i], J[i], d_i, layout=layout, spec=spec, rank_rtol=settings.rank_rtol,
                            condition_warn=settings.condition_warn,
                            delay_events=float(p_i.delay_events))
            warns += ident.warnings
            w = seed_disagreement(names, fit_pol[i], nat[i], ident.std_errors, ident.sigma,
                                  float(n_samples[i]), layout.dim)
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
            seed_spread=spread, seed_u=np.asarray(found.u[i]), identifiability=ident,
            history=hist[i, best_seed[i]], info=info,
            warnings=warns,
            timings={**found.timings, "identifiability_s": t3 - t2,
                     "n_batch": n_data * n_seeds}, deviation=spec.deviation))
    return results


#: the settling transient's bias on a set's phase means, relative to their noise standard
#: error, above which :func:`settle_warning` warns
SETTLE_BIAS_RATIO = 0.2


def settle_bias_afr(jump_afr, skip_events, window_events, time_constant_s: float, delay_events: float,
                    n_taps: int, period_s: float):
    """The mean offset the sensor's settling leaves on a set's settled part [A/F].

    The sensor (first-order lag, pole ``rho = exp(-Ts / T)``) starts settling from a step of
    ``jump_afr`` once the step has passed the delay and the taps; what is left of it when
    the settled part starts, ``jump rho^m`` with ``m = skip - delay - n_taps`` (at least
    0), decays over the ``n`` settled events, whose mean it offsets by
    ``jump rho^m (1 - rho^n) / ((1 - rho) n)``. Arrays broadcast (numpy).
    """
    rho = math.exp(-period_s / time_constant_s)
    m = np.maximum(np.asarray(skip_events, float) - delay_events - n_taps, 0.0)
    n = np.maximum(np.asarray(window_events, float), 1.0)
    return np.abs(np.asarray(jump_afr, float)) * rho ** m * (1.0 - rho ** n) / ((1.0 - rho) * n)


def settle_warning(info: DataInfo, time_constant_s: float, delay_events: float, n_taps: int,
                   speed_rpm: float, n_cyl: int) -> str | None:
    """A warning when the sensor has not settled enough when the sets' settled parts start:
    where the transient's offset on a set's phase means (:func:`settle_bias_afr`, from the
    step into each set as logged) exceeds :data:`SETTLE_BIAS_RATIO` times their noise
    standard error ``noise / sqrt(window / n_cyl)``. A transient far below the noise is not
    worth the samples a longer skip costs."""
    if info.kind != "steady" or not info.settle_events or not info.jump_afr:
        return None
    ts = float(event_period_s(float(speed_rpm), n_cyl))
    bias = settle_bias_afr(info.jump_afr, info.settle_events, info.window_events, time_constant_s,
                           delay_events, n_taps, ts)
    se = max(info.noise_afr, 1e-6) / np.sqrt(np.maximum(np.asarray(info.window_events, float) / n_cyl, 1.0))
    ratio = bias / se
    i = int(np.argmax(ratio))
    if ratio[i] <= SETTLE_BIAS_RATIO:
        return None
    return (f"the sensor (time constant {time_constant_s:g} s, delay {delay_events:g} events) has not "
            f"settled when the settled part of a set starts ({info.settle_events[i]} events after the "
            f"start of set {info.set_ids[i]}): it offsets that set's phase means by {bias[i]:.2g} A/F, "
            f"{ratio[i]:.1f} times their noise: raise identify.settle_fraction")


def prepare_many(logs: list[EventLog], settings: IdentifySettings, space: Space | list[Space], *,
                 speed_rpm: float | list[float], dtype=None) -> list[tuple]:
    """:func:`prepare` of each log, with the settling check's warning (:func:`settle_warning`)
    in its :class:`DataInfo`: what :func:`identify_many` identifies from, for several
    identifications of the same logs (the objective's kind and ``settle_fraction`` decide
    it, not the rest of the settings). **Returns:** one ``(data, DataInfo)`` per log."""
    for log in logs:
        check_cylinders(log, settings.layout.n_cyl)
    spaces = list(space) if isinstance(space, list) else [space] * len(logs)  # (a Space is a tuple)
    speeds = list(speed_rpm) if isinstance(speed_rpm, list) else [speed_rpm] * len(logs)
    prepared = [prepare(log, settings, dtype=dtype) for log in logs]
    for (_, info), sp, speed in zip(prepared, spaces, speeds):
        w = settle_warning(info, float(sp.time_constant_s), float(sp.delay_events), settings.layout.n_taps,
                           speed, settings.layout.n_cyl)
        if w:
            info.warnings.append(w)
    return prepared


def identify_many(logs: list[EventLog], settings: IdentifySettings, space: Space | list[Space], key, *,
                  speed_rpm: float | list[float], progress: bool = False, dtype=None,
                  start_params=None, start_u=None, prepared: list[tuple] | None = None,
                  analysis: bool = True) -> list[IdentifyResult]:
    """Identify the event model from each of ``logs`` (one compiled call for all).

    **Arguments:** ``logs``: event logs of one kind (all with steady sets, or all
    transient); ``settings``: :class:`IdentifySettings`; ``space``: the search box and the
    known sensor (:func:`~afrjax.identify.space.make_space`), or one per log (e.g. the grid
    points of a map, each with its own sensor); ``key``: PRNG key;
    ``speed_rpm``: the engine speed the settling check assumes (or one per log);
    ``progress``: a tqdm bar; ``start_params``, ``start_u``, ``analysis``: see
    :func:`identify_data`; ``prepared``: the logs' data from :func:`prepare_many` with the
    same settings (default: prepared here).
    (``afrjax.workflows.identify`` builds the settings and the space from a config.)

    **Returns:** one :class:`IdentifyResult` per log.
    """
    t0 = time.perf_counter()
    if not logs:
        raise AfrjaxError("no logs to identify")
    spaces = list(space) if isinstance(space, list) else [space] * len(logs)  # (a Space is a tuple)
    if prepared is None:
        prepared = prepare_many(logs, settings, spaces, speed_rpm=speed_rpm, dtype=dtype)
    elif len(prepared) != len(logs):
        raise AfrjaxError(f"prepared data for {len(prepared)} logs, {len(logs)} logs given")
    datas = [p[0] for p in prepared]
    infos = [p[1] for p in prepared]
    t1 = time.perf_counter()
    results = identify_data(spaces, datas, settings, key, infos=infos, progress=progress, start_params=start_params,
                            start_u=start_u, analysis=analysis)
    for res in results:
        res.timings = {"prepare_s": t1 - t0, **res.timings, "total_s": time.perf_counter() - t0}
    return results


def identify(log: EventLog, settings: IdentifySettings, space: Space, key, **kw) -> IdentifyResult:
    """Identify the event model from one log; see :func:`identify_many`."""
    return identify_many([log], settings, space, key, **kw)[0]
