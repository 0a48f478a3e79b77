"""The scheduled observer (issue 17 item 3) and the drive-cycle scenario (item 5).

An event plant whose taps, K, lag and delay follow a known 2 x 2 map (interpolated per
event, as the observer does) is estimated with the true map and with each single point of
it; the per-event observer model is checked against a plain numpy construction, the per-event
plant against a numpy loop, and a 1 x 1 map against the single-point observer.
"""
import dataclasses
import math
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax.config import load_config
from afrjax.data.eventlog import EventLog
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.observer import estimate_log, estimation_errors, true_cylinder_afr
from afrjax.config import sensor_delay_s
from afrjax.observer.estimate import (common_steps, initial_state, input_steps, kalman_filter, make_observer_model,
                                      phase_index, step_variance, steady_segments)
from afrjax.observer.scheduled import cycle_mean, event_load, scheduled_model
from afrjax.paramsfile import IdentifiedParams
from afrjax.paramsmap import ParamsMap, interpolate, single_point_map
from afrjax.plant.airflow import air_charge_mg
from afrjax.plant.event_model import EventInputs, make_params, simulate
from afrjax.plant.sensor import event_delay
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.scenarios import drive_cycle_plan, make_scenario

FO = (1, 3, 4, 2)
SPEEDS = np.array([1200.0, 2400.0])
LOADS = np.array([200.0, 230.0])
#: holds between and on the grid points, joined by a tip-out (210 -> 228 deg: less air) and ramps
DRIVE = ["scenario=drive-cycle", "scenarios.drive_cycle.points=[[1500,210],[1500,228],[2100,222],[2400,200]]",
         "scenarios.drive_cycle.hold_cycles=40", "scenarios.drive_cycle.ramp_cycles=[3,20,20]"]


def _point(c, K, T, delay_s):
    return IdentifiedParams(np.asarray(c, float), np.asarray(K, float), T, math.nan, "zoh", delay_s=delay_s)


@pytest.fixture(scope="module")
def true_map():
    """Parameters that differ clearly from point to point (taps, K, lag, delay)."""
    pts = ((_point([0.62, 0.25, 0.09, 0.04], [0.02, -0.03, 0.04, -0.03], 0.040, 0.030),
            _point([0.50, 0.28, 0.14, 0.08], [0.03, -0.02, 0.03, -0.04], 0.055, 0.036)),
           (_point([0.40, 0.30, 0.18, 0.12], [0.01, -0.04, 0.05, -0.02], 0.060, 0.042),
            _point([0.33, 0.30, 0.22, 0.15], [0.02, -0.03, 0.02, -0.01], 0.075, 0.048)))
    return ParamsMap(SPEEDS, LOADS, "ivo_duration_deg", pts)


def _phase_for(delay_s, period_s, frac=0.2):
    """A sampling phase per event that leaves the delay in events with fraction ``frac``
    (a pattern the sensor sees well at every speed)."""
    raw = np.asarray(delay_s) / np.asarray(period_s)
    return ((raw - frac) % 1.0) * 180.0


def _map_plant_log(cfg, pmap, noise_std=0.0, seed=0):
    """The event plant with per-event parameters from ``pmap`` at each event's speed and load."""
    sc = make_scenario(cfg, None)
    n_cyl = len(FO)
    load = cycle_mean(sc.ivo_duration_deg, sc.cylinder, n_cyl)
    pe = interpolate(pmap, sc.speed_rpm, load).params
    period = 120.0 / (sc.speed_rpm * n_cyl)
    phase = _phase_for(pe.delay_s, period)
    delay = np.asarray(event_delay(pe.delay_s, period, phase, n_cyl=n_cyl))
    e = cfg.engine
    params = make_params(pe.K, pe.c, pe.time_constant_s, delay, list(e.airflow_coeffs), e.airflow_speed_rpm)
    trace = simulate(params, sc.inputs(), discretisation="zoh")
    y = np.asarray(trace.afr_sensor, float)
    if noise_std:
        y = y + noise_std * np.random.default_rng(seed).normal(size=y.shape)
    n = len(sc.cylinder)
    return EventLog(event=np.arange(n), cylinder=sc.cylinder, speed_rpm=sc.speed_rpm,
                    ivo_duration_deg=sc.ivo_duration_deg, fuel_mg=sc.fuel_mg, afr_sensor=y, firing_order=FO,
                    set=sc.set, afr_cylinder=np.asarray(trace.afr_cylinder, float), sample_phase_deg=phase)


@pytest.fixture(scope="module")
def drive_cfg():
    return load_config(["plant=event", "sensor.noise_std=0", *DRIVE])


@pytest.fixture(scope="module")
def drive_log(drive_cfg, true_map):
    return _map_plant_log(drive_cfg, true_map)


def _quiet(f, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AfrjaxWarning)
        return f(*a, **kw)


def test_scheduled_observer_converges_to_the_truth_and_beats_every_single_point(drive_cfg, drive_log, true_map):
    # this map's imbalance (K) moves from point to point, and the log is noise-free: every
    # load change boosts each cylinder (with noise the common boost is better even here, below)
    ocfg = observer_settings_from_config(drive_cfg)._replace(common_steps="cylinders")
    est = _quiet(estimate_log, drive_log, true_map, ocfg)
    err = estimation_errors(est.afr_est, est.afr_cylinder_est, drive_log)
    assert len(err.segments) == 4  # the four holds, nothing else
    assert err.steady_max < 1e-3, err.steady_max  # 0.1 %: the truth, up to the ramps' decay
    singles = [estimation_errors(*(lambda e: (e.afr_est, e.afr_cylinder_est))(_quiet(estimate_log, drive_log, p, ocfg)),
                                 drive_log).steady_max for row in true_map.points for p in row]
    assert min(singles) > 20 * err.steady_max and min(singles) > 5e-3, (singles, err.steady_max)


def test_one_by_one_map_equals_the_single_point_observer(drive_cfg, drive_log, true_map):
    ocfg = observer_settings_from_config(drive_cfg)._replace(model="augmented")  # the map's observer
    p = true_map.points[1][0]
    m = single_point_map(p, speed_rpm=1800.0, load=215.0)
    a = _quiet(estimate_log, drive_log, p, ocfg)
    b = _quiet(estimate_log, drive_log, m, ocfg)
    np.testing.assert_allclose(b.afr_est, a.afr_est, rtol=0, atol=1e-12)
    # the fast path at one speed: gains tabulated at the map's point = the single point's
    one = EventLog(event=np.arange(160), cylinder=drive_log.cylinder[:160], speed_rpm=np.full(160, 1500.0),
                   ivo_duration_deg=drive_log.ivo_duration_deg[:160], fuel_mg=drive_log.fuel_mg[:160],
                   afr_sensor=drive_log.afr_sensor[:160], firing_order=FO, sample_phase_deg=np.full(160, 30.0))
    fast = ocfg._replace(steady_state=True)
    a = _quiet(estimate_log, one, p, fast)
    b = _quiet(estimate_log, one, single_point_map(p, speed_rpm=1500.0, load=210.0), fast)
    np.testing.assert_allclose(b.afr_est, a.afr_est, rtol=0, atol=1e-12)


def test_single_point_path_is_unchanged(drive_cfg, drive_log, true_map):
    """The single-point observer is the plain composition of the model, the step variance
    and the filter, bit for bit (a constant-speed log: one model)."""
    ocfg = observer_settings_from_config(drive_cfg)._replace(model="augmented")  # the map's observer
    p = true_map.points[0][1]
    n = 160
    log = EventLog(event=np.arange(n), cylinder=drive_log.cylinder[:n], speed_rpm=np.full(n, 1500.0),
                   ivo_duration_deg=drive_log.ivo_duration_deg[:n], fuel_mg=drive_log.fuel_mg[:n],
                   afr_sensor=drive_log.afr_sensor[:n], firing_order=FO, sample_phase_deg=np.full(n, 30.0))
    got = _quiet(estimate_log, log, p, ocfg)
    period = 120.0 / (1500.0 * 4)
    d = float(p.delay_events_at(period, 30.0))
    model = make_observer_model(p.event_model_params()._replace(delay_events=d), period, FO, q=ocfg.q, r=ocfg.r,
                                q_sensor=ocfg.q_sensor, discretisation="zoh")
    y = jnp.asarray(log.afr_sensor)
    init = initial_state(model, y, 4, n_samples=ocfg.init_samples, p0=ocfg.p0)
    q = step_variance(input_steps(log.ivo_duration_deg, log.fuel_mg, 4), np.full(n, d), 4, 5, ocfg.q_step)
    ref = jax.jit(kalman_filter, static_argnames=("cov",))(
        model, y, phase_index(model, jnp.asarray(log.cylinder - 1)), init, q_event=jnp.asarray(q),
        gate_chi2=ocfg.gate_chi2, gate_reset_events=ocfg.gate_reset_events, gate_window=4, cov="diag")
    np.testing.assert_array_equal(np.asarray(got.result.mean), np.asarray(ref.mean))


def test_the_filter_takes_a_covariance_per_event_as_it_takes_a_diagonal(drive_log, true_map):
    p = true_map.points[1][1]
    n, period = 160, 120.0 / (1500.0 * 4)
    model = make_observer_model(p.event_model_params()._replace(delay_events=2.3), period, FO, q=1e-6, r=4e-4,
                                discretisation="zoh")
    y = jnp.asarray(drive_log.afr_sensor[:n]) + 0.05 * jnp.sin(jnp.arange(n))
    ph = phase_index(model, jnp.asarray(drive_log.cylinder[:n] - 1))
    init = initial_state(model, y, 4, n_samples=8, p0=1.0)
    q = np.zeros((n, 5))
    q[[9, 30, 31, 77], [1, 2, 0, 3]] = [1.0, 0.5, 2.0, 0.1]
    diag = kalman_filter(model, y, ph, init, q_event=jnp.asarray(q), cov="full")
    full = kalman_filter(model, y, ph, init, q_event=jnp.asarray(np.stack([np.diag(r) for r in q])), cov="full")
    np.testing.assert_allclose(full.mean, diag.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(full.cov, diag.cov, rtol=0, atol=1e-12)
    # off-diagonal entries are used, not only the diagonal: a rank-one block differs from its diagonal
    block = np.zeros((n, 5, 5))
    block[30, :4, :4] = 0.5
    one = kalman_filter(model, y, ph, init, q_event=jnp.asarray(block), cov="full")
    its_diag = kalman_filter(model, y, ph, init, q_event=jnp.asarray(block[:, range(5), range(5)]), cov="full")
    np.testing.assert_array_equal(one.mean[:31], its_diag.mean[:31])  # the reading at 30 is the sensor state's
    assert np.abs(np.asarray(one.mean[31:40] - its_diag.mean[31:40])).max() > 1e-6


def _numpy_model(c, T, delay_s, period_s, phase_deg, n_cyl=4):
    """The augmented model's F at one event, written out: X(k) = A X(k-1) and the sensor
    y(k) = alpha y(k-1) + (1 - alpha) u(k - d - 1), u(k - m) = sum_j cf_j L(k - m - j)
    with the taps folded on the cycle and the fractional delay interpolated."""
    cf = np.zeros(n_cyl)
    for j, cj in enumerate(c):
        cf[j % n_cyl] += cj
    d = delay_s / period_s - phase_deg / 180.0
    i, f = int(np.floor(d)), d - np.floor(d)
    alpha = math.exp(-period_s / T)
    w = {i: 0.0, i + 1: (1 - alpha) * (1 - f), i + 2: (1 - alpha) * f}  # zoh: b0 = 0, b1 = 1 - alpha
    row = np.zeros(n_cyl)
    for m, wm in w.items():
        for j in range(n_cyl):  # L(k - m - j) is state (m + j - 1) mod n of X(k - 1)
            row[(m + j - 1) % n_cyl] += wm * cf[j]
    F = np.zeros((n_cyl + 1, n_cyl + 1))
    for r in range(n_cyl):
        F[r, (r - 1) % n_cyl] = 1.0
    F[n_cyl, :n_cyl], F[n_cyl, n_cyl] = row, alpha
    return F


def test_per_event_model_equals_a_numpy_construction(drive_log, true_map):
    load = event_load(drive_log, "ivo_duration_deg")
    pe = interpolate(true_map, drive_log.speed_rpm, load).params
    period = 120.0 / (drive_log.speed_rpm * 4)
    model = scheduled_model(pe.c, pe.time_constant_s, pe.delay_s, period, drive_log.sample_phase_deg, FO)
    assert model.F.shape == (drive_log.n_events, 5, 5) and model.H.shape == (drive_log.n_events, 5)
    for k in (0, 170, 200, 333, drive_log.n_events - 1):  # holds and ramps
        ref = _numpy_model(pe.c[k], pe.time_constant_s[k], pe.delay_s[k], period[k], drive_log.sample_phase_deg[k])
        np.testing.assert_allclose(np.asarray(model.F[k]), ref, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(model.H[k]), np.eye(5)[4])


def test_event_load_is_the_cycle_mean_duration_and_air_mg_is_required(drive_log):
    load = event_load(drive_log, "ivo_duration_deg")
    ivo, cyl = drive_log.ivo_duration_deg, drive_log.cylinder
    for k in (3, 100, 171, 250):  # each cylinder's latest duration, averaged
        latest = [ivo[max(j for j in range(k + 1) if cyl[j] == c)] for c in range(1, 5)]
        assert load[k] == pytest.approx(np.mean(latest), abs=1e-12)
    with pytest.raises(AfrjaxError, match="no air_mg column"):
        event_load(drive_log, "air_mg")
    # a log with the ECU's air charge (the air path of another branch): its cycle mean
    air = 300.0 + np.arange(drive_log.n_events, dtype=float) % 7
    with_air = types.SimpleNamespace(air_mg=air, cylinder=cyl, n_cyl=4, source="air.csv")
    got = event_load(with_air, "air_mg")
    for k in (3, 100, 250):
        latest = [air[max(j for j in range(k + 1) if cyl[j] == c)] for c in range(1, 5)]
        assert got[k] == pytest.approx(np.mean(latest), abs=1e-12)


def test_per_event_plant_equals_a_numpy_loop(drive_log, true_map, drive_cfg):
    n = 48
    load = event_load(drive_log, "ivo_duration_deg")[150:150 + n]
    speed = np.linspace(1500.0, 2300.0, n)
    pe = interpolate(true_map, speed, load).params
    period = 120.0 / (speed * 4)
    delay = np.asarray(event_delay(pe.delay_s, period, 20.0, n_cyl=4))
    e = drive_cfg.engine
    inputs = EventInputs(jnp.asarray(drive_log.cylinder[150:150 + n] - 1), jnp.asarray(drive_log.ivo_duration_deg[150:150 + n]),
                         jnp.asarray(drive_log.fuel_mg[150:150 + n]), jnp.asarray(speed))
    params = make_params(pe.K, pe.c, pe.time_constant_s, delay, list(e.airflow_coeffs), e.airflow_speed_rpm)
    got = simulate(params, inputs, initial=14.7)
    afr = np.asarray(got.afr_cylinder)
    base = np.asarray(simulate(make_params(np.zeros(4), pe.c[0], 0.05, 1.0, list(e.airflow_coeffs),
                                           e.airflow_speed_rpm), inputs, initial=14.7).afr_cylinder)
    cyl = drive_log.cylinder[150:150 + n] - 1
    np.testing.assert_allclose(afr, base * (1 + pe.K[np.arange(n), cyl]), rtol=1e-12)  # K of each event
    L = lambda j: afr[j] if j >= 0 else 14.7
    mix = np.array([sum(pe.c[k, j] * L(k - j) for j in range(4)) for k in range(n)])
    U = lambda j: mix[j] if j >= 0 else 14.7
    y, prev = np.zeros(n), 14.7
    for k in range(n):
        i, f = int(np.floor(delay[k])), delay[k] - np.floor(delay[k])
        alpha = math.exp(-period[k] / pe.time_constant_s[k])
        prev = alpha * prev + (1 - alpha) * ((1 - f) * U(k - i - 1) + f * U(k - i - 2))
        y[k] = prev
    np.testing.assert_allclose(np.asarray(got.afr_mix), mix, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got.afr_sensor), y, rtol=1e-12)


def test_outside_the_map_warns_naming_the_range_and_clamps(drive_cfg, drive_log, true_map):
    n = 160
    log = EventLog(event=np.arange(n), cylinder=drive_log.cylinder[:n], speed_rpm=np.full(n, 3000.0),
                   ivo_duration_deg=drive_log.ivo_duration_deg[:n], fuel_mg=drive_log.fuel_mg[:n],
                   afr_sensor=drive_log.afr_sensor[:n], firing_order=FO, sample_phase_deg=np.full(n, 30.0))
    ocfg = observer_settings_from_config(drive_cfg)
    with pytest.warns(AfrjaxWarning, match=r"outside its parameter map: speed_rpm 3000\.\.3000 \(map 1200\.\.2400\)"):
        a = estimate_log(log, true_map, ocfg)
    edge = ParamsMap(SPEEDS[1:], LOADS, "ivo_duration_deg", true_map.points[1:])  # the clamped edge
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AfrjaxWarning)
        b = estimate_log(log, edge, ocfg)
    np.testing.assert_allclose(a.afr_est, b.afr_est, rtol=0, atol=1e-12)
    with warnings.catch_warnings(record=True) as caught:  # inside: no such warning
        warnings.simplefilter("always", AfrjaxWarning)
        estimate_log(dataclasses.replace(log, speed_rpm=np.full(n, 2000.0)), true_map, ocfg)
    assert not [w for w in caught if "parameter map" in str(w.message)]


def test_load_changes_of_the_whole_engine_boost_the_common_level_not_each_cylinder(drive_cfg, true_map):
    """The drive cycle's ramps and tips change every cylinder's inputs alike: boosting each
    cylinder there makes the observer learn the pattern anew in every hold, which noise
    makes costly; the common-mode boost (the default) keeps it, as good as no boost at all
    (``q_step=0``). On this map's plant the imbalance even moves with the point."""
    ocfg = observer_settings_from_config(drive_cfg)._replace(model="augmented")  # the boosts are its
    assert ocfg.common_steps == "common"
    for seed in (0, 1):
        log = _map_plant_log(drive_cfg, true_map, noise_std=0.02, seed=seed)
        steps = input_steps(log.ivo_duration_deg, log.fuel_mg, 4)
        start, member = common_steps(log.load, log.fuel_mg, 4, steps)
        assert member.sum() == steps.sum() > 0  # every step of the drive cycle is common

        def hold_error(o):
            e = _quiet(estimate_log, log, true_map, o)
            return estimation_errors(e.afr_est, e.afr_cylinder_est, log).steady_max

        now = hold_error(ocfg)
        each, none = hold_error(ocfg._replace(common_steps="cylinders")), hold_error(ocfg._replace(q_step=0.0))
        assert now < 0.7 * each and now < 1.2 * none, (seed, now, each, none)


def test_a_common_valve_step_is_followed_as_fast_as_cylinder_boosts_follow_it():
    """All valves +12 / -8 deg at constant fuel: every cylinder's A/F jumps alike. The
    common-mode boost follows it (as the per-cylinder boost does); without a boost the
    observer is slow and its steady error twice as large."""
    from afrjax.workflows.scenarios import simulate_log

    cfg = load_config(["plant=event", "scenario=ivct-steps",
                       "scenarios.ivct_steps.ivo_step_offsets_deg=[[0,0,0,0],[12,12,12,12],[-8,-8,-8,-8]]"])
    ocfg = observer_settings_from_config(cfg)._replace(model="augmented")  # the boosts are its
    p = IdentifiedParams(np.asarray(cfg.mixing.c, float), np.asarray(cfg.engine.K, float),
                         float(cfg.sensor.time_constant_s), math.nan, "zoh", delay_s=sensor_delay_s(cfg))
    for seed in (0, 1):
        log = simulate_log(cfg, jax.random.key(seed))
        start, _ = common_steps(log.load, log.fuel_mg, 4, input_steps(log.ivo_duration_deg, log.fuel_mg, 4))
        assert start.sum() == 2  # the two steps
        err = {q: estimation_errors(*(lambda e: (e.afr_est, e.afr_cylinder_est))(
            _quiet(estimate_log, log, p, ocfg._replace(q_step=q))), log).steady_max for q in (ocfg.q_step, 0.0)}
        assert err[ocfg.q_step] < 0.6 * err[0.0] and err[ocfg.q_step] < 1e-2, (seed, err)


def test_drive_cycle_has_the_holds_and_speeds_it_says(drive_cfg):
    cfg = drive_cfg
    sc = make_scenario(cfg, None)
    dc = cfg.scenarios.drive_cycle
    n_cyl = 4
    assert len(sc.cylinder) == (len(dc.points) * dc.hold_cycles + sum(dc.ramp_cycles)) * n_cyl
    for h, (speed, load) in enumerate(dc.points):
        rows = np.nonzero(sc.set == h)[0]
        assert len(rows) == dc.hold_cycles * n_cyl and np.all(np.diff(rows) == 1)
        np.testing.assert_array_equal(sc.speed_rpm[rows], speed)
        np.testing.assert_allclose(sc.ivo_duration_deg[rows], load)
        # stoichiometric in the holds: the nominal air of the duration over the fuel
        air = np.asarray(air_charge_mg(sc.ivo_duration_deg[rows], 0.0, np.asarray(cfg.engine.airflow_coeffs),
                                       sc.speed_rpm[rows], cfg.engine.airflow_speed_rpm, n_cyl))
        np.testing.assert_allclose(air / sc.fuel_mg[rows], cfg.engine.stoich_afr, rtol=1e-6)
    for t, m in enumerate(dc.ramp_cycles):  # transitions: between their holds, monotone
        rows = np.nonzero(sc.set == -(t + 1))[0]
        assert len(rows) == m * n_cyl
        s0, s1 = dc.points[t][0], dc.points[t + 1][0]
        s = sc.speed_rpm[rows]
        if s0 == s1:  # a tip-in or tip-out: the load moves, the speed holds
            np.testing.assert_array_equal(s, s0)
        else:
            assert np.all((s - s0) * (s1 - s0) > 0) and np.all(np.abs(s - s0) < abs(s1 - s0))
            assert np.all(np.diff(s) * np.sign(s1 - s0) > 0)
        ld = sc.ivo_duration_deg[rows]
        l0, l1 = dc.points[t][1], dc.points[t + 1][1]
        assert np.all((ld - l0) * (l1 - l0) > 0) and np.all(np.abs(ld - l0) < abs(l1 - l0))
    # the scorer's steady windows are the holds'
    log = EventLog(event=np.arange(len(sc.cylinder)), cylinder=sc.cylinder, speed_rpm=sc.speed_rpm,
                   ivo_duration_deg=sc.ivo_duration_deg, fuel_mg=sc.fuel_mg,
                   afr_sensor=np.full(len(sc.cylinder), 14.7), firing_order=FO, set=sc.set)
    segs = steady_segments(log)
    assert [(int(sc.set[a]), b - a) for a, b in segs] == [(h, dc.hold_cycles * n_cyl) for h in range(len(dc.points))]
    plan = drive_cycle_plan(cfg)  # the fuel lags the air: a tip-out (less air, EMVT: longer) runs rich
    tip = slice(dc.hold_cycles, dc.hold_cycles + dc.ramp_cycles[0])
    air = np.asarray(air_charge_mg(plan.load_deg[tip], 0.0, np.asarray(cfg.engine.airflow_coeffs), 1500.0,
                                   cfg.engine.airflow_speed_rpm, n_cyl))
    assert np.all(np.diff(air) < 0) and np.all(air / plan.fuel_mg[tip] < cfg.engine.stoich_afr * 0.995)


def test_cli_simulates_the_drive_cycle_on_the_engine_and_estimates_with_a_map(tmp_path, true_map):
    from afrjax.cli import main
    from afrjax.data.eventlog import read_event_log
    from afrjax.paramsmap import write_map

    small = ["scenarios.drive_cycle.points=[[1500,210],[2100,222]]", "scenarios.drive_cycle.hold_cycles=12",
             "scenarios.drive_cycle.ramp_cycles=[4]"]
    log_path, map_path, out = tmp_path / "dc.csv", tmp_path / "map.json", tmp_path / "est.csv"
    assert main(["simulate", "--out", str(log_path), "plant=engine", "scenario=drive-cycle", *small]) == 0
    log = read_event_log(log_path)
    assert sorted(set(log.set.tolist())) == [-1, 0, 1] and log.n_events == (2 * 12 + 4) * 4
    write_map(map_path, true_map)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AfrjaxWarning)
        assert main(["estimate", str(log_path), "--params", str(map_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert "# params_map: 2 x 2 points, speed_rpm 1200..2400, ivo_duration_deg 200..230" in text
    assert len([ln for ln in text.splitlines() if ln and not ln.startswith("#")]) == log.n_events + 1


def test_one_by_one_map_equals_the_single_point_known_input_observer(drive_cfg, drive_log, true_map):
    """A 1 x 1 map runs the single point's known-input observer, to 1e-12."""
    ocfg = observer_settings_from_config(drive_cfg)._replace(model="known-input")
    p = true_map.points[1][0]
    a = _quiet(estimate_log, drive_log, p, ocfg)
    b = _quiet(estimate_log, drive_log, single_point_map(p, speed_rpm=1800.0, load=215.0), ocfg)
    assert a.observer == b.observer == "known-input"
    np.testing.assert_allclose(b.afr_est, a.afr_est, rtol=0, atol=1e-12)


def test_the_scheduled_known_input_observer_follows_the_map_through_the_drive_cycle(drive_cfg, drive_log, true_map):
    """The noise-free map plant (taps, K, lag and delay moving with speed and load) through
    holds, ramps and a tip-out: the scheduled known-input observer (``auto``) is told each
    event's parameters and each charge's K, and tracks every cylinder through the whole log
    after its first cycles, transitions included (1e-3), where the scheduled augmented
    observer is off by far more in the transitions."""
    ocfg = observer_settings_from_config(drive_cfg)
    est = _quiet(estimate_log, drive_log, true_map, ocfg)
    assert est.observer == "known-input"
    true = true_cylinder_afr(drive_log.afr_cylinder, drive_log.cylinder, 4)
    skip = 8 * 4
    err = np.max(np.abs(est.afr_est - true)[skip:] / true[skip:])
    assert err < 1e-3, err
    aug = _quiet(estimate_log, drive_log, true_map, ocfg._replace(model="augmented", common_steps="cylinders"))
    err_aug = np.max(np.abs(aug.afr_est - true)[skip:] / true[skip:])
    assert err_aug > 10 * err, (err, err_aug)


def test_fast_path_moves_each_grid_points_gain_to_the_events_delay_before_blending():
    """Two grid points whose models differ by one event of delay: the steady-state gain of
    the longer one is the shorter one's moved one cylinder state along (against the Riccati
    doubling of each model), and the fast path's blend at an event with either point's model
    is that point's gain exactly, where blending the gains as they are mixes two gains that
    point at different cylinders."""
    from afrjax.observer.scheduled import (grid_models, rotate_cylinder_states, scheduled_gains, sensor_rows,
                                           tabulated_gains)

    speed, phase = 2000.0, 20.0
    period = 120.0 / (speed * 4)
    a = _point([0.50, 0.28, 0.14, 0.08], [0.03, -0.02, 0.03, -0.04], 0.05, 0.031)
    b = dataclasses.replace(a, delay_s=a.delay_s + period)  # one event more
    pmap = ParamsMap(np.array([speed]), LOADS, "ivo_duration_deg", ((a, b),))
    grid = grid_models(pmap, phase, FO)
    table = tabulated_gains(pmap, phase, FO, model=grid)
    np.testing.assert_allclose(rotate_cylinder_states(table.gain[0, 0], 1, 4), table.gain[0, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(rotate_cylinder_states(table.cov[0, 0], 1, 4, axes=(-2, -1)), table.cov[0, 1],
                               rtol=0, atol=1e-12)
    rows = sensor_rows(grid, 4).reshape(1, 2, 4)
    mid = np.mean(LOADS)  # weights 1/2 and 1/2
    for j in (0, 1):
        moved = scheduled_gains(pmap, table, [speed], [mid], event_rows=rows[0, j][None], table_rows=rows, n_cyl=4)
        np.testing.assert_allclose(moved.gain[0], table.gain[0, j], rtol=0, atol=1e-12)
        np.testing.assert_allclose(moved.cov[0], table.cov[0, j], rtol=0, atol=1e-12)
    plain = scheduled_gains(pmap, table, [speed], [mid])
    assert np.max(np.abs(np.asarray(plain.gain[0]) - table.gain[0, 1])) > 0.3 * np.max(np.abs(table.gain[0, 1]))
    # at a grid point, with its own model, nothing moves
    at_point = scheduled_gains(pmap, table, [speed], [LOADS[0]], event_rows=rows[0, 0][None], table_rows=rows, n_cyl=4)
    np.testing.assert_array_equal(np.asarray(at_point.gain), np.asarray(scheduled_gains(pmap, table, [speed],
                                                                                        [LOADS[0]]).gain))


def test_event_margins_are_each_events_own_margin_whatever_the_log_length(true_map):
    """The map's per-event pattern margins (one compiled program, the events padded to a
    power of two) against :func:`pattern_margin` called event by event, for lengths on both
    sides of the padding's block."""
    from afrjax.observer.observability import pattern_margin
    from afrjax.observer.scheduled import MARGIN_BLOCK_EVENTS, event_margins

    rng = np.random.default_rng(3)
    for n in (7, MARGIN_BLOCK_EVENTS + 5):
        speed = rng.uniform(1000.0, 2600.0, n)
        load = rng.uniform(195.0, 235.0, n)
        per_event = interpolate(true_map, speed, load).params
        period = 120.0 / (speed * 4)
        delay = event_delay(per_event.delay_s, period, rng.uniform(0.0, 90.0, n), n_cyl=4)
        got = event_margins(per_event, period, delay, 4, "zoh")
        idx = rng.choice(n, size=6, replace=False)
        want = [float(pattern_margin(jnp.asarray(per_event.c[k]), float(per_event.time_constant_s[k]), float(delay[k]),
                                     float(period[k]), n_cyl=4, discretisation="zoh")) for k in idx]
        assert got.shape == (n,)
        np.testing.assert_allclose(got[idx], want, rtol=1e-12, atol=1e-15)
