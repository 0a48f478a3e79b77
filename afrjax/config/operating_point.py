"""The operating point: what the scenarios' nulls mean, and the sizes they imply.

A scenario's durations are ``engine.ivo_base_deg`` plus its offsets unless set absolutely;
the default fuel (``engine.fuel_mg`` null) is
:func:`afrjax.workflows.models.fuel_mg_from_config`.
"""
from __future__ import annotations

from ..paper import PAPER_SENSOR_DELAY_S

def identification_range_deg(cfg) -> tuple[float, float]:
    """``scenarios.identification``'s duration bounds [deg CA]: the absolute ones where
    set, else ``engine.ivo_base_deg -/+ ivo_span_deg``."""
    s, base = cfg.scenarios.identification, float(cfg.engine.ivo_base_deg)
    lo = s.ivo_min_deg if s.ivo_min_deg is not None else base - s.ivo_span_deg
    hi = s.ivo_max_deg if s.ivo_max_deg is not None else base + s.ivo_span_deg
    return float(lo), float(hi)


def identification_set_cycles(cfg) -> int:
    """Cycles per set of ``scenarios.identification``: ``set_cycles`` where set, else
    ``set_s`` at ``engine.speed_rpm`` (rounded, at least 2)."""
    s = cfg.scenarios.identification
    if s.set_cycles is not None:
        return int(s.set_cycles)
    return max(2, int(round(float(s.set_s) * float(cfg.engine.speed_rpm) / 120.0)))


def ivct_steps_deg(cfg) -> list[list[float]]:
    """``scenarios.ivct_steps``'s rows [deg CA], cylinder order: ``ivo_steps_deg`` where
    set, else ``engine.ivo_base_deg + ivo_step_offsets_deg``."""
    s, base = cfg.scenarios.ivct_steps, float(cfg.engine.ivo_base_deg)
    if s.ivo_steps_deg is not None:
        return [[float(v) for v in row] for row in s.ivo_steps_deg]
    return [[base + float(v) for v in row] for row in s.ivo_step_offsets_deg]


def sensor_step_ivo_deg(cfg) -> float:
    """``scenarios.sensor_step``'s duration [deg CA] (null: ``engine.ivo_base_deg``)."""
    d = cfg.scenarios.sensor_step.ivo_duration_deg
    return float(d if d is not None else cfg.engine.ivo_base_deg)


def speed_sweep_ivo_deg(cfg) -> list[float]:
    """``scenarios.speed_sweep``'s durations [deg CA], cylinder order (null:
    ``engine.ivo_base_deg + ivo_offsets_deg``)."""
    s, base = cfg.scenarios.speed_sweep, float(cfg.engine.ivo_base_deg)
    if s.ivo_duration_deg is not None:
        return [float(v) for v in s.ivo_duration_deg]
    return [base + float(v) for v in s.ivo_offsets_deg]


def control_ivo_deg(cfg) -> list[float]:
    """``control.ivo_duration_deg``, cylinder order [deg CA] (null: ``engine.ivo_base_deg``
    for every cylinder)."""
    d = cfg.control.ivo_duration_deg
    return [float(v) for v in d] if d is not None else [float(cfg.engine.ivo_base_deg)] * int(cfg.engine.n_cyl)


def speed_ramp_step_cycles(cfg) -> int:
    """Cycles per valve step of ``scenarios.speed_ramp`` (null: the ivct-steps')."""
    n = cfg.scenarios.speed_ramp.step_cycles
    return int(n if n is not None else cfg.scenarios.ivct_steps.step_cycles)


def scenario_duration_s(cfg) -> float:
    """Duration of ``cfg.scenario``'s log [s] (the engine's speed, per set for the sweep)."""
    sc, cycle_s = cfg.scenarios, 120.0 / cfg.engine.speed_rpm
    if cfg.scenario == "identification":
        return sc.identification.n_sets * identification_set_cycles(cfg) * cycle_s
    if cfg.scenario == "ivct-steps":
        return len(ivct_steps_deg(cfg)) * sc.ivct_steps.step_cycles * cycle_s
    if cfg.scenario == "sensor-step":
        return 3 * sc.sensor_step.segment_cycles * cycle_s
    if cfg.scenario == "speed-ramp":
        r = sc.speed_ramp  # the event periods of a linear ramp, event by event
        n = r.ramp_cycles * cfg.engine.n_cyl
        return sum(120.0 / cfg.engine.n_cyl / (r.speed_start_rpm + (r.speed_end_rpm - r.speed_start_rpm)
                                               * k / (n - 1)) for k in range(n))
    if cfg.scenario == "drive-cycle":
        from ..workflows.scenarios import drive_cycle_speed_rpm  # the event periods, event by event

        return float((120.0 / cfg.engine.n_cyl / drive_cycle_speed_rpm(cfg)).sum())
    if cfg.scenario == "operating-grid":
        return min(120.0 / v for v in sc.operating_grid.speeds_rpm) * grid_point_cycles(cfg)
    sw = sc.speed_sweep
    return sum(sw.cycles_per_speed * 120.0 / v for v in sw.speeds_rpm)


def grid_point_cycles(cfg) -> int:
    """Cycles per point of ``scenarios.operating_grid``."""
    g, sc = cfg.scenarios.operating_grid, cfg.scenarios
    return g.n_sets * identification_set_cycles(cfg) + (3 * sc.sensor_step.segment_cycles if g.sensor_step else 0)


def sensor_delay_s(cfg) -> float:
    """The sensor's transport delay [s]: ``sensor.delay_s``, else ``sensor.delay_events``
    events at ``engine.speed_rpm``, else the paper's 0.0375 s."""
    s, e = cfg.sensor, cfg.engine
    if s.delay_s is not None:
        return float(s.delay_s)
    if s.delay_events is not None:
        return float(s.delay_events) * 120.0 / (float(e.speed_rpm) * int(e.n_cyl))
    return PAPER_SENSOR_DELAY_S


