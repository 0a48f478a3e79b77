"""What ties several fields together, and what the sizes need in memory: the checks of
:func:`validate` beyond the table walk."""
from __future__ import annotations

import math
import os

from omegaconf import DictConfig

from ..errors import AfrjaxError
from .operating_point import (control_ivo_deg, grid_point_cycles, identification_range_deg,
                              identification_set_cycles, ivct_steps_deg,
                              scenario_duration_s, sensor_delay_s, sensor_step_ivo_deg, speed_sweep_ivo_deg)
from .rules import _check_table, _err, get_key

def _range(pair, key: str, strict: bool = True) -> tuple[float, float]:
    if len(pair) != 2:
        raise _err(key, f"must be two numbers [low, high], got {list(pair)}")
    lo, hi = (float(v) for v in pair)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise _err(key, f"must be finite, got {[lo, hi]}")
    if lo > hi or (strict and lo == hi):
        raise _err(key, f"low must be below high, got [{lo}, {hi}]")
    return lo, hi


def _within(values, lo: float, hi: float, key: str) -> None:
    for v in values:
        if not math.isfinite(float(v)):
            raise _err(key, f"must be finite, got {v}")
        if not lo <= float(v) <= hi:
            raise _err(key, f"{v} lies outside the air-flow fit's range [{lo:g}, {hi:g}] deg CA")


def _check_links(cfg) -> None:
    e = cfg.engine
    n = e.n_cyl
    if sorted(e.firing_order) != list(range(1, n + 1)):
        raise _err("engine.firing_order", f"must be a permutation of 1..{n}, got {list(e.firing_order)}")
    lo, hi = _range(e.airflow_range_deg, "engine.airflow_range_deg")
    c = list(cfg.mixing.c)
    if abs(sum(c) - 1.0) > 1e-6:
        raise _err("mixing.c", f"must sum to 1 (mass conservation), got sum {sum(c):.6g}")
    s = cfg.sensor
    _range([s.afr_min, s.afr_max], "sensor.afr_min/afr_max")
    sc = cfg.scenarios
    _within([e.ivo_base_deg], lo, hi, "engine.ivo_base_deg")
    # the scenarios' durations as the operating point resolves them (base + offsets, or
    # the absolute values set); a bad one is named by the key that set it
    ident = sc.identification
    key = ("scenarios.identification.ivo_min_deg/ivo_max_deg"
           if ident.ivo_min_deg is not None or ident.ivo_max_deg is not None
           else "scenarios.identification.ivo_span_deg (around engine.ivo_base_deg)")
    pair = list(identification_range_deg(cfg))
    _within(pair, lo, hi, key)
    _range(pair, key, strict=False)
    key = ("scenarios.ivct_steps.ivo_steps_deg" if sc.ivct_steps.ivo_steps_deg is not None
           else "scenarios.ivct_steps.ivo_step_offsets_deg (around engine.ivo_base_deg)")
    for row in ivct_steps_deg(cfg):
        if len(row) != n:
            raise _err(key.split()[0], f"rows must have {n} durations (engine.n_cyl), got {len(row)}")
        _within(row, lo, hi, key)
    key = ("scenarios.speed_sweep.ivo_duration_deg" if sc.speed_sweep.ivo_duration_deg is not None
           else "scenarios.speed_sweep.ivo_offsets_deg (around engine.ivo_base_deg)")
    _within(speed_sweep_ivo_deg(cfg), lo, hi, key)
    dc = sc.drive_cycle
    if any(len(p) != 2 or not float(p[0]) > 0 for p in dc.points):
        raise _err("scenarios.drive_cycle.points", "must be [speed_rpm, ivo_base_deg] pairs with a positive speed")
    if len(dc.ramp_cycles) != len(dc.points) - 1:
        raise _err("scenarios.drive_cycle.ramp_cycles", f"needs one entry per transition ({len(dc.points) - 1}), "
                                                        f"got {len(dc.ramp_cycles)}")
    _within([float(p[1]) + float(o) for p in dc.points for o in dc.ivo_offsets_deg], lo, hi,
            "scenarios.drive_cycle.points (loads plus ivo_offsets_deg)")
    g = sc.operating_grid
    for name, ax in (("speeds_rpm", g.speeds_rpm), ("ivo_base_deg", g.ivo_base_deg)):
        if any(b <= a for a, b in zip(ax[:-1], ax[1:])):
            raise _err(f"scenarios.operating_grid.{name}", f"must be strictly increasing, got {list(ax)}")
    # a bound given absolutely holds at every point; a relative one moves with each base
    span = [v - float(e.ivo_base_deg) for v, a in zip(pair, (ident.ivo_min_deg, ident.ivo_max_deg)) if a is None]
    _within([b + d for b in g.ivo_base_deg for d in span], lo, hi,
            "scenarios.operating_grid.ivo_base_deg (with the identification span around each)")
    ss = sc.sensor_step
    _within([sensor_step_ivo_deg(cfg)], lo, hi, "scenarios.sensor_step.ivo_duration_deg")
    if ss.fuel_step == 0:
        raise _err("scenarios.sensor_step.fuel_step", f"must be non-zero within (-0.5, 0.5), got {ss.fuel_step}")
    # the reference engine
    r = cfg.reference
    ev = 720.0 / n
    if abs(ev / r.crank_step_deg - round(ev / r.crank_step_deg)) > 1e-9:
        raise _err("reference.crank_step_deg", f"must divide {ev:g} deg CA (720 / engine.n_cyl), got {r.crank_step_deg}")
    for start, end in (("blowdown_start_deg", "blowdown_end_deg"),
                       ("displacement_start_deg", "displacement_end_deg")):
        a, b = float(r[start]), float(r[end])
        if not -180.0 <= a < b <= 360.0:
            raise _err(f"reference.{start}/{end}", f"must satisfy -180 <= start < end <= 360 deg CA, got [{a}, {b}]")
    if s.sample_phase_deg is not None and not -ev < s.sample_phase_deg < ev:
        raise _err("sensor.sample_phase_deg", f"must lie in ({-ev:g}, {ev:g}) deg CA, got {s.sample_phase_deg}")
    for v in s.extra_sample_phases_deg:
        if not -ev < v < ev:
            raise _err("sensor.extra_sample_phases_deg", f"entries must lie in ({-ev:g}, {ev:g}) deg CA, got {v}")
    if s.delay_s is not None and s.delay_events is not None:
        raise _err("sensor.delay_s/delay_events", f"set one of them, not both (got {s.delay_s} s "
                                                  f"and {s.delay_events} events)")
    _within([r.flow_reference_ivo_deg], lo, hi, "reference.flow_reference_ivo_deg")
    if cfg.plant == "engine":
        # the delay at engine.speed_rpm (the flow's load dependence left to the plant's check)
        delay_s = r.sensor_delay_s if r.sensor_delay_s is not None else sensor_delay_s(cfg)
        delay_s *= (r.flow_reference_speed_rpm / e.speed_rpm) ** r.flow_exponent
        log_s = scenario_duration_s(cfg)
        if delay_s >= log_s:
            raise _err("reference.sensor_delay_s",
                       f"(the sensor delay, {delay_s:.4g} s) must be shorter than the log ({log_s:.4g} s)")
    # identification
    i = cfg.identify
    k_lo, _ = _range(i.K_bounds, "identify.K_bounds")
    if k_lo <= -1.0:
        raise _err("identify.K_bounds", f"must lie above -1 (no air), got {list(i.K_bounds)}")
    t_lo, _ = _range(i.time_constant_bounds_s, "identify.time_constant_bounds_s")
    if t_lo <= 0:
        raise _err("identify.time_constant_bounds_s", f"must be positive, got {list(i.time_constant_bounds_s)}")
    d_lo, _ = _range(i.delay_bounds_s, "identify.delay_bounds_s")
    if d_lo < 0:
        raise _err("identify.delay_bounds_s", f"must be non-negative, got {list(i.delay_bounds_s)}")
    if i.delay_bounds_events is not None:
        d_lo, d_hi = _range(i.delay_bounds_events, "identify.delay_bounds_events")
        if d_lo < 0 or d_hi > s.max_delay_events:
            raise _err("identify.delay_bounds_events", f"must lie in [0, sensor.max_delay_events={s.max_delay_events}], "
                                                       f"got {list(i.delay_bounds_events)}")
    # the channel map
    ch = cfg.channels
    if not (ch.afr_sensor or ch.lambda_sensor):
        raise _err("channels.afr_sensor/lambda_sensor", "one sensor channel must be named")
    if ch.pulse_width_ms and not ch.injector_flow_mg_per_ms > 0:
        raise _err("channels.injector_flow_mg_per_ms", "must be positive when channels.pulse_width_ms is used")
    if ch.air_mg and ch.maf:
        raise _err("channels.air_mg/maf", "name one of the air-charge and the air-flow channel, not both")
    if not (ch.ivo_duration_current or ch.air_mg or ch.maf) and len(ch.ivo_duration) != n:
        raise _err("channels.ivo_duration", f"must name {n} channels (engine.n_cyl), got {len(ch.ivo_duration)}")
    for v in ch.extra_sample_phases_deg:
        if not -ev < v < ev:
            raise _err("channels.extra_sample_phases_deg", f"entries must lie in ({-ev:g}, {ev:g}) deg CA, got {v}")
    if not -ev < ch.sample_phase_deg < ev:
        raise _err("channels.sample_phase_deg", f"must lie in ({-ev:g}, {ev:g}) deg CA, got {ch.sample_phase_deg}")
    if ch.afr_cylinder and len(ch.afr_cylinder) != n:
        raise _err("channels.afr_cylinder", f"must name {n} channels or none, got {len(ch.afr_cylinder)}")
    # control and experiments
    _within(control_ivo_deg(cfg), lo, hi, "control.ivo_duration_deg")
    x = cfg.experiment
    _within(x.airflow_points_deg, lo, hi, "experiment.airflow_points_deg")
    if len(set(x.airflow_points_deg)) < 4:
        raise _err("experiment.airflow_points_deg", "needs at least 4 distinct durations for a cubic")


# --- Memory: refuse a job that cannot fit before it starts. ---------------------------

#: bytes per logged event while a log is simulated or read (columns and scan intermediates)
_BYTES_PER_EVENT = 512
#: bytes per DE member (its parameters, trial, fitness and the objective's working arrays)
_BYTES_PER_MEMBER = 4096


def memory_needs(cfg) -> dict[str, float]:
    """A lower estimate of the memory [bytes] each size of the config implies, by the key
    that sets it (the scenario's log, the DE population, the control studies)."""
    n = cfg.engine.n_cyl
    sc = cfg.scenarios
    ident = sc.identification
    events = {
        "scenarios.identification.n_sets": ident.n_sets * identification_set_cycles(cfg) * n,
        "scenarios.ivct_steps.step_cycles": len(ivct_steps_deg(cfg)) * sc.ivct_steps.step_cycles * n,
        "scenarios.sensor_step.segment_cycles": 3 * sc.sensor_step.segment_cycles * n,
        "scenarios.speed_sweep.cycles_per_speed": len(sc.speed_sweep.speeds_rpm) * sc.speed_sweep.cycles_per_speed * n,
        "scenarios.speed_ramp.ramp_cycles": sc.speed_ramp.ramp_cycles * n,
        "scenarios.drive_cycle.hold_cycles": (len(sc.drive_cycle.points) * sc.drive_cycle.hold_cycles
                                              + sum(sc.drive_cycle.ramp_cycles)) * n,
        "scenarios.operating_grid.n_sets": (len(sc.operating_grid.speeds_rpm) * len(sc.operating_grid.ivo_base_deg)
                                            * grid_point_cycles(cfg) * n),
    }
    if ident.n_sets < identification_set_cycles(cfg):  # name the larger factor
        events["scenarios.identification.set_cycles"] = events.pop("scenarios.identification.n_sets")
    out = {k: float(v) * _BYTES_PER_EVENT for k, v in events.items()}
    i = cfg.identify
    out["identify.population_size" if i.population_size >= i.n_seeds else "identify.n_seeds"] = (
        float(i.population_size) * i.n_seeds * _BYTES_PER_MEMBER)
    k, d = cfg.control, cfg.control.diagnosis
    out["control.n_cycles"] = float(k.n_cycles) * n * max(k.tune_engines, 1) * _BYTES_PER_EVENT
    out["control.diagnosis.n_engines"] = (float(d.n_engines) * (1 + len(d.fault_sizes)) * d.n_cycles * n
                                          * _BYTES_PER_EVENT)
    return out


def physical_memory_bytes() -> float:
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def _gb(x: float) -> str:
    return f"{x / 2 ** 30:.3g} GiB"


def check_memory(cfg, available_bytes: float | None = None) -> None:
    """Refuse, naming the key, a config whose sizes cannot fit in memory."""
    avail = physical_memory_bytes() if available_bytes is None else available_bytes
    key, need = max(memory_needs(cfg).items(), key=lambda kv: kv[1])
    if need > avail:
        raise AfrjaxError(f"bad config: {key}={get_key(cfg, key)} needs at least {_gb(need)} of memory; "
                          f"this machine has {_gb(avail)}")


def validate(cfg: DictConfig) -> None:
    """Check ranges and consistency; raise a one-line :class:`AfrjaxError` naming the key."""
    _check_table(cfg)
    _check_links(cfg)
    check_memory(cfg)


