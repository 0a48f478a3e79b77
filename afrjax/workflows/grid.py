"""Identification over an operating grid: one log of many (speed, load) points -> a
:class:`~afrjax.paramsmap.ParamsMap` (issue 17 items 2 and 6).

A grid log (``scenario=operating-grid``, or any log with a ``grid_point`` column) holds, per
point, its steady sets and optionally a sensor step: the point's sets whose inputs vary
within them (:func:`split_grid_log`). :func:`identify_grid` then identifies

1. the sensor (lag, delay) of every point from its step, all points in one compiled call
   (:func:`afrjax.identify.sensor_step.identify_sensor_steps`), or the known sensor
   (``--sensor`` file or the config) at every point;
2. ``K`` and ``c`` of every point from its steady sets with that point's sensor, all
   points on the batch axis of one call
   (:func:`afrjax.identify.pipeline.identify_many`, one search space per point), once per
   number of taps in ``identify.grid_n_taps`` (default 2 .. ``engine.n_cyl``); the map
   keeps the number with the lowest BIC over all points (:func:`choose_n_taps`);
3. where a point's largest tap comes third or later (its sensor step's delay off by whole
   events, which steady sets cannot see), the taps rotated and the delay moved by those
   events (:func:`rotate_taps`; the same fit; ``identify.grid_rotate_taps``); where a point's
   taps are still implausible (a gap, or the peak late), the point identified again with
   the median sensor of its plausible neighbours, kept where it fits the point's steady sets
   better (:func:`check_point_sensors`; ``identify.grid_neighbour_sensors``);
4. with ``identify.grid_smoothing=auto`` (the default), each point's charge deviations
   pooled over the map where one K fits every point within its errors (:func:`one_K_fits`,
   :func:`pool_grid`), else averaged with its grid neighbours' by inverse variance (``K``);
   ``pooled`` always pools; ``neighbours``: every parameter (:func:`smooth_map_as`).

Each point of the map is a complete single-point parameter set (its own standard errors,
fitness, sampling phase, operating point), so a point equals what ``afrjax identify`` gives
on that point's data alone but for step 3, which the point's ``taps_rotated`` and
``neighbour_sensor`` record, and step 4, which its ``unsmoothed`` keeps.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from ..data.eventlog import AIR_COLUMNS, EventLog, check_cylinders
from ..errors import AfrjaxError
from ..identify.results import clean_json, sensor_step_params
from ..identify.sensor_step import identify_sensor_steps
from ..paramsfile import IdentifiedParams
from ..paramsmap import LOAD_UNITS, ParamsMap
from ..plant.airflow import event_period_s
from ..identify.pipeline import identify_many
from ..plant.mixing import fuel_is_common
from .identify import (DEVIATION_CHI2, DEVIATION_POLISH_STEPS, _key, _model_params, _progress, _with_config,
                       delay_bounds_from_config, fit_evidence, identify_deviation_sides, log_sampling,
                       settings_from_config, space_from_config)


class GridPoint(NamedTuple):
    """One point of a grid log: its index (the ``grid_point`` value), grid position
    ``(i, j)`` (speed, load), speed [rpm], load (base valve duration [deg CA]), its steady
    sets and its sensor step (``None`` without)."""

    index: int
    i: int
    j: int
    speed_rpm: float
    load: float
    steady: EventLog
    step: EventLog | None


class GridLog(NamedTuple):
    speed_rpm: np.ndarray
    load: np.ndarray
    load_key: str
    points: list[GridPoint]  # speed-major: points[i * n_load + j]


def is_grid_log(log: EventLog) -> bool:
    """Whether ``log`` spans several operating points (a ``grid_point`` column with more than one)."""
    return log.grid_point is not None and len(np.unique(log.grid_point)) > 1


def _runs(ids: np.ndarray) -> list[tuple[int, int, int]]:
    """``(value, start, stop)`` of each run of equal ``ids``."""
    starts = np.concatenate([[0], np.nonzero(np.diff(ids))[0] + 1])
    stops = np.concatenate([starts[1:], [len(ids)]])
    return [(int(ids[a]), int(a), int(b)) for a, b in zip(starts, stops)]


def _steady_set(log: EventLog, a: int, b: int) -> bool:
    """Whether rows ``a..b-1`` hold every input constant per exhaust phase (the load within
    :attr:`EventLog.load_step_tolerance`: an ECU's charge estimate scatters from cycle to
    cycle)."""
    ph = np.asarray(log.event[a:b]) % log.n_cyl
    for col, tol in ((log.load, max(1e-6, log.load_step_tolerance)), (log.fuel_mg, 1e-6), (log.speed_rpm, 1e-6)):
        v = np.asarray(col[a:b], dtype=float)
        m = np.bincount(ph, weights=v, minlength=log.n_cyl) / np.maximum(np.bincount(ph, minlength=log.n_cyl), 1)
        if np.max(np.abs(v - m[ph]) / np.abs(m[ph])) > tol:
            return False
    return True


def _meta_axis(log: EventLog, key: str):
    v = log.meta.get(key)
    if not v:
        return None
    try:
        return np.asarray([float(x) for x in v.split()])
    except ValueError:
        raise AfrjaxError(f"{log.source}: metadata {key!r} must be numbers, got {v!r}") from None


def split_grid_log(log: EventLog) -> GridLog:
    """The points of a grid log. A point's rows are contiguous (its ``grid_point``); its
    steady sets are the sets whose inputs are constant per phase, its sensor step the rest
    (before or after them). The axes: the metadata ``grid_speeds_rpm`` and
    ``grid_ivo_base_deg`` where given, else each point's speed and, ranked within its
    speed, its mean load (averaged over speeds); every (speed, load) must hold exactly one
    point. The load is the air path's (:attr:`EventLog.load`): the valve duration, or on the
    charge path the air charge ``air_mg`` (its columns always at their points' mean charge).
    **Raises:** a one-line :class:`AfrjaxError`."""
    if log.grid_point is None:
        raise AfrjaxError(f"{log.source}: not a grid log (no 'grid_point' column)")
    if log.set is None:
        raise AfrjaxError(f"{log.source}: a grid log needs a 'set' column (each point's steady sets)")
    raw = []
    for p, a, b in _runs(np.asarray(log.grid_point)):
        if a % log.n_cyl or b % log.n_cyl:
            raise AfrjaxError(f"{log.source}: grid point {p} must start and end on a cycle boundary")
        sub = log.slice(a, b)
        sets = _runs(np.asarray(sub.set))
        steady = [_steady_set(sub, s0, s1) for _, s0, s1 in sets]
        if not any(steady):
            raise AfrjaxError(f"{log.source}: grid point {p} has no steady set")
        first = steady.index(True)
        last = len(steady) - 1 - steady[::-1].index(True)
        if not all(steady[first:last + 1]):
            raise AfrjaxError(f"{log.source}: grid point {p}: its sensor step must come before or after "
                              f"its steady sets, not between them")
        s_a, s_b = sets[first][1], sets[last][2]
        step_rows = (0, s_a) if s_a > 0 else (s_b, sub.n_events) if s_b < sub.n_events else None
        if s_a > 0 and s_b < sub.n_events:
            raise AfrjaxError(f"{log.source}: grid point {p} has unsteady rows both before and after its steady sets")
        src = f"{log.source} (grid point {p})"
        steady_log = replace(sub.slice(s_a, s_b), source=src)
        step_log = None if step_rows is None else replace(sub.slice(*step_rows), source=src, set=None)
        speed = float(np.mean(steady_log.speed_rpm))
        raw.append((p, speed, float(np.mean(steady_log.load)), steady_log, step_log))
    speeds = _meta_axis(log, "grid_speeds_rpm")
    # the charge path's load is the air charge: each column at its points' mean (the metadata
    # gives the base valve durations the scenario drew its loads around)
    loads = _meta_axis(log, "grid_ivo_base_deg") if log.air_path == "emvt" else None
    by_speed: dict[float, list] = {}
    for r in raw:
        by_speed.setdefault(round(r[1], 3), []).append(r)
    n_load = len(raw) // max(len(by_speed), 1)
    if any(len(v) != n_load for v in by_speed.values()) or n_load * len(by_speed) != len(raw):
        raise AfrjaxError(f"{log.source}: the grid points do not form a speed x load grid "
                          f"({len(raw)} points at {len(by_speed)} speeds)")
    ranked = {s: sorted(v, key=lambda r: r[2]) for s, v in by_speed.items()}
    sp_sorted = sorted(ranked)
    if speeds is None:
        speeds = np.asarray(sp_sorted, dtype=float)
    if loads is None:
        loads = np.asarray([np.mean([ranked[s][j][2] for s in sp_sorted]) for j in range(n_load)])
    if len(speeds) != len(sp_sorted) or len(loads) != n_load:
        raise AfrjaxError(f"{log.source}: metadata grid axes ({len(speeds)} speeds x {len(loads)} loads) do not "
                          f"match the log's points ({len(sp_sorted)} x {n_load})")
    points = []
    for i, s in enumerate(sp_sorted):
        for j, (p, speed, _, st, step) in enumerate(ranked[s]):
            points.append(GridPoint(p, i, j, float(speeds[i]), float(loads[j]), st, step))
    return GridLog(np.asarray(speeds, float), np.asarray(loads, float), AIR_COLUMNS[log.air_path], points)


def bic(fitness, n_samples, n_params: int) -> float:
    """The Bayesian information criterion of a set of point fits with Gaussian errors,
    each point its own variance: ``sum_p n_p ln(SSE_p / n_p) + k ln(sum_p n_p)``, with
    ``SSE_p = n_p (fitness_p / 100)^2`` (eq. 17's fitness is 100 x RMSE)."""
    f, n = np.asarray(fitness, float), np.asarray(n_samples, float)
    return float(np.sum(n * np.log((f / 100.0) ** 2)) + n_params * math.log(float(np.sum(n))))


def choose_n_taps(fits: dict[int, tuple[np.ndarray, np.ndarray]], n_cyl: int) -> tuple[int, dict[int, float]]:
    """The number of taps with the lowest :func:`bic`; ``fits``: per number of taps, the
    points' fitness and sample counts. Per point a fit has ``n_cyl + n_taps - 1`` free
    parameters (the taps sum to one). **Returns:** ``(n_taps, {n_taps: BIC})``."""
    scores = {m: bic(f, n, len(np.ravel(f)) * (n_cyl + m - 1)) for m, (f, n) in fits.items()}
    return min(scores, key=lambda m: scores[m]), scores


def smooth_grid(values: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Inverse-variance averaging of one parameter with its grid neighbours (the four
    adjacent points).

    ``values``, ``std``: shape (n_speed, n_load), the point estimates and their standard
    errors. The point-to-point variation ``tau^2`` is estimated from the map itself
    (method of moments over neighbour pairs, robust to a weak point: the median over the
    pairs of ``(v_p - v_q)^2 / 2 - (s_p^2 + s_q^2) / 2``, each at least 0), and a neighbour counts with variance
    ``s_q^2 + tau^2``: ``v'_p = (v_p / s_p^2 + sum_q v_q / (s_q^2 + tau^2)) /
    (1 / s_p^2 + sum_q 1 / (s_q^2 + tau^2))``. A point with a small error keeps its value; a
    weak one moves to its neighbours. **Returns:** ``(smoothed, std, tau)``."""
    v, s = np.asarray(values, float), np.asarray(std, float)
    n_s, n_l = v.shape
    pairs = [((a, b), (a + da, b + db)) for a in range(n_s) for b in range(n_l)
             for da, db in ((1, 0), (0, 1)) if a + da < n_s and b + db < n_l]
    if not pairs:
        return v.copy(), s.copy(), 0.0
    tau2 = float(np.median([max((v[p] - v[q]) ** 2 / 2.0 - (s[p] ** 2 + s[q] ** 2) / 2.0, 0.0) for p, q in pairs]))
    out, out_s = np.empty_like(v), np.empty_like(v)
    for a in range(n_s):
        for b in range(n_l):
            w = [1.0 / s[a, b] ** 2]
            x = [v[a, b]]
            for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                q = (a + da, b + db)
                if 0 <= q[0] < n_s and 0 <= q[1] < n_l:
                    w.append(1.0 / (s[q] ** 2 + tau2))
                    x.append(v[q])
            w = np.asarray(w)
            out[a, b] = float(np.sum(w * np.asarray(x)) / np.sum(w))
            out_s[a, b] = float(1.0 / math.sqrt(np.sum(w)))
    return out, out_s, math.sqrt(tau2)


def _std(p: IdentifiedParams, key: str, n: int | None = None):
    se = (p.extra.get("std_errors") or {}).get(key)
    if n is None:
        return math.nan if se is None else float(se)
    return np.full(n, math.nan) if se is None else np.asarray([math.nan if x is None else x for x in se], float)


SMOOTHED = {"neighbours": ("c", "K", "time_constant_s", "delay_s"), "K": ("K",), "pooled": ("K",)}
#: ``identify.grid_smoothing=auto`` pools K over the map where the points' scatter about the
#: pooled K is below this quantile of its chi-square distribution (one K fits them all)
POOL_QUANTILE_Z = 2.3263  # the standard normal's 99 % quantile


def chi2_quantile(dof: int, z: float = POOL_QUANTILE_Z) -> float:
    """The chi-square quantile with ``dof`` degrees of freedom at the normal quantile ``z``
    (Wilson-Hilferty: ``dof (1 - 2/(9 dof) + z sqrt(2/(9 dof)))^3``, within 1 % for dof >= 10)."""
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


def one_K_fits(m: ParamsMap) -> tuple[bool | None, float, int]:
    """Whether one K (per cylinder) fits every point of ``m`` within the points' standard
    errors: the points' chi-square about the precision-weighted mean, summed over the
    cylinders, against its 99 % quantile (:func:`chi2_quantile`). **Returns:** ``(fits,
    chi2, dof)``; ``fits`` None where a point has no standard errors of K."""
    K = np.array([[p.K for p in row] for row in m.points], float)
    se = np.array([[_std(p, "K", K.shape[-1]) for p in row] for row in m.points], float)
    if not np.all(np.isfinite(se) & (se > 0)):
        return None, math.nan, 0
    per_dof = K.shape[0] * K.shape[1] - 1  # per cylinder: pool_grid's degrees of freedom
    chi2 = float(sum(pool_grid(K[..., k], se[..., k])[2] * per_dof for k in range(K.shape[-1])))
    dof = per_dof * K.shape[-1]
    return chi2 <= chi2_quantile(dof), chi2, dof


def pool_grid(values: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One parameter taken as one value over the whole grid: every point gets the
    precision-weighted mean ``sum(v / s^2) / sum(1 / s^2)``, standard error
    ``1 / sqrt(sum(1 / s^2))`` (``identify.grid_smoothing=pooled``: K as a property of the
    cylinder, not of the operating point). ``values``, ``std``: shape (n_speed, n_load).
    **Returns:** ``(pooled, std, chi2_per_dof)``: the last, the points' scatter about the
    pooled value in their own standard errors (about 1 where they agree within them)."""
    v, s = np.asarray(values, float), np.asarray(std, float)
    w = 1.0 / s ** 2
    mean = float(np.sum(w * v) / np.sum(w))
    chi2 = float(np.sum(w * (v - mean) ** 2)) / max(v.size - 1, 1)
    return np.full(v.shape, mean), np.full(v.shape, 1.0 / math.sqrt(float(np.sum(w)))), chi2


def smooth_map(m: ParamsMap, keys: tuple[str, ...] = SMOOTHED["neighbours"], *, pooled: bool = False) -> ParamsMap:
    """:func:`smooth_grid` (or with ``pooled``, :func:`pool_grid`) on the parameters ``keys``
    of ``m`` (of ``K_i``, ``c_j``, ``time_constant_s``, ``delay_s``) that have standard
    errors at every point; the taps renormalised to sum 1. A smoothed ``K`` carries the
    smoothed standard errors. Each point keeps its raw values under ``extra["unsmoothed"]``
    (with the raw standard errors of K); the map's ``extra["smoothing"]`` gives each
    parameter's ``tau`` (pooled: the points' ``chi2_per_dof`` about the pooled value)."""
    n_s, n_l = m.shape
    pts = [[m.points[i][j] for j in range(n_l)] for i in range(n_s)]
    new = {(i, j): {"c": np.array(pts[i][j].c, float), "K": np.array(pts[i][j].K, float),
                    "time_constant_s": float(pts[i][j].time_constant_s), "delay_s": float(pts[i][j].delay_s)}
           for i in range(n_s) for j in range(n_l)}
    taus: dict = {}
    K_std: dict = {}  # the smoothed standard errors of K, per point, where K was smoothed
    for key in keys:
        vec = key in ("c", "K")
        n = len(new[0, 0][key]) if vec else None
        for k in range(n if vec else 1):
            val = np.array([[new[i, j][key][k] if vec else new[i, j][key] for j in range(n_l)] for i in range(n_s)])
            se = np.array([[_std(pts[i][j], key, n)[k] if vec else _std(pts[i][j], key) for j in range(n_l)]
                           for i in range(n_s)])
            if not np.all(np.isfinite(se) & (se > 0)):
                continue
            sm, sm_se, tau = (pool_grid if pooled else smooth_grid)(val, se)
            taus[f"{key}_{k + 1}" if vec else key] = tau
            for i in range(n_s):
                for j in range(n_l):
                    if key == "K":
                        if (i, j) not in K_std:
                            K_std[i, j] = _std(pts[i][j], "K", n)
                        K_std[i, j][k] = sm_se[i, j]
                    if vec:
                        new[i, j][key][k] = sm[i, j]
                    else:
                        new[i, j][key] = sm[i, j]
    rows = []
    for i in range(n_s):
        row = []
        for j in range(n_l):
            p, q = pts[i][j], new[i, j]
            c = q["c"]
            if "c" in keys:
                c = np.clip(c, 0.0, None)
                c = c / c.sum()
            raw_K_std = (p.extra.get("std_errors") or {}).get("K")
            extra = {**p.extra, "unsmoothed": {"c": [float(x) for x in p.c], "K": [float(x) for x in p.K],
                                               "time_constant_s": float(p.time_constant_s),
                                               "delay_s": float(p.delay_s), "std_errors_K": raw_K_std}}
            if (i, j) in K_std:
                extra["std_errors"] = {**p.extra["std_errors"], "K": [float(x) for x in K_std[i, j]]}
            period = float(event_period_s(m.speed_rpm[i], len(p.K)))
            row.append(replace(p, c=c, K=q["K"], time_constant_s=q["time_constant_s"], delay_s=q["delay_s"],
                               delay_events=q["delay_s"] / period, extra=extra))
        rows.append(tuple(row))
    method = ("pooled: one value over the map, the precision-weighted mean of every point's" if pooled else
              "inverse-variance average with the 4 grid neighbours (neighbour variance: its standard error^2 + tau^2)")
    extra = {**m.extra, "smoothing": {"method": method, "parameters": list(keys),
                                      ("chi2_per_dof" if pooled else "tau"): taus}}
    return ParamsMap(m.speed_rpm, m.load, m.load_key, tuple(rows), extra)


def smooth_map_as(m: ParamsMap, mode: str) -> ParamsMap:
    """``identify.grid_smoothing`` on ``m``: ``"K"`` (neighbour average of K), ``"pooled"``
    (K one value over the map), ``"auto"`` (pooled where one K fits every point within its
    errors, :func:`one_K_fits`, else the neighbour average; the map's ``smoothing`` records
    the test), ``"neighbours"`` (every parameter) or ``"none"``."""
    if mode == "none":
        return m
    test = None
    if mode == "auto":
        fits, chi2, dof = one_K_fits(m)
        test = {"one_K_fits": fits, "chi2": chi2, "dof": dof, "chi2_99": chi2_quantile(dof) if dof else math.nan}
        mode = "pooled" if fits else "K"
    out = smooth_map(m, SMOOTHED[mode], pooled=mode == "pooled")
    if test is not None:
        out = replace(out, extra={**out.extra, "smoothing": {**out.extra["smoothing"], "auto": clean_json(test)}})
    return out


def unsmoothed_map(m: ParamsMap) -> ParamsMap:
    """``m`` with every point's own values back (what :func:`smooth_map` keeps under each
    point's ``extra["unsmoothed"]``); a map that was not smoothed is returned as it is."""
    if not any("unsmoothed" in p.extra for row in m.points for p in row):
        return m
    rows = []
    for i, row in enumerate(m.points):
        out = []
        for p in row:
            raw = p.extra.get("unsmoothed")
            if raw is None:
                out.append(p)
                continue
            extra = {k: v for k, v in p.extra.items() if k != "unsmoothed"}
            if raw.get("std_errors_K") is not None:
                extra["std_errors"] = {**extra["std_errors"], "K": list(raw["std_errors_K"])}
            out.append(replace(p, c=np.asarray(raw["c"], float), K=np.asarray(raw["K"], float),
                               time_constant_s=float(raw["time_constant_s"]), delay_s=float(raw["delay_s"]),
                               delay_events=float(raw["delay_s"]) / float(event_period_s(m.speed_rpm[i], len(p.K))),
                               extra=extra))
        rows.append(tuple(out))
    return ParamsMap(m.speed_rpm, m.load, m.load_key, tuple(rows), {**m.extra, "smoothing": {"method": "none"}})


class GridResult(NamedTuple):
    """:func:`identify_grid`'s answer: the map, the grid log's points, per number of taps
    the points' parameters (speed-major lists) and the BIC per number of taps."""

    map: ParamsMap
    grid: GridLog
    by_n_taps: dict[int, list[IdentifiedParams]]
    bic: dict[int, float]


def identify_grid_sensors(grid: GridLog, cfg, *, key=None, progress=None) -> list[IdentifiedParams]:
    """Every point's sensor (lag, delay) from its step, in one compiled call; the delay's
    bounds per point as that point's samples see ``identify.delay_bounds_s``."""
    from ..identify.objective import ObjectiveSpec
    from ..identify.pipeline import IdentifySettings
    from .identify import de_settings_from_config

    idc = cfg.identify
    steps = [p.step for p in grid.points]
    settings = IdentifySettings(
        spec=ObjectiveSpec("sensor-step", str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events),
                           str(cfg.mixing.by)),
        de=de_settings_from_config(idc), n_seeds=int(idc.n_seeds), polish=bool(idc.polish),
        polish_steps=int(idc.polish_steps), rank_rtol=float(idc.rank_rtol), condition_warn=float(idc.condition_warn))
    res = identify_sensor_steps(
        steps, np.asarray(cfg.mixing.c, float), settings, _key(cfg, key),
        time_constant_bounds_s=list(idc.time_constant_bounds_s),
        delay_bounds_events=[delay_bounds_from_config(cfg, s) for s in steps],
        airflow_coeffs=list(cfg.engine.airflow_coeffs), airflow_speed_rpm=cfg.engine.airflow_speed_rpm,
        progress=_progress(cfg, progress), no_mixing=False)
    return [sensor_step_params(r, source=s.source, extra={"operating_point": s.operating_point()},
                               seen_at=log_sampling(s)) for r, s in zip(res, steps)]


def rotate_taps(c, delay_s: float, period_s: float, n_cyl: int) -> tuple[np.ndarray, float, int]:
    """Taps and delay that fit steady sets exactly as well, with the largest tap among the
    first two where the given ones have it later.

    In a periodic steady state a delay one event longer with the taps rotated one place
    (``c' = [c_2, ..., c_n, c_1]``) gives the same readings when ``n_taps == n_cyl``; a peak
    at ``c_(j+1)``, ``j >= 2``, is a delay off by whole events (``taps_warning``). The
    rotation with the smallest shift that keeps the delay non-negative: ``n_cyl - j``
    events shorter, or ``j`` longer. **Returns:** ``(c, delay_s, shift_events)`` (shift 0:
    unchanged)."""
    c = np.asarray(c, dtype=float)
    j = int(np.argmax(c))
    if len(c) != n_cyl or j < 2:
        return c, float(delay_s), 0
    options = [k for k in (j - n_cyl, j) if delay_s + k * period_s >= 0.0]
    if not options:
        return c, float(delay_s), 0
    k = min(options, key=lambda v: (abs(v), v))
    return np.roll(c, -k), float(delay_s + k * period_s), k


def _rotated(p: IdentifiedParams, period_s: float) -> IdentifiedParams:
    """``p`` with :func:`rotate_taps` applied (and its standard errors, the implausible-taps
    warning dropped, ``extra["taps_rotated"]`` saying what was done)."""
    c, delay_s, k = rotate_taps(p.c, float(p.delay_s), period_s, len(p.K))
    if k == 0:
        return p
    extra = dict(p.extra)
    se = dict(extra.get("std_errors") or {})
    if se.get("c") is not None:
        se["c"] = list(np.roll(np.asarray(se["c"], dtype=object), -k))
    extra["std_errors"] = se
    extra["warnings"] = [w for w in extra.get("warnings", []) if not w.startswith("implausible taps")]
    extra["taps_rotated"] = {"events": k, "c_before": [float(x) for x in p.c], "delay_s_before": float(p.delay_s),
                             "why": "the same steady-state fit with the largest tap first: the sensor step's "
                                    "delay (with the assumed taps) was off by whole events"}
    return replace(p, c=c, delay_s=delay_s, delay_events=p.delay_events + k, extra=extra)


def grid_n_taps_from_config(cfg) -> list[int]:
    """``identify.grid_n_taps``, or (null) 2 .. ``engine.n_cyl``: on steady sets a tap
    ``j + n_cyl`` acts as tap ``j`` (the steady state is periodic in ``n_cyl`` events), so
    more taps than cylinders fit no better."""
    n = cfg.identify.grid_n_taps
    return [int(v) for v in n] if n is not None else list(range(2, int(cfg.engine.n_cyl) + 1))


def _identify_points(pts: list[GridPoint], sensors: list, cfg, n_taps: int, key, progress, extra: dict,
                     sensor_source: str, *, start: list[IdentifiedParams] | None = None) -> list[IdentifiedParams]:
    """The steady sets of every point in ``pts`` with its sensor (``sensors``), ``n_taps``
    taps, in one compiled call: one params entry per point (its sensor's standard errors,
    where it sits in the grid, its taps rotated where asked for). ``start``: no DE, K and c
    polished from these points' (on the side K is on in ``start[0]``)."""
    logs = [p.steady for p in pts]
    settings = settings_from_config(cfg, logs[0], n_taps=n_taps)
    spaces = [space_from_config(cfg, settings.layout, lg, sensor=s) for lg, s in zip(logs, sensors)]
    if start is None:
        results = identify_deviation_sides(logs, settings, spaces, _key(cfg, key), str(cfg.mixing.deviation),
                                           joint=True, speed_rpm=[p.speed_rpm for p in pts],
                                           progress=_progress(cfg, progress))
    else:
        polish = replace(settings, spec=replace(settings.spec, deviation=str(start[0].deviation)), n_seeds=1,
                         polish=True, polish_steps=max(settings.polish_steps, DEVIATION_POLISH_STEPS))
        results = identify_many(logs, polish, spaces, _key(cfg, key), speed_rpm=[p.speed_rpm for p in pts],
                                start_params=[q.event_model_params() for q in start])
        for res, q in zip(results, start):
            res.deviation_fitness = dict(q.extra.get("deviation_fitness") or {})
    params = []
    for p, res, s in zip(pts, results, sensors):
        out = _model_params(res, p.steady, cfg, p.steady.source, dict(extra))
        se = out.extra["std_errors"]
        if s is not None:  # the sensor's standard errors and fit from its step
            sse = s.extra.get("std_errors", {})
            se.update({k: sse.get(k) for k in ("time_constant_s", "delay_events", "delay_s")})
            out.extra["sensor"] = {"source": sensor_source, "fitness": s.extra.get("fitness"),
                                   "time_constant_s": float(s.time_constant_s), "delay_s": s.delay_s}
        out.extra.update({"grid_point": p.index, "speed_rpm": p.speed_rpm, "ivo_base_deg": p.load,
                          "sample_phase_deg": float(np.mean(p.steady.phase_deg()))})
        out.extra.pop("timings", None)
        if cfg.identify.grid_rotate_taps:
            out = _rotated(out, event_period_s(p.speed_rpm, p.steady.n_cyl))
        params.append(out)
    return params


def check_point_sensors(params: list[IdentifiedParams], pts: list[GridPoint], sensors: list, cfg, n_taps: int,
                        key, progress, extra: dict) -> list[IdentifiedParams]:
    """Points whose taps are implausible (:func:`~afrjax.identify.identifiability.implausible_taps`)
    or have a tap on its bound, zero (:func:`~afrjax.identify.identifiability.taps_on_bound`),
    identified again with the median sensor (time constant, delay in seconds) of their
    other grid neighbours (up to four: one speed or one load away), all in one call; a
    refit replaces the point where it fits the point's steady sets better (lower fitness),
    with a warning naming both fits. A sensor step can go wrong at one point (here: a delay
    or lag far from its neighbours'), and the steady sets then take the error into taps
    with a gap or a zero; the steady sets themselves decide which sensor they follow."""
    from ..identify.identifiability import implausible_taps, suspect_taps

    at = {(p.i, p.j): k for k, p in enumerate(pts)}
    bad = {k for k, q in enumerate(params) if suspect_taps(q.c)}
    todo, new_sensors = [], []
    for k in sorted(bad):
        p = pts[k]
        nb = [params[at[q]] for q in ((p.i - 1, p.j), (p.i + 1, p.j), (p.i, p.j - 1), (p.i, p.j + 1))
              if q in at and at[q] not in bad]
        if not nb:
            continue
        tau = float(np.median([q.time_constant_s for q in nb]))
        delay_s = float(np.median([q.delay_s for q in nb]))
        s = sensors[k]
        se = {name: float(np.median([q.extra["std_errors"].get(name) or math.nan for q in nb]))
              for name in ("time_constant_s", "delay_s")}
        new_sensors.append(replace(s, time_constant_s=tau, delay_s=delay_s,
                                   delay_events=delay_s / float(event_period_s(p.speed_rpm, p.steady.n_cyl)),
                                   extra={**s.extra, "fitness": None,  # no step fit of its own
                                          "std_errors": {**s.extra.get("std_errors", {}), **se}}))
        todo.append(k)
    if not todo:
        return params
    refits = _identify_points([pts[k] for k in todo], new_sensors, cfg, n_taps, key, progress, extra,
                              "the median of the grid neighbours' sensors (the point's step gave implausible taps "
                              "or a tap on its bound)")
    out = list(params)
    for k, refit in zip(todo, refits):
        old, p = params[k], pts[k]
        f_old, f_new = float(old.extra["fitness"]), float(refit.extra["fitness"])
        where = f"taps [{', '.join(f'{x:.3f}' for x in old.c)}] with the point's own sensor step"
        if f_new < f_old and not implausible_taps(refit.c):
            refit.extra["neighbour_sensor"] = {"fitness_own_sensor": f_old, "c_own_sensor": [float(x) for x in old.c],
                                               "time_constant_s_own": float(old.time_constant_s),
                                               "delay_s_own": float(old.delay_s)}
            refit.extra.setdefault("warnings", []).append(
                f"{where} (fitness {f_old:.4g}); the neighbours' sensor (time constant {refit.time_constant_s:.4g} s, "
                f"delay {refit.delay_s:.4g} s) fits its steady sets better (fitness {f_new:.4g}) and is used")
            out[k] = refit
        else:
            old.extra.setdefault("warnings", []).append(
                f"{where}; the neighbours' sensor does not fit its steady sets better "
                f"(fitness {f_new:.4g} against {f_old:.4g}): check this point's sensor step")
    return out


#: the offsets of :func:`profile_point_delays` [events], walked outwards from the step's delay
DELAY_PROFILE_EVENTS = (0.125, 0.25, 0.375, 0.5)


def fuel_differs_within_sets(log: EventLog) -> bool:
    """Whether the cylinders' fuel differs within any steady set of ``log`` (then mixing by
    mass differs from mixing by A/F, :func:`afrjax.plant.mixing.fuel_is_common`)."""
    sets = np.asarray(log.set) if log.set is not None else np.zeros(log.n_events, int)
    return any(not fuel_is_common(np.asarray(log.fuel_mg)[sets == s]) for s in np.unique(sets))


def _with_delay(sensor: IdentifiedParams, q: IdentifiedParams, delay_s: float, period_s: float) -> IdentifiedParams:
    """``sensor`` (a point's step fit) with the lag of ``q`` and the delay ``delay_s``."""
    return replace(sensor, time_constant_s=float(q.time_constant_s), delay_s=float(delay_s),
                   delay_events=float(delay_s) / period_s)


def profile_point_delays(params: list[IdentifiedParams], pts: list[GridPoint], sensors: list, cfg, n_taps: int,
                         key, progress, extra: dict) -> list[IdentifiedParams]:
    """Each point's delay profiled over its steady sets, where they can tell it.

    A sensor step fits the lag and the delay with the taps held at ``mixing.c``; at other
    speeds the junction spreads the mixture more, and the step puts that spread into the
    delay. Where the model mixes by mass and the cylinders' fuel differs within the sets (the
    charge air path), the steady state depends on the delay's fractional part (a fuel-weighted
    mixture does not interpolate as its A/F does; whole events still trade with the taps), so
    the sets can correct it. Per point, the delay is moved by ``+-``
    :data:`DELAY_PROFILE_EVENTS` (walked outwards and back, K and c polished from the
    previous offset's optimum, every point in one call per offset; each offset keeps its
    better polish, the step's own delay included), and the best fit among those
    with plausible taps (no gap, no late peak, none on its bound) replaces the point where
    it beats the step's by more than :data:`~afrjax.workflows.identify.DEVIATION_CHI2`
    noise variances, or beats it at all where the step's own taps are not plausible
    (:func:`~afrjax.workflows.identify.fit_evidence`, the statistic of ``mixing.deviation=auto``). The point's ``delay_profile``
    records the delays tried, their fits and the evidence. Where the fuel is common in every
    set (the EMVT logs) the profile is flat and nothing is run."""
    todo = [k for k, p in enumerate(pts) if str(params[k].mixing) == "mass" and fuel_differs_within_sets(p.steady)]
    if not todo:
        return params
    periods = [float(event_period_s(pts[k].speed_rpm, pts[k].steady.n_cyl)) for k in todo]
    steps = (0.0,) + tuple(DELAY_PROFILE_EVENTS)
    fit_at = {k: {0.0: params[k]} for k in todo}  # offset [events] -> the best fit found there

    def polish(offsets, starts):
        cand = [_with_delay(sensors[k], q, float(params[k].delay_s) + o * per, per)
                for k, o, q, per in zip(todo, offsets, starts, periods)]
        fits = _identify_points([pts[k] for k in todo], cand, cfg, n_taps, key, progress, extra,
                                "the point's sensor step, the delay profiled over its steady sets", start=starts)
        for k, o, q in zip(todo, offsets, fits):
            if o not in fit_at[k] or float(q.extra["fitness"]) < float(fit_at[k][o].extra["fitness"]):
                fit_at[k][o] = q
        return fits

    # outwards from the step's delay, then back inwards from the ends (each offset keeps the
    # better of its two polishes): the step's own K and c are polished again from a
    # neighbouring delay, so a DE that stopped in a local optimum there is no evidence
    for sign in (-1.0, 1.0):
        prev = [params[k] for k in todo]
        for step in steps[1:]:
            prev = polish([sign * step] * len(todo), prev)
        for step in reversed(steps[:-1]):
            prev = polish([sign * step] * len(todo), prev)
    from ..identify.identifiability import suspect_taps

    out = list(params)
    for k, per in zip(todo, periods):
        offsets = sorted(fit_at[k])
        order = [(float(params[k].delay_s) + o * per, fit_at[k][o]) for o in offsets]
        old = fit_at[k][0.0]  # the step's delay, its best polish
        f0 = float(old.extra["fitness"])
        plausible = [t for o, t in zip(offsets, order) if o != 0.0 and not suspect_taps(t[1].c)]
        moved, evidence, best_delay = False, 0.0, float(old.delay_s)
        if plausible:
            best_delay, best = min(plausible, key=lambda t: float(t[1].extra["fitness"]))
            evidence = fit_evidence(float(old.extra["n_samples"]), f0, best.extra["fitness"])
            # a step's fit with suspect taps (a gap, the peak late, a tap on its bound) gives
            # way to a better plausible one; a plausible one only to a clearly better fit
            moved = evidence > DEVIATION_CHI2 or (suspect_taps(old.c) and evidence > 0)
        keep = replace(best if moved else old, extra=dict((best if moved else old).extra))
        keep.extra["delay_profile"] = {
            "delay_s": [d for d, _ in order], "fitness": [float(q.extra["fitness"]) for _, q in order],
            "plausible": [not suspect_taps(q.c) for _, q in order], "step_delay_s": float(old.delay_s),
            "evidence": float(evidence), "moved": bool(moved)}
        if moved:
            keep.extra.setdefault("warnings", []).append(
                f"the steady sets fit the sensor delay {best_delay:.4g} s better than the step's "
                f"{float(old.delay_s):.4g} s (fitness {float(keep.extra['fitness']):.4g} against {f0:.4g}, "
                f"evidence {evidence:.3g}{'; the step gave suspect taps' if suspect_taps(old.c) else ''}): used")
        out[k] = keep
    return out


def identify_grid(log: EventLog, cfg, *, sensor=None, key=None, progress=None, source: str = "",
                  extra: dict | None = None) -> GridResult:
    """A grid log (:func:`split_grid_log`) -> a :class:`~afrjax.paramsmap.ParamsMap` (see
    the module docstring). ``sensor``: a known sensor for every point (used where the points
    have no sensor step; default the config's)."""
    check_cylinders(log, cfg.engine.n_cyl)
    grid = split_grid_log(log)
    pts = grid.points
    has_step = [p.step is not None for p in pts]
    if any(has_step) and not all(has_step):
        raise AfrjaxError(f"{log.source}: some grid points have a sensor step and some not")
    if cfg.identify.fit_sensor:
        raise AfrjaxError("a grid log identifies the sensor from each point's step: set identify.fit_sensor=false")
    if all(has_step) and sensor is not None:
        import warnings

        from ..errors import AfrjaxWarning

        warnings.warn(f"{log.source}: every grid point has its own sensor step; the given sensor is not used",
                      AfrjaxWarning)
    sensors = identify_grid_sensors(grid, cfg, key=key, progress=progress) if all(has_step) else [sensor] * len(pts)
    extra = _with_config(cfg, extra)
    candidates = grid_n_taps_from_config(cfg)
    by_n, fits = {}, {}
    sensor_source = "the point's sensor step" if all(has_step) else "given"
    for n_taps in candidates:
        params = _identify_points(pts, sensors, cfg, n_taps, key, progress, extra, sensor_source)
        if all(has_step) and cfg.identify.grid_neighbour_sensors:
            params = check_point_sensors(params, pts, sensors, cfg, n_taps, key, progress, extra)
        by_n[n_taps] = params
        fits[n_taps] = (np.array([q.extra["fitness"] for q in params]),
                        np.array([q.extra["n_samples"] for q in params]))
    chosen, scores = choose_n_taps(fits, log.n_cyl)
    if all(has_step) and cfg.identify.grid_delay_profile:
        by_n[chosen] = profile_point_delays(by_n[chosen], pts, sensors, cfg, chosen, key, progress, extra)
    n_l = len(grid.load)
    rows = tuple(tuple(by_n[chosen][i * n_l + j] for j in range(n_l)) for i in range(len(grid.speed_rpm)))
    order = {"criterion": "BIC over all points (each point's own noise variance)", "candidates": candidates,
             "bic": {str(k): v for k, v in scores.items()}, "n_taps": chosen,
             "fitness": {str(k): [float(x) for x in f] for k, (f, _) in fits.items()}}
    m = ParamsMap(grid.speed_rpm, grid.load, grid.load_key, rows,
                  clean_json({"source": source or log.source, "model_order": order, "smoothing": {"method": "none"}}))
    m = smooth_map_as(m, str(cfg.identify.grid_smoothing))
    return GridResult(m, grid, by_n, scores)


def map_warnings(m: ParamsMap) -> list[str]:
    """Every point's warnings, each prefixed with the point; the fit check
    (:func:`~afrjax.fit_check.pattern_fit_warning`, a point's ``fit_check``) once
    for all the points it fails at, with the first such point's text (a wrong air-flow
    cubic fails it everywhere: one line, not one per point)."""
    out, failed = [], []
    for i, row in enumerate(m.points):
        for j, p in enumerate(row):
            where = f"{m.speed_rpm[i]:g} rpm, {m.load[j]:g} {LOAD_UNITS[m.load_key]}"
            fit = p.extra.get("fit_check")
            if fit:
                failed.append((where, fit))
            out += [f"grid point {where}: {w}" for w in p.extra.get("warnings", []) if w != fit]
    if len(failed) == 1:
        out.append(f"grid point {failed[0][0]}: {failed[0][1]}")
    elif failed:
        n = sum(len(r) for r in m.points)
        which = (f"all {n} grid points" if len(failed) == n else
                 f"grid points {'; '.join(w for w, _ in failed)} ({len(failed)} of the map's {n})")
        out.append(f"{which}, e.g. {failed[0][0]}: {failed[0][1]}")
    return out


def map_summary(m: ParamsMap) -> str:
    """One line per grid point for the terminal."""
    order = m.extra.get("model_order", {})
    smoothing = m.extra.get("smoothing", {})
    auto = smoothing.get("auto")
    why = "" if not auto else (f" (grid_smoothing=auto: one K {'fits' if auto.get('one_K_fits') else 'does not fit'} "
                               f"every point, chi-square {auto.get('chi2', math.nan):.4g} on {auto.get('dof')} degrees "
                               f"of freedom, 99 % at {auto.get('chi2_99', math.nan):.4g})")
    lines = [f"map {len(m.speed_rpm)} speeds x {len(m.load)} loads ({m.load_key}); taps {len(m.points[0][0].c)} "
             f"(BIC over {order.get('candidates')}); smoothing {smoothing.get('method', 'none')}{why}",
             "speed_rpm  load  fitness  c  K  time_constant_s  delay_s  sample_phase_deg"]
    for i, row in enumerate(m.points):
        for j, p in enumerate(row):
            lines.append(f"{m.speed_rpm[i]:7g} {m.load[j]:5g}  {p.extra.get('fitness', math.nan):.4g}  "
                         f"[{', '.join(f'{x:.3f}' for x in p.c)}]  [{', '.join(f'{x:+.4f}' for x in p.K)}]  "
                         f"{p.time_constant_s:.4g}  {p.delay_s:.4g}  {p.extra.get('sample_phase_deg', 0.0):.3g}")
    return "\n".join(lines)


def map_fitness(m: ParamsMap, log: EventLog, cfg) -> float:
    """Eq. 17's fitness of ``m``'s parameters interpolated at ``log``'s mean speed and mean
    valve duration (:func:`~afrjax.paramsmap.interpolate`) on ``log``'s settled steady sets,
    the delay in events as ``log``'s samples see it: how well the map predicts data it was
    not identified on (a held-out point)."""
    from ..identify.datasets import steady_data
    from ..identify.objective import ObjectiveSpec, fitness
    from ..paramsmap import interpolate
    from ..plant.event_model import make_params

    q = interpolate(m, float(np.mean(log.speed_rpm)), float(np.mean(log.load))).params
    period_s, phase = log_sampling(log)
    delay = float(q.delay_s[0]) / period_s - phase / (720.0 / log.n_cyl)
    data, _ = steady_data(log, settle_fraction=float(cfg.identify.settle_fraction))
    p = make_params(q.K[0], q.c[0], float(q.time_constant_s[0]), delay, list(cfg.engine.airflow_coeffs),
                    cfg.engine.airflow_speed_rpm)
    spec = ObjectiveSpec("steady", str(cfg.sensor.discretisation), int(cfg.sensor.max_delay_events),
                         str(m.central().mixing), str(m.central().deviation))
    return float(fitness(p, data, spec))
