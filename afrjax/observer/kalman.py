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
models (parameters, noise settings) or both. :func:`negative_log_likelihood` and
:func:`prediction_errors` are differentiable losses for identification.
:func:`steady_state_gains` and :func:`steady_state_filter` are the cheap path for long
logs: the periodic steady-state gains once, then a mean-only recursion.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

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
    - ``innovation``: shape (n_events,), ``y(k) - H m-(k)`` [A/F]; NaN where the sample is.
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


def symmetrize(P):
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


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


def _innovate(F, H, Q, R, mean, cov, y, q_k):
    """Predict and compute the innovation. Returns ``(m-, P-, v, S, valid, PHt)``."""
    m_pred = F @ mean
    P_pred = symmetrize(F @ cov @ F.T + Q)
    P_pred = P_pred.at[0, 0].add(q_k)
    valid = jnp.isfinite(y)
    v = jnp.where(valid, y, 0.0) - H @ m_pred
    PHt = P_pred @ H
    S = H @ PHt + R
    return m_pred, P_pred, v, S, valid, PHt


def _gate(valid, v, S, gate_chi2, burst, gate_reset_events, gate_window):
    """Chi-square gate with burst counting.

    ``burst = [rejections in the current burst, accepted samples since the last
    rejection]``; a burst ends after ``gate_window`` accepted samples in a row.
    **Returns:** ``(accepted, rejected, reset, burst)``; ``reset``: a failing sample accepted
    because its burst already holds ``gate_reset_events`` rejections (a real change).
    """
    n_burst, n_clean = burst[0], burst[1]
    on = gate_chi2 > 0
    passes = ~on | (v * v <= gate_chi2 * S)
    reset = valid & ~passes & (n_burst >= gate_reset_events)
    accepted = valid & (passes | reset)
    rejected = valid & ~accepted
    n_clean = jnp.where(rejected, 0, n_clean + accepted.astype(jnp.int32))
    n_burst = jnp.where(rejected, n_burst + 1, jnp.where(n_clean >= gate_window, 0, n_burst))
    return accepted, rejected, reset, jnp.stack([n_burst, n_clean])


def kalman_filter(model: ObserverModel, afr_sensor, phase, init: FilterInit, *,
                  q_event=None, gate_chi2=0.0, gate_reset_events=4, gate_window=4, cov: str = "diag",
                  unroll: int = 1) -> FilterResult:
    """Filter one log.

    **Arguments:**
    - ``model``: :class:`~afrjax.observer.models.ObserverModel`.
    - ``afr_sensor``: shape (n_events,), the sensor readings [A/F], NaN = missing.
    - ``phase``: shape (n_events,), int, each event's phase index into ``model.F``/``H``
      (:func:`~afrjax.observer.models.phase_index`).
    - ``init``: :class:`FilterInit`, the state before event 0.
    - ``q_event``: optional, shape (n_events,): extra process-noise variance of the
      exhausting cylinder's state (state 0) at each event [(A/F)^2], e.g. where that
      cylinder's inputs changed (:func:`~afrjax.observer.estimate.input_steps`).
    - ``gate_chi2``: chi-square threshold (1 dof) of the innovation gate; ``<= 0`` is off.
    - ``gate_reset_events``, ``gate_window``: a burst of rejections ends after
      ``gate_window`` accepted samples in a row; once a burst holds ``gate_reset_events``
      rejections, the next failing sample is accepted with an inflated covariance.
    - ``cov``: ``"full"``, ``"diag"`` or ``"none"``: which covariances to return (static).
    - ``unroll``: scan unrolling (static; speed only).

    **Returns:** :class:`FilterResult`.
    """
    if cov not in COVARIANCE_OUTPUTS:
        raise ValueError(f"cov must be one of {COVARIANCE_OUTPUTS}, got {cov!r}")
    y = jnp.asarray(afr_sensor, model.F.dtype)
    phase = jnp.asarray(phase, jnp.int32)
    eye = jnp.eye(model.F.shape[-1], dtype=model.F.dtype)

    q_event = jnp.zeros_like(y) if q_event is None else jnp.asarray(q_event, y.dtype)

    def step(carry, xs):
        mean, P, burst, n_rej = carry
        y_k, p, q_k = xs
        F, H = model.F[p], model.H[p]
        m_pred, P_pred, v, S, valid, PHt = _innovate(F, H, model.Q, model.R, mean, P, y_k, q_k)
        accepted, rejected, reset, burst = _gate(valid, v, S, gate_chi2, burst,
                                                 gate_reset_events, gate_window)
        # a reset (a real change, not an outlier): inflate P- until v^2 / S = gate_chi2
        scale = jnp.where(reset, jnp.maximum(1.0, (v * v - gate_chi2 * model.R)
                                             / jnp.maximum(gate_chi2 * (S - model.R), 1e-30)), 1.0)
        P_pred, PHt, S = scale * P_pred, scale * PHt, scale * (S - model.R) + model.R
        gain = jnp.where(accepted, PHt / S, 0.0)
        mean = m_pred + gain * v
        IKH = eye - jnp.outer(gain, H)
        P = symmetrize(IKH @ P_pred @ IKH.T + model.R * jnp.outer(gain, gain))
        out_cov = {"full": P, "diag": jnp.diagonal(P), "none": None}[cov]
        out = (mean, out_cov, jnp.where(valid, v, jnp.nan), S, accepted)
        return (mean, P, burst, n_rej + rejected.astype(jnp.int32)), out

    carry0 = (jnp.asarray(init.mean, model.F.dtype), jnp.asarray(init.cov, model.F.dtype),
              jnp.zeros(2, jnp.int32), jnp.zeros((), jnp.int32))
    (mean, P, _, n_rej), (means, covs, v, S, accepted) = jax.lax.scan(
        step, carry0, (y, phase, q_event), unroll=unroll)
    return FilterResult(means, covs, v, S, accepted, n_rej, FilterInit(mean, P))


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


class SteadyStateGains(NamedTuple):
    """Periodic steady state of the filter's covariance recursion, one row per phase index.

    **Fields:** ``gain``: shape (n_phase, n_state); ``innovation_var``: shape (n_phase,);
    ``cov``: shape (n_phase, n_state, n_state), the filtered covariance;
    ``change``: shape (), the largest relative change of ``gain`` over the last cycle
    (a convergence check).
    """

    gain: jax.Array
    innovation_var: jax.Array
    cov: jax.Array
    change: jax.Array


def steady_state_gains(model: ObserverModel, cycle_phase, *, n_cycles: int = 1000,
                       p0=1.0) -> SteadyStateGains:
    """Iterate the covariance recursion (no data needed) to its periodic steady state.

    **Arguments:** ``cycle_phase``: shape (n_per,), the phase indices of one cycle in the
    order they occur (``[0]`` for a time-invariant model; the 0-based cylinders in firing
    order for ``"periodic"``); every phase index of the model must occur exactly once;
    ``n_cycles``: static number of cycles iterated from ``P = p0 I``.

    **Returns:** :class:`SteadyStateGains`. An unobservable mode driven by process noise has
    no steady covariance (it grows), but its gain stays finite.
    """
    cycle_phase = jnp.asarray(cycle_phase, jnp.int32)
    n_phase, n = model.F.shape[0], model.F.shape[-1]
    eye = jnp.eye(n, dtype=model.F.dtype)

    def one_step(P, p):
        F, H = model.F[p], model.H[p]
        P_pred = symmetrize(F @ P @ F.T + model.Q)
        PHt = P_pred @ H
        S = H @ PHt + model.R
        gain = PHt / S
        IKH = eye - jnp.outer(gain, H)
        P = symmetrize(IKH @ P_pred @ IKH.T + model.R * jnp.outer(gain, gain))
        return P, (gain, S, P)

    def one_cycle(P, _):
        return jax.lax.scan(one_step, P, cycle_phase)

    P0 = jnp.asarray(p0, model.F.dtype) * eye
    P, (gain, S, Ps) = jax.lax.scan(one_cycle, P0, None, length=n_cycles)
    last, prev = gain[-1], gain[-2]
    change = jnp.max(jnp.abs(last - prev)) / jnp.maximum(jnp.max(jnp.abs(last)), 1e-30)
    zeros = jnp.zeros((n_phase,), model.F.dtype)
    return SteadyStateGains(
        jnp.zeros((n_phase, n), model.F.dtype).at[cycle_phase].set(last),
        zeros.at[cycle_phase].set(S[-1]),
        jnp.zeros((n_phase, n, n), model.F.dtype).at[cycle_phase].set(Ps[-1]),
        change)


def steady_state_filter(model: ObserverModel, gains: SteadyStateGains, afr_sensor, phase,
                        init_mean, *, gate_chi2=0.0, gate_reset_events=4, gate_window=4,
                        unroll: int = 1) -> FilterResult:
    """Filter with fixed (steady-state) gains: a mean-only recursion for long logs.

    ``m = F m; v = y - H m; m += K[p] v`` with the gate on ``v^2 / S[p]``. Same result
    type as :func:`kalman_filter`; ``cov`` is the steady covariance of each event's phase
    as diagonals, shape (n_events, n_state).

    **Arguments:** ``gains``: :func:`steady_state_gains` of ``model``; ``init_mean``: shape
    (n_state,); the rest as :func:`kalman_filter`.
    """
    y = jnp.asarray(afr_sensor, model.F.dtype)
    phase = jnp.asarray(phase, jnp.int32)

    def step(carry, xs):
        mean, burst, n_rej = carry
        y_k, p = xs
        m_pred = model.F[p] @ mean
        valid = jnp.isfinite(y_k)
        v = jnp.where(valid, y_k, 0.0) - model.H[p] @ m_pred
        S = gains.innovation_var[p]
        accepted, rejected, _, burst = _gate(valid, v, S, gate_chi2, burst,
                                             gate_reset_events, gate_window)
        mean = m_pred + jnp.where(accepted, v, 0.0) * gains.gain[p]
        return (mean, burst, n_rej + rejected.astype(jnp.int32)), (
            mean, jnp.where(valid, v, jnp.nan), accepted)

    carry0 = (jnp.asarray(init_mean, model.F.dtype), jnp.zeros(2, jnp.int32),
              jnp.zeros((), jnp.int32))
    (mean, _, n_rej), (means, v, accepted) = jax.lax.scan(step, carry0, (y, phase),
                                                          unroll=unroll)
    cov_diag = jnp.diagonal(gains.cov, axis1=-2, axis2=-1)[phase]
    return FilterResult(means, cov_diag, v, gains.innovation_var[phase], accepted, n_rej,
                        FilterInit(mean, gains.cov[phase[-1]]))
