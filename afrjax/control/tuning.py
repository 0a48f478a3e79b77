"""Tuning the controller's gains by gradient through the whole closed loop (optax).

The cost of a scenario is the mean squared relative deviation of every cylinder's
scatter-free A/F from the target, ``mean_{c, i} (L_i(c) / L_target - 1)^2`` (both the
imbalance and the mean's error, so the balancing and the lambda loop are tuned together),
averaged over a few engines / seeds (common random numbers: the same keys at every step).
The closed loop -- plant, observer, controller -- is differentiable, so
``jax.value_and_grad`` gives the cost's gradient with respect to the gains; Adam steps on
their logarithms keep them positive. Gains that start at zero stay at zero.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .balance import BalanceGains
from .closed_loop import LoopTrace, closed_loop
from .problem import BalanceProblem


def imbalance_cost(trace: LoopTrace, target_afr):
    """Mean squared relative deviation from the target [%^2] over cycles, cylinders, engines."""
    return 1e4 * jnp.mean((trace.afr_expected / target_afr - 1.0) ** 2)


class TuneResult(NamedTuple):
    """``gains`` (the tuned :class:`~afrjax.control.balance.BalanceGains`), ``cost``: shape
    (steps + 1,), the cost before each step and after the last [%^2]; ``history``: the gains
    at each of those points (each field shape (steps + 1,))."""

    gains: BalanceGains
    cost: np.ndarray
    history: BalanceGains


class Cost(NamedTuple):
    """A scenario's cost: ``value(gains)`` and ``value_and_grad(gains)``, both jit-compiled."""

    value: object
    value_and_grad: object


def cost_function(problem: BalanceProblem, keys: jax.Array, plant_params=None, plant_axes=None) -> Cost:
    """The cost of the problem over ``keys`` (one engine each) as a function of the gains.

    **Arguments:** ``keys``: shape (n_engines, 2); ``plant_params``, ``plant_axes``: batched
    plant parameters and their ``vmap`` axes (default: the problem's, shared).
    **Returns:** :class:`Cost`.
    """
    plant = problem.plant_params if plant_params is None else plant_params
    settings = problem.settings
    run = lambda p, g, k: closed_loop(p, problem.observer, g, problem.limits, problem.inputs, k,
                                      settings=settings)

    def cost(gains):
        trace = jax.vmap(run, in_axes=(plant_axes, None, 0))(plant, gains, keys)
        return imbalance_cost(trace, problem.inputs.target_afr)

    return Cost(jax.jit(cost), jax.jit(jax.value_and_grad(cost)))


def tune_gains(problem: BalanceProblem, keys: jax.Array, *, steps: int = 20,
               learning_rate: float = 0.1, gains: BalanceGains | None = None,
               cost: Cost | None = None) -> TuneResult:
    """Adam on the log-gains, minimising :func:`imbalance_cost` over ``keys``.

    **Arguments:** ``keys``: shape (n_engines, 2), the scenario's seeds; ``steps``;
    ``learning_rate`` (of the log-gains); ``gains``: the start (default the problem's);
    ``cost``: a :func:`cost_function` of the same problem and keys to reuse (compiled).

    **Returns:** :class:`TuneResult` (the gains with the lowest cost seen).
    """
    start = problem.gains if gains is None else gains
    cost = cost if cost is not None else cost_function(problem, keys)
    tmap = jax.tree_util.tree_map
    active = tmap(lambda g: jnp.asarray(g) > 0, start)
    to_gains = lambda log: tmap(lambda x, a, g: jnp.where(a, jnp.exp(x), g), log, active, start)
    log = tmap(lambda g, a: jnp.where(a, jnp.log(jnp.where(a, g, 1.0)), 0.0), start, active)
    opt = optax.adam(learning_rate)
    state = opt.init(log)
    costs, history = [], []
    for _ in range(steps):
        g = to_gains(log)
        value, grad = cost.value_and_grad(g)
        grad_log = tmap(lambda d, x, a: jnp.where(a, d * x, 0.0), grad, g, active)  # chain rule
        costs.append(float(value))
        history.append(g)
        updates, state = opt.update(grad_log, state, log)
        log = optax.apply_updates(log, updates)
    costs.append(float(cost.value(to_gains(log))))
    history.append(to_gains(log))
    best = int(np.argmin(costs))
    hist = tmap(lambda *x: np.asarray(jnp.stack(x)), *history)
    return TuneResult(history[best], np.asarray(costs), hist)
