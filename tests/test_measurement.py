"""Bring your own measurement: MDF4/MDF3 and time-based CSV resampled to exhaust events."""
import warnings

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.workflows.logs import load_log_from_config as load_log
from afrjax.data.measurement import Channel, Measurement
from afrjax.workflows.logs import import_measurement_from_config as import_measurement
from afrjax.workflows.logs import resample_from_config as resample_to_events
from afrjax.workflows.scenarios import simulate_log
from afrjax.errors import AfrjaxError, AfrjaxWarning

from _measurement import retime, write_mdf, write_timed_csv

CRANK = ["channels.crank_angle=crank"]


@pytest.fixture(scope="module")
def sim_log():
    cfg = load_config(["scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=6", "sensor.noise_std=0.02"])
    return simulate_log(cfg)


@pytest.fixture(scope="module")
def meas(sim_log):
    return retime(sim_log)


def _matches(imported, original, t_ev, sensor_atol):
    # the imported log starts at the first event whose commanded inputs were recorded
    # (the recording runs on 50 ms after the simulated log ends: compare the overlap)
    k0 = int(np.argmin(np.abs(t_ev - imported.time_s[0])))
    n = min(imported.n_events, original.n_events - k0)
    assert k0 <= 8 and n >= original.n_events - 8  # at most 2 cycles lost at the start
    sl = slice(k0, k0 + n)
    np.testing.assert_allclose(imported.time_s[:n], t_ev[sl], atol=1e-9)
    np.testing.assert_array_equal(imported.cylinder[:n], original.cylinder[sl])
    np.testing.assert_array_equal(imported.ivo_duration_deg[:n], original.ivo_duration_deg[sl])
    np.testing.assert_array_equal(imported.fuel_mg[:n], original.fuel_mg[sl])
    np.testing.assert_allclose(imported.speed_rpm[:n], original.speed_rpm[sl])
    np.testing.assert_allclose(imported.afr_sensor[:n], original.afr_sensor[sl], atol=sensor_atol)


def test_mdf4_round_trip_recovers_the_event_log(tmp_path, sim_log, meas):
    m, t_ev = meas
    path = write_mdf(m, tmp_path / "bench.mf4")
    log = import_measurement(path, load_config(CRANK))
    # lambda at 1 kHz, linear between events: interpolation error of the piecewise-linear trace
    step = np.max(np.abs(np.diff(sim_log.afr_sensor)))
    _matches(log, sim_log, t_ev, sensor_atol=step * 1e-3 / 0.01875 + 1e-9)


def test_mdf3_and_time_based_csv(tmp_path, sim_log, meas):
    m, t_ev = meas
    for path in (write_mdf(m, tmp_path / "bench.mdf", version="3.30"), write_timed_csv(m, tmp_path / "bench.csv")):
        log = load_log(path, load_config(CRANK))
        _matches(log, sim_log, t_ev, sensor_atol=0.02)


def test_smooth_sensor_is_recovered_within_interpolation_error(sim_log):
    f = lambda t: 14.7 + 0.5 * np.sin(2 * np.pi * 7.0 * t)
    m, t_ev = retime(sim_log, sensor=f)
    log = resample_to_events(m, load_config(CRANK))
    # linear interpolation of a sine sampled at 1 kHz: error <= A w^2 h^2 / 8
    bound = 0.5 * (2 * np.pi * 7.0) ** 2 * 1e-6 / 8
    err = np.abs(log.afr_sensor - f(log.time_s))
    assert err.max() <= bound * 1.01 and err.max() > bound * 0.01


def test_the_sensor_is_read_at_the_sample_phase(sim_log):
    """channels.sample_phase_deg: the sensor at BDC + phase (the time of phase / (6 n)
    after each event), the log says so in its sample_phase_deg column; the rest at the BDC."""
    f = lambda t: 14.7 + 0.5 * np.sin(2 * np.pi * 7.0 * t)
    m, _ = retime(sim_log, sensor=f)
    at_bdc = resample_to_events(m, load_config(CRANK))
    log = resample_to_events(m, load_config([*CRANK, "channels.sample_phase_deg=45"]))
    np.testing.assert_allclose(log.time_s, at_bdc.time_s)
    t_read = log.time_s + 45.0 / (6.0 * log.speed_rpm)
    np.testing.assert_allclose(log.afr_sensor, f(t_read), atol=0.5 * (2 * np.pi * 7.0) ** 2 * 1e-6 / 8 * 1.01)
    assert np.all(log.sample_phase_deg == 45.0) and at_bdc.sample_phase_deg is None
    with pytest.raises(AfrjaxError, match="channels.sample_phase_deg must lie in"):
        load_config([*CRANK, "channels.sample_phase_deg=180"])
    # several readings of each event from the same trace
    multi = resample_to_events(m, load_config([*CRANK, "channels.extra_sample_phases_deg=[60,120]"]))
    assert multi.samples_per_event == 3
    for j, p in enumerate((60.0, 120.0)):
        got = multi.extra_afr_sensor[:, j]
        ok = np.isfinite(got)  # a reading after the trace's end is missing, not invented
        assert ok[:-2].all()
        np.testing.assert_allclose(got[ok], f(multi.time_s + p / (6.0 * multi.speed_rpm))[ok],
                                   atol=0.5 * (2 * np.pi * 7.0) ** 2 * 1e-6 / 8 * 1.01)
        assert np.all(multi.extra_phase_deg[:, j] == p)


def test_trigger_and_speed_only_instants(sim_log, meas):
    m, t_ev = meas
    # a BDC trigger: a 1 ms pulse at every event, sampled at 10 kHz
    tt = np.arange(m.channels["crank"].time_s[0], m.channels["crank"].time_s[-1], 1e-4)
    pulse = np.zeros_like(tt)
    for t in t_ev:
        pulse[(tt >= t) & (tt < t + 1e-3)] = 1.0
    trig = Measurement({**m.channels, "bdc": Channel("bdc", tt, pulse)}, "<trig>")
    log = resample_to_events(trig, load_config(["channels.trigger=bdc"]))
    k0 = int(np.argmin(np.abs(t_ev - log.time_s[0])))
    n = min(log.n_events, sim_log.n_events - k0)
    assert np.abs(log.time_s[:n] - t_ev[k0:k0 + n]).max() < 1.1e-4  # trigger sampled at 10 kHz
    # the first edge is at event 0, so phase_offset=0 gives the log's cylinders
    np.testing.assert_array_equal(log.cylinder[:n], sim_log.cylinder[k0:k0 + n])
    shifted = resample_to_events(trig, load_config(["channels.trigger=bdc", "channels.phase_offset=1"]))
    assert shifted.cylinder[0] == sim_log.firing_order[(list(sim_log.firing_order).index(log.cylinder[0]) + 1) % 4] \
        if shifted.time_s[0] == log.time_s[0] else True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log2 = resample_to_events(m, load_config([f"channels.reference_time_s={t_ev[0]}"]))
    assert any("integrated from engine speed alone" in str(w.message) for w in caught)
    k0 = int(np.argmin(np.abs(t_ev - log2.time_s[0])))
    n = min(log2.n_events, sim_log.n_events - k0)
    np.testing.assert_allclose(log2.time_s[:n], t_ev[k0:k0 + n], atol=1e-9)
    np.testing.assert_array_equal(log2.cylinder[:n], sim_log.cylinder[k0:k0 + n])


def test_pulse_width_and_current_cylinder_channels(sim_log, meas):
    m, t_ev = meas
    ch = dict(m.channels)
    fuel = ch.pop("fuel_mg")
    ch["ti_ms"] = Channel("ti_ms", fuel.time_s, fuel.samples / 8.0 + 0.3)  # 8 mg/ms, 0.3 ms dead time
    # one channel, logged at 1 kHz, with the valve duration of the cylinder now in its
    # intake stroke (it switches at each intake TDC, 540 deg CA before that cylinder's event)
    ti = np.arange(0.0, t_ev[-1], 1e-3)
    k = np.searchsorted(t_ev - 540.0 / (6.0 * 1600.0), ti, side="right") - 1
    cur = np.where(k >= 0, sim_log.ivo_duration_deg[np.clip(k, 0, None)], np.nan)
    ch["ivo_now"] = Channel("ivo_now", ti[k >= 0], cur[k >= 0])
    cfg = load_config(CRANK + ["channels.pulse_width_ms=ti_ms", "channels.injector_flow_mg_per_ms=8",
                               "channels.injector_dead_time_ms=0.3", "channels.ivo_duration_current=ivo_now"])
    log = resample_to_events(Measurement(ch, "<pw>"), cfg)
    k0 = int(np.argmin(np.abs(t_ev - log.time_s[0])))
    n = min(log.n_events, sim_log.n_events - k0)
    np.testing.assert_allclose(log.fuel_mg[:n], sim_log.fuel_mg[k0:k0 + n], rtol=1e-12)
    np.testing.assert_array_equal(log.ivo_duration_deg[:n], sim_log.ivo_duration_deg[k0:k0 + n])


def test_gaps_and_dropped_samples_become_nan(sim_log, meas):
    m, t_ev = meas
    lam = m.channels["lambda"]
    t, x = lam.time_s.copy(), lam.samples.copy()
    x[200:203] = np.nan  # dropped samples
    keep = (t < 0.5) | (t > 0.6)  # a 100 ms gap
    gappy = Measurement({**m.channels, "lambda": Channel("lambda", t[keep], x[keep])}, "<gap>")
    log = resample_to_events(gappy, load_config(CRANK))
    in_gap = (log.time_s > 0.5) & (log.time_s < 0.6)
    assert in_gap.sum() >= 4 and np.isnan(log.afr_sensor[in_gap]).all()
    near_drop = np.abs(log.time_s - t[201]) < 2e-3
    assert np.isnan(log.afr_sensor[near_drop]).all()
    assert np.isfinite(log.afr_sensor[~in_gap & ~near_drop]).all()


def test_cli_import_writes_and_refuses_overwrite(tmp_path, capsys, meas):
    path = write_mdf(meas[0], tmp_path / "b.mf4")
    out = tmp_path / "log.csv"
    assert main(["import", str(path), "--out", str(out), *CRANK]) == 0
    text = capsys.readouterr().out
    assert "events" in text and "missing sensor samples: 0" in text and "rpm" in text
    assert read_event_log(out).n_events > 90  # 24 cycles simulated
    before = out.read_bytes()
    assert main(["import", str(path), "--out", str(out), *CRANK]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before


@pytest.mark.parametrize("case, pattern", [
    ("missing channel", r"channel 'crank' \(crank angle, channels.crank_angle\) not in the file"),
    ("crank backwards", r"channel 'crank' \(crank angle\) runs backwards at t = "),
    ("lambda in percent", r"channel 'lambda' \(lambda\) has median .* \(looks like percent\)"),
    ("not mdf", r"not an MDF file"),
    ("truncated", r"unreadable or truncated MDF file|may be truncated"),
])
def test_bad_measurements_give_one_line_errors(tmp_path, capsys, meas, case, pattern):
    m, _ = meas
    ch = dict(m.channels)
    if case == "missing channel":
        ch.pop("crank")
    if case == "crank backwards":
        c = ch["crank"]
        s = c.samples.copy()
        s[300] = s[299] - 5.0
        ch["crank"] = Channel("crank", c.time_s, s)
    if case == "lambda in percent":
        c = ch["lambda"]
        ch["lambda"] = Channel("lambda", c.time_s, c.samples * 100.0)
    path = write_mdf(Measurement(ch, "x"), tmp_path / "m.mf4")
    if case == "not mdf":
        path.write_bytes(b"this is not an MDF file at all" * 10)
    if case == "truncated":
        path.write_bytes(path.read_bytes()[:2000])
    rc = main(["import", str(path), "--out", str(tmp_path / "o.csv"), *CRANK])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "Traceback" not in err
    assert __import__("re").search(pattern, err), err
    assert not (tmp_path / "o.csv").exists()


def test_reference_engine_output_retimed_to_bench_rates(tmp_path):
    """Reference-engine output as a bench logger records it: lambda at 1 kHz (from the
    engine's sensor at every crank-angle step), speed at 100 Hz, crank angle at 2 kHz."""
    from _measurement import engine_sensor_trace

    cfg = load_config(["plant=engine", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=5",
                       "sensor.noise_std=0", *CRANK])
    log, t_fine, y_fine = engine_sensor_trace(cfg)
    # the fine trace passes through the engine's own samples (consistency of the re-derivation)
    on = np.searchsorted(t_fine, log.time_s[4:] - 1e-9)
    np.testing.assert_allclose(y_fine[on], log.afr_sensor[4:], atol=1e-9)
    m, t_ev = retime(log, sensor=lambda t: np.interp(t - t_ev_offset(log, t), t_fine, y_fine))
    path = write_mdf(m, tmp_path / "engine.mf4")
    imported = import_measurement(path, cfg)
    k0 = int(np.argmin(np.abs(t_ev - imported.time_s[0])))
    n = min(imported.n_events, log.n_events - k0)
    ref = log.afr_sensor[k0:k0 + n]
    covered = log.time_s[k0:k0 + n] > t_fine[0] + 1e-3  # the fine trace starts at cycle 1
    assert covered.sum() > n - 8
    err = np.abs(imported.afr_sensor[:n] - ref)[covered]
    # within the interpolation error of a 1 kHz channel: far below the event-to-event swing
    assert err.max() < 0.02 * np.abs(np.diff(ref)).max() + 1e-6
    np.testing.assert_array_equal(imported.cylinder[:n], log.cylinder[k0:k0 + n])
    np.testing.assert_array_equal(imported.ivo_duration_deg[:n], log.ivo_duration_deg[k0:k0 + n])


def t_ev_offset(log, t):
    """retime() puts event 0 of the log 50 ms after its first sample: the shift back."""
    return 0.0123 + 0.05 - log.time_s[0]
