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

from ..data.eventlog import EventLog, check_cylinders
from ..errors import AfrjaxError
from ..plant.event_model import EventInputs, EventModelParams, simulate
from .evolution import DESettings, batch_keys, repeat_data, run_de
from .identifiability import Identifiability, fisher_analysis
from .objective import ObjectiveSpec
from .polish import polish_batch
from .sharding import sharded_call
from .space import check_bounds


class StepData(NamedTuple):
    """A step log and the fixed parts of its model (a pytree).

    **Fields:** ``inputs``: :class:`EventInputs`, each (n_events,); ``afr_sensor``,
    ``weight``: (n_events,); ``n_samples``: (); ``c``: (n_taps,), the assumed taps;
    ``lower``, ``upper``: (2,), bounds of ``(time_constant_s, delay_events)``;
    ``airflow_coeffs``: (4,); ``airflow_speed_rpm``: ().
    """

    inputs: EventInputs
    afr_sensor: jax.Array
    weight: jax.Array
    n_samples: jax.Array
    c: jax.Array
    lower: jax.Array
    upper: jax.Array
    airflow_coeffs: jax.Array
    airflow_speed_rpm: jax.Array


def step_data(log: EventLog, c_assumed, *, time_constant_bounds_s=(0.005, 0.3),
              delay_bounds_events=(0.0, 6.0), airflow_coeffs=None, airflow_speed_rpm=1600.0,
              dtype=None) -> StepData:
    """:class:`StepData` of a step log (missing samples get weight 0)."""
    from ..plant import airflow

    n_cyl = log.n_cyl
    if log.n_events < 4 * n_cyl:
        raise AfrjaxError(f"{log.source}: too few events for a sensor-step identification "
                          f"({log.n_events}; need at least {4 * n_cyl})")
    fuel = np.asarray(log.fuel_mg)
    if np.allclose(fuel, fuel[0]) and np.allclose(log.ivo_duration_deg, log.ivo_duration_deg[0]):
        raise AfrjaxError(f"{log.source}: no step in the inputs (fuel and valve durations are "
                          f"constant): a sensor-step identification needs one")
    t_lo, t_hi = check_bounds("time_constant_bounds_s", time_constant_bounds_s)
    d_lo, d_hi = check_bounds("delay_bounds_events", delay_bounds_events)
    if t_lo <= 0 or d_lo < 0:
        raise AfrjaxError("the sensor bounds need time_constant_s > 0 and delay_events >= 0")
    c = np.asarray(c_assumed, dtype=float)
    if c.ndim != 1 or np.any(c < 0) or abs(c.sum() - 1.0) > 1e-6:
        raise AfrjaxError(f"the assumed taps c must be non-negative and sum to 1, got {c.tolist()}")
    y = np.asarray(log.afr_sensor, dtype=float)
    ok = ~np.isnan(y)
    if ok.sum() < 4 * n_cyl:
        raise AfrjaxError(f"{log.source}: too few sensor samples ({int(ok.sum())})")
    f = lambda x: jnp.asarray(np.asarray(x), dtype=dtype if dtype is not None else jnp.result_type(float))
    coeffs = airflow.PAPER_AIRFLOW_COEFFS if airflow_coeffs is None else airflow_coeffs
    return StepData(log.inputs(dtype), f(np.where(ok, y, 0.0)), f(ok.astype(float)), f(ok.sum()),
                    f(c), f([t_lo, d_lo]), f([t_hi, d_hi]), f(coeffs), f(airflow_speed_rpm))


def step_regressors(theta, data: StepData, n_cyl: int, spec: ObjectiveSpec):
    """The per-cylinder regressors ``x_i`` at ``theta = (time_constant_s, delay_events)``:
    the event model's sensor reading with ``1 + K = e_i``. **Returns:** shape (n_events, n_cyl)."""
    eye = jnp.eye(n_cyl, dtype=data.c.dtype)

    def one(e):
        p = EventModelParams(e - 1.0, data.c, theta[0], theta[1], data.airflow_coeffs,
                             data.airflow_speed_rpm)
        return simulate(p, data.inputs, discretisation=spec.discretisation,
                        max_delay_events=spec.max_delay_events).afr_sensor

    return jax.vmap(one)(eye).T


def profiled_gains(X, data: StepData):
    """Least-squares per-cylinder gains ``1 + K`` for regressors ``X`` (n_events, n_cyl)."""
    w = data.weight[:, None]
    A = (X * w).T @ X
    b = (X * w).T @ data.afr_sensor
    return jnp.linalg.solve(A, b)


def step_residuals(theta, data: StepData, *, n_cyl: int, spec: ObjectiveSpec):
    """Residuals of the profiled step model at ``theta = (T, d)``. Shape (n_events,)."""
    X = step_regressors(theta, data, n_cyl, spec)
    g = profiled_gains(X, data)
    return data.weight * (data.afr_sensor - X @ g)


@lru_cache(maxsize=None)
def _unit_fns(n_cyl: int, spec: ObjectiveSpec):
    def res(u, d):
        return step_residuals(d.lower + u * (d.upper - d.lower), d, n_cyl=n_cyl, spec=spec)

    def fit(u, d):
        r = res(u, d)
        f = 100.0 * jnp.sqrt(jnp.sum(r * r) / d.n_samples)
        return jnp.where(jnp.isfinite(f), f, jnp.inf)

    return res, fit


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


def identify_sensor_step(log: EventLog, cfg, *, c_assumed=None, key=None,
                         progress: bool | None = None, dtype=None) -> SensorStepResult:
    """The sensor's time constant and delay from a step log (see the module docstring).

    The same log is also fitted with no mixing (``c = [1, 0, ..., 0]``) in the same
    compiled call, so that the warning can say how far the result moves with the taps.

    **Arguments:** ``log``: a step log; ``cfg``: config (``identify`` DE settings and sensor
    bounds, ``sensor.discretisation``, ``engine``); ``c_assumed``: the mixing taps held fixed
    (default ``cfg.mixing.c``); ``key``: PRNG key (default from ``cfg.seed``).
    """
    t0 = time.perf_counter()
    check_cylinders(log, cfg.engine.n_cyl)
    idc = cfg.identify
    c = np.asarray(cfg.mixing.c if c_assumed is None else c_assumed, dtype=float)
    no_mix = np.eye(len(c))[0]
    datas = [step_data(log, cc, time_constant_bounds_s=list(idc.time_constant_bounds_s),
                       delay_bounds_events=list(idc.delay_bounds_events),
                       airflow_coeffs=list(cfg.engine.airflow_coeffs),
                       airflow_speed_rpm=cfg.engine.airflow_speed_rpm, dtype=dtype)
             for cc in (c, no_mix)]
    data = datas[0]
    spec = ObjectiveSpec("sensor-step", str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events))
    n_cyl = log.n_cyl
    res_fn, fit_fn = _unit_fns(n_cyl, spec)
    settings = DESettings.from_config(idc)
    n_seeds = int(idc.n_seeds)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    batch = repeat_data(jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *datas), n_seeds)
    progress = bool(idc.progress) if progress is None else progress
    de = run_de(fit_fn, batch_keys(key, 2, n_seeds), batch, 2, settings,
                dtype=data.lower.dtype, progress=progress, desc="DE (sensor step)")
    fit_de = np.asarray(de.best_fitness).reshape(2, n_seeds)
    t1 = time.perf_counter()
    u = de.best_u
    if idc.polish and idc.polish_steps > 0:
        pol = sharded_call(lambda uu, dd, mesh: polish_batch(res_fn, uu, dd, steps=int(idc.polish_steps),
                                                             mesh=mesh), (u, batch), pass_mesh=True)
        u = pol.u
        fit_pol = 100.0 * np.sqrt(pol.cost[:, -1] / float(data.n_samples))
    else:
        fit_pol = fit_de.ravel()
    fit_pol = np.where(np.isfinite(fit_pol), fit_pol, np.inf).reshape(2, n_seeds)
    theta_all = (batch.lower + u * (batch.upper - batch.lower)).reshape(2, n_seeds, 2)
    best = np.argmin(fit_pol, axis=1)
    theta = theta_all[0, best[0]].astype(np.asarray(data.lower).dtype)
    r, J, gains = (np.asarray(x) for x in _jacobian(theta, data, n_cyl=n_cyl, spec=spec))
    names = ("time_constant_s", "delay_events")
    ident = fisher_analysis(r, np.asarray(J), names, np.eye(2), float(np.sum(r * r)),
                            float(data.n_samples), rank_rtol=float(idc.rank_rtol),
                            condition_warn=float(idc.condition_warn))
    mean_delay = float(np.sum(np.arange(len(c)) * c))
    alt = theta_all[1, best[1]]
    text = (f"sensor-step: a step cannot fully separate the mixing spread from the sensor's "
            f"delay and lag; the taps were held at the assumed c = "
            f"[{', '.join(f'{x:.4g}' for x in c)}] (mean mixing delay {mean_delay:.3g} events), "
            f"and time_constant_s and delay_events hold for that c only")
    if not np.allclose(c, no_mix):
        text += (f": with no mixing (c = [1, 0, ...]) this log gives time_constant_s = "
                 f"{alt[0]:.4g}, delay_events = {alt[1]:.4g} at fitness {fit_pol[1, best[1]]:.4g} "
                 f"(vs {fit_pol[0, best[0]]:.4g})")
    warns = [text]
    warns += ident.warnings
    spread = {nm: float(np.std(theta_all[0, :, j])) for j, nm in enumerate(names)}
    t2 = time.perf_counter()
    return SensorStepResult(
        float(theta[0]), float(theta[1]), gains - 1.0, c, mean_delay, spec.discretisation,
        float(fit_pol[0, best[0]]), float(np.min(fit_de[0])), [float(x) for x in fit_pol[0]],
        spread, ident, warns, {"de_s": t1 - t0, "polish_s": t2 - t1, "total_s": t2 - t0},
        no_mixing={"time_constant_s": float(alt[0]), "delay_events": float(alt[1]),
                   "fitness": float(fit_pol[1, best[1]])})


@partial(jax.jit, static_argnames=("n_cyl", "spec"))
def _jacobian(theta, data: StepData, *, n_cyl: int, spec: ObjectiveSpec):
    f = lambda th: step_residuals(th, data, n_cyl=n_cyl, spec=spec)
    return f(theta), jax.jacfwd(f)(theta), profiled_gains(step_regressors(theta, data, n_cyl, spec), data)
