"""Several sensor samples per exhaust event: the multi-rate augmented observer.

A log may carry more than one reading per event (``afr_sensor`` at ``sample_phase_deg``,
``afr_sensor_2`` at ``sample_phase_deg_2``, ...: a high-rate trace read at several crank
angles). A reading taken ``phase`` after the exhaust BDC sees the delay
``d - phase / (720 / n_cyl)`` (:func:`~afrjax.plant.sensor.event_delay`, as both plants
sample). The state holds the cylinders' A/F and one lag state per sampling phase
(``n_cyl + m``); each lag state follows its own delayed drive of the same cylinder states.

The filter is :func:`~afrjax.observer.kalman.kalman_filter` over the ``m`` readings of each
event in turn: the event's transition with the first, the identity with the others. For a
diagonal sensor noise these sequential scalar updates are the vector update of the event.
The process noise enters with the first reading of each event, as a per-state variance
(``q_event`` of shape (n_steps, n_state)); ``model.Q`` is zero.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..errors import AfrjaxError
from ..plant.airflow import event_period_s
from ..plant.firing_order import FiringOrder
from ..plant.sensor import check_discretisation, sensor_kernel
from .models import ObserverModel, _sensor_row, cyclic_shift, fold_taps


def make_multirate_model(params, period_s, firing_order, seen_delays, *, discretisation: str = "zoh",
                         r=4e-4) -> ObserverModel:
    """The multi-rate augmented model (module doc).

    **Arguments:** ``params``: :class:`~afrjax.plant.event_model.EventModelParams` (``c``,
    ``time_constant_s``); ``period_s``: the event period [s]; ``seen_delays``: shape (m,),
    the delay each of an event's readings sees [events]; ``r``: sensor-noise variance.

    **Returns:** :class:`~afrjax.observer.models.ObserverModel` with ``m`` phases (one per
    reading of an event): ``F[0]`` the event's transition, ``F[j > 0] = I``; ``H[j]`` picks
    lag state ``j``; ``Q = 0``.
    """
    check_discretisation(discretisation)
    order = FiringOrder.of(firing_order)
    n_cyl = order.n_cyl
    c = jnp.asarray(params.c)
    dtype = jnp.result_type(c.dtype, jnp.asarray(params.time_constant_s).dtype)
    seen = jnp.atleast_1d(jnp.asarray(seen_delays, dtype))
    m = seen.shape[0]
    n = n_cyl + m
    taps = jnp.broadcast_to(fold_taps(c, n_cyl).astype(dtype), (n_cyl, n_cyl))
    exhausting = int(order.cylinder_of_phase[0])
    F = jnp.zeros((n, n), dtype).at[:n_cyl, :n_cyl].set(cyclic_shift(n_cyl, dtype))
    for j in range(m):
        kernel = sensor_kernel(params.time_constant_s, seen[j], period_s, discretisation=discretisation,
                               max_delay_events=None)
        F = F.at[n_cyl + j, :n_cyl].set(_sensor_row(taps, exhausting, order, kernel))
        F = F.at[n_cyl + j, n_cyl + j].set(kernel.pole)
    Fs = jnp.stack([F] + [jnp.eye(n, dtype=dtype)] * (m - 1))
    Hs = jnp.stack([jnp.zeros(n, dtype).at[n_cyl + j].set(1.0) for j in range(m)])
    return ObserverModel(Fs, Hs, jnp.zeros((n, n), dtype), jnp.asarray(r, dtype))


def readings(log) -> tuple[np.ndarray, np.ndarray]:
    """``(afr, phase_deg)`` of every reading, each shape (n_events, m): ``afr_sensor`` at
    ``sample_phase_deg`` first, then ``afr_sensor_2 ...``."""
    y = np.asarray(log.afr_sensor, float)[:, None]
    ph = log.phase_deg()[:, None]
    if log.extra_afr_sensor is not None:
        y = np.concatenate([y, np.asarray(log.extra_afr_sensor, float)], axis=1)
        ph = np.concatenate([ph, np.asarray(log.extra_phase_deg, float)], axis=1)
    return y, ph


def multirate_inputs(log, params, *, q: float, q_sensor: float, q_step: float, common_steps: str = "common"):
    """The flattened readings, phase indices and per-step variances for :func:`kalman_filter`.

    The process noise (``q`` on the cylinders, ``q_sensor`` on the lag states) and the
    input-step boosts (:func:`~afrjax.observer.estimate.step_variance`, ``q_step``, placed
    by the reading with the shortest delay, which sees a change first) go to the event's
    first reading.

    **Returns:** ``(y, phase, q_steps, seen_delays)``: shapes (n_events * m,), (n_events *
    m,), (n_events * m, n_cyl + m), (m,); ``q_steps`` is (n_events * m, n_cyl + m, n_cyl +
    m), full covariances, where the log has a step common to all cylinders.
    """
    from .estimate import log_step_variance

    y, ph = readings(log)
    if not all(np.allclose(ph[:, j], ph[0, j]) for j in range(ph.shape[1])) or not np.allclose(
            log.speed_rpm, log.speed_rpm[0]):
        raise AfrjaxError(f"{log.source}: several readings per event need one speed and one phase per "
                          f"reading column over the log")
    n_ev, m = y.shape
    n_cyl = log.n_cyl
    period = float(event_period_s(log.speed_rpm[0], n_cyl))
    seen = np.asarray(params.delay_events_at(period, ph[0]), float)
    steps = log_step_variance(log, float(np.min(seen)), n_cyl, q_step, common_steps)
    n = n_cyl + m
    base = np.r_[np.full(n_cyl, q), np.full(m, q_sensor)]
    phase = np.tile(np.arange(m, dtype=np.int32), n_ev)
    if steps.ndim == 2:
        q_steps = np.zeros((n_ev, m, n))
        q_steps[:, 0] = base
        q_steps[:, 0, :n_cyl] += steps
        return y.reshape(-1), phase, q_steps.reshape(n_ev * m, n), seen
    q_steps = np.zeros((n_ev, m, n, n))
    q_steps[:, 0, np.arange(n), np.arange(n)] = base
    q_steps[:, 0, :n_cyl, :n_cyl] += steps
    return y.reshape(-1), phase, q_steps.reshape(n_ev * m, n, n), seen


def last_reading_means(mean, m: int):
    """The state after each event's last reading, shape (n_events, n_state), from the
    flattened filter means (n_events * m, n_state)."""
    return jnp.asarray(mean)[m - 1::m]


__all__ = ["make_multirate_model", "multirate_inputs", "readings", "last_reading_means"]
