"""A log's estimates from the known-input observer: the identified model predicts, the sensor corrects.

``observer.model=known-input`` runs :mod:`afrjax.observer.known_inputs` over an event log:
the state is each cylinder's A/F at **base commands** (the log's first cycle) plus the
sensor, and the logged inputs say by how much each charge moves from it,
``s = (m_dot(d) / m_f) / (m_dot(d_base) / m_f,base)`` through the air-flow cubic the
parameters carry (``afrjax identify --airflow``). The estimate of a cylinder is its base
A/F times the ``s`` of its latest charge.

The prior is the identified model: base A/F ``Kbar (1 + K_i) m_dot(d_base,i) / m_f,base,i``,
scaled so its mean is the mean of the first valid sensor samples (the level comes from the
sensor); covariance ``diag((x_i se(K_i))^2) + p0 11^T``: each cylinder's deviation as
uncertain as its identified ``K_i`` (the parameters' ``std_errors``), the common level as
``observer.p0``. Where the parameters carry no standard errors of ``K`` the deviations get
``observer.p0`` as well (the sensor alone must find the pattern, as in ``augmented``).

The estimates track what the sensor sees of each cylinder: its exhaust-gas A/F at the
sensor, scavenged air included, not its trapped charge (see README, *OpenWAM*). The
sensor's lag and delay follow each event's speed and sampling phase, as in ``augmented``
(the delay in events is ``delay_s`` at that event's period less the phase); one reading
per event; no gate, no ``q_step`` (the inputs say by how much a charge moves). Parameters
that mix by mass (:mod:`afrjax.plant.mixing`) on a log whose cylinders' fuel differs give
every mixture its own taps, weighted by the logged fuel.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._export import exported_jit
from ..plant.airflow import event_period_s
from ..plant.event_model import common_charge_mg, make_params
from ..plant.firing_order import FiringOrder
from .estimate import (Estimate, _model_jit, check_sensor_samples, mass_mixture_taps, true_cylinder_afr, warn_mean_afr,
                       warn_outliers)
from .kalman import FilterInit, FilterResult
from .known_inputs import KnownInputObserver, KnownInputState, initial_effect_history, known_input_step
from .observability import check_observability


def _first_events(cylinder, n_cyl: int) -> np.ndarray:
    """The index of each cylinder's first event (cylinder order). ``cylinder``: shape
    (n_events,), 1-based. **Returns:** shape (n_cyl,)."""
    cylinder = np.asarray(cylinder)
    return np.array([np.nonzero(cylinder == c)[0][0] for c in range(1, n_cyl + 1)])


def charge_effects(log, airflow_coeffs, airflow_speed_rpm, K_event=None) -> tuple[np.ndarray, np.ndarray]:
    """``s`` of every event and the base nominal A/F of every cylinder.

    **Arguments:** ``K_event``: shape (n_events, n_cyl), the charge deviations in force at
    each event (a map's, interpolated), or None (one K: it cancels in ``s``).

    **Returns:** ``(s, base)``: shape (n_events,), the exhausting charge's nominal A/F (with
    its cylinder's ``K_event``) over its cylinder's at the log's first cycle; shape (n_cyl,),
    cylinder order, the nominal (``K = 0``) A/F of each cylinder's first charge.
    """
    n_cyl = log.n_cyl
    ep = make_params(np.zeros(n_cyl), [1.0], 0.0, 0.0, airflow_coeffs, airflow_speed_rpm)
    nominal = np.asarray(_common_charge_jit(ep, log.inputs())) / log.fuel_mg
    cyl0 = np.asarray(log.cylinder) - 1
    first = _first_events(log.cylinder, n_cyl)
    base = nominal[first]
    s = nominal / base[cyl0]
    if K_event is not None:
        k = 1.0 + np.asarray(K_event, float)[np.arange(len(cyl0)), cyl0]  # the exhausting cylinder's
        s = s * k / k[first][cyl0]
    return s, base


def _known_input_scan(obs, init, y, s, phase, period_s, c, time_constant_s, delay_events, *, firing_order,
                      discretisation: str, max_delay_events: int):
    """The filter over the events: one :func:`known_input_step` each, with that event's
    reading, charge effect, phase, period, taps, lag and delay (each leading axis n_events).
    **Returns:** ``(final state, (means, innovations, innovation variances, accepted))``."""
    def step(state, xs):
        y_k, s_k, ph, ts_k, c_k, T_k, d_k = xs
        obs_k = obs._replace(params=obs.params._replace(c=c_k, time_constant_s=T_k, delay_events=d_k))
        state, res = known_input_step(obs_k, state, y_k, s_k, ph, ts_k, firing_order=firing_order,
                                      discretisation=discretisation, max_delay_events=max_delay_events)
        return state, (state.filter.mean, res.innovation, res.innovation_var, res.accepted)
    return jax.lax.scan(step, init, (y, s, phase, period_s, c, time_constant_s, delay_events))


# one program each (a warm process reads them back untraced, :mod:`afrjax._export`)
_scan_jit = exported_jit(_known_input_scan, static_argnames=("firing_order", "discretisation", "max_delay_events"))
_common_charge_jit = exported_jit(common_charge_mg)


def _run(log, ocfg, ep, *, period_s, c, time_constant_s, delay_events, K_event, K0, se_K, discretisation,
         max_delay_events):
    """The known-input filter over ``log`` with per-event sensor and taps.

    **Arguments:** ``ep``: event-model parameters for the air-flow cubic; ``period_s``:
    shape (n_events,), each event's period; ``c``: shape
    (n_taps,), (n_events, n_taps), or (n_events, M, n_taps) (each event's mixtures' own taps:
    mixing by mass, :func:`~afrjax.observer.estimate.mass_mixture_taps`); ``time_constant_s``, ``delay_events``: shape (n_events,) (the delay
    as the samples see it); ``K_event``: (n_events, n_cyl) or None (see
    :func:`charge_effects`); ``K0``: (n_cyl,), the deviations at the log's start (the
    prior); ``se_K``: (n_cyl,) their standard errors, or None (``observer.p0``).

    **Returns:** ``(est, exhausting, FilterResult)``.
    """
    fo = tuple(log.firing_order)
    n_cyl = len(fo)
    dtype = jnp.result_type(float)
    s, base = charge_effects(log, np.asarray(ep.airflow_coeffs), float(ep.airflow_speed_rpm), K_event)
    y = np.asarray(log.afr_sensor, float)
    valid = y[np.isfinite(y)]
    level = float(np.mean(valid[:ocfg.init_samples])) if valid.size else 14.7
    x0 = base * (1.0 + np.asarray(K0, float))
    x0 = x0 * level / np.mean(x0)
    p_dev = (x0 * np.asarray(se_K, float)) ** 2 if se_K is not None else np.full(n_cyl, float(ocfg.p0))
    cov = np.zeros((n_cyl + 1, n_cyl + 1))
    cov[:n_cyl, :n_cyl] = np.diag(p_dev) + float(ocfg.p0)
    cov[n_cyl, n_cyl] = float(ocfg.p0)
    obs = KnownInputObserver(ep._replace(K=jnp.zeros_like(ep.K)), jnp.asarray(ocfg.q, dtype),
                             jnp.asarray(ocfg.r, dtype), jnp.asarray(ocfg.q_sensor, dtype), jnp.asarray(ocfg.p0, dtype))
    mean0 = np.concatenate([x0, [valid[0] if valid.size else level]])
    # known_input_init's state with this log's prior, made on the host (known_input_init's
    # eager ops cost a fresh process about 0.1 s)
    state = KnownInputState(FilterInit(jnp.asarray(mean0, dtype), jnp.asarray(cov, dtype)),
                            initial_effect_history(np.shape(ep.c)[-1], max_delay_events, dtype))
    phase = jnp.asarray(FiringOrder.of(fo).phase_of_cylinder[np.asarray(log.cylinder) - 1], jnp.int32)
    n = log.n_events
    final, (mean, innov, innov_var, accepted) = _scan_jit(
        obs, state, jnp.asarray(y, dtype), jnp.asarray(s, dtype), phase, jnp.asarray(period_s, dtype),
        jnp.asarray(c if np.ndim(c) == 3 else np.broadcast_to(c, (n, np.shape(c)[-1])), dtype),
        jnp.asarray(np.broadcast_to(time_constant_s, (n,)), dtype),
        jnp.asarray(np.broadcast_to(delay_events, (n,)), dtype),
        firing_order=fo, discretisation=discretisation, max_delay_events=max_delay_events)
    est = np.asarray(mean)[:, :n_cyl] * true_cylinder_afr(s, log.cylinder, n_cyl)
    exhausting = est[np.arange(n), log.cylinder - 1]
    result = FilterResult(np.asarray(mean), None, np.asarray(innov), np.asarray(innov_var), np.asarray(accepted),
                          np.asarray(0, np.int32), final.filter)
    return est, exhausting, result


def _std_errors_K(params):
    se = (params.extra.get("std_errors") or {}).get("K")
    return np.asarray(se, float) if se is not None and all(v is not None for v in se) else None


def estimate_log_known_inputs(log, params, ocfg, *, warn: bool = True, max_delay_events: int = 12):
    """:func:`afrjax.observer.estimate_log` for ``observer.model=known-input`` (module doc).

    **Returns:** :class:`~afrjax.observer.estimate.Estimate` (``result.mean``: the base A/F
    and sensor state per event; ``model``: the cyclic augmented model, for the report).
    """
    fo = tuple(log.firing_order)
    n_cyl = len(fo)
    check_sensor_samples(log, n_cyl, ocfg.init_samples, warn=warn)
    period_s = np.asarray(event_period_s(np.asarray(log.speed_rpm, float), n_cyl))  # per event
    delay = params.delay_events_at(period_s, log.phase_deg())  # per event, as the samples see it
    period = float(event_period_s(float(np.mean(log.speed_rpm)), n_cyl))  # the report's model: the mean speed's
    ep = params.event_model_params(period_s=period, sample_phase_deg=float(np.mean(log.phase_deg())))
    mixture = mass_mixture_taps(log, params, delay, "known-input")
    c = np.asarray(params.c, float) if mixture.taps is None else mixture.taps
    est, exhausting, result = _run(log, ocfg, ep, period_s=period_s, c=c,
                                   time_constant_s=float(params.time_constant_s), delay_events=delay,
                                   K_event=None, K0=np.asarray(params.K, float), se_K=_std_errors_K(params),
                                   discretisation=params.discretisation, max_delay_events=max_delay_events)
    model = _model_jit(ep, period, fo, kind="augmented", discretisation=params.discretisation,
                       q=ocfg.q, r=ocfg.r, q_sensor=ocfg.q_sensor)
    report = check_observability(model, fo, n_cyl, first_cylinder=int(log.cylinder[0]), warn=warn,
                                 label=f"observer model 'known-input' ({params.discretisation})")
    if warn:
        warn_outliers(result, log, n_cyl, 0.0, params)
        warn_mean_afr(log, ep)
    return Estimate(est, exhausting, result, model, report, "known-input")


def estimate_log_map_known_inputs(log, pmap, ocfg, interp, period_s, load, delay, model, report, *,
                                  warn: bool = True, max_delay_events: int = 12):
    """The scheduled known-input observer: :func:`estimate_log_known_inputs` with the map's
    taps, lag, delay and charge deviations interpolated at every event
    (``interp``, ``load``: :func:`afrjax.observer.scheduled.event_schedule`'s;
    ``period_s``, ``delay``: per event, the delay as the samples see it; ``model``, ``report``: the scheduled models and their
    observability, for the :class:`~afrjax.observer.estimate.Estimate`). A charge's effect
    ``s`` carries its cylinder's interpolated K at that event (:func:`charge_effects`); the
    prior is the map at the log's first event, its deviations' standard errors blended with
    the same weights where every point has them (each cylinder's K at its first charge).
    """
    from ..paramsmap import interpolate_values

    n_cyl = log.n_cyl
    pe = interp.params
    central = pmap.central()
    ep = central.event_model_params()
    K_event = np.asarray(pe.K, float)
    first = _first_events(log.cylinder, n_cyl)
    ses = [_std_errors_K(p) for row in pmap.points for p in row]
    se0 = None
    if all(v is not None for v in ses):
        grid = np.asarray(ses, float).reshape(len(pmap.points), len(pmap.points[0]), n_cyl)
        blended, _ = interpolate_values(pmap, grid, float(log.speed_rpm[0]), float(load[0]))
        se0 = np.asarray(blended)[0]
    mixture = mass_mixture_taps(log, central, delay, "known-input", c_event=np.asarray(pe.c, float),
                                K_event=K_event)
    c = np.asarray(pe.c, float) if mixture.taps is None else mixture.taps
    est, exhausting, result = _run(log, ocfg, ep, period_s=period_s, c=c,
                                   time_constant_s=np.asarray(pe.time_constant_s, float), delay_events=delay,
                                   K_event=K_event, K0=K_event[first, np.arange(n_cyl)], se_K=se0,
                                   discretisation=central.discretisation, max_delay_events=max_delay_events)
    if warn:
        warn_outliers(result, log, n_cyl, 0.0, pmap)
        warn_mean_afr(log, ep._replace(K=jnp.asarray(np.asarray(pe.K, float))))
    return Estimate(est, exhausting, result, model, report, "known-input")

