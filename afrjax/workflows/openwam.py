"""The paper's calibration pipeline on a plant afrjax did not write: OpenWAM 1-D gas dynamics.

:func:`openwam_validation` runs, on a folder holding ``airflow_bench.csv``,
``identification[_clean].csv`` and ``ivct_steps[_clean].csv`` (tests/data/openwam), what a
user runs as commands: ``fit-airflow`` on the bench, ``identify --airflow`` on the
identification sets (truth column dropped first: nothing but the sensor, the logged inputs
and the bench is used), ``estimate`` on the valve steps, each observer and the trivial
estimator scored against OpenWAM's trapped-charge A/F (``afr_cylinder``). Optional extra
sensor noise (seeded, ``jax.random``) for the robustness check.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from .._export import seed_key
from ..config import identification_range_deg, load_config, to_container
from ..data.bench import airflow_overrides, read_bench
from ..observer import estimate_log, estimation_errors, trivial_estimation_errors
from ..observer.estimate import constant_segments, steady_state_mask
from ..plant.airflow import fit_airflow
from .identify import identify_log
from .logs import load_log_from_config as load_log
from .models import observer_settings_from_config

OBSERVERS = ("augmented", "known-input")


def steady_floor(log, *, settle_fraction: float = 0.5) -> float:
    """100 x RMSE of the settled sensor samples about their own per-set, per-phase means.

    No model driven by the logged (per-set constant) inputs fits the steady objective
    below this: it is the sensor noise plus the plant's own cycle-to-cycle scatter.
    Uses the sensor and the ``set`` column only.
    """
    y, s, cyl = np.asarray(log.afr_sensor, float), np.asarray(log.set), np.asarray(log.cylinder)
    res = []
    for k in np.unique(s):
        idx = np.nonzero(s == k)[0]
        idx = idx[int(len(idx) * settle_fraction):]
        for c in np.unique(cyl[idx]):
            v = y[idx[cyl[idx] == c]]
            v = v[np.isfinite(v)]
            res.append(v - v.mean())
    return float(100.0 * np.sqrt(np.mean(np.concatenate(res) ** 2)))


def _with_noise(log, std: float, key):
    if std <= 0:
        return log
    noise = np.asarray(jax.random.normal(key, (log.n_events,), dtype=float)) * std
    return log.with_sensor(np.asarray(log.afr_sensor, float) + noise)


def _errors(est, log) -> dict:
    out = {}
    for label, k in (("all_segments", 0), ("steps_only", 2)):
        e = estimation_errors(est.afr_est, est.afr_cylinder_est, log, min_segment_cycles=k)
        out[label] = {"steady_max_vs_window_mean": e.steady_max_vs_mean, "steady_max": e.steady_max}
    return out


def openwam_validation(cfg, data_dir, *, clean: bool = False, added_noise_std: float = 0.0,
                       key=None) -> dict:
    """The pipeline on one OpenWAM case (module docstring). ``cfg``: the user's config (the
    sensor's time constant and delay, observer settings, DE sizes). **Returns:** metrics
    (JSON-able) and, under ``"_arrays"``, what the figures need."""
    data_dir = Path(data_dir)
    key = seed_key(cfg.seed) if key is None else key
    k_ident, k_steps = jax.random.split(key)
    suffix = "_clean" if clean else ""
    bench = read_bench(data_dir / "airflow_bench.csv", speed_rpm=float(cfg.engine.speed_rpm), n_cyl=cfg.engine.n_cyl)
    fit = fit_airflow(bench.durations_deg, bench.flow_kg_h, bench.speed_rpm)
    cfg = load_config(airflow_overrides(fit.to_dict()), base=to_container(cfg))
    ident = load_log(data_dir / f"identification{suffix}.csv", cfg)
    ident = _with_noise(replace(ident, afr_cylinder=None), added_noise_std, k_ident)  # no truth
    params = identify_log(ident, cfg, variant="model", source=str(data_dir / "identification.csv"))
    params.extra["airflow"] = {"airflow_coeffs": fit.to_dict()["airflow_coeffs"],
                               "airflow_speed_rpm": fit.speed_rpm, "source": "airflow_bench.csv"}
    steps = load_log(data_dir / f"ivct_steps{suffix}.csv", cfg)
    steps = _with_noise(steps, added_noise_std, k_steps)
    blind = replace(steps, afr_cylinder=None)
    lo, hi = identification_range_deg(cfg)
    in_range = (bench.durations_deg >= lo - 5) & (bench.durations_deg <= hi + 5)
    bench_K = bench.K_cyl[in_range].mean(axis=0) if bench.K_cyl is not None else None
    out = {"bench": {"coeffs": fit.coeffs.tolist(), "max_rel_error": fit.max_rel_error,
                     "points_deg": bench.durations_deg.tolist(), "flow_kg_h": bench.flow_kg_h.tolist(),
                     "K_cyl_near_identification_range": None if bench_K is None else bench_K.tolist()},
           "identified": {"c": params.c.tolist(), "K": params.K.tolist(),
                          "std_errors_K": (params.extra.get("std_errors") or {}).get("K"),
                          "fitness": params.extra.get("fitness"), "time_constant_s": params.time_constant_s,
                          "delay_events": params.delay_events},
           "floors": {"noise": 100.0 * float(np.sqrt(float(cfg.sensor.noise_std) ** 2 + added_noise_std ** 2))
                      if not clean else 100.0 * added_noise_std,
                      "steady_sets": steady_floor(ident, settle_fraction=float(cfg.identify.settle_fraction))},
           "errors": {}, "clean": clean, "added_noise_std": added_noise_std}
    if bench_K is not None:
        dK = params.K - bench_K
        out["identified"]["K_minus_bench"] = dK.tolist()
        out["identified"]["K_minus_bench_less_mean"] = (dK - dK.mean()).tolist()
    arrays = {"estimates": {}}
    for model in OBSERVERS:
        ocfg = observer_settings_from_config(load_config([f"observer.model={model}"], base=to_container(cfg)))
        est = estimate_log(blind, params, ocfg, warn=False)
        out["errors"][model] = _errors(est, steps)
        arrays["estimates"][model] = est.afr_est
    out["errors"]["trivial"] = {
        label: {"steady_max_vs_window_mean": (t := trivial_estimation_errors(steps, min_segment_cycles=k)).steady_max_vs_mean,
                "steady_max": t.steady_max}
        for label, k in (("all_segments", 0), ("steps_only", 2))}
    segs = constant_segments(steps.ivo_duration_deg, steps.fuel_mg, steps.n_cyl, steps.set)
    mask = steady_state_mask(segs, steps.n_events)
    out["level_offset_sensor_vs_trapped"] = float(np.nanmean(steps.afr_sensor[mask]) / np.mean(steps.afr_cylinder[mask]) - 1)
    out["_arrays"] = {**arrays, "steps": steps, "params": params, "fit": fit, "bench": bench}
    return out
