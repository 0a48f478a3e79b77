"""Every speed, not one: the cases of issue "Every speed, not one", as a new user runs them.

    python experiments/every_speed.py [key=value ...]

Logs are simulated and parameters identified with the command line (``afrjax simulate``,
``afrjax identify``, defaults but what each case names); the estimates are scored with the
code ``afrjax estimate`` runs (:func:`afrjax.observer.estimate_log` with the config's
observer settings) against the log's true A/F:

- ``delays``: the event model with its true parameters (a params file holding c, K, the lag
  and the delay in seconds), noise 0, ``ivct-steps``, delays 0.5 .. 6 events in steps of
  0.25: maximum steady-state error and settling (default sampling: the phase per event);
- ``speeds``: the reference engine at 1000 .. 4000 rpm (noise 0.02, 0.5 % charge scatter),
  identified (K and c, the sensor known) and estimated at that speed: error vs the window
  mean, beside the trivial estimator (every cylinder = the sensor's window mean);
- ``transfer``: the parameters identified at 1600 rpm used at 3000 and 4000 rpm (warned about);
- ``ramp``: ``speed-ramp`` (1200 -> 3000 rpm with the valve steps), sensor delay 37.5 ms,
  parameters identified at 1600 rpm, on both plants: the maximum error through the whole
  log outside the first ``experiment.ramp_skip_cycles`` cycles after each valve step;
- ``sensor_step``: the sensor identified from a step at 4000 rpm; the file read back by
  ``afrjax identify --sensor``.
"""
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np

from afrjax.cli import main
from afrjax.config import load_config, sensor_delay_s, to_container
from afrjax.data.eventlog import read_event_log
from afrjax.errors import AfrjaxWarning
from afrjax.observer import estimate_log, estimation_errors
from afrjax.observer.estimate import constant_segments, trivial_estimation_errors, true_cylinder_afr
from afrjax.paramsfile import IdentifiedParams, read_params
from afrjax.report.experiment import run_experiment
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.scenarios import true_params

SPEEDS_RPM = (1000.0, 1600.0, 2500.0, 3000.0, 4000.0)


def _cli(*args):
    rc = main([str(a) for a in args])
    if rc != 0:
        raise RuntimeError(f"afrjax {' '.join(map(str, args))} exited {rc}")


def _score(log_path, params, overrides, *, vs_mean):
    cfg = load_config(list(overrides))
    log = read_event_log(log_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AfrjaxWarning)
        est = estimate_log(log, params, observer_settings_from_config(cfg))
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    t = trivial_estimation_errors(log)
    err = e.steady_max_vs_mean if vs_mean else e.steady_max
    settle = e.settling_cycles_vs_mean if vs_mean else e.settling_cycles
    return {"steady_pct": 100 * err, "settling_cycles_max": float(np.nanmax(settle)) if np.all(np.isfinite(settle)) else math.inf,
            "trivial_pct": 100 * t.steady_max_vs_mean,
            "warnings": [str(w.message)[:160] for w in caught if issubclass(w.category, AfrjaxWarning)]}, est, log


def delays(tmp: Path, base):
    rows = []
    for d in np.arange(0.5, 6.01, 0.25):
        over = [*base, "plant=event", "scenario=ivct-steps", "sensor.noise_std=0", f"sensor.delay_events={d:g}"]
        cfg = load_config(over)
        path = tmp / f"delay{d:g}.csv"
        _cli("simulate", "--out", path, *over)
        tp = true_params(cfg)
        p = IdentifiedParams(np.asarray(cfg.mixing.c), np.asarray(tp.K), float(cfg.sensor.time_constant_s),
                             math.nan, str(cfg.sensor.discretisation), delay_s=sensor_delay_s(cfg))
        s, _, log = _score(path, p, over, vs_mean=False)
        rows.append({"delay_events": float(d), "sample_phase_deg": float(log.phase_deg()[0]), **s})
        print(f"delay {d:5.2f} events: phase {rows[-1]['sample_phase_deg']:6.1f} deg, max steady-state "
              f"{s['steady_pct']:.3f} %, settling {s['settling_cycles_max']:g} cycles", flush=True)
    return rows


def _identify(tmp: Path, name: str, over) -> Path:
    log, out = tmp / f"{name}_ident.csv", tmp / f"{name}.json"
    _cli("simulate", "--out", log, "scenario=identification", *over)
    _cli("identify", log, "--out", out, "--no-progress", *over)
    return out


def speeds(tmp: Path, base):
    rows, files = [], {}
    for speed in SPEEDS_RPM:
        over = [*base, "plant=engine", f"engine.speed_rpm={speed:g}"]
        files[speed] = _identify(tmp, f"engine{speed:g}", over)
        steps = tmp / f"engine{speed:g}_steps.csv"
        _cli("simulate", "--out", steps, "scenario=ivct-steps", *over)
        p = read_params(files[speed])
        s, _, _ = _score(steps, p, over, vs_mean=True)
        rows.append({"speed_rpm": speed, "c": [float(v) for v in p.c], "identify_warnings": p.extra.get("warnings", []), **s})
        print(f"engine at {speed:g} rpm: {s['steady_pct']:.2f} % vs window mean (trivial {s['trivial_pct']:.2f} %), "
              f"c = {np.round(p.c, 3).tolist()}", flush=True)
    return rows, files


def transfer(tmp: Path, base, files):
    rows = []
    for speed in (3000.0, 4000.0):
        over = [*base, "plant=engine", f"engine.speed_rpm={speed:g}"]
        steps = tmp / f"engine{speed:g}_steps.csv"
        s, _, _ = _score(steps, read_params(files[1600.0]), over, vs_mean=True)
        rows.append({"speed_rpm": speed, **s})
        print(f"1600-rpm parameters at {speed:g} rpm: {s['steady_pct']:.2f} % vs window mean, "
              f"warned: {any('operating point' in w for w in s['warnings'])}", flush=True)
    return rows


def ramp(tmp: Path, base, skip_cycles: int):
    rows = []
    for plant in ("event", "engine"):
        over = [*base, f"plant={plant}", "sensor.delay_s=0.0375"]
        params = _identify(tmp, f"ramp_{plant}", over)
        path = tmp / f"ramp_{plant}.csv"
        _cli("simulate", "--out", path, "scenario=speed-ramp", *over)
        s, est, log = _score(path, read_params(params), [*over, "scenario=speed-ramp"], vs_mean=False)
        true = true_cylinder_afr(log.afr_cylinder, log.cylinder, log.n_cyl)
        rel = np.max(np.abs(est.afr_est - true) / true, axis=1)
        keep = np.ones(log.n_events, bool)
        for start, _ in constant_segments(log.ivo_duration_deg, log.fuel_mg, log.n_cyl):
            keep[start: start + skip_cycles * log.n_cyl] = False
        whole = 100 * float(np.max(rel[keep]))
        rows.append({"plant": plant, "max_pct_outside_steps": whole, "skip_cycles": skip_cycles, **s})
        print(f"speed-ramp on the {plant} plant: max {whole:.2f} % through the log (outside {skip_cycles} "
              f"cycles after each step), steady-state {s['steady_pct']:.2f} %", flush=True)
    return rows


def sensor_step(tmp: Path, base):
    over = [*base, "plant=engine", "engine.speed_rpm=4000"]
    log, out = tmp / "step4000.csv", tmp / "step4000.json"
    _cli("simulate", "--out", log, "scenario=sensor-step", *over)
    _cli("identify", log, "--out", out, "--no-progress", *over)
    p = read_params(out)
    ident = tmp / "engine4000_ident.csv"
    _cli("identify", ident, "--sensor", out, "--out", tmp / "with_step_sensor.json", "--no-progress", *over)
    row = {"delay_s": p.delay_s, "true_delay_s": sensor_delay_s(load_config(over)),
           "time_constant_s": p.time_constant_s, "warnings": p.extra.get("warnings", []),
           "accepted_by_identify_sensor": True}
    print(f"sensor step at 4000 rpm: delay {1e3 * p.delay_s:.2f} ms (true {1e3 * row['true_delay_s']:.2f} ms), "
          f"lag {1e3 * p.time_constant_s:.1f} ms; the file is read by identify --sensor", flush=True)
    return row


def body(cfg, run):
    base = [f"seed={cfg.seed}"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out = {"delays": delays(tmp, base)}
        out["speeds"], files = speeds(tmp, base)
        out["transfer"] = transfer(tmp, base, files)
        out["ramp"] = ramp(tmp, base, int(cfg.experiment.ramp_skip_cycles))
        out["sensor_step"] = sensor_step(tmp, base)
    return out


if __name__ == "__main__":
    raise SystemExit(run_experiment("every_speed", body))
