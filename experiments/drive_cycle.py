"""Operating-range maps: the scheduled observer on the reference engine (issue 17 items 3, 5, 7).

    python experiments/drive_cycle.py [key=value ...]

As a new user runs it, with the command line and the defaults (noise 0.02 A/F, 0.5 %
charge scatter). Each log is sampled at its default phase: the reference engine samples at
one crank angle per log, the best one at its ``engine.speed_rpm`` (the drive cycle: the best
worst case over its holds' speeds, :func:`afrjax.workflows.models.common_sample_phase_deg`);
``sensor.sample_phase_deg=P`` samples every log, the identification logs included, at ``P``;
``observer.model=M`` runs every estimate with ``M`` (default ``auto``).

- ``map``: for every grid point (``experiment.map_speeds_rpm`` x ``experiment.map_loads_deg``)
  ``afrjax simulate plant=engine scenario=identification engine.speed_rpm=S
  engine.ivo_base_deg=L`` and ``afrjax identify``, one point after the other, gathered into
  one map file (:func:`afrjax.paramsmap.write_map`); or ``experiment.params_map=FILE``
  reuses a map. The one-point parameters are the grid point ``experiment.one_point``.
- ``between``: ``ivct-steps`` at the points ``experiment.between_points`` (between the grid
  points), ``experiment.n_repeats`` seeds each (``seed + 1``, ...: not the identification's), estimated with the map (the scheduled
  observer) and with the one point: the largest steady-state error against the window mean.
- ``drive_cycle``: ``afrjax simulate plant=engine scenario=drive-cycle`` (seeds), estimated with
  ``afrjax estimate --params map.json`` and scored with the same code in process: over the
  holds the largest steady-state error against the window mean; over the transitions (the
  ramps, tip-ins and tip-outs) the largest and the RMS of the worst cylinder's relative error
  against the per-event truth; the map (full filter and the fast path of tabulated gains)
  beside the one point; and both with ``observer.q_step=0`` (no extra variance where the
  inputs change: the drive cycle's imbalance does not change, its load does).

``engine.air_path=charge`` runs it all on the conventional air path (``engine.ecu_charge``:
what the simulated ECU's charge knows, forwarded to every command): every log carries the
ECU's air charge (``air_mg``) and no valve durations, and the map's load is the air charge
(each grid column at the mean ``air_mg`` of its identification logs).

Writes ``metrics.json``, ``map.json``, ``params_map.png`` and ``drive_cycle.png``.
"""
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.errors import AfrjaxWarning
from afrjax.observer import estimate_log, estimation_errors
from afrjax.observer.estimate import true_cylinder_afr
from afrjax.observer.scheduled import event_load
from afrjax.paramsfile import read_params
from afrjax.paramsmap import ParamsMap, read_params_or_map, write_map
from afrjax.report.experiment import run_experiment
from afrjax.report.map_figures import drive_cycle_figure, params_map_figure
from afrjax.workflows.models import observer_settings_from_config


def _cli(*args):
    rc = main([str(a) for a in args])
    if rc != 0:
        raise RuntimeError(f"afrjax {' '.join(map(str, args))} exited {rc}")


def _op(speed, load):
    return [f"engine.speed_rpm={speed:g}", f"engine.ivo_base_deg={load:g}"]


def build_map(tmp: Path, base, cfg) -> ParamsMap:
    x = cfg.experiment
    if x.params_map is not None:
        return read_params_or_map(x.params_map)
    rows, air = [], []
    for s in x.map_speeds_rpm:
        row = []
        for ld in x.map_loads_deg:
            over = [*base, "plant=engine", *_op(s, ld)]
            log, out = tmp / f"ident_{s:g}_{ld:g}.csv", tmp / f"p_{s:g}_{ld:g}.json"
            _cli("simulate", "--out", log, "scenario=identification", *over)
            _cli("identify", log, "--out", out, "--no-progress", *over)
            row.append(read_params(out))
            if _charge(cfg):
                air.append(float(np.mean(read_event_log(log).air_mg)))
            print(f"identified {s:g} rpm, {ld:g} deg: c = {np.round(row[-1].c, 3).tolist()}", flush=True)
        rows.append(tuple(row))
    loads, key = np.asarray(x.map_loads_deg, float), "ivo_duration_deg"
    extra = {"source": "experiments/drive_cycle.py: afrjax identify per grid point",
             "ivo_base_deg": [float(v) for v in x.map_loads_deg]}  # each column's base duration
    if _charge(cfg):  # each column at its logs' mean charge over the speeds, in increasing charge
        loads, key = np.asarray(air).reshape(len(x.map_speeds_rpm), -1).mean(axis=0), "air_mg"
        order = np.argsort(loads)  # above the flow's peak a longer duration traps less air
        loads, rows = loads[order], [tuple(row[j] for j in order) for row in rows]
        extra["ivo_base_deg"] = [extra["ivo_base_deg"][j] for j in order]
    return ParamsMap(np.asarray(x.map_speeds_rpm, float), loads, key, tuple(rows), extra)


def _charge(cfg) -> bool:
    return cfg.engine.air_path == "charge"


def _one_point(pmap: ParamsMap, cfg):
    s, ld = cfg.experiment.one_point
    i = int(np.argmin(np.abs(pmap.speed_rpm - s)))
    base_deg = pmap.extra.get("ivo_base_deg", pmap.load)  # each column's base duration
    j = int(np.argmin(np.abs(np.asarray(base_deg, float) - ld)))
    return pmap.points[i][j], (float(pmap.speed_rpm[i]), float(pmap.load[j]))


def _estimate(log, params, overrides):
    cfg = load_config(list(overrides))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AfrjaxWarning)
        est = estimate_log(log, params, observer_settings_from_config(cfg))
    return est, [str(w.message)[:160] for w in caught if issubclass(w.category, AfrjaxWarning)]


def _scores(log, est):
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, log.n_cyl)
    worst = np.max(np.abs(est.afr_est - true) / true, axis=1)
    trans = np.asarray(log.set) < 0 if log.set is not None else np.zeros(log.n_events, bool)
    out = {"steady_vs_mean_pct": 100 * e.steady_max_vs_mean, "n_steady_segments": len(e.segments)}
    if trans.any():
        out.update({"transient_max_pct": 100 * float(np.max(worst[trans])),
                    "transient_rms_pct": 100 * float(np.sqrt(np.mean(worst[trans] ** 2)))})
    return out


def between(tmp: Path, base, cfg, pmap, one):
    rows = []
    for s, ld in cfg.experiment.between_points:
        for seed in _seeds(cfg):
            over = [*base[1:], f"seed={seed}", "plant=engine", *_op(s, ld)]
            path = tmp / f"steps_{s:g}_{ld:g}_{seed}.csv"
            _cli("simulate", "--out", path, "scenario=ivct-steps", *over)
            log = read_event_log(path)
            row = {"speed_rpm": s, "ivo_base_deg": ld, "seed": seed, "sample_phase_deg": float(log.phase_deg()[0])}
            for name, p in (("map", pmap), ("one_point", one)):
                est, warned = _estimate(log, p, over)
                row[name] = {**_scores(log, est), "warnings": warned}
            rows.append(row)
            print(f"ivct-steps at {s:g} rpm, {ld:g} deg, seed {seed}: map {row['map']['steady_vs_mean_pct']:.2f} %, "
                  f"one point {row['one_point']['steady_vs_mean_pct']:.2f} % (vs window mean)", flush=True)
    return rows


def drive_cycle(tmp: Path, base, cfg, pmap, one, run):
    map_file = run.file("map.json")
    rows, shown = [], None
    for seed in _seeds(cfg):
        over = [*base[1:], f"seed={seed}", "plant=engine"]
        path = tmp / f"drive_cycle_{seed}.csv"
        _cli("simulate", "--out", path, "scenario=drive-cycle", *over)
        _cli("estimate", path, "--params", map_file, "--out", tmp / f"est_{seed}.csv", *over)  # as a user runs it
        log = read_event_log(path)
        row, ests = {"seed": seed, "sample_phase_deg": float(log.phase_deg()[0])}, {}
        for name, p, extra in (("map", pmap, []), ("map_fast", pmap, ["observer.steady_state=true"]),
                               ("one_point", one, []), ("map_q_step_0", pmap, ["observer.q_step=0"]),
                               ("one_point_q_step_0", one, ["observer.q_step=0"])):
            est, warned = _estimate(log, p, [*over, *extra])
            row[name] = {**_scores(log, est), "warnings": warned}
            ests[name] = est.afr_est
        rows.append(row)
        print(f"drive cycle, seed {seed}: holds map {row['map']['steady_vs_mean_pct']:.2f} % "
              f"(fast path {row['map_fast']['steady_vs_mean_pct']:.2f} %, q_step=0 "
              f"{row['map_q_step_0']['steady_vs_mean_pct']:.2f} %), one point "
              f"{row['one_point']['steady_vs_mean_pct']:.2f} %; transitions max / RMS: map "
              f"{row['map']['transient_max_pct']:.2f} / {row['map']['transient_rms_pct']:.2f} %, one point "
              f"{row['one_point']['transient_max_pct']:.2f} / {row['one_point']['transient_rms_pct']:.2f} %",
              flush=True)
        if shown is None:
            shown = (log, ests)
    log, ests = shown
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, log.n_cyl)
    s1, l1 = cfg.experiment.one_point
    fig = drive_cycle_figure(log.time_s, log.speed_rpm, event_load(log, pmap.load_key), true,
                             {"scheduled observer (map)": ests["map"],
                              f"one point ({s1:g} rpm, {l1:g} deg)": ests["one_point"],
                              "map, observer.q_step=0": ests["map_q_step_0"]},
                             holds=np.asarray(log.set) >= 0,
                             title=f"Drive cycle on the reference engine (seed {rows[0]['seed']}): the map against one point")
    run.savefig(fig, "drive_cycle.png")
    return rows


def _summary(rows, key):
    vals = lambda name, k: [r[name][k] for r in rows if k in r[name]]
    out = {}
    for name in rows[0]:
        if isinstance(rows[0][name], dict):
            out[name] = {k: float(np.max(vals(name, k))) for k in (key if isinstance(key, tuple) else (key,))
                         if vals(name, k)}
            out[name]["steady_vs_mean_pct_median"] = float(np.median(vals(name, "steady_vs_mean_pct")))
    return out


def _seeds(cfg):
    """The test logs' seeds: not the identification's (``seed``)."""
    return [cfg.seed + 1 + i for i in range(cfg.experiment.n_repeats)]


def body(cfg, run):
    phase = cfg.sensor.sample_phase_deg
    base = [f"seed={cfg.seed}"] + ([] if phase is None else [f"sensor.sample_phase_deg={phase:g}"])
    base += ["engine.air_path=charge", f"engine.ecu_charge={cfg.engine.ecu_charge}"] if _charge(cfg) else []
    base += [f"observer.model={cfg.observer.model}"] if cfg.observer.model != "auto" else []  # every estimate
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pmap = build_map(tmp, base, cfg)
        write_map(run.file("map.json"), pmap)
        run.savefig(params_map_figure(pmap, title="Reference engine: the map identified point by point"),
                    "params_map.png")
        one, at = _one_point(pmap, cfg)
        out = {"sample_phase_deg": "default per log" if phase is None else phase,
               "grid": {"speed_rpm": pmap.speed_rpm.tolist(), pmap.load_key: pmap.load.tolist()},
               "one_point": list(at),
               "taps": pmap.stacked().c.tolist(), "delay_s": pmap.stacked().delay_s.tolist()}
        out["between"] = between(tmp, base, cfg, pmap, one)
        out["between_worst"] = _summary(out["between"], "steady_vs_mean_pct")
        out["drive_cycle"] = drive_cycle(tmp, base, cfg, pmap, one, run)
        out["drive_cycle_worst"] = _summary(out["drive_cycle"],
                                            ("steady_vs_mean_pct", "transient_max_pct", "transient_rms_pct"))
    for name, v in out["drive_cycle_worst"].items():
        print(f"drive cycle, worst of {cfg.experiment.n_repeats} seeds, {name}: " +
              ", ".join(f"{k} {x:.2f}" for k, x in v.items()), flush=True)
    for name, v in out["between_worst"].items():
        print(f"between the grid points, worst, {name}: " + ", ".join(f"{k} {x:.2f}" for k, x in v.items()))
    assert all(math.isfinite(v) for d in out["drive_cycle_worst"].values() for v in d.values())
    return out


if __name__ == "__main__":
    raise SystemExit(run_experiment("drive_cycle", body))
