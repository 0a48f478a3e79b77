"""The sensor's time constant and delay from a ``sensor-step`` log (the paper's separate test).

In a step test all cylinders run the same valve duration and the fuel steps (low, high,
low) on all of them. The event model is linear in the per-cylinder gains ``1 + K_i``:

    y(k) = sum_i (1 + K_i) x_i(k; T, d),   x_i = S D M [1{cylinder i} Kbar m_dot(d) / m_f],

so for a candidate ``(T, d)`` the gains -- the step levels and the per-cylinder ripple -- are
profiled out by linear least squares (variable projection) and only ``(T, d)`` is searched,
by DE and a Levenberg-Marquardt polish. Each ``x_i`` is one run of
:func:`~afrjax.plant.event_model.simulate` with ``1 + K = e_i``.

**What is assumed about c:** the mixing taps ``M`` are held at ``c_assumed`` (default the
config's ``mixing.c``). A step cannot tell the mixing spread from the delay: both smear and
shift the step in the same way, so the identified delay holds only for the assumed ``c``;
with other taps it moves by about the change of the mean mixing delay
``sum_j (j - 1) c_j`` [events]. The result says so.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..paper import PAPER_AIRFLOW_SPEED_RPM
from ..data.eventlog import EventLog, check_events
from ..errors import AfrjaxError
from ..plant.event_model import EventModelParams, simulate
from .datasets import TransientData, stack_data, transient_data
from .evolution import finite_or_inf
from .identifiability import Identifiability, fisher_analysis
from .objective import ObjectiveSpec
from .pipeline import IdentifySettings
from .search import Problem, search, seed_spread
from .space import check_sensor_bounds


class StepData(NamedTuple):
    """A step log and the fixed parts of its model (a pytree).

    **Fields:** ``log``: :class:`~afrjax.identify.datasets.TransientData` (inputs, sensor,
    weights, sample count); ``c``: (n_taps,), the assumed taps; ``lower``, ``upper``: (2,),
    bounds of ``(time_constant_s, delay_events)``; ``airflow_coeffs``: (4,);
    ``airflow_speed_rpm``: ().
    """

    log: TransientData
    c: jax.Array
    lower: jax.Array
    upper: jax.Array
    airflow_coeffs: jax.Array
    airflow_speed_rpm: jax.Array


def step_data(log: EventLog, c_assumed, *, time_constant_bounds_s=(0.005, 0.3),
              delay_bounds_events=(0.0, 6.0), airflow_coeffs=None, airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM,
              dtype=None) -> StepData:
    """:class:`StepData` of a step log (missing samples get weight 0)."""
    from ..plant import airflow

    n_cyl = log.n_cyl
    check_events(log, 4 * n_cyl, "a sensor-step identification")
    fuel = np.asarray(log.fuel_mg)
    if np.allclose(fuel, fuel[0]) and np.allclose(log.load, log.load[0], rtol=log.load_step_tolerance):
        raise AfrjaxError(f"{log.source}: no step in the inputs (fuel and {'valve durations' if log.air_path == 'emvt' else 'air charge'} "
                          f"are constant): a sensor-step identification needs one")
    (t_lo, t_hi), (d_lo, d_hi) = check_sensor_bounds(time_constant_bounds_s, delay_bounds_events)
    c = np.asarray(c_assumed, dtype=float)
    if c.ndim != 1 or np.any(c < 0) or abs(c.sum() - 1.0) > 1e-6:
        raise AfrjaxError(f"the assumed taps c must be non-negative and sum to 1, got {c.tolist()}")
    n_ok = int(np.sum(~np.isnan(np.asarray(log.afr_sensor, dtype=float))))
    if n_ok < 4 * n_cyl:
        raise AfrjaxError(f"{log.source}: too few sensor samples ({n_ok})")
    f = lambda x: jnp.asarray(np.asarray(x), dtype=dtype if dtype is not None else jnp.result_type(float))
    coeffs = airflow.PAPER_AIRFLOW_COEFFS if airflow_coeffs is None else airflow_coeffs
    return StepData(transient_data(log, dtype=dtype)[0], f(c), f([t_lo, d_lo]), f([t_hi, d_hi]), f(coeffs),
                    f(airflow_speed_rpm))


def step_regressors(theta, data: StepData, n_cyl: int, spec: ObjectiveSpec):
    """The per-cylinder regressors ``x_i`` at ``theta = (time_constant_s, delay_events)``:
    the event model's sensor reading with ``1 + K = e_i``. **Returns:** shape (n_events, n_cyl)."""
    eye = jnp.eye(n_cyl, dtype=data.c.dtype)

    def one(e):
        delay = theta[1] * data.log.delay_scale + data.log.delay_offset  # as each sample sees it
        p = EventModelParams(e - 1.0, data.c, theta[0], delay, data.airflow_coeffs,
                             data.airflow_speed_rpm)
        return simulate(p, data.log.inputs, discretisation=spec.discretisation,
                        max_delay_events=spec.max_delay_events, mixing=spec.mixing).afr_sensor

    return jax.vmap(one)(eye).T


def profiled_gains(X, data: StepData):
    """Least-squares per-cylinder gains ``1 + K`` for regressors ``X`` (n_events, n_cyl)."""
    w = data.log.weight[:, None]
    A = (X * w).T @ X
    b = (X * w).T @ data.log.afr_sensor
    return jnp.linalg.solve(A, b)


def step_residuals(theta, data: StepData, *, n_cyl: int, spec: ObjectiveSpec):
    """Residuals of the profiled step model at ``theta = (T, d)``. Shape (n_events,)."""
    X = step_regressors(theta, data, n_cyl, spec)
    g = profiled_gains(X, data)
    return data.log.weight * (data.log.afr_sensor - X @ g)


def step_theta(u, data: StepData):
    """``(time_constant_s, delay_events)`` of the search vector ``u`` (shape (..., 2))."""
    return data.lower + u * (data.upper - data.lower)


@lru_cache(maxsize=None)
def problem(n_cyl: int, spec: ObjectiveSpec) -> Problem:
    """The sensor step as a search problem over ``u`` in [0, 1]^2 on one :class:`StepData`."""
    def res(u, d):
        return step_residuals(step_theta(u, d), d, n_cyl=n_cyl, spec=spec)

    def fit(u, d):
        r = res(u, d)
        return finite_or_inf(100.0 * jnp.sqrt(jnp.sum(r * r) / d.log.n_samples))

    return Problem(fit, res)


@dataclass
class SensorStepResult:
    """**Fields:** ``time_constant_s``, ``delay_events``; ``K``: per-cylinder deviations from
    the profiled gains (given the assumed c); ``c_assumed``; ``mean_mixing_delay_events``;
    ``fitness`` (eq. 17) after the polish, ``fitness_de`` before; ``seed_spread``;
    ``identifiability`` of ``(T, d)``; ``warnings``; ``timings``; ``no_mixing``: the same
    fit with ``c = [1, 0, ...]`` (how far the result moves with the assumed taps)."""

    time_constant_s: float
    delay_events: float
    K: np.ndarray
    c_assumed: np.ndarray
    mean_mixing_delay_events: float
    discretisation: str
    fitness: float
    fitness_de: float
    seed_fitness: list[float]
    seed_spread: dict[str, float]
    identifiability: Identifiability
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    no_mixing: dict[str, float] = field(default_factory=dict)


def identify_sensor_step(log: EventLog, c_assumed, settings: IdentifySettings, key, *,
                         time_constant_bounds_s=(0.005, 0.3), delay_bounds_events=(0.0, 6.0),
                         airflow_coeffs=None, airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM, progress: bool = False,
                         dtype=None) -> SensorStepResult:
    """The sensor's time constant and delay from a step log (see the module docstring).

    The same log is also fitted with no mixing (``c = [1, 0, ..., 0]``) in the same
    compiled call, so that the warning can say how far the result moves with the taps.

    **Arguments:** ``log``: a step log; ``c_assumed``: the mixing taps held fixed;
    ``settings``: DE, seeds, polish, discretisation (``settings.spec``) and the
    identifiability thresholds (``settings.layout`` is not used); ``key``: PRNG key;
    ``time_constant_bounds_s``, ``delay_bounds_events``: the search box; ``airflow_*``: the
    air-flow cubic.
    """
    return identify_sensor_steps([log], c_assumed, settings, key, time_constant_bounds_s=time_constant_bounds_s,
                                 delay_bounds_events=[delay_bounds_events], airflow_coeffs=airflow_coeffs,
                                 airflow_speed_rpm=airflow_speed_rpm, progress=progress, dtype=dtype)[0]


def identify_sensor_steps(logs: list[EventLog], c_assumed, settings: IdentifySettings, key, *,
                          time_constant_bounds_s=(0.005, 0.3), delay_bounds_events=None,
                          airflow_coeffs=None, airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM, progress: bool = False,
                          no_mixing: bool = True, dtype=None) -> list[SensorStepResult]:
    """:func:`identify_sensor_step` for several step logs in one compiled call (the logs,
    each with and, with ``no_mixing``, without mixing, on the batch axis; padded to the
    longest with weight 0). ``c_assumed``: shape (n_taps,) for every log, or (n_logs,
    n_taps), each log's own (e.g. the taps its steady sets gave). ``delay_bounds_events``: one ``(low, high)`` per log (default
    ``(0, 6)`` each). Every log draws the random numbers it draws alone, so each result
    equals :func:`identify_sensor_step`'s up to rounding. **Returns:** one result per log."""
    t0 = time.perf_counter()
    cs = np.asarray(c_assumed, dtype=float)
    cs = np.broadcast_to(cs, (len(logs), cs.shape[-1])) if cs.ndim == 1 else cs  # one row per log
    if cs.shape[0] != len(logs):
        raise AfrjaxError(f"c_assumed: one row of taps per step log, got {cs.shape[0]} for {len(logs)} logs")
    no_mix = np.eye(cs.shape[-1])[0]
    bounds = [(0.0, 6.0)] * len(logs) if delay_bounds_events is None else list(delay_bounds_events)
    datas = [step_data(log, cc, time_constant_bounds_s=time_constant_bounds_s,
                       delay_bounds_events=b, airflow_coeffs=airflow_coeffs,
                       airflow_speed_rpm=airflow_speed_rpm, dtype=dtype)
             for log, b, c in zip(logs, bounds, cs) for cc in ((c, no_mix) if no_mixing else (c,))]
    nv = 2 if no_mixing else 1  # data sets per log
    spec = ObjectiveSpec("sensor-step", settings.spec.discretisation, settings.spec.max_delay_events,
                         settings.spec.mixing)
    n_cyl = logs[0].n_cyl
    rest = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *[d._replace(log=None) for d in datas])
    stacked = rest._replace(log=jax.tree.map(np.asarray, stack_data([d.log for d in datas])))
    n_samples = np.asarray(stacked.log.n_samples, dtype=float)
    found = search(problem(n_cyl, spec), stacked, key, dim=2, de=settings.de, n_seeds=settings.n_seeds,
                   polish_steps=settings.polish_steps if settings.polish else 0,
                   n_samples=n_samples, dtype=datas[0].lower.dtype, progress=progress,
                   desc=f"DE (sensor step, {len(datas)}x{settings.n_seeds} runs)")
    t1 = time.perf_counter()
    fit_pol, fit_de, best = found.fitness, found.fitness_de, found.best_seed
    theta_all = np.asarray(step_theta(found.u, jax.tree.map(lambda x: x[:, None], stacked)))  # (n_data, n_seeds, 2)
    names = ("time_constant_s", "delay_events")
    out = []
    for i, log in enumerate(logs):
        a, data, c = i * nv, datas[i * nv], np.array(cs[i])
        mean_delay = float(np.sum(np.arange(len(c)) * c))
        theta = theta_all[a, best[a]].astype(np.asarray(data.lower).dtype)
        r, J, gains = (np.asarray(x) for x in _jacobian(theta, data, n_cyl=n_cyl, spec=spec))
        ident = fisher_analysis(r, np.asarray(J), names, np.eye(2), float(np.sum(r * r)),
                                float(data.log.n_samples), rank_rtol=settings.rank_rtol,
                                condition_warn=settings.condition_warn)
        text = (f"sensor-step: a step cannot fully separate the mixing spread from the sensor's "
                f"delay and lag; the taps were held at the assumed c = "
                f"[{', '.join(f'{x:.4g}' for x in c)}] (mean mixing delay {mean_delay:.3g} events), "
                f"and time_constant_s and delay_events hold for that c only")
        alt = {}
        if no_mixing:
            th, fb = theta_all[a + 1, best[a + 1]], fit_pol[a + 1, best[a + 1]]
            alt = {"time_constant_s": float(th[0]), "delay_events": float(th[1]), "fitness": float(fb)}
            if not np.allclose(c, no_mix):
                text += (f": with no mixing (c = [1, 0, ...]) this log gives time_constant_s = "
                         f"{th[0]:.4g}, delay_events = {th[1]:.4g} at fitness {fb:.4g} "
                         f"(vs {fit_pol[a, best[a]]:.4g})")
        t2 = time.perf_counter()
        out.append(SensorStepResult(
            float(theta[0]), float(theta[1]), gains - 1.0, c, mean_delay, spec.discretisation,
            float(fit_pol[a, best[a]]), float(np.min(fit_de[a])), [float(x) for x in fit_pol[a]],
            seed_spread(names, theta_all[a]), ident, [text] + ident.warnings,
            {**found.timings, "identifiability_s": t2 - t1, "total_s": t2 - t0}, no_mixing=alt))
    return out


@partial(jax.jit, static_argnames=("n_cyl", "spec"))
def _jacobian(theta, data: StepData, *, n_cyl: int, spec: ObjectiveSpec):
    f = lambda th: step_residuals(th, data, n_cyl=n_cyl, spec=spec)
    return f(theta), jax.jacfwd(f)(theta), profiled_gains(step_regressors(theta, data, n_cyl, spec), data)
