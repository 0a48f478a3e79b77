"""An observer that knows what the commands did: cylinder A/F at base commands as the state.

The cyclic models of :mod:`afrjax.observer.models` hold the last ``n_cyl`` exhaust A/F
values and fold older taps (and, with a sensor delay, older mixtures) onto the same
cylinders' newer values. That is exact in periodic steady state. When the commands change
every cycle (a balancing controller), the folded taps see the new value where the sensor
still sees the old one, and the filter does not know by how much a cylinder's A/F moved:
:func:`~afrjax.observer.estimate.estimate_log` only inflates the covariance where inputs
change (``q_step``), which, with inputs changing every cycle, keeps the estimate from
settling (in the tests, durations drawn anew every cycle on the noise-free event model:
the cyclic filter ends 17 % off, this observer within 1e-6).

Here the state is ``z = [x_1, ..., x_n, y]``: ``x_i`` the A/F cylinder ``i`` would have at
the **base commands** (constant but for drift: the engine's own imbalance), cylinder order,
and the sensor state ``y``. The A/F of the cylinder exhausting at event ``e`` is
``L(e) = x_cyl(e) s(e)`` with ``s(e)`` the known relative effect of that cycle's commands,
``s = (m_dot(d) / m_f) / (m_dot(d_base) / m_f,base)`` (``K_i`` and injector deviations
cancel in it). The event model (:mod:`afrjax.plant.event_model`) is then linear in ``x``
with a sensor row that changes from event to event:

``y(k) = pole y(k-1) + sum_m w_m sum_j c_j x_cyl(k-m-j) s(k-m-j)``, ``m = i, i+1, i+2``
(the fractional delay ``d = i + f``: ``w = (b0 (1-f), b0 f + b1 (1-f), b1 f)``),

computed from a history of the last events' ``s`` -- no folding, every tap on its own
event. In periodic steady state at the base commands it is the augmented model.
:func:`known_input_step` runs one event through :func:`afrjax.observer.kalman.filter_step`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..plant.event_model import EventModelParams
from ..plant.event_step import history_events
from ..plant.firing_order import FiringOrder
from ..plant.sensor import SensorKernel, sensor_kernel
from ..plant.sensor import sensor_row
from .kalman import FilterInit, StepResult, filter_step
from .models import ObserverModel


class KnownInputObserver(NamedTuple):
    """Settings of the known-input observer (a pytree).

    **Fields:** ``params``: :class:`~afrjax.plant.event_model.EventModelParams` (its ``c``,
    ``time_constant_s`` and ``delay_events``; identified or effective taps); ``q``:
    process-noise variance of each cylinder's base A/F [(A/F)^2 per event]; ``r``: sensor
    noise variance [(A/F)^2]; ``q_sensor``: of the sensor state; ``p0``: initial variance.
    """

    params: EventModelParams
    q: jax.Array
    r: jax.Array
    q_sensor: jax.Array
    p0: jax.Array


class KnownInputState(NamedTuple):
    """``filter``: :class:`~afrjax.observer.kalman.FilterInit` of ``[x_1..x_n, y]``;
    ``effect_history``: shape (n_history,), ``s`` of the last events, oldest first."""

    filter: FilterInit
    effect_history: jax.Array


def known_input_init(obs: KnownInputObserver, afr_level, afr_sensor, n_cyl: int, *,
                              max_delay_events: int = 12) -> KnownInputState:
    """Every cylinder at ``afr_level``, the sensor state at ``afr_sensor``, ``s = 1`` before.

    **Returns:** :class:`KnownInputState` (covariance ``p0 I``).
    """
    dtype = jnp.result_type(obs.params.c)
    mean = jnp.concatenate([jnp.full((n_cyl,), afr_level, dtype), jnp.asarray(afr_sensor, dtype)[None]])
    return KnownInputState(FilterInit(mean, obs.p0 * jnp.eye(n_cyl + 1, dtype=dtype)),
                           initial_effect_history(np.shape(obs.params.c)[-1], max_delay_events, dtype))


def initial_effect_history(n_taps: int, max_delay_events: int, dtype):
    """``s = 1`` for the events before the first (no charge effect yet), shape
    (:func:`~afrjax.plant.event_step.history_events`,); made on the host (no program)."""
    return jnp.asarray(np.ones(history_events(n_taps, max_delay_events)), dtype)


def known_input_row(c, effect_history, phase, kernel: SensorKernel, firing_order):
    """The row ``h`` with ``y(k) = pole y(k-1) + h . x`` at an event of phase ``phase``.

    :func:`afrjax.plant.sensor.sensor_row` with ``u(k-m) = sum_j c_j x_cyl(k-m-j) s(k-m-j)``.

    **Arguments:** ``c``: shape (n_taps,), or (M, n_taps): the taps of the mixtures at events
    ``k, k-1, ..., k-M+1`` (mixing by mass, each mixture its own,
    :func:`afrjax.observer.models.event_mixture_taps`; a larger index takes the last row);
    ``effect_history``: shape (n_history,), ``s`` of
    the events up to and including this one (newest last); ``phase``: position in the
    firing order of the cylinder exhausting now (may be traced); ``kernel``: the sensor at
    this event (scalar fields). **Returns:** shape (n_cyl,).
    """
    order = FiringOrder.of(firing_order)
    cyl_of_phase = jnp.asarray(order.cylinder_of_phase)
    n_cyl = order.n_cyl
    j = jnp.arange(c.shape[-1])
    newest = effect_history.shape[0] - 1

    def row_back(m):  # u(k - m) as a row on x
        back = m + j  # events back from k
        cyl = cyl_of_phase[jnp.mod(phase - back, n_cyl)]
        taps = c if c.ndim == 1 else c[jnp.minimum(m, c.shape[0] - 1)]
        return jnp.zeros((n_cyl,), effect_history.dtype).at[cyl].add(taps * effect_history[newest - back])

    return sensor_row(kernel, row_back)


def known_input_step(obs: KnownInputObserver, state: KnownInputState, afr_sensor, effect,
                     phase, period_s, *, firing_order, discretisation: str = "zoh",
                     max_delay_events: int = 12) -> tuple[KnownInputState, StepResult]:
    """One exhaust event: push ``s``, build this event's model, one Kalman step.

    **Arguments:** ``afr_sensor``: the reading (NaN = missing); ``effect``: ``s`` of the
    exhausting cylinder's cycle; ``phase``: position in the firing order of the exhausting
    cylinder (int, may be traced); ``period_s``: the event period; the rest static.

    **Returns:** ``(state, StepResult)``; ``state.filter.mean[:n_cyl]`` are the cylinders'
    A/F at base commands, cylinder order.
    """
    p = obs.params
    n_cyl = len(firing_order)
    hist = jnp.concatenate([state.effect_history[1:], jnp.asarray(effect, state.effect_history.dtype)[None]])
    kernel = sensor_kernel(p.time_constant_s, p.delay_events, period_s,
                           discretisation=discretisation, max_delay_events=max_delay_events)
    pole = kernel.pole
    h = known_input_row(p.c, hist, phase, kernel, firing_order)
    n = n_cyl + 1
    dtype = h.dtype
    F = jnp.eye(n, dtype=dtype).at[n_cyl, :n_cyl].set(h).at[n_cyl, n_cyl].set(pole)
    H = jnp.zeros((n,), dtype).at[n_cyl].set(1.0)
    Q = jnp.diag(jnp.concatenate([jnp.full((n_cyl,), obs.q, dtype), jnp.asarray(obs.q_sensor, dtype)[None]]))
    model = ObserverModel(F[None], H[None], Q, jnp.asarray(obs.r, dtype))
    res = filter_step(model, state.filter, afr_sensor, 0)
    return KnownInputState(res.state, hist), res
