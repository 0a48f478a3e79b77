"""``afrjax demo [--out DIR] [key=value ...]``: the paper reproduced end to end.

On the reference engine: simulate the identification sets, a sensor-step test and the
Fig. 5 valve-closing steps; identify the sensor, then K and c with DE and polish; run the
paper's and the augmented observer; print a short table and write a run folder (config,
metrics.json, identified parameters, figures). See :mod:`afrjax.workflows.reproduce`.
"""
from __future__ import annotations

from ._common import add_overrides


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="reproduce the paper end to end on the reference engine",
                       description="Simulate, identify and estimate on the reference engine; "
                                   "write a run folder under runs/ (or --out).")
    p.add_argument("--out", help="run folder to create (default: a new runs/demo-<timestamp>)")
    add_overrides(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import sys
    import time

    from ._common import setup
    from ..report.rundir import machine_info, new_run_dir

    t0 = time.perf_counter()
    overrides = ["plant=engine", *args.overrides]
    cfg = setup(overrides)
    run_dir = new_run_dir("demo", out=args.out)
    run_dir.write_config(cfg, overrides)
    from ..paramsfile import params_to_dict
    from ..workflows.reproduce import metrics, reproduce, table, write_figures

    def progress(name):  # one line per step; DE shows its own bar
        print(f"[{time.perf_counter() - t0:6.1f} s] {name}", file=sys.stderr, flush=True)

    rep = reproduce(cfg, progress=progress)
    m = metrics(rep, cfg)
    run_dir.write_json("params.json", params_to_dict(rep.model))
    run_dir.write_json("sensor_params.json", params_to_dict(rep.sensor))
    figures = write_figures(rep, cfg, run_dir)
    m["figures"] = figures
    m["timings_s"]["total_s"] = time.perf_counter() - t0
    m["machine"] = machine_info()
    run_dir.write_json("metrics.json", m)
    print(f"afrjax demo: {cfg.engine.name}, {cfg.engine.speed_rpm:g} rpm, plant={cfg.plant}")
    print(table(m))
    for w in m["identified"]["warnings"]:
        print(f"note: {w}")
    print(f"wrote {run_dir.path} ({m['timings_s']['total_s']:.0f} s)")
    return 0
