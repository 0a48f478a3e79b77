"""Every speed: the sensor delay in seconds, the sampling phase, the observer at any delay,
params files with their operating point, and the warnings against silent extrapolation."""
from __future__ import annotations

import dataclasses
import json
import math
import re
import warnings

import jax
import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config, sensor_delay_s
from afrjax.data.eventlog import read_event_log, write_event_log
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.identify.identifiability import bound_warnings, taps_warning
from afrjax.observer.estimate import (common_steps, estimate_log, estimation_errors, input_steps, step_variance,
                                      true_cylinder_afr, warn_operating_range)
from afrjax.observer.observability import best_sample_phase_deg, pattern_margin
from afrjax.paramsfile import IdentifiedParams, params_from_dict, read_params, write_params
from afrjax.plant.sensor import delay_s_of, event_delay
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.scenarios import simulate_log, true_params

C = [0.516, 0.278, 0.132, 0.074]


def _np_margin(c, T, d, ts, n_cyl=4):
    """Independent: the zoh lag, the interpolated delay and the taps as polynomials in z^-1."""
    alpha = math.exp(-ts / T)
    i, f = int(math.floor(d)), d - math.floor(d)

    def gain(z):
        taps = sum(cj * z ** (-j) for j, cj in enumerate(c))
        delay = ((1 - f) + f / z) * z ** (-i)
        lag = (1 - alpha) / z / (1 - alpha / z)
        return abs(taps * delay * lag)

    return min(gain(np.exp(2j * np.pi * m / n_cyl)) for m in range(1, n_cyl)) / gain(1.0 + 0j)


def test_event_delay_is_seconds_over_the_period_less_the_phase():
    ts = np.array([0.01875, 0.01, 0.0075])
    d = np.asarray(event_delay(0.0375, ts, np.array([0.0, 45.0, 90.0]), n_cyl=4))
    np.testing.assert_allclose(d, [2.0, 3.75 - 0.25, 5.0 - 0.5], rtol=1e-6)
    np.testing.assert_allclose(delay_s_of(d, ts, np.array([0.0, 45.0, 90.0]), n_cyl=4), 0.0375, rtol=1e-6)


@pytest.mark.parametrize("d", [0.0, 1.25, 2.5, 3.8])
def test_pattern_margin_against_the_transfer_function_in_numpy(d):
    got = float(pattern_margin(np.asarray(C), 0.05, d, 0.01875, n_cyl=4))
    assert got == pytest.approx(_np_margin(C, 0.05, d, 0.01875), rel=1e-4, abs=1e-7)


def test_the_best_phase_makes_the_seen_delay_whole_and_beats_every_other_phase():
    ts = np.array([0.03, 0.01875, 0.01, 0.0075])  # 1000, 1600, 3000, 4000 rpm
    phase, margin = best_sample_phase_deg(np.asarray(C), 0.05, 0.0375, ts, n_cyl=4)
    seen = 0.0375 / ts - phase / 180.0
    np.testing.assert_allclose(seen, np.round(seen), atol=1e-9)
    assert np.all(seen >= 0)
    for k, t in enumerate(ts):  # no phase of a fine grid does better (numpy reference)
        others = [_np_margin(C, 0.05, 0.0375 / t - p / 180.0, t) for p in np.linspace(0, 179, 180)
                  if 0.0375 / t - p / 180.0 >= 0]
        assert margin[k] >= max(others) * (1 - 1e-4)
    # at x.5 events and the exhaust BDC the alternating pattern is hidden
    assert _np_margin(C, 0.05, 2.5, 0.01875) < 1e-9


def test_config_delay_in_seconds_and_the_events_shorthand():
    assert sensor_delay_s(load_config([])) == pytest.approx(0.0375)
    assert sensor_delay_s(load_config(["sensor.delay_events=3", "engine.speed_rpm=3200"])) == pytest.approx(
        3 * 120 / (3200 * 4))
    assert sensor_delay_s(load_config(["sensor.delay_s=0.05", "engine.speed_rpm=3200"])) == 0.05
    with pytest.raises(AfrjaxError, match="set one of them"):
        load_config(["sensor.delay_s=0.05", "sensor.delay_events=2"])
    with pytest.raises(AfrjaxError, match="sensor.sample_phase_deg must lie in"):
        load_config(["sensor.sample_phase_deg=200"])


def _np_event_sensor(afr_cyl, c, T, delay_events, ts, n_pre=300):
    """A plain loop of the event model's sensor: mixture, interpolated per-event delay, zoh
    lag; before the log the first cycle repeats (the log starts in periodic steady state)."""
    n = len(afr_cyl)
    L = np.concatenate([np.tile(afr_cyl[:4], n_pre), afr_cyl])
    d = np.concatenate([np.full(4 * n_pre, delay_events[0]), delay_events])
    t = np.concatenate([np.full(4 * n_pre, ts[0]), ts])
    mix = np.array([sum(c[j] * L[k - j] for j in range(len(c)) if k >= j) for k in range(len(L))])
    y, out = mix[0], np.empty(len(L))
    for k in range(len(L)):
        i, f = int(np.floor(d[k])), d[k] - np.floor(d[k])
        if k >= i + 2:
            a = math.exp(-t[k] / T)
            y = a * y + (1 - a) * ((1 - f) * mix[k - i - 1] + f * mix[k - i - 2])
        out[k] = y
    return out[-n:]


def test_a_speed_sweep_sees_the_delay_in_seconds_at_every_speed():
    cfg = load_config(["plant=event", "scenario=speed-sweep", "sensor.noise_std=0", "sensor.delay_s=0.03",
                       "sensor.sample_phase_deg=0", "scenarios.speed_sweep.cycles_per_speed=12"])
    log = simulate_log(cfg)
    ts = 120.0 / (log.speed_rpm * 4)
    d = 0.03 / ts
    assert len(np.unique(np.round(d, 6))) == len(cfg.scenarios.speed_sweep.speeds_rpm)
    ref = _np_event_sensor(log.afr_cylinder, C, 0.05, d, ts)
    np.testing.assert_allclose(log.afr_sensor, ref, rtol=2e-5)


def test_step_variance_lands_where_and_when_the_readings_see_the_change():
    steps = np.zeros(20, bool)
    steps[[5, 9]] = True
    q = step_variance(steps, 6.3, 4, 5, 0.7)  # seen 6 events later, in state 6 mod 4 = 2
    expected = np.zeros((20, 5))
    expected[11, 2] = expected[15, 2] = 0.7
    np.testing.assert_array_equal(q, expected)
    q = step_variance(steps, np.r_[np.zeros(10), np.full(10, 1.9)], 4, 5, 1.0)
    assert q[5, 0] == 1.0 and q[9, 0] == 1.0 and q.sum() == 2.0


def test_a_step_common_to_all_cylinders_boosts_the_common_level_only():
    n_cyl, n = 4, 40
    load = np.full(n, 200.0)
    fuel = np.full(n, 20.0)
    load[10:] *= 1.05  # every cylinder +5 % from event 10 (mid-cycle): a common step
    fuel[14:] *= 1.05  # and the fuel a cycle later, alike: a second one
    fuel[29] *= 1.10  # one cylinder's fuel, cycle 7 only: two cylinder steps (29 and 33)
    steps = input_steps(load, fuel, n_cyl)
    start, member = common_steps(load, fuel, n_cyl, steps)
    assert list(np.nonzero(start)[0]) == [10, 14]
    assert list(np.nonzero(member)[0]) == list(range(10, 18))
    assert list(np.nonzero(steps & ~member)[0]) == [29, 33]
    # nearly alike (within the tolerance) is common; a step whose cylinders differ is not
    ragged = load.copy()
    ragged[12] *= 1.01
    assert common_steps(ragged, np.full(n, 20.0), n_cyl, input_steps(ragged, np.full(n, 20.0), n_cyl))[0].any()
    ragged[12] *= 1.05
    assert not common_steps(ragged, np.full(n, 20.0), n_cyl, input_steps(ragged, np.full(n, 20.0), n_cyl))[0].any()
    # the boost: a plain loop over the events, delay 2.6 then 5.2 events
    delay = np.r_[np.full(20, 2.6), np.full(20, 5.2)]
    q = step_variance(steps, delay, n_cyl, 6, 0.3, common=(start, member))
    ref = np.zeros((n, 6, 6))
    for k in range(n):
        at, j = k + int(delay[k]), int(delay[k]) % n_cyl
        if at >= n or not steps[k] or (member[k] and not start[k]):
            continue
        if start[k]:
            ref[at, :n_cyl, :n_cyl] += 0.3  # one jump shared by the cylinder states, none on the sensor's
        else:
            ref[at, j, j] += 0.3
    np.testing.assert_array_equal(q, ref)
    assert np.linalg.matrix_rank(q[12]) == 1 and q[12][4:, :].sum() == 0.0
    # without common steps the diagonal form, as before
    np.testing.assert_array_equal(step_variance(steps, delay, n_cyl, 6, 0.3),
                                  step_variance(steps, delay, n_cyl, 6, 0.3, common=(np.zeros(n, bool),) * 2))


def _true_params_file(cfg):
    tp = true_params(cfg)
    return IdentifiedParams(np.asarray(cfg.mixing.c), np.asarray(tp.K), float(cfg.sensor.time_constant_s),
                            math.nan, str(cfg.sensor.discretisation), delay_s=sensor_delay_s(cfg))


@pytest.mark.parametrize("delay_events", [0.5, 2.5, 3.75, 6.0])
def test_true_parameters_estimate_at_any_delay(delay_events):
    """The issue's target: event model, true parameters, no noise, default sampling (the
    phase chosen per event): <= 0.2 % steady-state error and settling within 4 cycles."""
    cfg = load_config(["plant=event", "scenario=ivct-steps", "sensor.noise_std=0",
                       f"sensor.delay_events={delay_events}"])
    log = simulate_log(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("error", AfrjaxWarning)  # observable, inside its operating point
        est = estimate_log(log, _true_params_file(cfg), observer_settings_from_config(cfg))
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    assert e.steady_max <= 0.002, e
    assert np.nanmax(e.settling_cycles) <= 4, e.settling_cycles
    # sampled at the exhaust BDC, x.5 events hide the alternating pattern
    if delay_events % 1 == 0.5:
        at_bdc = load_config(["plant=event", "scenario=ivct-steps", "sensor.noise_std=0",
                              f"sensor.delay_events={delay_events}", "sensor.sample_phase_deg=0"])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AfrjaxWarning)
            estimate_log(simulate_log(at_bdc), _true_params_file(at_bdc), observer_settings_from_config(at_bdc))
        messages = [str(w.message) for w in caught]
        assert any("not observable" in m for m in messages), messages
        # and the sampling instant is named, with one half an event later
        assert any(re.search(r"at 0 deg CA after the exhaust BDC .* against \S+ at 90 deg", m) for m in messages), messages


def test_the_log_says_how_it_was_sampled(tmp_path):
    cfg = load_config(["plant=event", "scenario=ivct-steps", "sensor.delay_events=2.5",
                       "scenarios.ivct_steps.step_cycles=20"])
    log = simulate_log(cfg)
    np.testing.assert_allclose(log.sample_phase_deg, 90.0)
    write_event_log(log, tmp_path / "log.csv")
    back = read_event_log(tmp_path / "log.csv")
    np.testing.assert_allclose(back.sample_phase_deg, 90.0)
    text = (tmp_path / "log.csv").read_text().replace(",90.0\n", ",190.0\n", 1)
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(AfrjaxError, match=r"column 'sample_phase_deg': 190 deg CA lies outside \(-180, 180\)"):
        read_event_log(tmp_path / "bad.csv")


def test_params_files_hold_seconds_and_their_operating_point_and_old_files_read(tmp_path):
    base = {"c": C, "K": [0.02, -0.03, 0.04, -0.01], "time_constant_s": 0.05, "discretisation": "zoh"}
    old = params_from_dict({**base, "delay_events": 2.0})  # version 1: events at any speed
    assert old.delay_s is None
    np.testing.assert_allclose(old.delay_events_at(np.array([0.01875, 0.0075]), 45.0), [1.75, 1.75])
    new = params_from_dict({**base, "format_version": 2, "delay_s": 0.0375,
                            "operating_point": {"speed_rpm": [1600, 1600]}})
    np.testing.assert_allclose(new.delay_events_at(np.array([0.01875, 0.0075]), 45.0), [1.75, 4.75])
    write_params(tmp_path / "p.json", new)
    obj = json.loads((tmp_path / "p.json").read_text())
    assert obj["format_version"] == 2 and obj["delay_s"] == 0.0375
    assert read_params(tmp_path / "p.json").operating_point == {"speed_rpm": [1600, 1600]}
    with pytest.raises(AfrjaxError, match="'format_version' 4 is not one this afrjax reads"):
        params_from_dict({**base, "format_version": 4, "delay_s": 0.0375})
    with pytest.raises(AfrjaxError, match="missing key 'delay_s'"):
        params_from_dict(base)


def test_estimate_warns_outside_the_operating_point():
    cfg = load_config(["plant=event", "scenario=ivct-steps", "engine.speed_rpm=3000",
                       "scenarios.ivct_steps.step_cycles=20"])
    log = simulate_log(cfg)
    p = _true_params_file(cfg)
    inside = IdentifiedParams(p.c, p.K, p.time_constant_s, p.delay_events, p.discretisation,
                              extra={"operating_point": {"speed_rpm": [2950.0, 3050.0]}}, delay_s=p.delay_s)
    assert warn_operating_range(log, inside) is None
    outside = IdentifiedParams(p.c, p.K, p.time_constant_s, p.delay_events, p.discretisation,
                               extra={"operating_point": {"speed_rpm": [1600.0, 1600.0],
                                                          "ivo_duration_deg": [205.0, 235.0]}}, delay_s=p.delay_s)
    with pytest.warns(AfrjaxWarning, match=r"speed_rpm 3000..3000 rpm \(identified on 1600..1600\)"):
        warn_operating_range(log, outside)


def test_bound_and_taps_warnings():
    w = bound_warnings({"delay_events": 6.0, "time_constant_s": 0.05, "K": [0.2, 0.01]},
                       {"delay_events": (0.0, 6.0), "time_constant_s": (0.005, 0.3), "K": (-0.2, 0.2)})
    assert len(w) == 2 and w[0].startswith("delay_events = 6 ended on its search upper bound 6")
    assert "K[1] = 0.2" in w[1]
    assert bound_warnings({"delay_events": 0.0}, {"delay_events": (0.0, 6.0)}) == []
    assert taps_warning([0.5, 0.3, 0.1, 0.1], 0.0375) is None
    # the case: 1000 rpm with a delay of 2 events, 0.75 too long (the peak moves back)
    assert "about 3 events too short or 1 too long" in taps_warning([0.36, 0.10, 0.03, 0.51], 0.0375)


def test_identify_at_another_speed_writes_seconds_the_estimate_reads(tmp_path, capsys):
    """CLI, defaults but the speed: identify (sensor known) at 3000 rpm, the file's delay is
    the config's in seconds; estimate on a log at 3000 rpm with it, no warning; at 1600 rpm a
    warning that it extrapolates."""
    small = ["scenarios.identification.n_sets=12", "identify.generations=60", "identify.n_seeds=1"]
    for name, scen, speed in (("ident", "identification", 3000), ("steps", "ivct-steps", 3000),
                              ("slow", "ivct-steps", 1600)):
        assert main(["simulate", "--out", str(tmp_path / f"{name}.csv"), f"scenario={scen}",
                     f"engine.speed_rpm={speed}", "scenarios.ivct_steps.step_cycles=20", *small]) == 0
    assert main(["identify", str(tmp_path / "ident.csv"), "--out", str(tmp_path / "p.json"), "--no-progress",
                 "engine.speed_rpm=3000", *small]) == 0
    p = read_params(tmp_path / "p.json")
    assert p.delay_s == pytest.approx(0.0375, rel=1e-9)
    assert p.delay_events == pytest.approx(3.75, rel=1e-9)
    assert p.operating_point["speed_rpm"] == [3000.0, 3000.0]
    capsys.readouterr()
    assert main(["estimate", str(tmp_path / "steps.csv"), "--params", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "e.csv")]) == 0
    assert "afrjax: warning" not in capsys.readouterr().err
    assert main(["estimate", str(tmp_path / "slow.csv"), "--params", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "e2.csv")]) == 0
    err = capsys.readouterr().err
    assert "afrjax: warning" in err and "outside the operating point of its parameters: speed_rpm 1600" in err


def test_the_estimate_reports_the_pattern_margin_of_the_log_as_sampled():
    from afrjax.observer.observability import log_pattern_margin

    for phase, seen in (("null", 2.0), ("0", 2.5)):
        cfg = load_config(["plant=event", "scenario=ivct-steps", "sensor.delay_events=2.5",
                           f"sensor.sample_phase_deg={phase}", "scenarios.ivct_steps.step_cycles=8"])
        got = log_pattern_margin(simulate_log(cfg), _true_params_file(cfg))
        assert got == pytest.approx(_np_margin(C, 0.05, seen, 0.01875), rel=1e-4, abs=1e-7)


def test_the_reference_engine_reads_several_phases_of_one_run():
    """``sensor.extra_sample_phases_deg`` on the reference engine: each further reading is
    the same run (the same charges) sampled at its phase, exactly what a one-reading log at
    that phase reads, with noise of its own."""
    base = ["plant=engine", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=12", "sensor.sample_phase_deg=10"]
    key = jax.random.key(3)
    multi = simulate_log(load_config([*base, "sensor.noise_std=0", "sensor.extra_sample_phases_deg=[40,100]"]), key)
    assert multi.samples_per_event == 3
    np.testing.assert_array_equal(multi.extra_phase_deg, np.tile([40.0, 100.0], (multi.n_events, 1)))
    for phase, column in ((10, multi.afr_sensor), (100, multi.extra_afr_sensor[:, 1])):
        one = simulate_log(load_config([*base[:-1], f"sensor.sample_phase_deg={phase}", "sensor.noise_std=0"]), key)
        np.testing.assert_array_equal(column, one.afr_sensor)
        np.testing.assert_array_equal(multi.afr_cylinder, one.afr_cylinder)
    assert np.abs(multi.extra_afr_sensor[:, 0] - multi.afr_sensor).max() > 0.01  # another instant, another reading
    noisy = simulate_log(load_config([*base, "sensor.noise_std=0.02", "sensor.extra_sample_phases_deg=[40,100]"]), key)
    r = np.column_stack([noisy.afr_sensor - multi.afr_sensor, noisy.extra_afr_sensor - multi.extra_afr_sensor])
    np.testing.assert_allclose(r.std(axis=0), 0.02, rtol=0.15)
    corr = np.corrcoef(r.T)[np.triu_indices(3, 1)]
    assert np.abs(corr).max() < 4 / np.sqrt(len(r)), corr  # independent noise per reading


def test_several_readings_per_event_filter_equals_filterpy_vector_updates(tmp_path):
    """The multi-rate observer (sequential scalar updates of an event's readings) against
    filterpy's KalmanFilter with the event's readings as one measurement vector."""
    import jax.numpy as jnp
    from filterpy.kalman import KalmanFilter

    from afrjax.observer.multirate import last_reading_means, make_multirate_model

    cfg = load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=10",
                       "sensor.extra_sample_phases_deg=[60,120]", "observer.q_step=0", "observer.gate_chi2=0"])
    log = simulate_log(cfg)
    assert log.samples_per_event == 3
    write_event_log(log, tmp_path / "log.csv")  # the readings round-trip through the file
    log = read_event_log(tmp_path / "log.csv")
    np.testing.assert_allclose(log.extra_phase_deg, np.tile([60.0, 120.0], (log.n_events, 1)))
    p = _true_params_file(cfg)
    o = observer_settings_from_config(cfg)
    est = estimate_log(log, p, o, warn=False)
    # filterpy: one predict and one vector update per event, the same model
    ts = 120.0 / (1600.0 * 4)
    seen = p.delay_events_at(ts, np.r_[log.phase_deg()[0], 60.0, 120.0])
    model = make_multirate_model(p.event_model_params(), ts, log.firing_order, seen, r=o.r)
    F, H = np.asarray(model.F[0]), np.asarray(model.H)
    kf = KalmanFilter(dim_x=7, dim_z=3)
    kf.F, kf.H, kf.R = F, H, o.r * np.eye(3)
    kf.Q = np.diag([o.q] * 4 + [o.q_sensor] * 3)
    y = np.column_stack([log.afr_sensor, log.extra_afr_sensor])
    level = float(np.mean(y.reshape(-1)[:o.init_samples]))
    kf.x = np.r_[np.full(4, level), np.full(3, y[0, 0])]
    kf.P = o.p0 * np.eye(7)
    ref = []
    for z in y:
        kf.predict()
        kf.update(z)
        ref.append(kf.x.copy())
    got = np.asarray(last_reading_means(est.result.mean, 3))
    np.testing.assert_allclose(got, np.asarray(ref), rtol=0, atol=1e-9)


def test_more_readings_per_event_lower_the_error_at_speed():
    """At 4000 rpm (a 50 ms lag over 6.7 events), four readings per event instead of one."""
    errs = []
    for extra in ("[]", "[45,90,135]"):
        cfg = load_config(["plant=event", "scenario=ivct-steps", "engine.speed_rpm=4000",
                           f"sensor.extra_sample_phases_deg={extra}"])
        log = simulate_log(cfg)
        ocfg = observer_settings_from_config(cfg)._replace(model="augmented")  # the observer of several readings
        est = estimate_log(log, _true_params_file(cfg), ocfg, warn=False)
        errs.append(estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max)
    assert errs[1] < 0.85 * errs[0], errs


def test_auto_observer_is_known_input_where_it_applies():
    """``observer.model=auto`` (the default): known-input on one reading per event of the
    EMVT air path with the full filter and no gate; the sensor-only augmented model for
    several readings, fixed gains, a gate or the charge air path; an explicit choice is kept."""
    from afrjax.observer import observer_kind

    one = simulate_log(load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=8"]))
    many = simulate_log(load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=8",
                                     "sensor.extra_sample_phases_deg=[90]"]))
    auto = observer_settings_from_config(load_config([]))
    assert auto.model == "auto"
    assert observer_kind(auto, one) == "known-input"
    assert observer_kind(auto, many) == "augmented"
    assert observer_kind(auto._replace(steady_state=True), one) == "augmented"
    assert observer_kind(auto._replace(gate_chi2=16.0), one) == "augmented"
    charge = simulate_log(load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=8",
                                       "engine.air_path=charge"]))
    assert charge.air_path == "charge" and observer_kind(auto, charge) == "augmented"
    for kind in ("augmented", "paper", "periodic", "known-input"):
        assert observer_kind(auto._replace(model=kind), one) == kind
    p = _true_params_file(load_config(["plant=event"]))
    assert estimate_log(one, p, auto, warn=False).observer == "known-input"
    assert estimate_log(many, p, auto, warn=False).observer == "augmented"


def test_a_sampling_instant_that_hides_the_pattern_is_named_with_the_best_one():
    """Sampled 85 deg after the exhaust BDC at 1600 rpm, a 37.5 ms delay (2 events) is seen
    as 1.53 events: the interpolation keeps |1 - 2 f| = 0.056 of the alternating pattern, so
    every event's pattern margin falls below a tenth of the margin with the delay whole.
    The estimate warns, naming the instant, the seen delay and the instant where it would be
    whole (checked here), for one point's parameters and for a map. A speed ramp that passes
    the half events only briefly, a log sampled at the default instant and a version-1 file
    (its delay in events whatever the instant) are not warned about."""
    from afrjax.observer.observability import sampling_phase_warning
    from afrjax.paramsmap import ParamsMap

    cfg = load_config(["plant=event", "scenario=ivct-steps", "sensor.sample_phase_deg=85"])
    log = simulate_log(cfg)
    p = _true_params_file(cfg)
    ocfg = observer_settings_from_config(cfg)
    period = 60.0 / 1600.0 * 2 / 4
    f = (0.0375 / period - 85 / 180) % 1
    assert abs(f - 0.5278) < 1e-3 and abs(1 - 2 * f) < 0.1  # the alternating pattern's factor
    pmap = ParamsMap([1000.0, 2000.0], [190.0, 240.0], "ivo_duration_deg", [[p, p], [p, p]])
    for params in (p, pmap):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AfrjaxWarning)
            estimate_log(log, params, ocfg)
        msg = [str(w.message) for w in caught if "sampled where" in str(w.message)]
        assert len(msg) == 1, [str(w.message) for w in caught]
        got = re.search(r"100 % of the events .* at 85 deg CA after the exhaust BDC the samples see the parameters' "
                        r"delay \(37\.5 ms\) as 1\.53 events, a pattern margin of (\S+) against (\S+) at (\S+) deg",
                        msg[0])
        assert got, msg
        margin, best, best_phase = (float(v) for v in got.groups())
        assert margin < 0.1 * best and 0.0 <= best_phase < 180.0, msg
        seen = 0.0375 / period - best_phase / 180  # whole at that instant: no interpolation
        assert abs(seen - round(seen)) < 1e-2, msg  # (the message rounds the instant to 3 digits)
    # the fraction of the events: below POORLY_SAMPLED_FRACTION nothing is said
    ones = np.ones(100)
    poor = np.where(np.arange(100) < 20, 0.01, 1.0)  # 20 % of the events at a hundredth of their best
    assert sampling_phase_warning(poor, ones, np.full(100, 1.5), np.zeros(100), np.full(100, 0.03), n_cyl=4) is None
    assert sampling_phase_warning(poor, ones, np.full(100, 1.5), np.zeros(100), np.full(100, 0.03), 1 + 3 * (poor < 1),
                                  n_cyl=4).startswith(": 50 % of the events")  # weighted: 20 * 4 / (20 * 4 + 80)
    v1 = dataclasses.replace(p, delay_s=None, delay_events=2.0 - 85 / 180)
    at_best = load_config(["plant=event", "scenario=ivct-steps"])
    for lg, params in ((log, v1), (simulate_log(at_best), _true_params_file(at_best))):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AfrjaxWarning)
            estimate_log(lg, params, observer_settings_from_config(at_best))
        assert not [w for w in caught if "sampled where" in str(w.message)]


def test_known_input_by_name_refuses_what_it_would_ignore(tmp_path, capsys):
    """``observer.model=known-input`` runs the full filter on one reading per event without a
    gate: asked for by name with fixed gains, a gate or several readings per event (which it
    would silently ignore) it is a one-line error naming the setting, for one point's
    parameters, for a map and through the CLI (nothing written); ``auto`` runs ``augmented``
    for them, and known-input itself still runs where it applies."""
    from afrjax.paramsmap import ParamsMap

    one = simulate_log(load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=8"]))
    many = simulate_log(load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=8",
                                     "sensor.extra_sample_phases_deg=[90]"]))
    p = _true_params_file(load_config(["plant=event"]))
    pmap = ParamsMap([1000.0, 2000.0], [190.0, 240.0], "ivo_duration_deg", [[p, p], [p, p]])
    ki = observer_settings_from_config(load_config(["observer.model=known-input"]))
    cases = [(one, ki._replace(steady_state=True), r"observer\.steady_state=true would be ignored"),
             (one, ki._replace(gate_chi2=16.0), r"observer\.gate_chi2=16 \(a gate\) would be ignored"),
             (many, ki, r"2 readings per event would be ignored")]
    for log, o, msg in cases:
        with pytest.raises(AfrjaxError, match=msg + r"; use observer\.model=augmented"):
            estimate_log(log, p, o, warn=False)
        with pytest.raises(AfrjaxError, match=msg if log is one else "one reading per event"):
            estimate_log(log, pmap, o, warn=False)  # (a map takes one reading per event in any case)
        assert estimate_log(log, p, o._replace(model="auto"), warn=False).observer == "augmented"
    assert estimate_log(one, p, ki, warn=False).observer == "known-input"
    log_csv, params_json, out = tmp_path / "log.csv", tmp_path / "p.json", tmp_path / "est.csv"
    write_event_log(one, log_csv)
    write_params(params_json, p)
    capsys.readouterr()
    assert main(["estimate", str(log_csv), "--params", str(params_json), "--out", str(out),
                 "observer.model=known-input", "observer.steady_state=true"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "observer.steady_state=true would be ignored" in err[0], err
    assert not out.exists()


def test_known_input_follows_the_speed_of_every_event():
    """A speed ramp (1200 -> 3000 rpm, valve steps on top) on the noise-free event model with
    its true parameters: the known-input observer, whose lag and delay follow each event's
    period, tracks every cylinder to 1e-5 after its first cycles; told the log's mean speed
    instead (one model, as before), it is off by far more."""
    cfg = load_config(["plant=event", "scenario=speed-ramp", "sensor.noise_std=0", "sensor.delay_s=0.0375"])
    log = simulate_log(cfg)
    assert np.ptp(log.speed_rpm) > 1000
    ocfg = observer_settings_from_config(cfg)._replace(model="known-input")
    p = _true_params_file(cfg)
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    skip = 8 * 4  # the first cycles: the prior's level from the first samples
    err = np.max(np.abs(estimate_log(log, p, ocfg, warn=False).afr_est - true)[skip:] / true[skip:])
    assert err < 1e-5, err
    flat = dataclasses.replace(log, speed_rpm=np.full_like(log.speed_rpm, np.mean(log.speed_rpm)))
    err_flat = np.max(np.abs(estimate_log(flat, p, ocfg, warn=False).afr_est - true)[skip:] / true[skip:])
    assert err_flat > 1e-2, err_flat


def test_the_reference_engine_at_4000_rpm_with_the_defaults(tmp_path):
    """The issue's target at its hardest speed: reference engine at 4000 rpm (noise 0.02,
    0.5 % charge scatter), ``afrjax simulate`` / ``identify`` / the default estimate (sets of
    2.25 s, 75 cycles here; ``observer.model=auto``, known-input on this log): <= 1 % max
    steady-state error vs the windows' mean, where the sensor-only augmented observer, which
    must find each step's pattern from a sensor that sees 1 % of it, is far off."""
    over = ["plant=engine", "engine.speed_rpm=4000", "seed=3"]  # a seed no README figure uses
    ident, steps, out = tmp_path / "i.csv", tmp_path / "s.csv", tmp_path / "p.json"
    assert main(["simulate", "--out", str(ident), "scenario=identification", *over]) == 0
    assert main(["identify", str(ident), "--out", str(out), "--no-progress", *over]) == 0
    assert main(["simulate", "--out", str(steps), "scenario=ivct-steps", *over]) == 0
    log, p = read_event_log(steps), read_params(out)
    errs = {}
    for model in ("auto", "augmented"):
        ocfg = observer_settings_from_config(load_config([*over, f"observer.model={model}"]))
        est = estimate_log(log, p, ocfg, warn=False)
        errs[model] = estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max_vs_mean
    assert errs["auto"] <= 0.01, errs
    assert errs["augmented"] > 1.5 * errs["auto"], errs


def test_identification_sets_last_seconds_at_every_speed():
    """``scenarios.identification.set_s`` (2.25 s) sets the cycles per set at the operating
    point's speed; ``set_cycles`` fixes them; the grid keeps one length at every point."""
    from afrjax.config import identification_set_cycles

    for speed in (1000.0, 1600.0, 4000.0):
        cfg = load_config(["plant=event", "scenario=identification", f"engine.speed_rpm={speed:g}",
                           "scenarios.identification.n_sets=3"])
        n = round(2.25 * speed / 120.0)  # seconds over the cycle time
        assert identification_set_cycles(cfg) == n
        log = simulate_log(cfg)
        assert np.all(np.bincount(np.asarray(log.set) - np.min(log.set)) == 4 * n)
    fixed = load_config(["engine.speed_rpm=4000", "scenarios.identification.set_cycles=16"])
    assert identification_set_cycles(fixed) == 16
    from afrjax.workflows.scenarios import grid_point_config

    grid = load_config(["scenario=operating-grid"])
    assert {identification_set_cycles(grid_point_config(grid, v, 215.0, "identification"))
            for v in (1000.0, 4000.0)} == {identification_set_cycles(grid)}
