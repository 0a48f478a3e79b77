"""The Kalman filter over events (paper eq. 13), as one ``lax.scan``.

Per event ``k`` (phase index ``p``): predict ``m- = F[p] m``, ``P- = F[p] P F[p]^T + Q``;
innovation ``v = y - H[p] m-`` with variance ``S = H[p] P- H[p]^T + R``; gain
``K = P- H[p]^T / S``; update ``m = m- + K v`` and the Joseph form
``P = (I - K H) P- (I - K H)^T + R K K^T``, symmetrised. A NaN sample skips the update
(``K = 0``). Optional chi-square gating: a sample whose ``v^2 / S`` exceeds ``gate_chi2``
(1 degree of freedom, e.g. 16 = 4 sigma) is rejected and counted; after
``gate_reset_events`` rejections in one burst (a burst ends after ``gate_window``
accepted samples in a row) the next failing sample is taken for a real change, not an
outlier: ``P-`` is inflated until ``v^2 / S = gate_chi2`` and the sample is accepted, so a
step in the A/F cannot lock the filter out.

The initial mean and covariance are those of the state *before* event 0 (as in filterpy:
``predict`` then ``update`` per sample); :func:`initial_state` builds them from the first
valid samples.

Everything is jit-, vmap- and grad-compatible: vmap over logs (``afr_sensor``), over
models (parameters, noise settings) or both; :func:`kalman_filter_batch` runs many logs
with one model several times faster than vmap on a CPU (logs in the vector axis). :func:`negative_log_likelihood` and
:func:`prediction_errors` are differentiable losses for identification.
:func:`filter_step` is one event of the filter, for loops that decide between events
(:mod:`afrjax.control`). All three paths run the one step :func:`_step`; the products over
trailing log axes are in :mod:`afrjax.observer._batched`, the fixed-gain path for long logs
(steady-state gains by Riccati doubling) in :mod:`afrjax.observer.steady_state`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._batched import ex, mm, mv, outer, symmetrize, vdot
from .models import ObserverModel

COVARIANCE_OUTPUTS = ("full", "diag", "none")


class FilterInit(NamedTuple):
    """The state before event 0: ``mean`` shape (n_state,), ``cov`` shape (n_state, n_state)."""

    mean: jax.Array
    cov: jax.Array


class FilterResult(NamedTuple):
    """Output of :func:`kalman_filter` (leading axes: any vmap axes, then events).

    **Fields:**
    - ``mean``: shape (n_events, n_state), filtered means ``E[z(k) | y(0..k)]``.
    - ``cov``: shape (n_events, n_state, n_state) (``cov="full"``), (n_events, n_state)
      (``"diag"``: the variances) or None (``"none"``).
    - ``innovation``: shape (n_events,), ``y(k) - H m-(k)`` [A/F]; NaN where the sample is missing.
    - ``innovation_var``: shape (n_events,), ``S(k)`` [(A/F)^2].
    - ``accepted``: shape (n_events,), bool: the sample updated the state.
    - ``n_rejected``: shape (), int32: valid samples rejected by the gate.
    - ``final``: :class:`FilterInit` after the last event (to continue a log in chunks).
    """

    mean: jax.Array
    cov: jax.Array | None
    innovation: jax.Array
    innovation_var: jax.Array
    accepted: jax.Array
    n_rejected: jax.Array
    final: FilterInit


def initial_state(model: ObserverModel, afr_sensor, n_cyl: int, *, n_samples: int = 4,
                  p0=1.0, afr_default=14.7) -> FilterInit:
    """The state before event 0 from the first valid samples.

    Every cylinder state starts at the mean of the first ``n_samples`` valid samples (the
    log's mean A/F, no imbalance assumed); a sensor state (``n_state > n_cyl``) at the first
    valid sample. Covariance ``p0 * I`` [(A/F)^2]. With no valid sample: ``afr_default``.

    **Arguments:** ``afr_sensor``: shape (n_events,), NaN for missing samples.
    **Returns:** :class:`FilterInit`.
    """
    y = jnp.asarray(afr_sensor)
    n_state = model.F.shape[-1]
    dtype = model.F.dtype
    valid = jnp.isfinite(y)
    rank = jnp.cumsum(valid)
    take = valid & (rank <= n_samples)
    y_safe = jnp.where(valid, y, 0.0)
    count = jnp.sum(take)
    level = jnp.where(count > 0, jnp.sum(jnp.where(take, y_safe, 0.0)) / jnp.maximum(count, 1),
                      afr_default)
    first = jnp.where(count > 0, jnp.sum(jnp.where(valid & (rank == 1), y_safe, 0.0)), afr_default)
    mean = jnp.full((n_state,), level, dtype)
    if n_state > n_cyl:
        mean = mean.at[n_cyl:].set(first.astype(dtype))
    return FilterInit(mean, jnp.asarray(p0, dtype) * jnp.eye(n_state, dtype=dtype))


def _predict(F, Q, mean, P):
    """``m- = F m``, ``P- = F P F^T + Q``."""
    k = P.ndim - 2
    return mv(F, mean), mm(mm(F, P), jnp.swapaxes(F, 0, 1)) + ex(Q, k - (Q.ndim - 2))


def _innovation(H, R, m_pred, P_pred, y):
    """``(v, S, P- H^T)`` for the readings ``y`` (already free of NaN)."""
    PHt = mv(P_pred, H)
    return y - vdot(H, m_pred), vdot(H, PHt) + R, PHt


def _joseph(P_pred, PHt, H, R, gain):
    """Joseph form ``(I - K H) P- (I - K H)^T + R K K^T``, symmetrised, for any gain ``K``.

    The products use the rank one of ``K H``: ``M = (I - K H) P- = P- - K (P- H^T)^T``,
    ``M (I - K H)^T = M - (M H^T) K^T``, and with ``R K K^T``:
    ``P = M - (M H^T - R K) K^T``. ``K = 0`` leaves ``P-`` unchanged.
    """
    M = P_pred - outer(gain, PHt)
    return symmetrize(M - outer(mv(M, H) - R * gain, gain))


def _gate(valid, v, S, gate_chi2, burst, gate_reset_events, gate_window):
    """Chi-square gate with burst counting.

    ``burst = (rejections in the current burst, accepted samples since the last
    rejection)``; a burst ends after ``gate_window`` accepted samples in a row.
    **Returns:** ``(accepted, rejected, reset, burst)``; ``reset``: a failing sample accepted
    because its burst already holds ``gate_reset_events`` rejections (a real change).
    """
    n_burst, n_clean = burst
    passes = (gate_chi2 <= 0) | (v * v <= gate_chi2 * S)
    reset = valid & ~passes & (n_burst >= gate_reset_events)
    accepted = valid & (passes | reset)
    rejected = valid & ~accepted
    n_clean = jnp.where(rejected, 0, n_clean + accepted.astype(jnp.int32))
    n_burst = jnp.where(rejected, n_burst + 1, jnp.where(n_clean >= gate_window, 0, n_burst))
    return accepted, rejected, reset, (n_burst, n_clean)


def _check_cov(cov):
    if cov not in COVARIANCE_OUTPUTS:
        raise ValueError(f"cov must be one of {COVARIANCE_OUTPUTS}, got {cov!r}")


def _step(model: ObserverModel, mean, P, y, valid, p, q_k, first, burst, gate):
    """One event of the filter: predict, innovation, gate, Joseph update.

    **Arguments:** ``mean``, ``P``: the state before the event (layout of
    :mod:`afrjax.observer._batched`); ``y``: the reading, free of NaN; ``valid``: it may be
    used; ``p``: the phase index; ``q_k``: extra variance of state 0, added as ``q_k *
    first``; ``burst``: the gate's counters; ``gate``: ``(gate_chi2, gate_reset_events,
    gate_window)``, or None for no gate (every valid sample accepted).

    **Returns:** ``(mean, P, burst, v, S, accepted, rejected)``.
    """
    R = model.R
    F, H = model.F[p], model.H[p]
    m_pred, P_pred = _predict(F, model.Q, mean, P)
    P_pred = P_pred + q_k * first
    v, S, PHt = _innovation(H, R, m_pred, P_pred, y)
    if gate is None:
        accepted, rejected = valid, jnp.zeros(v.shape, bool)
    else:
        gate_chi2, gate_reset_events, gate_window = gate
        accepted, rejected, reset, burst = _gate(valid, v, S, gate_chi2, burst,
                                                 gate_reset_events, gate_window)
        # a reset (a real change, not an outlier): inflate P- until v^2 / S = gate_chi2
        scale = jnp.where(reset, jnp.maximum(1.0, (v * v - gate_chi2 * R)
                                             / jnp.maximum(gate_chi2 * (S - R), 1e-30)), 1.0)
        P_pred, PHt, S = scale * P_pred, scale * PHt, scale * (S - R) + R
    gain = jnp.where(accepted, PHt / S, 0.0)
    mean = m_pred + ex(gain, v.ndim - (gain.ndim - 1)) * v
    P = _joseph(P_pred, PHt, H, R, gain)
    return mean, P, burst, v, S, accepted, rejected


def _standard_diag(P_pred, PHt, gain):
    """The updated covariance's diagonal in the standard form, ``diag(P-) - K * (P- H^T)``
    (the Joseph form's to rounding). What the one-log two-pass filter writes per event: read
    off the carried Joseph ``P`` instead, it cost XLA's CPU backend 2.5x the whole recursion
    there (measured 2026-12-21; the one-pass and batched filters showed no such cost)."""
    return jnp.stack([P_pred[i, i] for i in range(P_pred.shape[0])]) - gain * PHt


def _first_entry(n: int, dtype, k: int = 0):
    """The (n, n) one-hot of entry (0, 0) with ``k`` trailing axes: where ``q_event`` goes."""
    return ex(jnp.zeros((n, n), dtype).at[0, 0].set(1.0), k)


def _filter_core(model, y, phase, mean0, P0, q_event, gate_chi2, gate_reset_events,
                 gate_window, cov, unroll, mask=None):
    """:func:`_step` scanned over events; ``y`` shape (n_events, *b), states as in
    :mod:`afrjax.observer._batched`.

    With ``mask`` (shape (n_events,), shared by all logs) the covariance recursion has no
    log axes (``P0``, ``q_event`` shared) and the gate is off.
    """
    shared = mask is not None
    n = model.F.shape[-1]
    valid = mask if shared else jnp.isfinite(y)
    y_safe = jnp.where(ex(valid, y.ndim - valid.ndim), y, 0.0)
    first = _first_entry(n, y.dtype, P0.ndim - 2)
    if q_event.ndim == 2 and P0.ndim == 2:  # one log, a variance per state: diagonal matrices
        q_event, first = jax.vmap(jnp.diag)(q_event), jnp.ones((), y.dtype)
    elif q_event.ndim == 3 and P0.ndim == 2:  # one log, a covariance per event
        first = jnp.ones((), y.dtype)
    gate = None if shared else (gate_chi2, gate_reset_events, gate_window)

    def step(carry, xs):
        mean, P, burst, n_rej = carry
        y_k, ok, p, q_k = xs
        mean, P, burst, v, S, accepted, rejected = _step(model, mean, P, y_k, ok, p, q_k, first,
                                                         burst, gate)
        out_cov = _cov_output(P, cov)
        out = (mean, out_cov, jnp.where(ok, v, jnp.nan), S, accepted)
        return (mean, P, burst, n_rej + rejected.astype(jnp.int32)), out

    zeros = jnp.zeros(y.shape[1:], jnp.int32)
    carry0 = (mean0, P0, (zeros, zeros), zeros)

    def one_pass():
        (mean, P, _, n_rej), outs = jax.lax.scan(
            step, carry0, (y_safe, valid, phase, q_event), unroll=unroll)
        return outs, n_rej, mean, P

    if shared or y.ndim != 1 or P0.ndim != 2:
        return one_pass()
    # One log: without the gate the covariances depend on no reading, so they run in a loop
    # of their own and the means in a second, light one (the same arithmetic as _step).
    def two_pass():
        return _two_pass(model, y_safe, valid, phase, mean0, P0, q_event, first, cov, unroll)

    if isinstance(gate_chi2, (int, float)) and not isinstance(gate_chi2, bool):
        return two_pass() if gate_chi2 <= 0 else one_pass()
    return jax.lax.cond(jnp.asarray(gate_chi2) <= 0, two_pass, one_pass)


def _two_pass(model, y, valid, phase, mean0, P0, q_event, first, cov, unroll):
    """:func:`_filter_core` of one log with the gate off, in two scans: the covariance
    recursion (gains, innovation variances, covariance outputs), then the means. Every
    valid sample is accepted, as in :func:`_step` without a gate."""
    R = model.R
    n = model.F.shape[-1]
    zero = jnp.zeros(n, P0.dtype)  # the covariance pass has no mean (XLA drops its half)

    def cov_step(P, xs):
        ok, p, q_k = xs
        F, H = model.F[p], model.H[p]
        _, P_pred = _predict(F, model.Q, zero, P)
        P_pred = P_pred + q_k * first
        _, S, PHt = _innovation(H, R, zero, P_pred, 0.0)
        gain = jnp.where(ok, PHt / S, 0.0)
        P = _joseph(P_pred, PHt, H, R, gain)
        # one output row per event (gain, S and the covariance output side by side): each
        # output of a scan is a write of its own per event, and they cost more than the
        # recursion (measured); the diagonal in the standard form (_standard_diag)
        out_cov = _standard_diag(P_pred, PHt, gain) if cov == "diag" else _cov_output(P, cov)
        return P, jnp.concatenate([gain, S[None]] + ([] if out_cov is None else [out_cov.reshape(-1)]))

    P, rows = jax.lax.scan(cov_step, P0, (valid, phase, q_event), unroll=unroll)
    gains, S = rows[:, :n], rows[:, n]
    covs = {"full": lambda r: r.reshape(-1, n, n), "diag": lambda r: r, "none": lambda r: None}[cov](rows[:, n + 1:])

    def mean_step(mean, xs):
        y_k, p, gain = xs
        m_pred = mv(model.F[p], mean)
        v = y_k - vdot(model.H[p], m_pred)
        mean = m_pred + gain * v
        return mean, (mean, v)

    mean, (means, v) = jax.lax.scan(mean_step, mean0, (y, phase, gains), unroll=unroll)
    outs = (means, covs, jnp.where(valid, v, jnp.nan), S, valid)
    return outs, jnp.zeros((), jnp.int32), mean, P


def _cov_output(P, cov: str):
    """What a filter writes of one event's covariance ``P`` (n, n, then any log axes, the
    layout of :mod:`afrjax.observer._batched`): all of it, its diagonal or nothing (``cov``)."""
    n = P.shape[0]
    return {"full": P, "diag": jnp.stack([P[i, i] for i in range(n)]), "none": None}[cov]


def _as_dtype(x, dtype):
    return jnp.asarray(x, dtype)


def kalman_filter(model: ObserverModel, afr_sensor, phase, init: FilterInit, *,
                  q_event=None, gate_chi2=0.0, gate_reset_events=4, gate_window=4,
                  cov: str = "diag", unroll: int = 1) -> FilterResult:
    """Filter one log.

    **Arguments:**
    - ``model``: :class:`~afrjax.observer.models.ObserverModel`.
    - ``afr_sensor``: shape (n_events,), the sensor readings [A/F], NaN = missing.
    - ``phase``: shape (n_events,), int, each event's phase index into ``model.F``/``H``
      (:func:`~afrjax.observer.models.phase_index`).
    - ``init``: :class:`FilterInit`, the state before event 0.
    - ``q_event``: optional, shape (n_events,): extra process-noise variance of the
      exhausting cylinder's state (state 0) at each event [(A/F)^2], e.g. where that
      cylinder's inputs changed (:func:`~afrjax.observer.estimate.input_steps`); or shape
      (n_events, n_state): extra variance of every state (a diagonal), e.g. of a cylinder
      whose change reaches the sensor only after the delay
      (:func:`~afrjax.observer.estimate.step_variance`); or shape (n_events, n_state,
      n_state): an extra covariance per event (a step common to all cylinders).
    - ``gate_chi2``: chi-square threshold (1 dof) of the innovation gate; ``<= 0`` is off.
    - ``gate_reset_events``, ``gate_window``: a burst of rejections ends after
      ``gate_window`` accepted samples in a row; once a burst holds ``gate_reset_events``
      rejections, the next failing sample is accepted with an inflated covariance.
    - ``cov``: ``"full"``, ``"diag"`` or ``"none"``: which covariances to return (static).
    - ``unroll``: scan unrolling (static; speed only).

    **Returns:** :class:`FilterResult`. For many logs, :func:`kalman_filter_batch` is the
    fast path (``vmap`` of this function works too).
    """
    _check_cov(cov)
    dtype = model.F.dtype
    y = _as_dtype(afr_sensor, dtype)
    q = jnp.zeros_like(y) if q_event is None else _as_dtype(q_event, dtype)
    (means, covs, v, S, accepted), n_rej, mean, P = _filter_core(
        model, y, jnp.asarray(phase, jnp.int32), _as_dtype(init.mean, dtype),
        _as_dtype(init.cov, dtype), q, gate_chi2, gate_reset_events, gate_window, cov, unroll)
    return FilterResult(means, covs, v, S, accepted, n_rej, FilterInit(mean, P))


class StepResult(NamedTuple):
    """One event of :func:`filter_step`: ``state`` (:class:`FilterInit` after the event),
    ``innovation`` (NaN where the sample is missing), ``innovation_var``, ``accepted``."""

    state: FilterInit
    innovation: jax.Array
    innovation_var: jax.Array
    accepted: jax.Array


def filter_step(model: ObserverModel, state: FilterInit, afr_sensor, phase, *,
                q_event=0.0) -> StepResult:
    """One event of the filter (predict, then update), for loops that decide as they go.

    The same predict / Joseph update as :func:`kalman_filter` (no gate): scanned over a log
    it gives :func:`kalman_filter`'s means and covariances. A model of one phase built
    anew at every event (``F`` shape (1, n, n)) makes it a time-varying filter
    (:mod:`afrjax.observer.known_inputs`).

    **Arguments:**
    - ``model``: :class:`~afrjax.observer.models.ObserverModel`; ``state``: the state
      before the event, ``mean`` (n_state,) and ``cov`` (n_state, n_state).
    - ``afr_sensor``: scalar reading [A/F] (NaN = missing: no update); ``phase``: int, the
      event's phase index into ``model.F``/``H``.
    - ``q_event``: extra process-noise variance of state 0 [(A/F)^2].

    **Returns:** :class:`StepResult`.
    """
    dtype = model.F.dtype
    y = jnp.asarray(afr_sensor, dtype)
    valid = jnp.isfinite(y)
    first = _first_entry(model.F.shape[-1], dtype)
    mean, P, _, v, S, _, _ = _step(model, state.mean, state.cov, jnp.where(valid, y, 0.0), valid,
                                   phase, q_event, first, None, None)
    return StepResult(FilterInit(mean, P), jnp.where(valid, v, jnp.nan), S, valid)


def _logs_last(x, k_state: int):
    """(n_logs, ...) -> (..., n_logs) for an init field with ``k_state`` state axes."""
    return jnp.moveaxis(x, 0, -1) if x.ndim > k_state else x


def kalman_filter_batch(model: ObserverModel, afr_sensor, phase, init: FilterInit, *,
                        q_event=None, mask=None, gate_chi2=0.0, gate_reset_events=4,
                        gate_window=4, cov: str = "none", unroll: int = 1) -> FilterResult:
    """Filter many logs of one length with one model: the same filter, vectorised over logs.

    Equal to ``vmap(kalman_filter)`` over the logs, but runs the logs in the last (vector)
    axis of every product, which is several times faster on a CPU.

    **Arguments:**
    - ``afr_sensor``: shape (n_logs, n_events); ``phase``: shape (n_events,), shared.
    - ``init``: :class:`FilterInit` with fields (n_logs, n_state) and
      (n_logs, n_state, n_state), or unbatched ones (shared by the logs).
    - ``q_event``: None, (n_events,) (shared) or (n_logs, n_events).
    - ``mask``: optional, shape (n_events,), bool: the samples to use, the same for every
      log (they must be finite there). The covariance recursion then depends on no log and
      runs once for the batch -- the exact filter of each log at the cost of its mean
      recursion. Needs a shared ``init.cov`` and ``q_event``; the gate is off.
    - the rest as :func:`kalman_filter` (default ``cov="none"``: per-event covariances of
      many logs are large).

    **Returns:** :class:`FilterResult` with a leading n_logs axis on every field.
    """
    _check_cov(cov)
    dtype = model.F.dtype
    y = _as_dtype(afr_sensor, dtype).T  # (n_events, n_logs)
    n_events, n_logs = y.shape
    n = model.F.shape[-1]
    mean0 = _logs_last(_as_dtype(init.mean, dtype), 1)
    P0 = _logs_last(_as_dtype(init.cov, dtype), 2)
    q = jnp.zeros(n_events, dtype) if q_event is None else _as_dtype(q_event, dtype)
    mean0 = jnp.broadcast_to(ex(mean0, 2 - mean0.ndim), (n, n_logs))
    if mask is not None:
        if P0.ndim != 2 or q.ndim != 1:
            raise ValueError("mask= needs a shared init.cov (n_state, n_state) and q_event (n_events,)")
        mask = jnp.asarray(mask, bool)
    else:
        P0 = jnp.broadcast_to(ex(P0, 3 - P0.ndim), (n, n, n_logs))
        q = jnp.broadcast_to(q[:, None] if q.ndim == 1 else q.T, y.shape)
    (means, covs, v, S, accepted), n_rej, mean, P = _filter_core(
        model, y, jnp.asarray(phase, jnp.int32), mean0, P0, q, gate_chi2, gate_reset_events,
        gate_window, cov, unroll, mask)

    def first(x, state_axes):  # (n_events, *state, [n_logs]) -> (n_logs, n_events, *state)
        if x is None:
            return None
        if mask is not None and x.ndim == 1 + state_axes:  # shared by the logs
            return jnp.broadcast_to(x, (n_logs,) + x.shape)
        return jnp.moveaxis(x, -1, 0)

    P_final = jnp.broadcast_to(P, (n_logs, n, n)) if mask is not None else jnp.moveaxis(P, -1, 0)
    return FilterResult(first(means, 1), first(covs, 2 if cov == "full" else 1), first(v, 0),
                        first(S, 0), first(accepted, 0), n_rej,
                        FilterInit(jnp.moveaxis(mean, -1, 0), P_final))


class PredictionErrors(NamedTuple):
    """One-step prediction errors: ``innovation`` (0 where not accepted), ``innovation_var``
    and ``accepted``, each shape (n_events,)."""

    innovation: jax.Array
    innovation_var: jax.Array
    accepted: jax.Array


def prediction_errors(model: ObserverModel, afr_sensor, phase, init: FilterInit, *,
                      q_event=None, gate_chi2=0.0, gate_reset_events=4, gate_window=4) -> PredictionErrors:
    """The filter's one-step prediction errors, safe to differentiate (no NaN).

    ``innovation / sqrt(innovation_var)`` are the standardised residuals of a
    prediction-error (Gauss-Newton) fit of the model's parameters.
    """
    res = kalman_filter(model, afr_sensor, phase, init, q_event=q_event, gate_chi2=gate_chi2,
                        gate_reset_events=gate_reset_events, gate_window=gate_window, cov="none")
    v = jnp.where(res.accepted, res.innovation, 0.0)
    return PredictionErrors(v, res.innovation_var, res.accepted)


def negative_log_likelihood(model: ObserverModel, afr_sensor, phase, init: FilterInit, *,
                            q_event=None, gate_chi2=0.0, gate_reset_events=4, gate_window=4):
    """Gaussian negative log-likelihood of the accepted samples (prediction-error form).

    ``0.5 * sum_k [log(2 pi S(k)) + v(k)^2 / S(k)]`` over accepted samples. Shape ();
    differentiable in the model (hence in the parameters it was built from).
    """
    e = prediction_errors(model, afr_sensor, phase, init, q_event=q_event, gate_chi2=gate_chi2,
                          gate_reset_events=gate_reset_events, gate_window=gate_window)
    S = jnp.where(e.accepted, e.innovation_var, 1.0)
    terms = jnp.log(2.0 * math.pi * S) + e.innovation ** 2 / S
    return 0.5 * jnp.sum(jnp.where(e.accepted, terms, 0.0))


