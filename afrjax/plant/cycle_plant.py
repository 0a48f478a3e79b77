"""The step protocol: a plant stepped one engine cycle at a time, as the closed loop runs it.

Every stateful piece of afrjax is an init/step pair of pure functions with one shape:
``<x>_init(params, ...) -> state`` and ``<x>_step(params, state, ...) -> (state, output)``
(the event model :func:`~afrjax.plant.event_step.event_init` /
:func:`~afrjax.plant.event_step.event_step`, the reference engine
:func:`~afrjax.plant.engine_model.engine_init` / :func:`~afrjax.plant.engine_model.engine_step`,
the known-input observer :func:`~afrjax.observer.known_inputs.known_input_init` /
:func:`~afrjax.observer.known_inputs.known_input_step`, the controller
:func:`~afrjax.control.balance.balance_init` / :func:`~afrjax.control.balance.balance_step`).

A :class:`CyclePlant` wraps a plant's pair for whole engine cycles: a static, hashable
object (its shape-defining settings) whose methods take the plant's parameters (a pytree
that may carry ``vmap`` axes) first. :class:`~afrjax.plant.engine_model.EngineCyclePlant`
and :class:`~afrjax.plant.event_step.EventCyclePlant` implement it.
"""
from __future__ import annotations

from typing import Any, Protocol


class CyclePlant(Protocol):
    """A plant stepped per engine cycle. All arrays in phase order (see
    :class:`~afrjax.plant.firing_order.FiringOrder`)."""

    firing_order: tuple[int, ...]

    def charge(self, params, ivo_duration_deg, fuel_mg, speed_rpm, scatter):
        """``(air_mg, fuel_mg)``, shape (n_cyl,): what a cycle's commands put in each cylinder;
        ``scatter``: standard-normal draws of the charge scatter (0: none)."""

    def init(self, params, ivo_duration_deg, fuel_mg, speed_rpm, scatter) -> Any:
        """The plant's state in periodic steady state on one cycle's commands."""

    def step(self, params, state, air_mg, fuel_mg, speed_rpm, noise) -> tuple[Any, Any]:
        """One cycle ``c``: ``air_mg``, ``fuel_mg`` shape (3, n_cyl) for cycles ``c-1, c,
        c+1``; ``noise`` shape (n_cyl,), standard normal. Returns ``(state, readings)``,
        readings shape (n_cyl,) [A/F]."""
