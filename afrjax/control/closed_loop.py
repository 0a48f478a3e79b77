"""The closed loop: plant, observer and controller in one ``lax.scan`` over engine cycles.

One scan step is one engine cycle ``c`` (``n_cyl`` exhaust events, phase order):

1. **plant**: one step of the :class:`~afrjax.plant.cycle_plant.CyclePlant` in
   ``settings.plant`` -- the reference engine's window of cycle ``c``
   (:func:`afrjax.plant.engine_model.engine_step`, which needs the air and fuel of cycles
   ``c-1, c, c+1``), or ``n_cyl`` steps of the event model
   (:func:`afrjax.plant.event_step.event_step`); the readings get sensor noise.
2. **observer**: ``n_cyl`` Kalman steps of the known-input observer
   (:func:`afrjax.observer.known_inputs.known_input_step`), one per event: its state is
   each cylinder's A/F at the base commands, and it is told the known effect of every
   event's commands (the nominal A/F ``m_dot(d) / m_f`` relative to the base's: ``K_i`` and
   injector deviations cancel in it). The cyclic observers of :mod:`afrjax.observer.models`
   fold old events onto new ones, which biases them while the commands move (see
   :mod:`afrjax.observer.known_inputs`).
3. **controller** (:func:`afrjax.control.balance.balance_step`, from ``start_cycle`` on):
   each cylinder's base A/F times the effect of the commands already decided for cycle
   ``c+1`` is its predicted A/F; the controller balances those and runs the global lambda
   loop on the cycle's mean reading.
4. **commands** of cycle ``c+2`` from the controller's state
   (:func:`afrjax.control.balance.commands`).

**Timing.** The commands of cycle ``c+2`` are decided after the reading of event
``n_cyl c + n_cyl - 1`` (the last of cycle ``c``): the engine's window ``c+1`` already needs
cycle ``c+2``'s first exhaust pulse, and cycle ``c+2``'s intake strokes begin 180 deg CA
later. A correction therefore reaches the exhaust ``n_cyl + 1`` to ``2 n_cyl`` events after
the last reading it used (5 to 8 events for 4 cylinders), and the sensor sees it a further
``delay_events`` plus its lag later. The controller does not count that delay twice: it
acts on the prediction for the cycle already decided (a Smith-predictor form), so its
integral gain can be near 1 for the part the commands explain.

Before cycle 0 the plant runs in periodic steady state on the base commands (the
engine's ``warmup_cycles``; the event model's closed form); the observer starts at cycle 0
from the mean of that cycle's readings. With zero gains the loop is the open-loop plant
(:func:`~afrjax.plant.engine_model.simulate_engine` on the same draws).

Everything is ``jit``-compiled with :class:`LoopSettings` static, ``vmap``-able over
engines (plant parameters, inputs, keys) and differentiable in the gains.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..observer.known_inputs import KnownInputObserver, known_input_init, known_input_step
from ..plant.airflow import airflow_kg_h, event_period_s
from ..plant.cycle_plant import CyclePlant
from ..plant.engine_model import EngineCyclePlant
from ..plant.event_step import EventPlant
from ..plant.firing_order import FiringOrder
from .balance import BalanceGains, BalanceLimits, balance_init, balance_step, check_actuator, commands

__all__ = ["LoopInputs", "LoopSettings", "LoopTrace", "closed_loop"]


@dataclass(frozen=True)
class LoopSettings:
    """Static settings of a closed loop (hashable, for ``jit``).

    **Fields:** ``plant``: the :class:`~afrjax.plant.cycle_plant.CyclePlant` (the reference
    engine :class:`~afrjax.plant.engine_model.EngineCyclePlant` with its grid, or the event
    model :class:`~afrjax.plant.event_step.EventCyclePlant` with its discretisation);
    ``actuator``: ``"fuel"`` or ``"valve"``; ``firing_order``; ``n_cycles``;
    ``start_cycle``: the first cycle whose readings update the controller (the observer
    converges before); ``observer_discretisation``: the observer's; ``max_delay_events``:
    the bound of its delay; ``newton_steps``: of the valve's inversion.
    """

    plant: CyclePlant = EngineCyclePlant()
    actuator: str = "fuel"
    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    n_cycles: int = 60
    start_cycle: int = 6
    observer_discretisation: str = "zoh"
    max_delay_events: int = 12
    newton_steps: int = 4

    @property
    def n_cyl(self) -> int:
        return len(self.firing_order)


class LoopInputs(NamedTuple):
    """Per-engine inputs of the loop (a pytree; cylinder order).

    **Fields:** ``base_ivo_deg``, ``base_fuel_mg``: shape (n_cyl,), the base commands;
    ``speed_rpm``: the (constant) speed; ``target_afr``; ``min_deg``, ``max_deg``: shape
    (n_cyl,), the valve durations allowed (:class:`~afrjax.control.balance.ValveSides`;
    unused by the fuel actuator); ``airflow_coeffs``: shape (4,), the cubic the controller
    and the observer's command effects use.
    """

    base_ivo_deg: jax.Array
    base_fuel_mg: jax.Array
    speed_rpm: jax.Array
    target_afr: jax.Array
    min_deg: jax.Array
    max_deg: jax.Array
    airflow_coeffs: jax.Array


class LoopTrace(NamedTuple):
    """Per-cycle record of a closed loop, leading axis n_cycles (then any vmap axes first).

    **Fields** (cylinder order unless said): ``afr_cylinder``: (n_cycles, n_cyl), true A/F
    of each cylinder's cycle; ``afr_expected``: the same without the cycle's charge scatter
    (what the commands and the engine's deviations give); ``afr_est``: the observer's
    estimate after the cycle's readings; ``afr_est_base``: that estimate mapped back to the
    base commands (the imbalance the corrections compensate; for diagnosis);
    ``afr_sensor``: (n_cycles, n_cyl), the readings at the cycle's events, phase order;
    ``correction``: the per-cylinder corrections applied in the cycle (relative air or
    fuel, sum 0); ``lambda_correction``: (n_cycles,), the global fuel correction applied;
    ``ivo_duration_deg``, ``fuel_mg``: the commands applied.
    """

    afr_cylinder: jax.Array
    afr_expected: jax.Array
    afr_est: jax.Array
    afr_est_base: jax.Array
    afr_sensor: jax.Array
    correction: jax.Array
    lambda_correction: jax.Array
    ivo_duration_deg: jax.Array
    fuel_mg: jax.Array


class _Cmd(NamedTuple):  # the commands of one cycle (cylinder order) and why
    ivo: jax.Array
    fuel: jax.Array
    correction: jax.Array
    lambda_correction: jax.Array


def _stack(*xs):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)


def closed_loop(plant_params, observer: KnownInputObserver, gains: BalanceGains, limits: BalanceLimits,
                inputs: LoopInputs, key: jax.Array, *, settings: LoopSettings) -> LoopTrace:
    """Run plant, observer and controller for ``settings.n_cycles`` cycles.

    **Arguments:**
    - ``plant_params``: the parameters of ``settings.plant``:
      :class:`~afrjax.plant.engine_model.EngineParams` (the engine) or
      :class:`~afrjax.plant.event_step.EventPlant` (the event model).
    - ``observer``: :class:`~afrjax.observer.known_inputs.KnownInputObserver` (identified
      or effective taps, sensor lag and delay; noise settings).
    - ``gains``: :class:`~afrjax.control.balance.BalanceGains`; ``limits``:
      :class:`~afrjax.control.balance.BalanceLimits`; ``inputs``: :class:`LoopInputs`.
    - ``key``: PRNG key (charge scatter and sensor noise, as
      :func:`afrjax.plant.engine.simulate_engine_plant` splits it).
    - ``settings``: :class:`LoopSettings` (static).

    **Returns:** :class:`LoopTrace`.
    """
    plant = settings.plant
    actuator = check_actuator(settings.actuator)
    fo = settings.firing_order
    if tuple(plant.firing_order) != tuple(fo):
        raise ValueError(f"the plant's firing order {plant.firing_order} is not the loop's {fo}")
    n_cyl, n_cycles = settings.n_cyl, settings.n_cycles
    to_phase = FiringOrder(fo).cylinder_of_phase  # x_phase = x_cyl[to_phase]
    to_cyl = FiringOrder(fo).phase_of_cylinder  # x_cyl = x_phase[to_cyl]
    dtype = inputs.base_fuel_mg.dtype
    coeffs = inputs.airflow_coeffs
    speed = inputs.speed_rpm

    key_scatter, key_noise = jax.random.split(key)
    eps = jax.random.normal(key_scatter, (n_cycles, n_cyl), dtype=jnp.float32)
    eps = jnp.concatenate([eps, eps[-1:], eps[-1:]])  # after the end: the last cycle's
    noise = jax.random.normal(key_noise, (n_cycles * n_cyl,), dtype=jnp.float32).reshape(n_cycles, n_cyl)

    def actual(cmd: _Cmd, eps_c):
        """Air and fuel of a cycle (phase order); ``eps_c`` = 0: without the scatter."""
        return plant.charge(plant_params, cmd.ivo[to_phase], cmd.fuel[to_phase], speed, eps_c)

    nominal = lambda cmd: airflow_kg_h(cmd.ivo, coeffs) / cmd.fuel  # A/F up to K, injectors

    zeros = jnp.zeros((n_cyl,), dtype)
    base = _Cmd(jnp.asarray(inputs.base_ivo_deg, dtype), jnp.asarray(inputs.base_fuel_mg, dtype),
                zeros, jnp.zeros((), dtype))
    air0, fuel0 = actual(base, eps[0])
    air1, fuel1 = actual(base, eps[1])
    state0 = plant.init(plant_params, base.ivo[to_phase], base.fuel[to_phase], speed, eps[0])
    Ts = event_period_s(speed, n_cyl)
    obs_init = lambda level, y0: known_input_init(
        observer, level, y0, n_cyl, max_delay_events=settings.max_delay_events)
    obs0 = obs_init(jnp.zeros((), dtype), jnp.zeros((), dtype))
    carry0 = (state0, _stack(base, base, base), jnp.stack([air0, air0, air1]),
              jnp.stack([fuel0, fuel0, fuel1]), obs0, balance_init(n_cyl, dtype))

    def cycle(carry, xs):
        plant_state, cmds, air3, fuel3, obs, ctrl = carry
        c, eps_next, noise_c = xs
        # 1. the plant
        plant_state, y = plant.step(plant_params, plant_state, air3, fuel3, speed, noise_c)
        # 2. the observer, one event at a time, told what the commands did
        _, now, nxt = (jax.tree_util.tree_map(lambda x: x[i], cmds) for i in range(3))
        effect = lambda cmd: nominal(cmd) / nominal(base)  # cylinder order
        level = jnp.mean(y)
        obs = jax.tree_util.tree_map(lambda a, b: jnp.where(c == 0, a, b), obs_init(level, y[0]), obs)
        effect_now = effect(now)[to_phase]

        def observe(o, xs):  # one event
            y_q, s_q, q = xs
            o, _ = known_input_step(observer, o, y_q, s_q, q, Ts, firing_order=fo,
                                    discretisation=settings.observer_discretisation,
                                    max_delay_events=settings.max_delay_events)
            return o, None

        obs, _ = jax.lax.scan(observe, obs, (y, effect_now, jnp.arange(n_cyl)))
        x_base = obs.filter.mean[:n_cyl]  # each cylinder's A/F at the base commands
        est = x_base * effect(now)
        # 3. the controller, on the prediction for the cycle already decided
        pred = x_base * effect(nxt)
        ctrl, _ = balance_step(gains, limits, ctrl, pred, level, inputs.target_afr,
                               actuator=actuator, active=c >= settings.start_cycle)
        # 4. the commands of cycle c + 2
        ivo, fuel = commands(ctrl, base.ivo, base.fuel, actuator=actuator, airflow_coeffs=coeffs,
                             ivo_prev_deg=nxt.ivo, min_deg=inputs.min_deg, max_deg=inputs.max_deg,
                             newton_steps=settings.newton_steps)
        new = _Cmd(ivo, fuel, ctrl.correction, ctrl.lambda_correction)
        air_n, fuel_n = actual(new, eps_next)
        mean_air, _ = actual(now, jnp.zeros_like(eps_next))
        record = LoopTrace(
            afr_cylinder=(air3[1] / fuel3[1])[to_cyl], afr_expected=(mean_air / fuel3[1])[to_cyl],
            afr_est=est, afr_est_base=x_base, afr_sensor=y,
            correction=now.correction, lambda_correction=now.lambda_correction,
            ivo_duration_deg=now.ivo, fuel_mg=now.fuel)
        cmds = _stack(now, nxt, new)
        carry = (plant_state, cmds, jnp.stack([air3[1], air3[2], air_n]),
                 jnp.stack([fuel3[1], fuel3[2], fuel_n]), obs, ctrl)
        return carry, record

    xs = (jnp.arange(n_cycles), eps[2:], noise)
    _, trace = jax.lax.scan(cycle, carry0, xs)
    return trace
