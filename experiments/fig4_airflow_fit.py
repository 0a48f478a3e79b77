"""Fig. 4 analogue: least-squares cubic of air mass flow against valve duration.

Simulated bench points on the reference engine (see afrjax.workflows.airflow_bench): an
air-mass meter and, indirectly, lambda x fuel. The paper's fit has a maximum relative error
below 4 %.

    python experiments/fig4_airflow_fit.py [key=value ...]
"""
import jax
import numpy as np

from afrjax.plant.airflow import fit_airflow_cubic
from afrjax.workflows.airflow_bench import bench_points
from afrjax.report.experiment import run_experiment
from afrjax.report.figures import airflow_fit_figure, close


def body(cfg, run):
    pts = bench_points(cfg, jax.random.PRNGKey(cfg.seed))
    out = {}
    for source in ("meter", "lambda"):
        coeffs, max_rel = fit_airflow_cubic(pts["durations_deg"], pts[f"{source}_kg_h"])
        fig = airflow_fit_figure(pts["durations_deg"], pts[f"{source}_kg_h"], coeffs, true=pts["true_kg_h"],
                                 label=f"bench points ({source})",
                                 title=f"Air mass flow at {cfg.engine.speed_rpm:g} rpm: cubic fit to {source} points")
        run.savefig(fig, f"fig4_airflow_fit_{source}.png")
        close(fig)
        out[source] = {"coeffs": coeffs, "max_rel_error": max_rel,
                       "max_rel_error_vs_true_curve": float(np.max(np.abs(
                           np.polyval(coeffs, pts["durations_deg"]) / pts["true_kg_h"] - 1)))}
        print(f"{source:>6}: cubic {np.array2string(coeffs, precision=6)}; max relative error {100 * max_rel:.2f} % "
              f"(paper: below 4 %)")
    return {"points": pts, "fits": out, "paper_coeffs": list(cfg.engine.airflow_coeffs)}


if __name__ == "__main__":
    raise SystemExit(run_experiment("fig4_airflow_fit", body, defaults=["plant=engine"]))
