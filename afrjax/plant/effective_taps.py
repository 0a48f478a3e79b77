"""Effective event-level mixing taps of a plant, by least squares on its sensor output.

The event model with ``discretisation=zoh`` says
``y(k) = alpha y(k-1) + (1 - alpha) sum_j c_j L_ev(k - d - j)``, ``j = 1..n_taps``,
``alpha = exp(-Ts / T)``, with the fractional delay ``d`` interpolated as in
:mod:`afrjax.plant.sensor`. Given a plant's noise-free sensor output ``y`` and the true
event A/F ``L_ev``, ``r(k) = (y(k) - alpha y(k-1)) / (1 - alpha)`` is linear in ``c``: the
least-squares ``c`` is what the event model with these sensor settings sees of the plant.
:func:`effective_taps` runs the reference engine under random per-cycle valve durations
and fits them; ``per_phase=True`` fits one set per exhaust phase (the paper's RLS, Table 2).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .airflow import event_period_s
from .sensor import delay_weights, event_delay, sensor_kernel
from .engine import simulate_plant
from .engine_model import EngineGrid, EngineParams, cycle_air_fuel, flow_ratio, history_cycles_needed


class TapFit(NamedTuple):
    """Least-squares taps.

    **Fields:** ``c``: shape (n_taps,), or (n_cyl, n_taps) per exhaust phase of the newest
    event ``k - d - 1`` (phase ``p`` is cylinder ``firing_order[p]``); ``rms_residual``:
    RMS of ``r(k) - sum_j c_j L_ev(k-d-j)`` [A/F]; ``time_constant_s``, ``delay_events``,
    ``period_s``: the sensor settings of the fit.
    """

    c: np.ndarray
    rms_residual: float
    time_constant_s: float
    delay_events: float
    period_s: float


def fit_event_taps(afr_events, afr_sensor, *, time_constant_s: float, period_s: float,
                   delay_events: float, n_taps: int = 6, per_phase: bool = False,
                   n_cyl: int = 4, skip_events: int = 0) -> TapFit:
    """Fit the zoh event model's taps to a noise-free sensor trace at constant speed.

    **Arguments:** ``afr_events``: shape (n,), true A/F of each event's cylinder;
    ``afr_sensor``: shape (n,), the sensor at each event; ``time_constant_s``,
    ``period_s`` (Ts), ``delay_events``: the event model's sensor settings; ``per_phase``:
    one tap set per exhaust phase; ``skip_events``: leading events left out.

    **Returns:** :class:`TapFit`.
    """
    L = np.asarray(afr_events, dtype=float)
    y = np.asarray(afr_sensor, dtype=float)
    kernel = sensor_kernel(time_constant_s, delay_events, period_s, discretisation="zoh",
                           max_delay_events=None)
    alpha, i_d = float(kernel.pole), int(kernel.shift)
    weights = [float(w) / (1.0 - alpha) for w in delay_weights(kernel.frac, kernel.b0, kernel.b1)]
    first = max(skip_events, i_d + n_taps + 2)
    k = np.arange(first, len(y))
    if len(k) < n_taps * (n_cyl if per_phase else 1) + 1:
        raise ValueError(f"too few events ({len(y)}) to fit {n_taps} taps")
    # r(k) = u(k-d-1) = sum_m w_m u(k-i-m) / (1 - alpha), u(k) = sum_j c_j L_ev(k-j+1)
    r = (y[k] - alpha * y[k - 1]) / (1.0 - alpha)
    X = np.stack([sum(w * L[k - i_d - m - j + 1] for m, w in enumerate(weights))
                  for j in range(1, n_taps + 1)], axis=1)
    if not per_phase:
        c, *_ = np.linalg.lstsq(X, r, rcond=None)
        res = r - X @ c
    else:
        phase = (k - i_d - 1) % n_cyl
        c = np.zeros((n_cyl, n_taps))
        res = np.zeros_like(r)
        for p in range(n_cyl):
            sel = phase == p
            c[p], *_ = np.linalg.lstsq(X[sel], r[sel], rcond=None)
            res[sel] = r[sel] - X[sel] @ c[p]
    return TapFit(c, float(np.sqrt(np.mean(res ** 2))), float(time_constant_s), float(delay_events),
                  float(period_s))


def effective_taps(params: EngineParams, grid: EngineGrid, *, ivo_range_deg, fuel_mg: float,
                   speed_rpm: float, n_taps: int = 6, n_cycles: int = 300, per_phase: bool = False,
                   key: jax.Array | None = None) -> TapFit:
    """Effective taps of a reference engine at one speed.

    Runs the engine noise-free (no sensor noise, offset or drift; the charge scatter kept)
    on ``n_cycles`` cycles whose per-cylinder durations are drawn uniformly, every cycle,
    from ``ivo_range_deg = (low, high)`` (fuel ``fuel_mg``), and fits
    :func:`fit_event_taps` with the sensor settings the event model would use: the
    engine's sensor time constant and its mean transport delay over the run as the samples
    see it (``sensor_delay_s / r / Ts - sample_phase_deg / (720 / n_cyl)``, the flow ratio
    ``r`` of each cycle's nominal charge, :func:`~afrjax.plant.engine_model.flow_ratio`).

    **Arguments:** ``params``, ``grid``: the engine (the grid's delay history is recomputed
    for ``speed_rpm``); ``key``: PRNG key of the durations and the scatter (default key 0).
    :func:`afrjax.workflows.models.effective_taps_from_config` reads them from a config.

    **Returns:** :class:`TapFit`.
    """
    speed = float(speed_rpm)
    zero = jnp.zeros_like(params.noise_std)
    params = params._replace(noise_std=zero, offset_afr=zero, drift_afr_per_s=zero)
    key = key if key is not None else jax.random.PRNGKey(0)
    key_ivo, key_sim = jax.random.split(key)
    n_cyl = grid.n_cyl
    dtype = jnp.result_type(float)
    low, high = ivo_range_deg
    ivo = jax.random.uniform(key_ivo, (n_cycles, n_cyl), dtype, low, high)
    fuel = jnp.full((n_cycles, n_cyl), fuel_mg, dtype)
    speeds = jnp.full((n_cycles,), speed, dtype)
    nominal = cycle_air_fuel(params, ivo, fuel, speeds, jnp.zeros_like(ivo), firing_order=grid.firing_order)
    total = np.asarray(nominal.air_mg + nominal.fuel_mg)
    grid = dataclasses.replace(grid, history_cycles=history_cycles_needed(params, total, np.asarray(speeds)))
    trace = simulate_plant(params, ivo, fuel, speeds, key_sim, grid=grid)
    Ts = float(event_period_s(speed, n_cyl))
    delay_s = float(np.mean(float(params.sensor_delay_s) / np.asarray(flow_ratio(params, total, speed))))
    return fit_event_taps(np.asarray(trace.afr_cylinder), np.asarray(trace.afr_sensor_clean),
                          time_constant_s=float(params.sensor_time_constant_s), period_s=Ts,
                          delay_events=float(event_delay(delay_s, Ts, params.sample_phase_deg, n_cyl=n_cyl)),
                          n_taps=n_taps,
                          per_phase=per_phase, n_cyl=n_cyl)
