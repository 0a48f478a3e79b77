"""The event model: per-cylinder valve timing and fuel -> sensor A/F (paper eqs. 1-12).

One *event* is one exhaust BDC; the cylinder exhausting at event ``k`` is
``firing_order[(k + offset) % n_cyl]``. Per event the log gives that cylinder's number, its
intake-valve open duration, its fuel and the engine speed (:class:`EventInputs`); the model
returns the exhausting cylinder's A/F, the junction mixture and the sensor reading
(:class:`EventTrace`).

:func:`simulate` is one ``lax.scan`` over events; it works under ``jit``, ``vmap`` (over
parameters and over logs of one length) and ``grad`` (also in the delay, through the
fractional delay). Before event 0 the engine is taken to have run for ever on the first
cycle's inputs (``initial="periodic"``): the log starts in periodic steady state.
:func:`periodic_steady_state` is the closed form of that steady state (the DFT at the cycle
harmonics, done in real arithmetic as circular convolutions over one cycle).
"""
from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import airflow as _airflow
from .mixing import check_deviation, check_mixing, taps_response
from .sensor import (check_discretisation, delay_response, delayed_lag, lag_coefficients, lag_response,
                     sensor_kernel, split_delay)


class EventModelParams(NamedTuple):
    """Parameters of the event model (a pytree; every leaf may carry a batch axis).

    **Fields:**
    - ``K``: shape (n_cyl,), charge deviation of each cylinder, cylinder-number order.
    - ``c``: shape (n_taps,), mixing taps, ``sum c = 1``.
    - ``time_constant_s``: sensor lag time constant [s].

    :func:`simulate` also takes ``K`` shape (n_events, n_cyl), ``c`` shape (n_events,
    n_taps) and ``time_constant_s`` shape (n_events,): parameters that follow the operating
    point event by event (a map interpolated per event, :mod:`afrjax.observer.scheduled`);
    the mixture at event ``k`` uses the taps of event ``k``.
    - ``delay_events``: sensor transport delay as the model sees it [events], may be
      fractional; :func:`simulate` also takes one per event, shape (n_events,)
      (:func:`~afrjax.plant.sensor.event_delay` of a delay in seconds at each event's
      period and sampling phase).
    - ``airflow_coeffs``: shape (4,), air-flow cubic [kg/h], highest power first.
    - ``airflow_speed_rpm``: the speed the cubic was fitted at [rpm].
    """

    K: jax.Array
    c: jax.Array
    time_constant_s: jax.Array
    delay_events: jax.Array
    airflow_coeffs: jax.Array
    airflow_speed_rpm: jax.Array


class EventInputs(NamedTuple):
    """Per-event inputs, each shape (n_events,).

    **Fields:** ``cylinder``: int, 0-based index of the exhausting cylinder (number - 1);
    ``ivo_duration_deg``: its intake-valve open duration [deg CA] (the EMVT air path; None
    on the charge path); ``fuel_mg``: its fuel [mg]; ``speed_rpm``: engine speed [rpm];
    ``air_mg``: None (EMVT air path: the charge from the air-flow cubic), or the ECU's air
    charge estimate common to all cylinders [mg per cylinder and cycle] (the charge air
    path of a conventional engine). :func:`common_charge_mg` is the one place that reads
    either.
    """

    cylinder: jax.Array
    ivo_duration_deg: jax.Array | None
    fuel_mg: jax.Array
    speed_rpm: jax.Array
    air_mg: jax.Array | None = None


class EventTrace(NamedTuple):
    """Model outputs per event, each shape (n_events,) [A/F by mass]."""

    afr_cylinder: jax.Array
    afr_mix: jax.Array
    afr_sensor: jax.Array


def make_params(K, c, time_constant_s, delay_events,
                airflow_coeffs=_airflow.PAPER_AIRFLOW_COEFFS, airflow_speed_rpm=_airflow.PAPER_AIRFLOW_SPEED_RPM,
                dtype=None) -> EventModelParams:
    """Build :class:`EventModelParams` from plain numbers or arrays."""
    f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
    return EventModelParams(f(K), f(c), f(time_constant_s), f(delay_events),
                            f(airflow_coeffs), f(airflow_speed_rpm))


def take_cylinder(values, cylinder):
    """``values[cylinder]`` for ``values`` of shape (n_cyl,) and integer ``cylinder`` of any
    shape, as a sum of one-hot products: under ``vmap`` over ``values`` a gather is several
    times slower on CPU than these ``n_cyl`` fused multiply-adds (an index outside
    ``0 .. n_cyl-1`` gives 0). ``values`` of shape (n_events, n_cyl) (one row per event)
    take event ``k``'s row at event ``k``."""
    n_cyl = values.shape[-1]
    return sum(values[..., i] * (cylinder == i) for i in range(n_cyl))


def air_path_of(inputs: EventInputs) -> str:
    """``"charge"`` where the inputs carry the air charge (``air_mg``), else ``"emvt"``."""
    return "emvt" if inputs.air_mg is None else "charge"


def common_charge_mg(params: EventModelParams, inputs: EventInputs):
    """The air charge per cylinder and cycle that all cylinders share at each event [mg]:
    the cylinder's charge is this times ``1 + K_i``.

    The one owner of "the charge from the log": on the EMVT air path the air-flow cubic at
    the event's valve duration and speed, ``Kbar m_dot(d)`` (eq. 9 with ``K = 0``); on the
    charge path the ECU's estimate ``inputs.air_mg`` as logged. Shape of the inputs' fields.
    """
    if inputs.air_mg is not None:
        return jnp.asarray(inputs.air_mg)
    return _airflow.air_charge_mg(inputs.ivo_duration_deg, 0.0, params.airflow_coeffs, inputs.speed_rpm,
                                  params.airflow_speed_rpm, params.K.shape[-1])


def cylinder_afr(params: EventModelParams, inputs: EventInputs):
    """A/F of the exhausting cylinder at each event, ``m_ac / m_f`` (eq. 11). Shape of the
    inputs' fields."""
    # air charge (eq. 9) over fuel, with the factor (1 + K_i) last: when only K varies
    # (a vmapped population), everything before it is computed once
    base = common_charge_mg(params, inputs) / inputs.fuel_mg
    return base * (1.0 + take_cylinder(params.K, inputs.cylinder))


def mixing_fuel_mg(K, cylinder, fuel_mg, deviation="air"):
    """The fuel that weighs each pulse in a mixture by mass [mg]: the logged ``fuel_mg``
    where the charge deviation is on the air (``deviation="air"``), ``fuel_mg / (1 + K_i)``
    where it is on the fuel (injector deviations; :data:`afrjax.plant.mixing.DEVIATIONS`).

    **Arguments:** ``K``: shape (n_cyl,), or (n_events, n_cyl) (one row per event, as
    :func:`take_cylinder`); ``cylinder``: 0-based exhausting cylinder; ``fuel_mg``: the
    logged fuel, the shape of ``cylinder``; ``deviation``: ``"air"``, ``"fuel"``, or the side
    as a number (an array, traced or not: shape ()): ``fuel_mg / (1 + s K_i)``, 0 the air
    side and 1 the fuel side, so that one compiled program serves both
    (:data:`afrjax.identify.objective.SIDE_FROM_SPACE`). numpy or jax arrays (the result is of
    their kind).
    """
    if not isinstance(deviation, str):
        return fuel_mg / (1.0 + deviation * take_cylinder(K, cylinder))
    check_deviation(deviation)
    if deviation == "fuel":
        return fuel_mg / (1.0 + take_cylinder(K, cylinder))
    return fuel_mg


def transfer_function(params: EventModelParams, z, period_s, discretisation: str):
    """Event-level transfer function from ``L_ev`` to ``L_sen``: ``M(z) D(z) S(z)``."""
    return (taps_response(params.c, z) * delay_response(params.delay_events, z)
            * lag_response(params.time_constant_s, period_s, z, discretisation))


# --- the periodic steady state in real arithmetic ------------------------------------
# A signal repeated every cycle is n_cyl numbers, one per exhaust phase; a linear
# time-invariant filter acts on it as a circular convolution with its impulse response
# folded over one period (the inverse DFT of its transfer function at the cycle harmonics).
# Every array below has the phase on axis 0; further axes (independent sets) broadcast.

def circular_convolve(g, x):
    """``y[p] = sum_j g[j] x[(p - j) mod n]`` along axis 0 (shapes (n, ...), broadcast).

    As a few array operations (the circulant matrix of ``g`` from constant shift matrices,
    then one product and a sum), not n^2 scalar ones: JAX traces this inside every
    identification's objective, and the traced program's size is the CLI's start-up time."""
    n = g.shape[0]
    rank = max(g.ndim, x.ndim)
    g = g.reshape(g.shape + (1,) * (rank - g.ndim))
    x = x.reshape(x.shape + (1,) * (rank - x.ndim))
    G = jnp.tensordot(jnp.asarray(_shifts(n), g.dtype), g, axes=(0, 0))  # G[p, q] = g[(p - q) mod n]
    return jnp.sum(G * x[None], axis=1)


@lru_cache(maxsize=None)
def _shifts(n: int) -> np.ndarray:
    """``S[j, p, q] = 1`` where ``q = (p - j) mod n``. Shape (n, n, n)."""
    j, p, q = np.ogrid[:n, :n, :n]
    return (q == (p - j) % n).astype(float)


def periodic_taps(c, n_cyl: int):
    """The mixing taps folded over one period: ``g[j] = sum_{k = j mod n_cyl} c_k``. Shape (n_cyl,)."""
    m = c.shape[-1]
    zero = jnp.zeros((), c.dtype)
    return jnp.stack([sum((c[k] for k in range(j, m, n_cyl)), zero) for j in range(n_cyl)])


def periodic_delay(delay_events, n_cyl: int, dtype):
    """The fractional delay ``(1-f) z^-i + f z^-(i+1)`` folded over one period. Shape (n_cyl,)."""
    i, f = split_delay(jnp.asarray(delay_events, dtype), None)
    phase = jnp.arange(n_cyl)
    return (1.0 - f) * (phase == i % n_cyl) + f * (phase == (i + 1) % n_cyl)


def periodic_lag(time_constant_s, period_s, n_cyl: int, discretisation: str):
    """The discrete lag ``(b0 + b1 z^-1) / (1 - pole z^-1)`` folded over one period:
    ``h_j = pole^j / (1 - pole^n_cyl)``, ``g_j = b0 h_j + b1 h_(j-1)``.
    Shape (n_cyl, *period_s.shape)."""
    pole, b0, b1 = lag_coefficients(time_constant_s, period_s, discretisation)
    powers = [jnp.ones_like(pole)]
    for _ in range(n_cyl - 1):
        powers.append(powers[-1] * pole)
    h = [pw / (1.0 - pole * powers[-1]) for pw in powers]
    return jnp.stack([b0 * h[j] + b1 * h[(j - 1) % n_cyl] for j in range(n_cyl)])


def periodic_sensor(params: EventModelParams, period_s, n_cyl: int, discretisation: str):
    """Delay and lag folded over one period, ``D(z) S(z)``. Shape (n_cyl, *period_s.shape)."""
    lag = periodic_lag(params.time_constant_s, period_s, n_cyl, discretisation)
    delay = periodic_delay(params.delay_events, n_cyl, lag.dtype)
    return circular_convolve(delay.reshape((n_cyl,) + (1,) * (lag.ndim - 1)), lag)


def periodic_steady_state(params: EventModelParams, cycle_inputs: EventInputs, *,
                          discretisation: str = "zoh", mixing: str = "afr", deviation: str = "air") -> EventTrace:
    """Closed-form periodic steady state for inputs repeated every cycle.

    **Arguments:** ``cycle_inputs``: each field shape (n_cyl, *sets): the inputs of the
    events of phase ``p = k mod n_cyl`` for ``p = 0..n_cyl-1``, phase first; trailing axes
    are independent steady states (vectorised along them, the fast layout on CPU). Each
    set's speed is taken constant (its mean over the phases).

    **Returns:** :class:`EventTrace`, each field shape (n_cyl, *sets): the values at events
    of phase ``p`` once the system is in periodic steady state, ``Y_m = H(exp(2 pi i m /
    n_cyl)) V_m`` at the cycle harmonics, computed in real arithmetic as circular
    convolutions with the folded impulse responses (:func:`periodic_taps`,
    :func:`periodic_sensor`); no simulation, no FFT. ``mixing="mass"``: the mixture is
    ``circ(g, air) / circ(g, fuel)`` (:mod:`afrjax.plant.mixing`), the sensor linear on it;
    ``deviation``: which side ``K`` is on, a name or a number (:func:`mixing_fuel_mg`).
    """
    check_discretisation(discretisation)
    check_mixing(mixing)
    n_cyl = cycle_inputs.cylinder.shape[0]
    afr = cylinder_afr(params, cycle_inputs)
    period_s = _airflow.event_period_s(jnp.mean(cycle_inputs.speed_rpm, axis=0), params.K.shape[-1])
    taps = periodic_taps(params.c, n_cyl).reshape((n_cyl,) + (1,) * (afr.ndim - 1))
    if mixing == "mass":
        fuel = jnp.asarray(mixing_fuel_mg(params.K, cycle_inputs.cylinder, jnp.asarray(cycle_inputs.fuel_mg), deviation),
                           afr.dtype)
        mix = circular_convolve(taps, afr * fuel) / circular_convolve(taps, fuel)
    else:
        mix = circular_convolve(taps, afr)
    sensor = circular_convolve(periodic_sensor(params, period_s, n_cyl, discretisation), mix)
    return EventTrace(afr, mix.astype(afr.dtype), sensor.astype(afr.dtype))


def _first_cycle(inputs: EventInputs, n_cyl: int) -> EventInputs:
    """The first cycle's inputs at the speed of event 0 (the history before the log)."""
    first = jax.tree.map(lambda x: x[:n_cyl], inputs)
    return first._replace(speed_rpm=jnp.full_like(first.speed_rpm, inputs.speed_rpm[0]))


def _at_first_event(params: EventModelParams) -> EventModelParams:
    """The parameters of event 0 where they are given per event (a delay per event: a speed
    or phase that varies; taps, K and lag per event: a map)."""
    per_event = {k: getattr(params, k)[0] for k, nd in (("K", 2), ("c", 2), ("time_constant_s", 1))
                 if jnp.ndim(getattr(params, k)) == nd}
    if jnp.ndim(params.delay_events):
        per_event["delay_events"] = jnp.reshape(params.delay_events, (-1,))[0]
    return params._replace(**per_event)


def simulate(params: EventModelParams, inputs: EventInputs, *, discretisation: str = "zoh",
             max_delay_events: int = 12, initial: str | float = "periodic", mixing: str = "afr",
             deviation: str = "air") -> EventTrace:
    """Simulate the event model over a log's inputs.

    **Arguments:**
    - ``params``: :class:`EventModelParams`.
    - ``inputs``: :class:`EventInputs`, each shape (n_events,), n_events >= n_cyl; events
      are consecutive from 0 (phase ``k mod n_cyl``).
    - ``discretisation``: ``"zoh"`` or ``"tustin"`` (static).
    - ``max_delay_events``: static bound; the delay is clipped to ``[0, max_delay_events]``.
    - ``initial``: ``"periodic"`` -- before event 0 the engine ran on the first cycle's
      inputs (at the speed of event 0) for ever; or a number: every A/F before event 0 (cylinders, mixture and
      sensor) equals it.
    - ``mixing``: ``"afr"`` (``sum_j c_j L(k-j)``, the paper) or ``"mass"`` (``sum_j c_j
      m_air(k-j) / sum_j c_j m_fuel(k-j)``, :mod:`afrjax.plant.mixing`; with a constant
      ``initial`` the fuel before event 0 is event 0's); ``deviation``: ``"air"`` or
      ``"fuel"``, which side ``K`` is on (static), or that side as a number
      (:func:`mixing_fuel_mg`).

    **Returns:** :class:`EventTrace`, each shape (n_events,).
    """
    check_discretisation(discretisation)
    check_mixing(mixing)
    n_cyl = params.K.shape[-1]
    n_taps = params.c.shape[-1]
    n = inputs.cylinder.shape[-1]
    if n < n_cyl:
        raise ValueError(f"a log needs at least one cycle ({n_cyl} events), got {n}")
    afr = cylinder_afr(params, inputs)
    dtype = afr.dtype
    first_params = _at_first_event(params)
    # History before event 0: periodic repetition of the first cycle (or a constant).
    n_pad = n_taps - 1 + max_delay_events + 2
    n_pad += (-n_pad) % n_cyl
    back = jnp.mod(jnp.arange(-n_pad, 0), n_cyl)
    if isinstance(initial, str):
        if initial != "periodic":
            raise ValueError(f"initial must be 'periodic' or a number, got {initial!r}")
        history = afr[back]
    else:
        history = jnp.full((n_pad,), initial, dtype)
    ext = jnp.concatenate([history, afr])
    # Mixture at events -(n_pad - n_taps + 1) .. n-1 (per-event taps: event 0's before the log).
    offset = n_pad - n_taps + 1  # index of event 0 in mix_ext
    c = params.c
    if c.ndim == 2:
        c = jnp.concatenate([jnp.broadcast_to(c[0], (offset, n_taps)), c]).T  # (n_taps, offset + n)
    window = lambda x, j: x[n_taps - 1 - j: x.shape[0] - j]  # x at events j back
    if mixing == "mass":
        fuel = jnp.asarray(mixing_fuel_mg(params.K, inputs.cylinder, jnp.asarray(inputs.fuel_mg), deviation), dtype)
        fuel_history = fuel[back] if isinstance(initial, str) else jnp.full((n_pad,), fuel[0], dtype)
        fuel_ext = jnp.concatenate([fuel_history, fuel])
        mix_ext = (sum(c[j] * window(ext * fuel_ext, j) for j in range(n_taps))
                   / sum(c[j] * window(fuel_ext, j) for j in range(n_taps)))
    else:
        mix_ext = sum(c[j] * window(ext, j) for j in range(n_taps))
    period_s = _airflow.event_period_s(inputs.speed_rpm, n_cyl)
    kernel = sensor_kernel(params.time_constant_s, params.delay_events, period_s,
                           discretisation=discretisation, max_delay_events=max_delay_events)
    if isinstance(initial, str):
        ss = periodic_steady_state(first_params, _first_cycle(inputs, n_cyl),
                                   discretisation=discretisation, mixing=mixing, deviation=deviation)
        y_init = ss.afr_sensor[n_cyl - 1]  # event -1 has phase n_cyl - 1
    else:
        y_init = jnp.asarray(initial, dtype)
    # u at negative events comes from the history
    sensor = delayed_lag(kernel, mix_ext, offset, y_init.astype(dtype))
    return EventTrace(afr, mix_ext[offset:], sensor)
