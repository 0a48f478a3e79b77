"""The wide-band lambda (UEGO) sensor: first-order lag with transport delay.

Continuous model ``G(s) = exp(-delay_s * s) / (time_constant_s * s + 1)``. (The paper's
eq. 3 calls the time constant ``T_lag`` a delay and the delay ``tau`` a time constant; the
names here say what they are.) The delay in events is ``delay_events = delay_s / Ts``.

Discretisations over exhaust events with period ``Ts``:

- ``"tustin"`` -- the paper's eq. 12 **with the sign corrected**:
  ``y(k) = a y(k-1) + b [u(k-d) + u(k-d-1)]``, ``a = (2T - Ts)/(2T + Ts)``,
  ``b = Ts/(2T + Ts)``. (The paper prints ``-`` between the u terms, which has zero DC
  gain.) Its numerator ``1 + z^-1`` vanishes at ``z = -1``: the alternating pattern in
  firing order does not reach the output.
- ``"zoh"`` -- ``y(k) = alpha y(k-1) + (1 - alpha) u(k-d-1)``, ``alpha = exp(-Ts/T)``.

A non-integer delay ``d = i + f`` is linear interpolation between integer taps,
``u(k - d) = (1 - f) u(k - i) + f u(k - i - 1)``: continuous and differentiable in ``d``.
"""
from __future__ import annotations

import jax.numpy as jnp

DISCRETISATIONS = ("tustin", "zoh")


def check_discretisation(discretisation: str) -> str:
    if discretisation not in DISCRETISATIONS:
        raise ValueError(
            f"unknown discretisation {discretisation!r}; expected one of {DISCRETISATIONS}")
    return discretisation


def lag_coefficients(time_constant_s, period_s, discretisation: str):
    """Coefficients of the discrete lag.

    **Returns:** ``(pole, b0, b1)`` such that
    ``y(k) = pole y(k-1) + b0 u(k-d) + b1 u(k-d-1)``.
    """
    check_discretisation(discretisation)
    T = jnp.asarray(time_constant_s)
    Ts = jnp.asarray(period_s)
    if discretisation == "tustin":
        den = 2.0 * T + Ts
        b = Ts / den
        return (2.0 * T - Ts) / den, b, b
    alpha = jnp.exp(-Ts / T)
    return alpha, jnp.zeros_like(alpha), 1.0 - alpha


def split_delay(delay_events, max_delay_events: int):
    """Integer part and fraction of a delay clipped to ``[0, max_delay_events]``."""
    d = jnp.clip(jnp.asarray(delay_events), 0.0, float(max_delay_events))
    i = jnp.floor(d)
    return i.astype(jnp.int32), d - i


def delay_response(delay_events, z):
    """Fractional-delay transfer function ``(1-f) z^-i + f z^-(i+1)`` at complex ``z``."""
    d = jnp.maximum(jnp.asarray(delay_events), 0.0)
    i = jnp.floor(d)
    f = d - i
    z = jnp.asarray(z)
    return ((1.0 - f) + f / z) * z ** (-i)


def lag_response(time_constant_s, period_s, z, discretisation: str):
    """Discrete lag transfer function ``(b0 + b1 z^-1) / (1 - pole z^-1)`` at complex ``z``."""
    pole, b0, b1 = lag_coefficients(time_constant_s, period_s, discretisation)
    zi = 1.0 / jnp.asarray(z)
    return (b0 + b1 * zi) / (1.0 - pole * zi)


def step_response_continuous(t_s, time_constant_s, delay_s):
    """Unit step response of ``G(s)`` at times ``t_s`` after the step (closed form)."""
    t = jnp.asarray(t_s) - delay_s
    return jnp.where(t > 0, 1.0 - jnp.exp(-jnp.maximum(t, 0.0) / time_constant_s), 0.0)
