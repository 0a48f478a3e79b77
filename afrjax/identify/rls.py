"""The RLS baseline (paper Table 2): one set of taps C per exhaust phase from known cylinder A/F.

The paper regresses the sensor reading on the last ``n_taps`` cylinder A/F values, with a
separate C for each exhaust phase. Here the regression runs **through the known sensor**
(no deconvolution, which would amplify the noise and cannot undo a fractional delay): the
mixture at event ``k`` is ``sum_j C_{p(k), j} L_ev(k - j)`` (``p(k) = k mod n_cyl``,
``j = 0 .. n_taps-1``), so the reading is linear in all ``n_cyl * n_taps`` taps,

    y(k) = sum_{p, j} C_{p, j} x_{p, j}(k),   x_{p, j} = S D [1{phase = p} L_ev(. - j)],

with ``S D`` the known sensor (lag and delay). The regressors are built with
:func:`sensor_filter` and the taps estimated by least squares: the final state of recursive
least squares (:func:`rls`) with forgetting factor 1 and ``P_0 = delta I``, computed in closed
form (:func:`rls_final_state`; the recursion over 4800 samples cost 10-20 ms a log). Before
event 0 the log is taken to be in periodic steady state (the first cycle repeated), as in
:func:`~afrjax.plant.event_model.simulate`. The taps are not constrained to sum to 1; their
sums are reported.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._export import SMALL_PROGRAM_OPTIONS, exported_jit
from ..data.eventlog import EventLog, check_events
from ..errors import AfrjaxError
from ..plant import airflow as _airflow
from ..plant.sensor import check_discretisation, delayed_lag, lag_coefficients, sensor_kernel


def _settle_events(time_constant_s, period_s, discretisation, max_delay_events, n_cyl) -> int:
    """Events of periodic history after which the lag's start-up is below exp(-40)."""
    T, ts = float(time_constant_s), float(np.min(period_s))
    pole = abs(float(lag_coefficients(T, ts, discretisation)[0]))
    decay = 40.0 / max(-math.log(pole), 1e-3) if pole > 0 else 1.0
    n = int(math.ceil(decay)) + max_delay_events + 2
    return n + (-n) % n_cyl


@partial(jax.jit, static_argnames=("discretisation", "max_delay_events"))
def _filter(u, period_s, time_constant_s, delay_events, *, discretisation, max_delay_events):
    """``y(k) = pole y(k-1) + b0 u(k-d) + b1 u(k-d-1)`` from ``y(-1) = 0``, ``u`` before 0 = ``u[0]``."""
    kernel = sensor_kernel(time_constant_s, delay_events, period_s[:, None],
                           discretisation=discretisation, max_delay_events=max_delay_events)
    pad = max_delay_events + 2  # u before event 0 = u[0]
    u_ext = jnp.concatenate([jnp.broadcast_to(u[:1], (pad,) + u.shape[1:]), u])
    return delayed_lag(kernel, u_ext, pad, jnp.zeros_like(u[0]))

def sensor_filter(u, period_s, time_constant_s: float, delay_events: float, *,
                  discretisation: str = "zoh", max_delay_events: int = 12, n_cyl: int = 4):
    """The known sensor (lag and delay) applied to columns of a junction-level signal.

    **Arguments:** ``u``: shape (n_events, n_cols); ``period_s``: shape (n_events,), the
    event periods. Before event 0 every column is taken to repeat its first ``n_cyl``
    events for ever (periodic steady state, as in
    :func:`~afrjax.plant.event_model.simulate`).

    **Returns:** shape (n_events, n_cols), the sensor's response.
    """
    check_discretisation(discretisation)
    n_pre = _settle_events(time_constant_s, np.asarray(period_s), discretisation,
                           max_delay_events, n_cyl)
    return _sensor_filter(jnp.asarray(u), jnp.asarray(period_s), time_constant_s, delay_events,
                          discretisation=discretisation, max_delay_events=max_delay_events,
                          n_cyl=n_cyl, n_pre=n_pre)


@partial(jax.jit, static_argnames=("discretisation", "max_delay_events", "n_cyl", "n_pre"))
def _sensor_filter(u, period_s, time_constant_s, delay_events, *, discretisation,
                   max_delay_events, n_cyl, n_pre):
    hist = u[jnp.mod(jnp.arange(-n_pre, 0), n_cyl)]
    ext = jnp.concatenate([hist, u])
    ts = jnp.concatenate([jnp.full((n_pre,), period_s[0], period_s.dtype), period_s])
    y = _filter(ext, ts.astype(u.dtype), jnp.asarray(time_constant_s, u.dtype),
                jnp.asarray(delay_events, u.dtype), discretisation=discretisation,
                max_delay_events=max_delay_events)
    return y[n_pre:]


@exported_jit(static_argnames=("discretisation", "max_delay_events", "n_cyl", "n_taps", "n_pre"),
              compiler_options=SMALL_PROGRAM_OPTIONS)
def _regression(L, speed_rpm, time_constant_s, delay_events, *, discretisation, max_delay_events,
                n_cyl, n_taps, n_pre):
    Z = phase_regressors(L, n_cyl, n_taps)
    period_s = _airflow.event_period_s(speed_rpm, n_cyl)
    return _sensor_filter(Z, period_s, time_constant_s, delay_events, discretisation=discretisation,
                          max_delay_events=max_delay_events, n_cyl=n_cyl, n_pre=n_pre)


def phase_regressors(afr_cylinder, n_cyl: int, n_taps: int):
    """Junction-level regressors ``1{k mod n_cyl = p} L_ev(k - j)``, before the sensor.

    **Arguments:** ``afr_cylinder``: shape (n_events,), the A/F of the exhausting cylinder
    at each event (periodic before event 0).

    **Returns:** shape (n_events, n_cyl * n_taps), column ``p * n_taps + j``.
    """
    L = jnp.asarray(afr_cylinder)
    n = L.shape[0]
    k = jnp.arange(n)
    lagged = jnp.stack([L[jnp.where(k - j >= 0, k - j, jnp.mod(k - j, n_cyl))] for j in range(n_taps)], 1)
    onehot = (jnp.mod(k, n_cyl)[:, None] == jnp.arange(n_cyl)[None, :]).astype(L.dtype)
    return (onehot[:, :, None] * lagged[:, None, :]).reshape(n, n_cyl * n_taps)


#: the prior covariance ``P_0 = DELTA I`` of the recursion (ridge ``1 / DELTA``)
DELTA = 1e6


class RLSState(NamedTuple):
    theta: jax.Array
    P: jax.Array


@exported_jit(compiler_options=SMALL_PROGRAM_OPTIONS)
def rls(X, y, weight, forgetting=1.0, delta=DELTA) -> RLSState:
    """Recursive least squares over samples (``lax.scan``); a sample with weight 0 is skipped.

    **Arguments:** ``X``: shape (n, p); ``y``, ``weight``: shape (n,); ``forgetting``:
    factor ``lambda`` in (0, 1]; ``delta``: the prior covariance ``P_0 = delta I``.

    **Returns:** :class:`RLSState` (``theta`` shape (p,), ``P`` shape (p, p)); with
    ``forgetting = 1`` this is the least-squares solution (ridge ``1/delta``).
    """
    p = X.shape[1]
    init = RLSState(jnp.zeros(p, X.dtype), delta * jnp.eye(p, dtype=X.dtype))

    def step(s, xs):
        x, yk, w = xs
        Px = s.P @ x
        gain = Px / (forgetting + x @ Px)
        theta = s.theta + gain * (yk - x @ s.theta)
        P = (s.P - jnp.outer(gain, Px)) / forgetting
        P = 0.5 * (P + P.T)
        new = RLSState(theta, P)
        keep = w > 0
        return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, s), None

    out, _ = jax.lax.scan(step, init, (X, y, weight))
    return out


def rls_final_state(X, y, weight, delta=DELTA) -> RLSState:
    """The state :func:`rls` ends in with forgetting factor 1, in closed form (numpy):
    ``P = (X_w^T X_w + I / delta)^-1``, ``theta = P X_w^T y_w`` over the samples with
    weight > 0 (ridge ``1 / delta``). Shapes as :func:`rls`."""
    gram, Xty, _, _ = _normal_equations(X, y, weight)
    return _final_state(gram, Xty, delta)


def _normal_equations(X, y, weight):
    """``(X_w^T X_w, X_w^T y_w, X_w, y_w)`` over the samples with weight > 0 (numpy)."""
    X, y = np.asarray(X, dtype=float), np.asarray(y, dtype=float)
    keep = np.asarray(weight) > 0
    Xk, yk = (X, y) if keep.all() else (X[keep], y[keep])  # (no copy where every sample counts)
    return Xk.T @ Xk, Xk.T @ yk, Xk, yk


def _final_state(gram, Xty, delta) -> RLSState:
    """:func:`rls_final_state` from the normal equations."""
    A = gram + np.eye(gram.shape[0]) / delta
    P = np.linalg.inv(A)
    return RLSState(np.linalg.solve(A, Xty), 0.5 * (P + P.T))


@dataclass
class RLSResult:
    """Per-phase taps from RLS.

    **Fields:** ``c_phase``: shape (n_cyl, n_taps), row ``i`` = taps at the events where
    cylinder ``i + 1`` exhausts (cylinder-number order); ``c_by_phase``: the same by event
    phase ``k mod n_cyl``; ``sums``: per row; ``rmse_afr``: the fit's residual RMS;
    ``condition_number`` of the (column-scaled) regression; ``n_samples``; ``warnings``.
    """

    c_phase: np.ndarray
    c_by_phase: np.ndarray
    sums: np.ndarray
    rmse_afr: float
    condition_number: float
    n_samples: int
    warnings: list[str] = field(default_factory=list)


def rls_regression(log: EventLog, time_constant_s: float, delay_events: float, *,
                   discretisation: str = "zoh", n_taps: int = 4, max_delay_events: int = 12,
                   dtype=None):
    """The regressors and target of the per-phase regression of ``log``.

    **Returns:** ``(X, y, weight)``: shapes (n, n_cyl * n_taps), (n,), (n,); weight 0 where
    the sensor or the cylinder A/F is missing. ``X`` is a jax array, ``y`` and ``weight``
    numpy (the inputs go to the compiled regressors as numpy: a jax conversion each cost
    more than the regressors' program).
    """
    if log.afr_cylinder is None:
        raise AfrjaxError(f"{log.source}: RLS needs the known cylinder A/F (column 'afr_cylinder')")
    n_cyl = log.n_cyl
    check_events(log, 2 * n_cyl * n_taps, "RLS")
    dt = np.dtype(dtype if dtype is not None else jnp.result_type(float))
    f = lambda x: np.asarray(x, dtype=dt)
    L = np.asarray(log.afr_cylinder, dtype=float)
    y = np.asarray(log.afr_sensor, dtype=float)
    ok = ~np.isnan(y) & ~np.isnan(L)
    if np.isnan(L[:n_cyl]).any():
        raise AfrjaxError(f"{log.source}: RLS needs the cylinder A/F of the first cycle")
    L = np.where(np.isnan(L), np.nanmean(L), L)
    period_s = _airflow.event_period_s(log.speed_rpm, n_cyl)
    n_pre = _settle_events(time_constant_s, period_s, discretisation, max_delay_events, n_cyl)
    X = _regression(f(L), f(log.speed_rpm), f(time_constant_s), f(delay_events),
                    discretisation=discretisation, max_delay_events=max_delay_events,
                    n_cyl=n_cyl, n_taps=n_taps, n_pre=n_pre)
    return X, f(np.where(ok, y, 0.0)), f(ok.astype(float))


def scaled_condition_number(X) -> float:
    """The condition number of ``X`` (shape (n, p)) with its columns scaled to unit norm,
    from the eigenvalues of the scaled Gram matrix (``sqrt(max / min)``; ``inf`` where it
    is singular): a tenth of a singular value decomposition's time on 4800 x 16. Accurate
    to a few digits up to about 1e7 in float64 (the Gram matrix squares the condition);
    above, a figure still far over any warning threshold."""
    return _gram_condition_number(np.asarray(X).T @ np.asarray(X))


def _gram_condition_number(A) -> float:
    """:func:`scaled_condition_number` of the matrix whose Gram matrix is ``A``."""
    col = np.sqrt(np.diag(A))
    col = np.where(col > 0, col, 1.0)
    ev = np.linalg.eigvalsh(A / np.outer(col, col))
    return float(math.sqrt(ev[-1] / ev[0])) if ev[0] > 0 else math.inf


def identify_c_phase(log: EventLog, time_constant_s: float, delay_events: float, *,
                     discretisation: str = "zoh", n_taps: int = 4, max_delay_events: int = 12,
                     condition_warn: float = 1e6, dtype=None) -> RLSResult:
    """Per-phase taps by RLS from the log's ``afr_cylinder`` and ``afr_sensor`` columns,
    through the known sensor (``time_constant_s``, ``delay_events``, ``discretisation``)."""
    n_cyl = log.n_cyl
    X, y, w = rls_regression(log, time_constant_s, delay_events, discretisation=discretisation,
                             n_taps=n_taps, max_delay_events=max_delay_events, dtype=dtype)
    gram, Xty, Xk, yk = _normal_equations(X, y, w)  # the one Gram matrix of the fit and its condition
    theta = _final_state(gram, Xty, DELTA).theta  # rls_final_state's
    resid = yk - Xk @ theta
    cond = _gram_condition_number(gram)
    by_phase = theta.reshape(n_cyl, n_taps)
    cyl_of_phase = np.asarray(log.cylinder[:n_cyl]) - 1
    c_phase = np.zeros_like(by_phase)
    c_phase[cyl_of_phase] = by_phase
    warns = []
    if not cond < condition_warn:
        warns.append(f"RLS: the per-phase regression is badly conditioned (condition number "
                     f"{cond:.3g}); c_phase is poorly determined by this log")
    return RLSResult(c_phase, by_phase, c_phase.sum(axis=1), float(np.sqrt(np.mean(resid ** 2))),
                     cond, len(yk), warns)
