"""Closed-loop cylinder balancing and imbalance diagnosis (beyond the paper).

- :mod:`.balance` -- the controller: per-cylinder integral action with anti-windup and
  limits, corrections that sum to zero, a global lambda loop; fuel trims or valve durations
  (on either side of the air-flow peak, never across it).
- :mod:`.closed_loop` -- plant (reference engine or event model), observer and controller
  in one ``lax.scan`` over cycles; ``jit``/``vmap``/``grad``.
- :mod:`.problem` -- from the config to a closed loop, and its scores.
"""
from .balance import (ACTUATORS, BalanceGains, BalanceLimits, BalanceState, ValveSides,
                      balance_step, commands, fuel_limits, balance_init, make_gains,
                      project_sum_zero, relative_imbalance, solve_ivo, valve_limits, valve_sides)
from ..plant.event_step import EventPlant
from .closed_loop import LoopInputs, LoopSettings, LoopTrace, closed_loop
from .problem import (BalanceProblem, BalanceSummary, balance_problem, base_fuel_mg, deviations,
                      format_summary, run_balance, run_batch, summarise, target_afr)

__all__ = [
    "ACTUATORS", "BalanceGains", "BalanceLimits", "BalanceProblem", "BalanceState",
    "BalanceSummary", "EventPlant", "LoopInputs", "LoopSettings", "LoopTrace", "ValveSides",
    "balance_problem", "balance_step", "base_fuel_mg", "closed_loop", "commands",
    "deviations", "format_summary", "fuel_limits", "balance_init", "make_gains",
    "project_sum_zero", "relative_imbalance", "run_balance", "run_batch", "solve_ivo",
    "summarise", "target_afr", "valve_limits", "valve_sides",
]
