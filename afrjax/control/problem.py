"""A closed loop as one object (plant, observer, gains, limits and inputs), its runs and scores.

:class:`BalanceProblem` holds everything :func:`~afrjax.control.closed_loop.closed_loop`
needs; :func:`afrjax.workflows.models.balance_problem_from_config` builds one from the
config (the observer's taps, lag and delay from identified parameters when given, else
from the plant itself: the event model's true parameters, or the reference engine's
effective taps, :func:`afrjax.plant.effective_taps.effective_taps`). :func:`run_balance` runs it
(compiled once per :class:`~afrjax.control.closed_loop.LoopSettings`), :func:`run_batch`
runs many engines in one call, :func:`summarise` scores a trace.

Scores (fractions, not %): ``max_dev`` = the largest ``|L_i / L_target - 1|`` over the
cylinders of the scatter-free A/F (``afr_expected``: what the commands and the engine's
deviations give; the cycle-to-cycle charge scatter is no controller's to remove);
``imbalance`` = the largest ``|L_i / mean(L) - 1|``. *Before* is cycle 0 (base commands),
*after* the worst of the last ``final_cycles`` cycles. The *settling time* is the number of
cycles after which ``max_dev`` stays within ``control.settle_tol``.
"""
from __future__ import annotations

import functools
import math
import warnings
from typing import NamedTuple

import jax
import numpy as np

from ..errors import AfrjaxWarning
from ..observer.estimate import settling_cycles
from ..observer.known_inputs import KnownInputObserver
from .balance import BalanceGains, BalanceLimits, ValveSides
from .closed_loop import LoopInputs, LoopSettings, LoopTrace, closed_loop


class BalanceProblem(NamedTuple):
    """Everything a closed loop needs (see :func:`~afrjax.control.closed_loop.closed_loop`).

    **Fields:** ``plant_params``, ``observer``, ``gains``, ``limits``, ``inputs``,
    ``settings`` (static); ``sides``: :class:`~afrjax.control.balance.ValveSides` (valve
    actuator) or None; ``observer_source``: where the observer's parameters came from.
    """

    plant_params: object
    observer: KnownInputObserver
    gains: BalanceGains
    limits: BalanceLimits
    inputs: LoopInputs
    settings: LoopSettings
    sides: ValveSides | None
    observer_source: str


def check_balance_observable(ep, discretisation: str, firing_order, speed_rpm: float) -> None:
    """Warn when the balancing observer's readings cannot see a pattern (Tustin: the
    alternating one). ``ep``: the observer's :class:`~afrjax.plant.event_model.EventModelParams`."""
    from ..observer.models import make_observer_model
    from ..observer.observability import check_observability
    from ..plant.airflow import event_period_s

    fo = tuple(int(c) for c in firing_order)
    model = make_observer_model(ep, event_period_s(speed_rpm, len(fo)), fo,
                                discretisation=discretisation)
    report = check_observability(model, fo, len(fo), warn=False,
                                 label=f"the balancing observer ({discretisation})")
    if report.message:
        warnings.warn(report.message + "; the balancing cannot correct that pattern", AfrjaxWarning,
                      stacklevel=3)


_loop = jax.jit(closed_loop, static_argnames=("settings",))


@functools.partial(jax.jit, static_argnames=("settings", "axes"))
def _loop_batch(plant_params, observer, gains, limits, inputs, keys, *, settings, axes):
    run = lambda p, o, g, l, i, k: closed_loop(p, o, g, l, i, k, settings=settings)
    return jax.vmap(run, in_axes=axes)(plant_params, observer, gains, limits, inputs, keys)


def run_balance(problem: BalanceProblem, key: jax.Array, *, gains: BalanceGains | None = None) -> LoopTrace:
    """Run one closed loop (jit-compiled, shared per settings). **Returns:** :class:`LoopTrace`."""
    return _loop(problem.plant_params, problem.observer, problem.gains if gains is None else gains,
                 problem.limits, problem.inputs, key, settings=problem.settings)


def run_batch(problem: BalanceProblem, keys: jax.Array, *, plant_params=None, plant_axes=None,
              gains: BalanceGains | None = None) -> LoopTrace:
    """Run many engines in one call: one key each, optionally batched plant parameters.

    **Arguments:** ``keys``: shape (n_engines, 2); ``plant_params``: default the problem's
    (shared); ``plant_axes``: its ``vmap`` axes (a pytree prefix, e.g. ``0`` on ``K`` and
    ``injector_deviation``, None elsewhere). **Returns:** :class:`LoopTrace` with a leading
    n_engines axis.
    """
    plant = problem.plant_params if plant_params is None else plant_params
    axes = (plant_axes, None, None, None, None, 0)
    return _loop_batch(plant, problem.observer, problem.gains if gains is None else gains,
                       problem.limits, problem.inputs, keys, settings=problem.settings,
                       axes=axes)


class BalanceSummary(NamedTuple):
    """Scores of a closed-loop trace (fractions; see the module docstring).

    **Fields:** ``max_dev_before``, ``imbalance_before``, ``max_dev_after``,
    ``imbalance_after``, ``settling_cycles`` (NaN: never within ``settle_tol``),
    ``settle_tol``, ``final_cycles``, ``max_abs_correction``, ``max_abs_correction_sum``
    (how far the corrections are from summing to zero), ``lambda_correction_final``.
    """

    max_dev_before: float
    imbalance_before: float
    max_dev_after: float
    imbalance_after: float
    settling_cycles: float
    settle_tol: float
    final_cycles: int
    max_abs_correction: float
    max_abs_correction_sum: float
    lambda_correction_final: float


def deviations(trace: LoopTrace, target_afr: float):
    """``(max_dev, imbalance)`` per cycle, each shape (..., n_cycles) (numpy)."""
    L = np.asarray(trace.afr_expected, dtype=float)
    return (np.max(np.abs(L / target_afr - 1.0), axis=-1),
            np.max(np.abs(L / L.mean(axis=-1, keepdims=True) - 1.0), axis=-1))


def summarise(trace: LoopTrace, target_afr: float, *, settle_tol: float = 0.005,
              final_cycles: int = 10) -> BalanceSummary:
    """Score one (unbatched) trace. **Returns:** :class:`BalanceSummary`."""
    dev, imb = deviations(trace, target_afr)
    n = dev.shape[0]
    final = min(final_cycles, n)
    settle = settling_cycles(dev, [(0, n)], 1, settle_tol)[0]
    corr = np.asarray(trace.correction, dtype=float)
    return BalanceSummary(float(dev[0]), float(imb[0]), float(dev[-final:].max()), float(imb[-final:].max()),
                          float(settle), settle_tol, final, float(np.abs(corr).max()),
                          float(np.abs(corr.sum(axis=-1)).max()),
                          float(np.asarray(trace.lambda_correction)[-1]))


def format_summary(s: BalanceSummary) -> str:
    pct = lambda x: f"{100 * x:.3f} %"
    settle = "never" if math.isnan(s.settling_cycles) else f"{s.settling_cycles:.0f} cycles"
    return (f"max deviation from the target: before {pct(s.max_dev_before)}, after {pct(s.max_dev_after)} "
            f"(worst of the last {s.final_cycles} cycles)\n"
            f"imbalance (deviation from the cylinders' mean): before {pct(s.imbalance_before)}, "
            f"after {pct(s.imbalance_after)}\n"
            f"settling time (every cylinder within {pct(s.settle_tol)} of the target): {settle}\n"
            f"largest correction {pct(s.max_abs_correction)}, global lambda correction at the end "
            f"{pct(s.lambda_correction_final)}")


def trace_csv(trace: LoopTrace, firing_order) -> str:
    """The text of a per-cycle CSV of an unbatched trace (cylinder-number columns).

    Columns: ``cycle``; per cylinder ``afr_expected_i``, ``afr_cylinder_i``, ``afr_est_i``,
    ``afr_est_base_i``, ``correction_i``, ``ivo_duration_deg_i``, ``fuel_mg_i``; then
    ``lambda_correction`` and ``afr_sensor_p`` for the readings of each exhaust phase ``p``.
    """
    import csv
    import io

    n_cycles, n_cyl = np.asarray(trace.afr_expected).shape
    fields = ("afr_expected", "afr_cylinder", "afr_est", "afr_est_base", "correction",
              "ivo_duration_deg", "fuel_mg")
    header = ["cycle"] + [f"{f}_{i + 1}" for f in fields for i in range(n_cyl)] + ["lambda_correction"]
    header += [f"afr_sensor_phase{p}_cyl{int(c)}" for p, c in enumerate(firing_order)]
    cols = [np.asarray(getattr(trace, f), dtype=float) for f in fields]
    lam = np.asarray(trace.lambda_correction, dtype=float)
    sensor = np.asarray(trace.afr_sensor, dtype=float)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    buf.write("# afrjax: closed-loop balancing trace (one row per engine cycle)\n")
    w.writerow(header)
    for c in range(n_cycles):
        w.writerow([str(c)] + [repr(float(x[c, i])) for x in cols for i in range(n_cyl)]
                   + [repr(float(lam[c]))] + [repr(float(v)) for v in sensor[c]])
    return buf.getvalue()
