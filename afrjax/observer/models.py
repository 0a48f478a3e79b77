"""State-space models of the path cylinder A/F -> sensor, for the Kalman observer.

All models share one state convention (the paper's eq. 14): the first ``n_cyl`` states at
event ``k`` are ``X(k) = [L(k), L(k-1), ..., L(k-n_cyl+1)]``, the A/F of the cylinders
that exhausted at events ``k, k-1, ...``. Under the cyclic assumption the cylinder
exhausting at ``k+1`` is the one that exhausted at ``k-n_cyl+1``, so ``X(k+1) = A X(k)``
with ``A`` the cyclic shift of eq. 16 (a permutation, ``A^-1 = A^T``, ``A^n_cyl = I``).
Taps beyond the ``n_cyl``-th fall on the same cylinders again and are folded onto them.

- ``"paper"`` (eqs. 13-16): state ``X``, ``Y(k) = C X(k)``: the sensor's lag and delay
  are ignored (the sensor reading is taken for the junction mixture).
- ``"augmented"`` (default): state ``[X(k), y(k)]`` with ``y`` the sensor reading. Under
  the cyclic assumption the mixture ``m`` events back is ``u(k-m) = C A^-m X(k)``, so the
  sensor's discrete lag and (fractional) delay fit in one extra state, for both
  ``"zoh"`` (``y(k) = alpha y(k-1) + (1-alpha) u(k-d-1)``) and ``"tustin"``
  (``y(k) = a y(k-1) + b [u(k-d) + u(k-d-1)]``): in periodic steady state the model
  reproduces :func:`afrjax.plant.event_model.simulate` exactly.
- ``"periodic"``: as ``"augmented"`` but with one row of taps per exhausting cylinder
  (``c_phase[i]`` applies to the mixture at events where cylinder ``i+1`` exhausts, as the
  paper's RLS found four C sets): a cyclo-stationary model.

A model is an :class:`ObserverModel`: per-phase tables ``F`` and ``H`` (one row per
*phase index*; the filter gets the phase index of every event), ``Q`` and ``R``. For the
time-invariant models there is one phase; for ``"periodic"`` one per cylinder, indexed by
the 0-based exhausting cylinder (:func:`phase_index`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..plant.airflow import event_period_s
from ..errors import check_choice
from ..plant.event_model import EventModelParams
from ..plant.firing_order import FiringOrder
from ..plant.sensor import SensorKernel, check_discretisation, sensor_kernel, sensor_row

MODELS = ("augmented", "paper", "periodic")


class ObserverModel(NamedTuple):
    """A linear Gaussian state-space model over events (a pytree).

    ``z(k) = F[p(k)] z(k-1) + w``, ``w ~ N(0, Q)``; ``y(k) = H[p(k)] z(k) + v``,
    ``v ~ N(0, R)``, with ``p(k)`` the phase index of event ``k``.

    **Fields:**
    - ``F``: shape (n_phase, n_state, n_state), transition into an event of each phase.
    - ``H``: shape (n_phase, n_state), the (scalar) measurement row of each phase.
    - ``Q``: shape (n_state, n_state), process-noise covariance [(A/F)^2 per event].
    - ``R``: shape (), measurement-noise variance [(A/F)^2].
    """

    F: jax.Array
    H: jax.Array
    Q: jax.Array
    R: jax.Array


def check_model(kind: str) -> str:
    return check_choice(kind, MODELS, "observer model")


def fold_taps(c, n_cyl: int):
    """Fold taps onto ``n_cyl`` cyclic states: ``c_fold[j mod n_cyl] += c[j]``.

    **Arguments:** ``c``: shape (..., n_taps). **Returns:** shape (..., n_cyl).
    """
    c = jnp.asarray(c)
    n_taps = c.shape[-1]
    pad = (-n_taps) % n_cyl
    c = jnp.concatenate([c, jnp.zeros(c.shape[:-1] + (pad,), c.dtype)], axis=-1)
    return c.reshape(c.shape[:-1] + (-1, n_cyl)).sum(axis=-2)


def cyclic_shift(n_cyl: int, dtype=None):
    """The paper's eq. 16: ``A[r, s] = 1`` iff ``s = r - 1 (mod n_cyl)``. Shape (n, n)."""
    r = jnp.arange(n_cyl)
    return (r[None, :] == (r[:, None] - 1) % n_cyl).astype(dtype or jnp.result_type(float))


def _shift_row(row, power):
    """``row @ A^power`` for the cyclic shift ``A``: ``out[s] = row[(s + power) mod n]``.

    ``power`` may be a traced integer (the delay's integer part).
    """
    n = row.shape[-1]
    return row[(jnp.arange(n) + power) % n]


def _sensor_row(taps, exhausting: int, firing_order: FiringOrder, kernel: SensorKernel):
    """Row mapping ``X(k-1)`` to the sensor drive at event ``k`` (:func:`~afrjax.plant.sensor.sensor_row`).

    ``u(k-m) = taps[cyl(k-m)] A^(1-m) X(k-1)``; ``taps``: shape (n_cyl, n_cyl), folded taps
    of the mixture at events where each (0-based) cylinder exhausts; ``exhausting``: the
    cylinder exhausting at event ``k``.
    """
    fo = jnp.asarray(firing_order.cylinder_of_phase)
    n = firing_order.n_cyl
    pos = int(firing_order.phase_of_cylinder[exhausting])
    return sensor_row(kernel, lambda m: _shift_row(taps[fo[(pos - m) % n]], 1 - m))


def make_observer_model(params: EventModelParams, period_s, firing_order, *,
                        kind: str = "augmented", discretisation: str = "zoh",
                        q=1e-6, r=4e-4, q_sensor=0.0, c_phase=None) -> ObserverModel:
    """Build an observer model from event-model parameters.

    **Arguments:**
    - ``params``: :class:`~afrjax.plant.event_model.EventModelParams`; the observer uses
      ``c``, ``time_constant_s`` and ``delay_events`` (not ``K`` or the air flow: the
      observer estimates the cylinders' A/F from the sensor alone).
    - ``period_s``: event period ``Ts`` [s], a scalar (see :func:`model_period_s`).
    - ``firing_order``: static tuple of cylinder numbers, e.g. ``(1, 3, 4, 2)``.
    - ``kind``: ``"augmented"``, ``"paper"`` or ``"periodic"`` (static).
    - ``discretisation``: ``"zoh"`` or ``"tustin"`` (static; ignored by ``"paper"``).
    - ``q``: process-noise variance of each cylinder's A/F [(A/F)^2 per event]: how far a
      cylinder's A/F may move from one event to the next.
    - ``r``: sensor-noise variance [(A/F)^2] (``0.02**2`` for 0.02 A/F white noise).
    - ``q_sensor``: process-noise variance of the sensor state [(A/F)^2 per event].
    - ``c_phase``: ``"periodic"`` only: shape (n_cyl, n_taps), the taps of the mixture at
      events where cylinder ``i+1`` exhausts; default: ``params.c`` for every cylinder.

    **Returns:** :class:`ObserverModel`; ``n_state = n_cyl`` for ``"paper"``, ``n_cyl + 1``
    otherwise; ``n_phase = 1``, or ``n_cyl`` for ``"periodic"``.
    """
    check_model(kind)
    order = FiringOrder.of(firing_order)
    n_cyl = order.n_cyl
    c = jnp.asarray(params.c)
    dtype = jnp.result_type(c.dtype, jnp.asarray(params.time_constant_s).dtype)
    A = cyclic_shift(n_cyl, dtype)
    q = jnp.asarray(q, dtype)
    R = jnp.asarray(r, dtype)
    if kind == "paper":
        H = fold_taps(c, n_cyl).astype(dtype)[None, :]
        return ObserverModel(A[None], H, q * jnp.eye(n_cyl, dtype=dtype), R)
    check_discretisation(discretisation)
    if kind == "periodic" and c_phase is not None:
        taps = fold_taps(jnp.asarray(c_phase, dtype), n_cyl)
        if taps.shape[0] != n_cyl:
            raise ValueError(f"c_phase needs one row per cylinder ({n_cyl}), got {taps.shape[0]}")
    else:
        taps = jnp.broadcast_to(fold_taps(c, n_cyl).astype(dtype), (n_cyl, n_cyl))
    kernel = sensor_kernel(params.time_constant_s, params.delay_events, period_s,
                           discretisation=discretisation, max_delay_events=None)
    pole = kernel.pole
    phases = range(n_cyl) if kind == "periodic" else (int(order.cylinder_of_phase[0]),)
    n = n_cyl + 1
    Fs, Hs = [], []
    for exhausting in phases:
        row = _sensor_row(taps, exhausting, order, kernel)
        F = jnp.zeros((n, n), dtype)
        F = F.at[:n_cyl, :n_cyl].set(A).at[n_cyl, :n_cyl].set(row).at[n_cyl, n_cyl].set(pole)
        Fs.append(F)
        Hs.append(jnp.zeros(n, dtype).at[n_cyl].set(1.0))
    Q = jnp.zeros((n, n), dtype).at[:n_cyl, :n_cyl].set(q * jnp.eye(n_cyl, dtype=dtype))
    Q = Q.at[n_cyl, n_cyl].set(jnp.asarray(q_sensor, dtype))
    return ObserverModel(jnp.stack(Fs), jnp.stack(Hs), Q, R)


def make_event_observer_model(taps_back, time_constant_s, delay_events, period_s, n_cyl: int, *,
                              kind: str = "augmented", discretisation: str = "zoh", q=1e-6, r=4e-4,
                              q_sensor=0.0) -> ObserverModel:
    """One event's observer model from the taps of the mixtures its reading sees.

    Where the mixture's taps differ from event to event (mixing by mass with the
    cylinders' fuel different, :func:`event_mixture_taps`), the sensor drive at event ``k``
    is ``u(k-m) = taps(k-m) . [L(k-m), L(k-m-1), ...] = fold(taps(k-m)) A^(1-m) X(k-1)``,
    each mixture with its own taps: exact, in holds and across steps.

    **Arguments:** ``taps_back``: shape (M, n_taps), the taps of the mixtures at events
    ``k, k-1, ..., k-M+1`` (``M`` at least the delay's whole events + 3; a larger index
    takes the last row); ``time_constant_s``, ``delay_events``, ``period_s``: this event's;
    ``n_cyl``: static; ``kind``: ``"augmented"`` / ``"periodic"`` (the same state; the
    per-phase taps are in ``taps_back``) or ``"paper"`` (``y(k) = fold(taps(k)) X(k)``); the
    rest as :func:`make_observer_model`. Traceable (jit, vmap over events).

    **Returns:** :class:`ObserverModel` with one phase.
    """
    check_model(kind)
    taps_back = jnp.asarray(taps_back)
    dtype = jnp.result_type(taps_back.dtype, jnp.asarray(time_constant_s).dtype)
    folded = fold_taps(taps_back, n_cyl).astype(dtype)  # (M, n_cyl)
    A = cyclic_shift(n_cyl, dtype)
    q = jnp.asarray(q, dtype)
    R = jnp.asarray(r, dtype)
    if kind == "paper":
        return ObserverModel(A[None], folded[:1], q * jnp.eye(n_cyl, dtype=dtype), R)
    check_discretisation(discretisation)
    kernel = sensor_kernel(time_constant_s, delay_events, period_s, discretisation=discretisation,
                           max_delay_events=None)
    last = folded.shape[0] - 1
    row = sensor_row(kernel, lambda m: _shift_row(folded[jnp.minimum(m, last)], 1 - m))
    n = n_cyl + 1
    F = jnp.zeros((n, n), dtype).at[:n_cyl, :n_cyl].set(A).at[n_cyl, :n_cyl].set(row).at[n_cyl, n_cyl].set(kernel.pole)
    H = jnp.zeros(n, dtype).at[n_cyl].set(1.0)
    Q = jnp.zeros((n, n), dtype).at[:n_cyl, :n_cyl].set(q * jnp.eye(n_cyl, dtype=dtype))
    Q = Q.at[n_cyl, n_cyl].set(jnp.asarray(q_sensor, dtype))
    return ObserverModel(F[None], H[None], Q, R)


def event_observer_models(taps_back, time_constant_s, delay_events, period_s, n_cyl: int, *,
                          kind: str = "augmented", discretisation: str = "zoh", q=1e-6, r=4e-4,
                          q_sensor=0.0) -> ObserverModel:
    """:func:`make_event_observer_model` of every event: ``taps_back`` shape (n_events, M,
    n_taps), the rest shape (n_events,). **Returns:** :class:`ObserverModel` with ``F``
    shape (n_events, n_state, n_state) and ``H`` shape (n_events, n_state) (event ``k`` is
    phase index ``k``)."""
    m = jax.vmap(lambda tb, T, d, ts: make_event_observer_model(
        tb, T, d, ts, n_cyl, kind=kind, discretisation=discretisation, q=q, r=r, q_sensor=q_sensor))(
        taps_back, time_constant_s, delay_events, period_s)
    return ObserverModel(m.F[:, 0], m.H[:, 0], m.Q[0], m.R[0])


def event_mixture_taps(c, fuel_mg, n_cyl: int, n_back: int, *, mixing: str = "mass") -> np.ndarray:
    """The taps of every event's mixture, and of the ``n_back - 1`` mixtures before it.

    **Arguments:** ``c``: shape (n_taps,) or (n_events, n_taps) (a map's taps per event, or
    the periodic model's ``c_phase`` of each event's exhausting cylinder); ``fuel_mg``:
    shape (n_events,), each event's logged fuel; ``mixing``: ``"mass"`` (each pulse weighted
    by its fuel, :func:`~afrjax.plant.mixing.fuel_weighted_taps`) or ``"afr"`` (the taps as
    given). Before event 0 the engine ran on the first cycle, as
    :func:`~afrjax.plant.event_model.simulate` has it (``initial="periodic"``): its fuel, and
    event 0's taps. numpy.

    **Returns:** shape (n_events, n_back, n_taps): ``[k, m]``, the taps of the mixture at
    event ``k - m`` as weights on the pulses' A/F (for :func:`make_event_observer_model`).
    """
    from ..plant.mixing import check_mixing, fuel_weighted_taps

    check_mixing(mixing)
    fuel = np.asarray(fuel_mg, dtype=float)
    n = fuel.shape[0]
    c = np.asarray(c, dtype=float)
    n_taps = c.shape[-1]
    c = np.broadcast_to(c, (n, n_taps))
    pad = n_back + n_taps
    pad += (-pad) % n_cyl
    fuel_ext = np.concatenate([fuel[np.mod(np.arange(-pad, 0), n_cyl)], fuel])
    c_ext = np.concatenate([np.broadcast_to(c[0], (pad, n_taps)), c])
    mixture = np.arange(pad, pad + n)[:, None] - np.arange(n_back)[None, :]  # (n, n_back): event k - m
    taps = c_ext[mixture]
    if mixing == "afr":
        return taps
    return fuel_weighted_taps(taps, fuel_ext[mixture[..., None] - np.arange(n_taps)])  # pulse j before mixture k - m


def model_period_s(speed_rpm, n_cyl: int):
    """The event period [s] a model is built for: that of the mean speed of a log."""
    return event_period_s(jnp.mean(jnp.asarray(speed_rpm)), n_cyl)


def phase_index(model: ObserverModel, cylinder):
    """Phase index of each event for a model: ``cylinder mod n_phase`` (0-based cylinders).

    **Arguments:** ``cylinder``: shape (n_events,), int, 0-based exhausting cylinder.
    **Returns:** shape (n_events,), int32: 0 for the time-invariant models, the cylinder
    for ``"periodic"``.
    """
    return (jnp.asarray(cylinder) % model.F.shape[-3]).astype(jnp.int32)


def n_cyl_of(model: ObserverModel, kind: str) -> int:
    """Number of cylinder states of a model of ``kind``."""
    n = model.F.shape[-1]
    return n if kind == "paper" else n - 1
