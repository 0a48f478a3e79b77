"""The cylinder-balancing controller: per-cylinder integral action on the observer's estimates.

Per cycle the controller gets each cylinder's predicted A/F for the next cycle (the
observer's estimate times the known effect of the commands already decided, see
:mod:`afrjax.control.closed_loop`) and the mean sensor reading of the cycle. It keeps

- a **per-cylinder correction** ``u_i`` (relative: the cylinder's air for the valve
  actuator, its fuel for the fuel actuator). Its error is the cylinder's relative
  deviation from the cylinders' mean, ``e_i = L_i / mean(L) - 1``; the update is the PI
  law in velocity form ``u <- P(u + s (ki e + kp (e - e_prev)))`` with ``s = +1`` for fuel
  (a lean cylinder gets more fuel) and ``s = -1`` for the valve (a lean cylinder gets less
  air). ``P`` is the Euclidean projection onto ``{sum u = 0, lower <= u <= upper}``
  (:func:`project_sum_zero`): the corrections **sum to zero**, so they move no mean, and
  they stay **within their limits**. The integrator's state is the applied correction
  itself, clamped at every update, so nothing winds up beyond the limits (anti-windup by
  clamping: a saturated cylinder's correction leaves its limit as soon as its error
  changes sign).
- a **global lambda loop** ``g`` (relative fuel on every cylinder), the engine's ordinary
  lambda controller: ``g <- clip(g + k_lambda (mean(y) / L_target - 1), +-lambda_limit)``
  from the mean sensor reading ``y`` of the cycle. It moves the mean A/F to the target; the
  balancing moves every cylinder to the mean, so together every cylinder reaches the target.

Commands (:func:`commands`): fuel actuator ``fuel_i = base_fuel_i (1 + g)(1 + u_i)`` at the
base durations; valve actuator ``fuel_i = base_fuel_i (1 + g)`` and the duration ``d_i`` with
``m_dot(d_i) = m_dot(d_base,i) (1 + u_i)`` (eq. 8 cubic), by Newton steps whose gain is the
cubic's local slope (:func:`afrjax.plant.airflow.airflow_slope`).

**The air-flow peak (valve actuator).** The cubic peaks near 171 deg CA; the slope, and so
the sign of the gain, changes there. The valve controller works on **either side** of the
peak and **never crosses it**: each cylinder stays on the side of its base duration, at
least ``peak_margin_deg`` from the peak (:func:`valve_limits` turns that into limits on
``u_i``: a cylinder cannot ask for more air than its side of the peak gives). A base
duration within the margin of the peak is refused with a one-line
:class:`~afrjax.errors.AfrjaxError`.

All functions are pure, ``jit``/``vmap``/``grad``-compatible; :class:`BalanceGains` is the
pytree to tune by gradient.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import AfrjaxError, check_choice
from ..plant.airflow import airflow_kg_h, airflow_peak_deg, airflow_slope

ACTUATORS = ("fuel", "valve")


class BalanceGains(NamedTuple):
    """Controller gains (a pytree; what gradient tuning adjusts).

    **Fields:** ``ki``: balancing integral gain [per cycle]; ``kp``: balancing proportional
    gain (velocity form); ``k_lambda``: global lambda loop integral gain [per cycle].
    """

    ki: jax.Array
    kp: jax.Array
    k_lambda: jax.Array


class BalanceLimits(NamedTuple):
    """Limits of the corrections (relative).

    **Fields:** ``lower``, ``upper``: shape (n_cyl,), cylinder order, bounds of each
    cylinder's correction (``lower <= 0 <= upper``); ``lambda_limit``: bound of the global
    correction's magnitude.
    """

    lower: jax.Array
    upper: jax.Array
    lambda_limit: jax.Array


class BalanceState(NamedTuple):
    """The controller's state.

    **Fields:** ``correction``: shape (n_cyl,), cylinder order, sum 0; ``error_prev``:
    shape (n_cyl,), the last relative imbalance; ``lambda_correction``: the global fuel
    correction.
    """

    correction: jax.Array
    error_prev: jax.Array
    lambda_correction: jax.Array


def check_actuator(actuator: str) -> str:
    return check_choice(actuator, ACTUATORS, "actuator", AfrjaxError)


def make_gains(ki, kp=0.0, k_lambda=0.3, dtype=None) -> BalanceGains:
    f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
    return BalanceGains(f(ki), f(kp), f(k_lambda))


def balance_init(n_cyl: int, dtype=None) -> BalanceState:
    """Zero corrections. **Returns:** :class:`BalanceState`."""
    dtype = dtype if dtype is not None else jnp.result_type(float)
    z = jnp.zeros((n_cyl,), dtype)
    return BalanceState(z, z, jnp.zeros((), dtype))


def fuel_limits(n_cyl: int, limit: float, lambda_limit: float, dtype=None) -> BalanceLimits:
    """Symmetric limits ``|u_i| <= limit`` (fuel trims). **Returns:** :class:`BalanceLimits`."""
    dtype = dtype if dtype is not None else jnp.result_type(float)
    lim = jnp.full((n_cyl,), limit, dtype)
    return BalanceLimits(-lim, lim, jnp.asarray(lambda_limit, dtype))


class ValveSides(NamedTuple):
    """Where each cylinder's duration may move (numpy, cylinder order).

    **Fields:** ``peak_deg``: the cubic's peak; ``side``: +1 above the peak (air falls with
    the duration), -1 below it; ``min_deg``, ``max_deg``: the allowed durations (the side of
    the peak, ``peak_margin_deg`` away from it, within the fit's range).
    """

    peak_deg: float
    side: np.ndarray
    min_deg: np.ndarray
    max_deg: np.ndarray


def valve_sides(base_ivo_deg, airflow_coeffs, range_deg, peak_margin_deg: float) -> ValveSides:
    """The side of the air-flow peak each cylinder stays on; refuses a base at the peak.

    **Arguments:** ``base_ivo_deg``: shape (n_cyl,), the base durations [deg CA];
    ``airflow_coeffs``: the cubic; ``range_deg``: ``(low, high)`` of its fit;
    ``peak_margin_deg``: the closest a duration may come to the peak.

    **Returns:** :class:`ValveSides`. **Raises:** :class:`~afrjax.errors.AfrjaxError` when a
    base duration lies outside the range or within the margin of the peak.
    """
    base = np.asarray(base_ivo_deg, dtype=float)
    lo, hi = (float(v) for v in range_deg)
    peak = airflow_peak_deg(airflow_coeffs)
    if not np.isfinite(peak):
        raise AfrjaxError("control.actuator=valve needs an air-flow cubic with a peak (engine.airflow_coeffs)")
    for i, d in enumerate(base):
        if not lo <= d <= hi:
            raise AfrjaxError(f"bad config: control.ivo_duration_deg: cylinder {i + 1}'s {d:g} deg CA lies "
                              f"outside the air-flow fit's range [{lo:g}, {hi:g}]")
        if abs(d - peak) < peak_margin_deg:
            raise AfrjaxError(
                f"control.actuator=valve: cylinder {i + 1}'s base duration {d:g} deg CA lies within "
                f"control.peak_margin_deg={peak_margin_deg:g} of the air-flow peak ({peak:.1f} deg CA); "
                f"the valve controller stays on one side of the peak and does not cross it")
    side = np.where(base > peak, 1.0, -1.0)
    min_deg = np.where(side > 0, peak + peak_margin_deg, lo)
    max_deg = np.where(side > 0, hi, peak - peak_margin_deg)
    return ValveSides(float(peak), side, min_deg, max_deg)


def valve_limits(base_ivo_deg, sides: ValveSides, airflow_coeffs, limit: float,
                 lambda_limit: float, dtype=None) -> BalanceLimits:
    """Limits on the relative air corrections that keep each cylinder on its side of the peak.

    ``upper_i = min(limit, m_dot(peak side end) / m_dot(base_i) - 1)``,
    ``lower_i = max(-limit, m_dot(far end) / m_dot(base_i) - 1)``.
    **Returns:** :class:`BalanceLimits`.
    """
    dtype = dtype if dtype is not None else jnp.result_type(float)
    base = np.asarray(base_ivo_deg, dtype=float)
    flow = lambda d: np.asarray(airflow_kg_h(np.asarray(d, float), np.asarray(airflow_coeffs, float)))
    at_min, at_max, at_base = flow(sides.min_deg), flow(sides.max_deg), flow(base)
    most = np.maximum(at_min, at_max) / at_base - 1.0
    least = np.minimum(at_min, at_max) / at_base - 1.0
    upper = np.minimum(limit, most)
    lower = np.maximum(-limit, least)
    return BalanceLimits(jnp.asarray(lower, dtype), jnp.asarray(upper, dtype),
                         jnp.asarray(lambda_limit, dtype))


def project_sum_zero(v, lower, upper):
    """Euclidean projection of ``v`` onto ``{x : sum x = 0, lower <= x <= upper}``.

    ``x_i = clip(v_i - mu, lower_i, upper_i)`` with ``mu`` the root of the piecewise-linear,
    non-increasing ``s(mu) = sum_i clip(v_i - mu, lower_i, upper_i)``: found exactly between
    its ``2 n`` breakpoints (no iteration), then recomputed in closed form on the active
    set, so the result is differentiable (the gradient of the exact projection). Needs
    ``sum lower <= 0 <= sum upper``.

    **Arguments:** ``v``, ``lower``, ``upper``: shape (n,). **Returns:** shape (n,).
    """
    v_sg, lo, hi = (jax.lax.stop_gradient(x) for x in (v, lower, upper))
    bp = jnp.sort(jnp.concatenate([v_sg - hi, v_sg - lo]))  # breakpoints of s, increasing
    s_bp = jnp.sum(jnp.clip(v_sg[None, :] - bp[:, None], lo, hi), axis=1)  # non-increasing
    j = jnp.clip(jnp.sum(s_bp > 0) - 1, 0, bp.shape[0] - 2)  # s(bp_j) > 0 >= s(bp_j+1)
    drop = s_bp[j] - s_bp[j + 1]
    mu0 = jnp.where(drop > 0, bp[j] + s_bp[j] * (bp[j + 1] - bp[j]) / jnp.where(drop > 0, drop, 1.0), bp[j])
    free = (v_sg - mu0 > lo) & (v_sg - mu0 < hi)
    n_free = jnp.sum(free)
    clipped = jnp.where(v_sg - mu0 >= hi, upper, jnp.where(v_sg - mu0 <= lo, lower, 0.0))
    mu = (jnp.sum(jnp.where(free, v, 0.0)) + jnp.sum(clipped)) / jnp.maximum(n_free, 1)
    mu = jnp.where(n_free > 0, mu, mu0)
    return jnp.clip(jnp.where(free, v - mu, v - mu0), lower, upper)


def relative_imbalance(afr):
    """``L_i / mean(L) - 1`` over the last axis (cylinders)."""
    return afr / jnp.mean(afr, axis=-1, keepdims=True) - 1.0


def balance_step(gains: BalanceGains, limits: BalanceLimits, state: BalanceState, afr_pred,
                 afr_sensor_mean, target_afr, *, actuator: str, active=True):
    """One controller update (once per cycle); the step of the pair :func:`balance_init` /
    :func:`balance_step`.

    **Arguments:** ``afr_pred``: shape (n_cyl,), cylinder order, each cylinder's predicted
    A/F for the next cycle [A/F]; ``afr_sensor_mean``: the mean reading of the cycle [A/F];
    ``target_afr``: the target; ``actuator``: ``"fuel"`` or ``"valve"`` (static);
    ``active``: bool, False keeps the state (control off).

    **Returns:** ``(state, state)``: the new :class:`BalanceState` is also the step's
    output (the corrections for :func:`commands`).
    """
    sign = 1.0 if check_actuator(actuator) == "fuel" else -1.0
    e = relative_imbalance(afr_pred)
    v = state.correction + sign * (gains.ki * e + gains.kp * (e - state.error_prev))
    u = project_sum_zero(v, limits.lower, limits.upper)
    g = jnp.clip(state.lambda_correction + gains.k_lambda * (afr_sensor_mean / target_afr - 1.0),
                 -limits.lambda_limit, limits.lambda_limit)
    new = BalanceState(u, e, g)
    new = jax.tree_util.tree_map(lambda n, o: jnp.where(active, n, o), new, state)
    return new, new


def solve_ivo(target_flow, start_deg, min_deg, max_deg, airflow_coeffs, *, n_steps: int = 4):
    """Durations with ``m_dot(d) = target_flow`` on one side of the peak, by Newton steps.

    ``d <- clip(d - (m_dot(d) - target) / m_dot'(d), min_deg, max_deg)`` from ``start_deg``
    (the last command: a warm start), ``m_dot'`` the cubic's local slope. On one side of the
    peak the cubic is monotone, so a reachable target is found in a few steps.

    **Arguments:** shapes broadcast (per cylinder); ``n_steps``: static. **Returns:** [deg CA].
    """
    d = jnp.clip(start_deg, min_deg, max_deg)
    for _ in range(n_steps):
        d = jnp.clip(d - (airflow_kg_h(d, airflow_coeffs) - target_flow)
                     / airflow_slope(d, airflow_coeffs), min_deg, max_deg)
    return d


def commands(state: BalanceState, base_ivo_deg, base_fuel_mg, *, actuator: str,
             airflow_coeffs=None, ivo_prev_deg=None, min_deg=None, max_deg=None,
             newton_steps: int = 4):
    """The commands of a cycle from the controller's state (cylinder order).

    **Arguments:** ``base_ivo_deg``, ``base_fuel_mg``: shape (n_cyl,); for the valve:
    ``airflow_coeffs``, ``ivo_prev_deg`` (the last commanded durations, Newton's start) and
    ``min_deg``/``max_deg`` (:class:`ValveSides`).

    **Returns:** ``(ivo_duration_deg, fuel_mg)``, each shape (n_cyl,).
    """
    fuel = base_fuel_mg * (1.0 + state.lambda_correction)
    if check_actuator(actuator) == "fuel":
        return jnp.asarray(base_ivo_deg, fuel.dtype), fuel * (1.0 + state.correction)
    target = airflow_kg_h(base_ivo_deg, airflow_coeffs) * (1.0 + state.correction)
    return solve_ivo(target, ivo_prev_deg, min_deg, max_deg, airflow_coeffs, n_steps=newton_steps), fuel
