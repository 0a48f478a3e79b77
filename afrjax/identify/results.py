"""Identification results as PARAMS.json content (design section 6) and as text.

Keys written besides the required ``c``, ``K``, ``time_constant_s``, ``delay_s``,
``discretisation``: ``delay_events`` (at the log's mean speed, sampled at the exhaust BDC),
``operating_point``, ``fitness`` (eq. 17 after the polish), ``fitness_de`` (before it),
``std_errors`` (per parameter, ``null`` where not determined or not fitted),
``identified`` (the fitted parameters), ``warnings``, ``seed_spread``, ``seed_fitness``,
``identifiability`` (rank, condition number, undetermined combinations), ``timings``,
``c_phase`` and ``rls`` (the RLS baseline, when the log has ``afr_cylinder``), ``variant``,
``objective``, ``source``.
"""
from __future__ import annotations

import math

import numpy as np

from ..paramsfile import IdentifiedParams
from ..plant.sensor import delay_s_of


def clean_json(obj):
    """Numpy scalars/arrays to Python, non-finite floats to ``None`` (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean_json(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _group(names, values: dict):
    """Split a name -> value mapping into ``{"K": [...], "c": [...], "time_constant_s": v, ...}``."""
    out: dict = {}
    for nm in names:
        v = values.get(nm)
        head, _, idx = nm.rpartition("_")
        if head in ("K", "c") and idx.isdigit():
            out.setdefault(head, []).append(v)
        else:
            out[nm] = v
    return out


def _physical_delay(delay_events: float, seen_at, n_cyl: int, std_errors: dict) -> tuple[float, float | None]:
    """``(delay_events at the exhaust BDC, delay_s)`` of a delay the samples saw at
    ``seen_at = (period_s, sample_phase_deg)`` (``None``: kept in events); adds
    ``std_errors["delay_s"]``."""
    if seen_at is None:
        return float(delay_events), None
    period_s, phase_deg = (float(v) for v in seen_at)
    delay_s = float(delay_s_of(float(delay_events), period_s, phase_deg, n_cyl=n_cyl))
    se = std_errors.get("delay_events")
    std_errors["delay_s"] = None if se is None else float(se) * period_s
    return delay_s / period_s, delay_s


def model_params(result, *, rls=None, source: str = "", extra: dict | None = None,
                 seen_at=None) -> IdentifiedParams:
    """:class:`~afrjax.paramsfile.IdentifiedParams` of an
    :class:`~afrjax.identify.pipeline.IdentifyResult` (plus an optional RLS result);
    ``seen_at``: ``(period_s, sample_phase_deg)`` at which the log's samples saw the
    result's delay in events (its mean event period and sampling phase): the file then holds
    the physical ``delay_s`` and the delay in events at the exhaust BDC."""
    p = result.params
    ident = result.identifiability
    names = list(result.names)
    if not result.fit_sensor:
        names += ["time_constant_s", "delay_events"]
    std = _group(names, ident.std_errors)
    spread = _group(result.names, result.seed_spread)
    warnings = list(result.warnings)
    info = {
        "variant": "model", "objective": result.objective, "source": source,
        "identified": list(result.names),
        "fitness": result.fitness, "fitness_de": result.fitness_de,
        "std_errors": std, "warnings": warnings,
        "seed_spread": spread, "seed_fitness": list(result.seed_fitness),
        "seed_fitness_de": list(result.seed_fitness_de),
        "identifiability": ident.to_dict(),
        "n_samples": result.info.n_samples if result.info is not None else None,
        "n_sets": result.info.n_sets if result.info is not None else None,
        # with no cylinder differences at all (steady sets; :func:`~afrjax.fit_check.pattern_fit_warning`)
        "fitness_no_pattern": result.info.fitness_no_pattern if result.info is not None else None,
        "timings": dict(result.timings),
    }
    c_phase = None
    if rls is not None:
        c_phase = rls.c_phase
        info["rls"] = {"c_phase_order": "cylinder number (row i: cylinder i+1 exhausting)",
                       "sums": [float(x) for x in rls.sums], "rmse_afr": rls.rmse_afr,
                       "condition_number": rls.condition_number, "n_samples": rls.n_samples,
                       "method": "least squares through the known sensor (the final state of RLS with forgetting 1)"}
        warnings.extend(rls.warnings)
    info.update(extra or {})
    d_bdc, delay_s = _physical_delay(float(p.delay_events), seen_at, len(p.K), std)
    return IdentifiedParams(np.asarray(p.c, float), np.asarray(p.K, float),
                            float(p.time_constant_s), d_bdc, result.discretisation,
                            c_phase, clean_json(info), delay_s)


def sensor_step_params(result, *, source: str = "", extra: dict | None = None,
                       seen_at=None) -> IdentifiedParams:
    """:class:`~afrjax.paramsfile.IdentifiedParams` of a
    :class:`~afrjax.identify.sensor_step.SensorStepResult` (``seen_at`` as :func:`model_params`)."""
    ident = result.identifiability
    n = len(result.K)
    info = {
        "variant": "sensor-step", "objective": "sensor-step (step levels profiled)",
        "source": source, "identified": ["time_constant_s", "delay_events"],
        "c_assumed": True, "mean_mixing_delay_events": result.mean_mixing_delay_events,
        "fitness": result.fitness, "fitness_de": result.fitness_de,
        "std_errors": {"K": [None] * n, "c": [None] * len(result.c_assumed),
                       "time_constant_s": ident.std_errors["time_constant_s"],
                       "delay_events": ident.std_errors["delay_events"]},
        "warnings": list(result.warnings),
        "seed_spread": dict(result.seed_spread), "seed_fitness": list(result.seed_fitness),
        "identifiability": ident.to_dict(), "no_mixing": dict(result.no_mixing),
        "timings": dict(result.timings),
    }
    info.update(extra or {})
    d_bdc, delay_s = _physical_delay(float(result.delay_events), seen_at, n, info["std_errors"])
    return IdentifiedParams(np.asarray(result.c_assumed, float), np.asarray(result.K, float),
                            result.time_constant_s, d_bdc, result.discretisation,
                            None, clean_json(info), delay_s)


def _fmt(v, spec=".4f"):
    return "-" if v is None else format(v, spec)


def summary(params: IdentifiedParams) -> str:
    """A few lines for the terminal."""
    x = params.extra
    se = x.get("std_errors", {})
    lines = [f"variant {x.get('variant')}, objective {x.get('objective')}, "
             f"discretisation {params.discretisation}; identified: {', '.join(x.get('identified', []))}",
             f"fitness (100 x RMSE) {_fmt(x.get('fitness'), '.4g')} (DE best {_fmt(x.get('fitness_de'), '.4g')})"]
    for key, vals in (("c", params.c), ("K", params.K)):
        errs = se.get(key) or [None] * len(vals)
        lines.append(f"{key} = [" + ", ".join(f"{v:.4f}" for v in vals) + "]  +- ["
                     + ", ".join(_fmt(e) for e in errs) + "]")
    delay = "" if params.delay_s is None else f"delay_s = {params.delay_s:.5g} ("
    lines.append(f"time_constant_s = {params.time_constant_s:.5g} +- {_fmt(se.get('time_constant_s'), '.3g')}, "
                 f"{delay}delay_events = {params.delay_events:.4g} +- {_fmt(se.get('delay_events'), '.3g')}"
                 + (" at the log's mean speed)" if delay else ""))
    if params.c_phase is not None:
        lines.append("c_phase (RLS, by cylinder): " + "; ".join(
            "#%d [%s]" % (i + 1, ", ".join(f"{v:.3f}" for v in row)) for i, row in enumerate(params.c_phase)))
    sf = [v for v in x.get("seed_fitness") or [] if v is not None]
    if sf:
        lines.append(f"seeds: {len(x['seed_fitness'])}, fitness {min(sf):.4g} .. {max(sf):.4g}")
    return "\n".join(lines)
