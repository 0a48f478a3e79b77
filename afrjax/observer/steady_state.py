"""Steady-state Kalman gains and the fixed-gain filter, the cheap path for long logs.

:func:`steady_state_gains` runs the filter's covariance recursion (no data needed) to its
periodic steady state -- by the structure-preserving doubling algorithm for a time-invariant
model, event by event for a periodic one; :func:`steady_state_filter` then runs a mean-only
recursion with those gains and the same gate as :func:`afrjax.observer.kalman.kalman_filter`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._batched import ex, mv, symmetrize, vdot
from .kalman import FilterInit, FilterResult, _as_dtype, _gate, _innovation, _joseph, _logs_last, _predict
from .models import ObserverModel


class SteadyStateGains(NamedTuple):
    """Periodic steady state of the filter's covariance recursion, one row per phase index.

    **Fields:** ``gain``: shape (n_phase, n_state); ``innovation_var``: shape (n_phase,);
    ``cov``: shape (n_phase, n_state, n_state), the filtered covariance;
    ``change``: shape (), the largest relative change of ``gain`` over the second half of
    the iterations (a convergence check).
    """

    gain: jax.Array
    innovation_var: jax.Array
    cov: jax.Array
    change: jax.Array


def steady_state_gains(model: ObserverModel, cycle_phase, *, n_events: int | None = None,
                       p0=1.0) -> SteadyStateGains:
    """Iterate the covariance recursion (no data needed) to its periodic steady state.

    **Arguments:** ``cycle_phase``: shape (n_per,), the phase indices of one cycle in the
    order they occur (``[0]`` for a time-invariant model; the 0-based cylinders in firing
    order for ``"periodic"``); every phase index of the model must occur exactly once;
    ``n_events``: static number of events the recursion runs. A time-invariant model
    (one phase) uses doubling: ``ceil(log2(n_events))`` steps, each doubling the events
    covered (from ``P- = Q``; ``p0`` is not used; default ``2^24`` events). A periodic
    model iterates the recursion event by event from ``P = p0 I`` (rounded up to whole
    cycles; default 16,384 events); this converges geometrically and slowly for small
    ``q``: with ``q = 1e-6``, ``r = 4e-4`` 4,000 events leave the gain about 1e-5 away.

    **Returns:** :class:`SteadyStateGains`; ``change`` compares the gain with the one after
    half the events (an upper estimate of the remaining error). An unobservable mode
    driven by process noise has no steady covariance (it grows), but its gain stays finite.
    """
    cycle_phase = jnp.asarray(cycle_phase, jnp.int32)
    n_phase, n = model.F.shape[0], model.F.shape[-1]
    zero = jnp.zeros(n, model.F.dtype)

    def filtered(P_pred, p):  # gain, innovation variance, filtered covariance
        H = model.H[p]
        _, S, PHt = _innovation(H, model.R, zero, P_pred, 0.0)
        gain = PHt / S
        return gain, S, _joseph(P_pred, PHt, H, model.R, gain)

    if cycle_phase.shape[0] == 1:
        n_events = 2 ** 24 if n_events is None else n_events
        P_pred, P_half = _doubling(model, cycle_phase[0], max(1, math.ceil(math.log2(max(n_events, 2)))))
        gain, S, P = filtered(P_pred, cycle_phase[0])
        prev = filtered(P_half, cycle_phase[0])[0]
        gain, S, P, prev = gain[None], S[None], P[None], prev[None]
    else:
        def one_step(P, p):
            _, P_pred = _predict(model.F[p], model.Q, zero, P)
            gain, S, P = filtered(P_pred, p)
            return P, (gain, S, P)

        def one_cycle(P, _):
            return jax.lax.scan(one_step, P, cycle_phase)

        n_events = 16384 if n_events is None else n_events
        n_cycles = max(2, -(-n_events // cycle_phase.shape[0]))
        P0 = jnp.asarray(p0, model.F.dtype) * jnp.eye(n, dtype=model.F.dtype)
        _, (gains, Ss, Ps) = jax.lax.scan(one_cycle, P0, None, length=n_cycles)
        gain, S, P, prev = gains[-1], Ss[-1], Ps[-1], gains[n_cycles // 2]
    change = jnp.max(jnp.abs(gain - prev)) / jnp.maximum(jnp.max(jnp.abs(gain)), 1e-30)
    return SteadyStateGains(
        jnp.zeros((n_phase, n), model.F.dtype).at[cycle_phase].set(gain),
        jnp.zeros((n_phase,), model.F.dtype).at[cycle_phase].set(S),
        jnp.zeros((n_phase, n, n), model.F.dtype).at[cycle_phase].set(P),
        change)


def _doubling(model: ObserverModel, p, n_doublings: int):
    """Steady prediction covariance of a time-invariant model by the structure-preserving
    doubling algorithm (Chu, Fan & Lin 2005): after ``j`` doublings ``X`` equals ``2^j``
    steps of the Riccati recursion from ``P- = Q``. Returns ``(X, X one doubling earlier)``.
    """
    F, H = model.F[p], model.H[p]
    n = F.shape[0]
    eye = jnp.eye(n, dtype=F.dtype)

    def step(carry, _):
        A, G, X = carry
        W = eye + G @ X
        WA, WG = jnp.linalg.solve(W, A), jnp.linalg.solve(W, G)
        A, G, X = A @ WA, symmetrize(G + A @ WG @ A.T), symmetrize(X + A.T @ X @ WA)
        return (A, G, X), X

    init = (F.T, jnp.outer(H, H) / model.R, model.Q)
    _, Xs = jax.lax.scan(step, init, None, length=n_doublings + 1)
    return Xs[-1], Xs[-2]


def steady_state_filter(model: ObserverModel, gains: SteadyStateGains, afr_sensor, phase,
                        init_mean, *, gate_chi2=0.0, gate_reset_events=4, gate_window=4,
                        unroll: int = 1) -> FilterResult:
    """Filter with fixed (steady-state) gains: a mean-only recursion for long logs.

    ``m = F m; v = y - H m; m += K[p] v`` with the gate on ``v^2 / S[p]`` (no covariance
    inflation on a reset: the gains are fixed). Same result type as :func:`kalman_filter`;
    ``cov`` holds the steady covariance's diagonal of each event's phase, shape
    (n_events, n_state).

    **Arguments:** ``gains``: :func:`steady_state_gains` of ``model``; ``afr_sensor``: shape
    (n_events,) for one log or (n_logs, n_events) for many (then vectorised over the logs,
    and every result field has a leading n_logs axis); ``init_mean``: shape (n_state,) or
    (n_logs, n_state); the rest as :func:`kalman_filter`.
    """
    dtype = model.F.dtype
    y = _as_dtype(afr_sensor, dtype)
    batched = y.ndim == 2
    y = y.T if batched else y  # (n_events, *b)
    batch = y.shape[1:]
    n = model.F.shape[-1]
    mean0 = _logs_last(_as_dtype(init_mean, dtype), 1)
    mean0 = jnp.broadcast_to(ex(mean0, 1 + len(batch) - mean0.ndim), (n,) + batch)
    phase = jnp.asarray(phase, jnp.int32)
    valid = jnp.isfinite(y)

    def step(carry, xs):
        mean, burst, n_rej = carry
        y_k, ok, p = xs
        m_pred = mv(model.F[p], mean)
        v = y_k - vdot(model.H[p], m_pred)
        accepted, rejected, _, burst = _gate(ok, v, gains.innovation_var[p], gate_chi2, burst,
                                             gate_reset_events, gate_window)
        mean = m_pred + jnp.where(accepted, v, 0.0) * ex(gains.gain[p], len(batch))
        return (mean, burst, n_rej + rejected.astype(jnp.int32)), (
            mean, jnp.where(ok, v, jnp.nan), accepted)

    zeros = jnp.zeros(batch, jnp.int32)
    (mean, _, n_rej), (means, v, accepted) = jax.lax.scan(
        step, (mean0, (zeros, zeros), zeros), (jnp.where(valid, y, 0.0), valid, phase),
        unroll=unroll)
    S = jnp.broadcast_to(ex(gains.innovation_var[phase], len(batch)), y.shape)
    cov_diag = jnp.diagonal(gains.cov, axis1=-2, axis2=-1)[phase]  # (n_events, n)
    final_cov = gains.cov[phase[-1]]
    if batched:
        first = lambda x: jnp.moveaxis(x, -1, 0)
        n_logs = y.shape[1]
        return FilterResult(first(means), jnp.broadcast_to(cov_diag, (n_logs,) + cov_diag.shape),
                            first(v), first(S), first(accepted), n_rej,
                            FilterInit(first(mean), jnp.broadcast_to(final_cov, (n_logs, n, n))))
    return FilterResult(means, cov_diag, v, S, accepted, n_rej, FilterInit(mean, final_cov))


#: the error fraction the fixed-gain filter's settling time is counted to (1 %)
SETTLE_FRACTION = 0.01


def fixed_gain_settling_events(F, H, gain) -> float:
    """Events the fixed-gain filter takes to bring an error of its state down to
    :data:`SETTLE_FRACTION`: the slowest mode of its closed loop over one cycle.

    The filter's error moves as ``e <- (I - K H) F e`` at every event
    (:func:`steady_state_filter`), so over one cycle of phases by the product of those
    matrices; its largest eigenvalue modulus ``rho`` sets the settling,
    ``n_events_in_cycle * ln(0.01) / ln(rho)`` (inf where ``rho >= 1``). numpy.

    **Arguments:** ``F``: shape (n_per, n, n), ``H``: shape (n_per, n), ``gain``: shape
    (n_per, n): one cycle's models and gains in the order they occur (one row for a
    time-invariant model).
    """
    F, H, gain = (np.asarray(x, float) for x in (F, H, gain))
    n = F.shape[-1]
    M = np.eye(n)
    for Fp, Hp, Kp in zip(F, H, gain):
        M = (np.eye(n) - np.outer(Kp, Hp)) @ Fp @ M
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    if not np.isfinite(rho) or rho >= 1.0:
        return math.inf
    if rho <= 0.0:
        return float(len(F))
    return len(F) * math.log(SETTLE_FRACTION) / math.log(rho)
