"""``afrjax fit-airflow BENCH.csv --out AIRFLOW.json [key=value ...]``: the paper's Fig. 4.

Fits the least-squares cubic of the engine's air mass flow against the intake-valve open
duration to a bench file (:mod:`afrjax.data.bench`), prints it with the fit's maximum
relative error, and writes AIRFLOW.json for ``afrjax identify --airflow AIRFLOW.json``.
The bench's speed comes from its ``# speed_rpm:`` line, else ``engine.speed_rpm``.
"""
from __future__ import annotations

from ._common import add_force, add_overrides


def add_parser(sub) -> None:
    p = sub.add_parser("fit-airflow", help="fit the air-flow cubic to an air-flow bench file (Fig. 4)",
                       description="Least-squares cubic of air mass flow [kg/h] against the "
                                   "intake-valve open duration [deg CA]; write AIRFLOW.json.")
    p.add_argument("bench", metavar="BENCH.csv",
                   help="bench points: ivo_duration_deg and mdot_kg_h [kg/h] or air_mg [mg per cylinder and cycle]")
    p.add_argument("--out", required=True, metavar="AIRFLOW.json", help="the fit to write")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from ..config import load_config
    from ..data.bench import read_bench, write_airflow_file
    from ..io import check_writable
    from ..plant.airflow import airflow_peak_deg, fit_airflow

    check_writable(args.out, args.force)
    cfg = load_config(args.overrides)
    bench = read_bench(args.bench, speed_rpm=float(cfg.engine.speed_rpm), n_cyl=int(cfg.engine.n_cyl))
    fit = fit_airflow(bench.durations_deg, bench.flow_kg_h, bench.speed_rpm)
    out = {"afrjax": "air-flow cubic (fit-airflow)", "source": str(args.bench), **fit.to_dict(),
           "flow_column": bench.flow_column, "peak_deg": airflow_peak_deg(fit.coeffs),
           "points": {"ivo_duration_deg": bench.durations_deg.tolist(), "flow_kg_h": bench.flow_kg_h.tolist(),
                      "rel_error": fit.rel_error.tolist()}}
    if bench.K_cyl is not None:
        out["bench_K_cyl"] = bench.K_cyl.tolist()
        out["bench_K_mean"] = bench.K_cyl.mean(axis=0).tolist()
    if not np.isfinite(out["peak_deg"]):
        out["peak_deg"] = None
    write_airflow_file(args.out, out, force=args.force)
    c = ", ".join(f"{x:.6g}" for x in fit.coeffs)
    print(f"wrote {args.out}: cubic [{c}] kg/h (highest power first) at {bench.speed_rpm:g} rpm, "
          f"{len(bench.durations_deg)} points {fit.range_deg[0]:g}-{fit.range_deg[1]:g} deg CA "
          f"(from {bench.flow_column}); max relative error {100 * fit.max_rel_error:.2f} % (paper: below 4 %)")
    if bench.K_cyl is not None:
        print("bench charge deviations K (mean over points, cylinder order): ["
              + ", ".join(f"{k:+.4f}" for k in bench.K_cyl.mean(axis=0)) + "]")
    return 0
