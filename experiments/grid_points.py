"""The operating grid point by point (issue 17's first target), as a new user runs it.

    python experiments/grid_points.py [key=value ...]

- ``afrjax simulate plant=engine scenario=operating-grid`` and ``afrjax identify`` on it
  (defaults): the map;
- at every grid point, ``afrjax simulate plant=engine scenario=ivct-steps
  engine.speed_rpm=S engine.ivo_base_deg=L seed=<seed + 1>`` (a seed the grid never saw),
  estimated with the point's own parameters out of the map and with the whole map, with
  ``observer.model`` = ``auto`` (the default) and ``augmented``: the largest steady-state
  error against the steady windows' mean true A/F (:func:`afrjax.observer.estimation_errors`);
- the default ``drive-cycle`` (seeds ``seed + 1 .. seed + experiment.n_repeats``) with the
  map and with its centre point, both observers.

``sensor.sample_phase_deg=P`` samples every log (the grid's and the test logs) at ``P``;
``engine.air_path=charge`` runs it all on the conventional air path (logs with ``air_mg``, the
map's load the air charge; ``engine.ecu_charge`` what the simulated ECU's charge knows).
``identify.grid_delay_profile``, ``identify.grid_neighbour_sensors``,
``identify.grid_smoothing`` and ``identify.settle_fraction`` reach the map's identification,
``scenarios.operating_grid.sensor_step=false`` leaves the grid log without sensor steps (the
map then takes the config's sensor, the engine's own, at every point); other overrides (the grid's size,
say) do not reach the commands.

Writes ``metrics.json`` and ``map.json``.
"""
import tempfile
import warnings
from pathlib import Path

import numpy as np

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.errors import AfrjaxWarning
from afrjax.observer import estimate_log, estimation_errors
from afrjax.paramsmap import read_params_or_map
from afrjax.report.experiment import run_experiment
from afrjax.workflows.models import observer_settings_from_config

OBSERVERS = ("auto", "augmented")


def _cli(*args):
    if main([str(a) for a in args]) != 0:
        raise RuntimeError(f"afrjax {' '.join(map(str, args))} failed")


def _score_pct(log, params, model: str) -> float:
    ocfg = observer_settings_from_config(load_config([f"observer.model={model}"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AfrjaxWarning)
        est = estimate_log(log, params, ocfg)
    return 100.0 * estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max_vs_mean


def body(cfg, run):
    seed = int(cfg.seed)
    phase = cfg.sensor.sample_phase_deg  # forwarded to every log, as drive_cycle.py does
    idc = cfg.identify  # the grid identification's switches and the simulated ECU, forwarded to every command
    base = ([] if phase is None else [f"sensor.sample_phase_deg={phase:g}"]) + [
        f"engine.air_path={cfg.engine.air_path}", f"engine.ecu_charge={cfg.engine.ecu_charge}",
        f"identify.grid_delay_profile={idc.grid_delay_profile}",
        f"identify.grid_neighbour_sensors={idc.grid_neighbour_sensors}", f"identify.grid_smoothing={idc.grid_smoothing}", f"identify.settle_fraction={idc.settle_fraction}",
        f"scenarios.operating_grid.sensor_step={cfg.scenarios.operating_grid.sensor_step}"]
    g = cfg.scenarios.operating_grid
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        grid, map_path = tmp / "grid.csv", run.path / "map.json"
        _cli("simulate", "--out", grid, "plant=engine", "scenario=operating-grid", f"seed={seed}", *base)
        _cli("identify", grid, "--out", map_path, "--no-progress", "plant=engine", f"seed={seed}", *base)
        pmap = read_params_or_map(map_path)
        points = []
        for i, speed in enumerate(g.speeds_rpm):  # the grid's points as the scenario names them
            for load in g.ivo_base_deg:
                path = tmp / f"steps_{i}_{load:g}.csv"
                _cli("simulate", "--out", path, "plant=engine", "scenario=ivct-steps", f"engine.speed_rpm={speed:g}",
                     f"engine.ivo_base_deg={load:g}", f"seed={seed + 1}", *base)
                log = read_event_log(path)
                # the map's point: the grid point's speed and the column nearest the log's mean load
                # (the valve duration, or on the charge path the air charge)
                j = int(np.argmin(np.abs(np.asarray(pmap.load) - float(np.mean(log.load)))))
                row = {"speed_rpm": float(speed), "load": float(load), "map_load": float(pmap.load[j])}
                for model in OBSERVERS:
                    row[f"own_{model}_pct"] = _score_pct(log, pmap.points[i][j], model)
                    row[f"map_{model}_pct"] = _score_pct(log, pmap, model)
                points.append(row)
                print(f"{speed:g} rpm, {load:g}: own point " + ", ".join(
                    f"{m} {row[f'own_{m}_pct']:.2f} %" for m in OBSERVERS) + "; map " + ", ".join(
                    f"{m} {row[f'map_{m}_pct']:.2f} %" for m in OBSERVERS), flush=True)
        drive = []
        for k in range(int(cfg.experiment.n_repeats)):
            path = tmp / f"drive_{k}.csv"
            _cli("simulate", "--out", path, "plant=engine", "scenario=drive-cycle", f"seed={seed + 1 + k}", *base)
            log = read_event_log(path)
            row = {"seed": seed + 1 + k, **{f"map_{m}_pct": _score_pct(log, pmap, m) for m in OBSERVERS},
                   **{f"centre_{m}_pct": _score_pct(log, pmap.central(), m) for m in OBSERVERS}}
            drive.append(row)
            print(f"drive cycle, seed {row['seed']}: " + ", ".join(f"{key} {v:.2f} %" for key, v in row.items()
                                                                   if key != "seed"), flush=True)
    met = {m: sum(r[f"own_{m}_pct"] <= 0.5 for r in points) for m in OBSERVERS}
    print(f"points within 0.5 %, own parameters: {met}", flush=True)
    return {"points": points, "drive_cycle": drive, "points_within_half_percent": met}


if __name__ == "__main__":
    raise SystemExit(run_experiment("grid_points", body))
