"""Operating-range maps (issue 17 items 2 and 6): identify a grid with the CLI, then check
the map on held-out points and against single-point identification.

    python experiments/operating_grid.py GRID.csv MAP.json OUT_DIR [--map-only] [key=value ...]

``GRID.csv``: ``afrjax simulate --out GRID.csv plant=engine scenario=operating-grid``;
``MAP.json``: ``afrjax identify GRID.csv --out MAP.json`` (both with defaults). Prints

- per grid point: the map's parameters and fit beside a single-point identification of
  the same point's data (the points ``SINGLE``, by index; the step with
  variant sensor-step, the sets with that sensor, as ``afrjax identify`` on one point);
- the model order: the BIC per number of taps and each point's fit per number of taps;
- per grid point the map's values as identified (before the default smoothing of K);
- held-out points (between the grid points, simulated separately, 16 sets each): eq. 17's
  fitness of the map interpolated there, without smoothing, with K smoothed (the default)
  and with every parameter smoothed (:func:`afrjax.workflows.grid.smooth_map`), beside the
  point's own identification.

``--map-only``: no identification here (neither the single points nor the held-out
points' own), only the map's parameters and its held-out fits.
"""
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.errors import AfrjaxWarning
from afrjax.paramsmap import read_params_or_map
from afrjax.workflows.grid import SMOOTHED, map_fitness, smooth_map, split_grid_log, unsmoothed_map
from afrjax.workflows.identify import identify_log
from afrjax.workflows.scenarios import grid_point_config, simulate_log

HELD_OUT = [(1375.0, 202.5), (2125.0, 227.5), (2875.0, 202.5), (3625.0, 227.5)]
SINGLE = [0, 4, 7, 14]


def main(argv):
    map_only = "--map-only" in argv
    argv = [a for a in argv if a != "--map-only"]
    grid_csv, map_json, out_dir = argv[:3]
    cfg = load_config(["plant=engine", "identify.progress=false"] + argv[3:])
    warnings.simplefilter("ignore", AfrjaxWarning)
    m = read_params_or_map(map_json)
    grid = split_grid_log(read_event_log(grid_csv))
    out = {"points": [], "held_out": []}
    raw = unsmoothed_map(m)  # each point as identified; the default map smooths K across the grid
    for p in grid.points:
        q = raw.points[p.i][p.j]
        row = {"speed_rpm": p.speed_rpm, "load": p.load, "map": {"c": q.c.tolist(), "K": q.K.tolist(),
               "time_constant_s": q.time_constant_s, "delay_s": q.delay_s, "fitness": q.extra["fitness"],
               "sample_phase_deg": q.extra["sample_phase_deg"]}}
        if p.index in SINGLE and not map_only:
            sensor = identify_log(p.step, cfg, variant="sensor-step")
            single = identify_log(p.steady, load_config(["plant=engine", "identify.progress=false",
                                                         f"mixing.c={[1.0 / len(q.c)] * len(q.c)}"] + argv[3:]),
                                  sensor=sensor)
            row["single"] = {"c": single.c.tolist(), "K": single.K.tolist(), "time_constant_s": sensor.time_constant_s,
                             "delay_s": sensor.delay_s, "fitness": single.extra["fitness"]}
        out["points"].append(row)
        print(json.dumps(row))
    sm_K, sm = smooth_map(raw, SMOOTHED["K"]), smooth_map(raw, SMOOTHED["neighbours"])
    for speed, load in HELD_OUT:
        c_pt = grid_point_config(cfg, speed, load, "identification")
        log = simulate_log(c_pt, key=None)
        row = {"speed_rpm": speed, "load": load, "map": map_fitness(raw, log, cfg),
               "smoothed_K": map_fitness(sm_K, log, cfg), "smoothed": map_fitness(sm, log, cfg)}
        if not map_only:
            step = simulate_log(grid_point_config(cfg, speed, load, "sensor-step"))
            own = identify_log(log, c_pt, sensor=identify_log(step, c_pt, variant="sensor-step"))
            row["own_identification"] = own.extra["fitness"]
        out["held_out"].append(row)
        print(json.dumps(row))
    out["model_order"] = m.extra.get("model_order")
    out["smoothing_tau"] = sm.extra["smoothing"]["tau"]
    out["smoothing_K_tau"] = sm_K.extra["smoothing"]["tau"]
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / "operating_grid.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out["model_order"]))


if __name__ == "__main__":
    main(sys.argv[1:])
