"""The wide-band lambda (UEGO) sensor: first-order lag with transport delay.

Continuous model ``G(s) = exp(-delay_s * s) / (time_constant_s * s + 1)``. (The paper's
eq. 3 calls the time constant ``T_lag`` a delay and the delay ``tau`` a time constant; the
names here say what they are.) The delay is physical, in seconds; an event-level model sees
it in events, ``delay_events = delay_s / Ts`` at each event's period, less the sampling
phase (:func:`event_delay`).

Discretisations over exhaust events with period ``Ts``:

- ``"tustin"`` -- the paper's eq. 12 **with the sign corrected**:
  ``y(k) = a y(k-1) + b [u(k-d) + u(k-d-1)]``, ``a = (2T - Ts)/(2T + Ts)``,
  ``b = Ts/(2T + Ts)``. (The paper prints ``-`` between the u terms, which has zero DC
  gain.) Its numerator ``1 + z^-1`` vanishes at ``z = -1``: the alternating pattern in
  firing order does not reach the output.
- ``"zoh"`` -- ``y(k) = alpha y(k-1) + (1 - alpha) u(k-d-1)``, ``alpha = exp(-Ts/T)``.

A non-integer delay ``d = i + f`` is linear interpolation between integer taps,
``u(k - d) = (1 - f) u(k - i) + f u(k - i - 1)``: continuous and differentiable in ``d``.

This module is the one owner of taps -> fractional delay -> lag over events:
:func:`sensor_kernel` turns the sensor's settings into the per-event quantities
(:class:`SensorKernel`: pole, numerator, whole and fractional delay), :func:`delayed_drive`
is the delayed, interpolated input of one event, :func:`delayed_lag` the recursion over a
sequence, :func:`delay_weights` and :func:`sensor_row` the same drive as weights on the
inputs ``u(k-i), u(k-i-1), u(k-i-2)`` (the sensor row of an observer model). Every field of
a kernel broadcasts over events, so settings given per event (a delay in seconds divided by
each event's period) change only what is passed to :func:`sensor_kernel`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._jax import array_module
from ..errors import check_choice

DISCRETISATIONS = ("tustin", "zoh")


def check_discretisation(discretisation: str) -> str:
    return check_choice(discretisation, DISCRETISATIONS, "discretisation")


def lag_coefficients(time_constant_s, period_s, discretisation: str):
    """Coefficients of the discrete lag.

    **Returns:** ``(pole, b0, b1)`` such that
    ``y(k) = pole y(k-1) + b0 u(k-d) + b1 u(k-d-1)``.
    """
    check_discretisation(discretisation)
    xp = array_module(time_constant_s, period_s)
    T = xp.asarray(time_constant_s)
    Ts = xp.asarray(period_s)
    if discretisation == "tustin":
        den = 2.0 * T + Ts
        b = Ts / den
        return (2.0 * T - Ts) / den, b, b
    alpha = xp.exp(-Ts / T)
    return alpha, xp.zeros_like(alpha), 1.0 - alpha


def split_delay(delay_events, max_delay_events: int | None):
    """Integer part (int32) and fraction of a delay clipped to ``[0, max_delay_events]``
    (``None``: no upper bound)."""
    xp = array_module(delay_events)
    d = xp.asarray(delay_events)
    d = xp.maximum(d, 0.0) if max_delay_events is None else xp.clip(d, 0.0, float(max_delay_events))
    i = xp.floor(d)
    return i.astype(np.int32), d - i


class SensorKernel(NamedTuple):
    """The sensor per event: ``y(k) = pole y(k-1) + b0 u(k-d) + b1 u(k-d-1)``, ``d = shift + frac``.

    **Fields** (each scalar or shape (n_events,), broadcasting): ``pole``, ``b0``, ``b1``
    (:func:`lag_coefficients` at the event's period); ``shift``: int32, the whole events of
    the delay; ``frac``: its fraction in [0, 1).
    """

    pole: jax.Array
    b0: jax.Array
    b1: jax.Array
    shift: jax.Array
    frac: jax.Array


def sensor_kernel(time_constant_s, delay_events, period_s, *, discretisation: str,
                  max_delay_events: int | None) -> SensorKernel:
    """The per-event sensor quantities from its settings.

    **Arguments** (broadcasting over events): ``time_constant_s`` [s]; ``delay_events``
    [events], clipped to ``[0, max_delay_events]``; ``period_s``: event period(s) ``Ts``
    [s]; ``discretisation``: static.

    **Returns:** :class:`SensorKernel`.
    """
    pole, b0, b1 = lag_coefficients(time_constant_s, period_s, discretisation)
    shift, frac = split_delay(delay_events, max_delay_events)
    return SensorKernel(pole, b0, b1, shift, frac)


def delayed_drive(kernel: SensorKernel, u_back: Callable):
    """The lag's input at an event, ``b0 u(k-d) + b1 u(k-d-1)``, the delay interpolated.

    **Arguments:** ``u_back(m)``: ``u(k - m)`` for ``m = shift, shift + 1, shift + 2``.
    """
    f = kernel.frac
    u_i, u_i1, u_i2 = u_back(kernel.shift), u_back(kernel.shift + 1), u_back(kernel.shift + 2)
    return kernel.b0 * ((1.0 - f) * u_i + f * u_i1) + kernel.b1 * ((1.0 - f) * u_i1 + f * u_i2)


def delay_weights(frac, b0, b1):
    """:func:`delayed_drive` as weights on ``u(k-i), u(k-i-1), u(k-i-2)``:
    ``(b0 (1-f), b0 f + b1 (1-f), b1 f)`` (plain arithmetic: numpy or JAX)."""
    return (b0 * (1.0 - frac), b0 * frac + b1 * (1.0 - frac), b1 * frac)


def sensor_row(kernel: SensorKernel, row_back: Callable):
    """The sensor drive as a row on a state: ``sum_m w_m row_back(shift + m)``, ``m = 0, 1, 2``.

    **Arguments:** ``row_back(m)``: the row that gives ``u(k - m)`` from the state (shape
    (n,)); ``kernel``: scalar fields. **Returns:** shape (n,).
    """
    weights = delay_weights(kernel.frac, kernel.b0, kernel.b1)
    return sum(w * row_back(kernel.shift + m) for m, w in enumerate(weights))


def lag_recursion(pole, drive, y_init):
    """``y(k) = pole(k) y(k-1) + drive(k)`` from ``y(-1) = y_init`` (one ``lax.scan``).

    **Arguments:** ``pole``: scalar or shape (n,); ``drive``: shape (n, ...). **Returns:**
    shape of ``drive``.
    """
    pole = jnp.broadcast_to(pole, drive.shape[:1] + jnp.shape(pole)[1:])

    def step(y_prev, xs):
        p, d = xs
        y = p * y_prev + d
        return y, y

    _, y = jax.lax.scan(step, y_init, (pole, drive))
    return y


def delayed_lag(kernel: SensorKernel, u_ext, offset: int, y_init):
    """The sensor over a sequence: delay and lag of ``u`` at events ``0 .. n-1``.

    **Arguments:** ``u_ext``: shape (offset + n, ...), ``u`` at events ``-offset .. n-1``
    (the history before event 0 first; ``offset >= max_delay_events + 2``); ``kernel``:
    fields scalar or with a leading events axis that broadcasts against ``u_ext[offset:]``
    (shape (n, 1) for ``u`` of shape (n + offset, n_cols)); ``y_init``: the sensor output
    at event -1, shape ``u.shape[1:]``.

    **Returns:** shape (n, ...), the sensor output at events ``0 .. n-1``.
    """
    n = u_ext.shape[0] - offset
    k = jnp.arange(n)
    # a per-event shift (leading events axis, trailing singletons) indexes event by event
    events_of = lambda m: jnp.reshape(m, jnp.shape(m)[:1]) if jnp.ndim(m) else m
    drive = delayed_drive(kernel, lambda m: u_ext[offset + k - events_of(m)])
    return lag_recursion(kernel.pole, drive, y_init)


def event_angle_deg(n_cyl: int) -> float:
    """Crank angle between two exhaust events, ``720 / n_cyl`` [deg CA]."""
    return 720.0 / n_cyl


def event_delay(delay_s, period_s, sample_phase_deg=0.0, *, n_cyl: int):
    """The delay an event-level model sees [events]: ``delay_s / Ts - phase / (720 / n_cyl)``.

    A sample taken ``sample_phase_deg`` after the exhaust BDC sees the delayed, lagged gas
    that much later, i.e. the delay in events is shorter by the phase in events (exact for
    a time-invariant sensor). **Arguments** (broadcasting over events): ``delay_s`` [s];
    ``period_s``: event period(s) ``Ts`` [s]; ``sample_phase_deg`` [deg CA after BDC].
    **Returns:** the delay in events, not clipped (:func:`split_delay` clips).
    """
    xp = array_module(delay_s, period_s, sample_phase_deg)
    return (xp.asarray(delay_s) / xp.asarray(period_s)
            - xp.asarray(sample_phase_deg) / event_angle_deg(n_cyl))


def delay_s_of(delay_events, period_s, sample_phase_deg=0.0, *, n_cyl: int):
    """The inverse of :func:`event_delay`: the physical delay [s] of a delay in events seen
    at period ``period_s`` and sampling phase ``sample_phase_deg`` (numpy or JAX)."""
    return (delay_events + sample_phase_deg / event_angle_deg(n_cyl)) * period_s


def delay_response(delay_events, z):
    """Fractional-delay transfer function ``(1-f) z^-i + f z^-(i+1)`` at complex ``z``."""
    i, f = split_delay(delay_events, None)
    i = i.astype(f.dtype)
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
