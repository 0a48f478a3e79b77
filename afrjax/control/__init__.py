"""Closed-loop cylinder balancing and imbalance diagnosis (beyond the paper).

- :mod:`.balance` -- the controller: per-cylinder integral action with anti-windup and
  limits, corrections that sum to zero, a global lambda loop; fuel trims or valve durations
  (on either side of the air-flow peak, never across it).
- :mod:`.closed_loop` -- plant (reference engine or event model), observer and controller
  in one ``lax.scan`` over cycles; ``jit``/``vmap``/``grad``.
- :mod:`.problem` -- a closed loop as one object, its runs and scores (built from the
  config by :mod:`afrjax.workflows.models`).
- :mod:`.diagnosis` -- the imbalance monitor and its rates.
"""
from .balance import (ACTUATORS, BalanceGains, BalanceLimits, BalanceState, ValveSides,
                      balance_step, commands, fuel_limits, balance_init, make_gains,
                      project_sum_zero, relative_imbalance, solve_ivo, valve_limits, valve_sides)
from ..plant.event_step import EventPlant
from .closed_loop import LoopInputs, LoopSettings, LoopTrace, closed_loop
from .problem import (BalanceProblem, BalanceSummary, check_balance_observable, deviations,
                      format_summary, run_balance, run_batch, summarise)

__all__ = [
    "ACTUATORS", "BalanceGains", "BalanceLimits", "BalanceProblem", "BalanceState",
    "BalanceSummary", "EventPlant", "LoopInputs", "LoopSettings", "LoopTrace", "ValveSides",
    "balance_step", "check_balance_observable", "closed_loop", "commands",
    "deviations", "format_summary", "fuel_limits", "balance_init", "make_gains",
    "project_sum_zero", "relative_imbalance", "run_balance", "run_batch", "solve_ivo",
    "summarise", "valve_limits", "valve_sides",
]
