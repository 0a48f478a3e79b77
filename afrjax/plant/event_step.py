"""The event model one event at a time, for loops that decide their inputs as they go.

:func:`afrjax.plant.event_model.simulate` needs the whole log's inputs up front. A closed
loop (:mod:`afrjax.control`) decides each cycle's inputs from the readings before it, so it
needs the model as a step: the state :class:`EventState` holds the last cylinder A/F values
and the sensor's output, :func:`event_step` advances it by one exhaust event. The maths is
that of :func:`~afrjax.plant.event_model.simulate` (eqs. 1-12, sign-corrected Tustin or zoh,
the fractional delay interpolated between whole events):

``u(k) = sum_j c_j L(k - j + 1)``; ``y(k) = pole y(k-1) + b0 u(k-d) + b1 u(k-d-1)`` with
``u(k-d) = (1-f) u(k-i) + f u(k-i-1)``, ``d = i + f``.

:func:`event_init` starts it in the periodic steady state of one cycle's A/F, as
``simulate(initial="periodic")`` does, so stepping through a log gives ``simulate``'s trace.
:func:`event_init` / :func:`event_step` are the init/step pair; :class:`EventCyclePlant` is
the cycle-plant protocol over them (:mod:`afrjax.plant.cycle_plant`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dataclasses import dataclass

from .airflow import air_charge_mg, event_period_s
from .event_model import EventInputs, EventModelParams, periodic_steady_state
from .firing_order import FiringOrder
from .sensor import check_discretisation, delayed_drive, sensor_kernel


class EventState(NamedTuple):
    """State of the event model between events (a pytree).

    **Fields:** ``afr_history``: shape (n_history,), the A/F of the cylinders that exhausted
    at the last events, oldest first (the newest last); ``afr_sensor``: the sensor's output
    at the last event [A/F].
    """

    afr_history: jax.Array
    afr_sensor: jax.Array


def history_events(n_taps: int, max_delay_events: int) -> int:
    """Events of A/F history :func:`event_step` needs: ``n_taps + max_delay_events + 2``."""
    return n_taps + max_delay_events + 2


def event_init(params: EventModelParams, cycle_inputs: EventInputs, *,
                        discretisation: str = "zoh", max_delay_events: int = 12) -> EventState:
    """The periodic steady state of one cycle's inputs, as the state before its first event.

    **Arguments:** ``cycle_inputs``: :class:`~afrjax.plant.event_model.EventInputs`, each
    field shape (n_cyl,), the events of phases 0..n_cyl-1 (the next event is phase 0).

    **Returns:** :class:`EventState`: history ``L(-n), ..., L(-1)`` repeating the cycle's A/F,
    the sensor at event -1 of the steady state.
    """
    n_cyl = cycle_inputs.cylinder.shape[-1]
    n_hist = history_events(params.c.shape[-1], max_delay_events)
    ss = periodic_steady_state(params, cycle_inputs, discretisation=discretisation)
    history = ss.afr_cylinder[jnp.mod(jnp.arange(-n_hist, 0), n_cyl)]
    return EventState(history, ss.afr_sensor[n_cyl - 1])


def event_step(params: EventModelParams, state: EventState, afr_cylinder, speed_rpm, *,
               discretisation: str = "zoh", max_delay_events: int = 12):
    """Advance the event model by one exhaust event.

    **Arguments:** ``state``: :class:`EventState` (from :func:`event_init` or a
    previous step, with the same ``max_delay_events``); ``afr_cylinder``: scalar, the A/F
    of the cylinder exhausting at this event (``m_ac / m_f``); ``speed_rpm``: the event's
    speed (sets the period of the lag); ``discretisation``, ``max_delay_events``: static.

    **Returns:** ``(state, (afr_mix, afr_sensor))``: the junction mixture and the
    noise-free sensor output at this event.
    """
    check_discretisation(discretisation)
    c = params.c
    n_taps = c.shape[-1]
    n_cyl = params.K.shape[-1]
    hist = jnp.concatenate([state.afr_history[1:], jnp.asarray(afr_cylinder)[None]])
    n_hist = hist.shape[0]
    j = jnp.arange(n_taps)

    def mix(m):  # u(k - m) = sum_j c_j L(k - m - j); hist[-1] = L(k)
        return jnp.sum(c * hist[n_hist - 1 - m - j])

    kernel = sensor_kernel(params.time_constant_s, params.delay_events, event_period_s(speed_rpm, n_cyl),
                           discretisation=discretisation, max_delay_events=max_delay_events)
    y = kernel.pole * state.afr_sensor + delayed_drive(kernel, mix)
    return EventState(hist, y), (mix(0), y)


def simulate_steps(params: EventModelParams, inputs: EventInputs, *, discretisation: str = "zoh",
                   max_delay_events: int = 12):
    """:func:`event_step` scanned over a log (from the first cycle's periodic steady state).

    **Returns:** ``(afr_mix, afr_sensor)``, each shape (n_events,); equal to
    :func:`~afrjax.plant.event_model.simulate`'s.
    """
    from .event_model import _first_cycle, cylinder_afr

    n_cyl = params.K.shape[-1]
    state = event_init(params, _first_cycle(inputs, n_cyl), discretisation=discretisation,
                                max_delay_events=max_delay_events)

    def step(s, xs):
        return event_step(params, s, *xs, discretisation=discretisation,
                          max_delay_events=max_delay_events)

    _, (mix, y) = jax.lax.scan(step, state, (cylinder_afr(params, inputs), inputs.speed_rpm))
    return mix, y


class EventPlant(NamedTuple):
    """The event model as a plant: ``params`` (:class:`~afrjax.plant.event_model.
    EventModelParams`, injector deviations folded into ``K``) and ``noise_std`` [A/F]."""

    params: EventModelParams
    noise_std: jax.Array


@dataclass(frozen=True)
class EventCyclePlant:
    """The event model as a cycle plant (see :mod:`afrjax.plant.cycle_plant`); params:
    :class:`EventPlant`. Static and hashable. The event model has no charge scatter."""

    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    discretisation: str = "zoh"
    max_delay_events: int = 12

    def charge(self, plant: EventPlant, ivo_duration_deg, fuel_mg, speed_rpm, scatter):
        """Air (eq. 9 with ``K``) and fuel of one cycle's phases; ``scatter`` is unused."""
        p = plant.params
        cyl = FiringOrder(self.firing_order).cylinder_of_phase
        air = air_charge_mg(ivo_duration_deg, p.K[cyl], p.airflow_coeffs, speed_rpm,
                            p.airflow_speed_rpm, len(cyl))
        return air, fuel_mg

    def init(self, plant: EventPlant, ivo_duration_deg, fuel_mg, speed_rpm, scatter) -> EventState:
        """:func:`event_init` on one cycle's commands (phase order)."""
        cyl = FiringOrder(self.firing_order).cylinder_of_phase
        dtype = jnp.result_type(fuel_mg)
        cycle = EventInputs(jnp.asarray(cyl, jnp.int32), ivo_duration_deg, fuel_mg,
                            jnp.full((len(cyl),), speed_rpm, dtype))
        return event_init(plant.params, cycle, discretisation=self.discretisation,
                          max_delay_events=self.max_delay_events)

    def step(self, plant: EventPlant, state: EventState, air_mg, fuel_mg, speed_rpm, noise):
        """``n_cyl`` events of cycle ``c`` (:func:`event_step`); ``air_mg``, ``fuel_mg``: shape
        (3, n_cyl), cycles ``c-1, c, c+1`` (only ``c`` is used). **Returns:** ``(state,
        readings (n_cyl,))`` with ``noise_std`` times ``noise``."""
        step = lambda st, L_q: event_step(plant.params, st, L_q, speed_rpm, discretisation=self.discretisation,
                                          max_delay_events=self.max_delay_events)
        state, (_, clean) = jax.lax.scan(step, state, air_mg[1] / fuel_mg[1])
        return state, clean + plant.noise_std * noise.astype(clean.dtype)
