"""The paper's pipeline on OpenWAM 1-D gas dynamics (tests/data/openwam): Fig. 4, Table 2
and Fig. 5 analogues, with the trivial estimator alongside, on the noisy files, the
noise-free ones and the noise-free ones with 0.05 A/F added (seeded).

    python experiments/openwam_validation.py [data_dir=PATH] [key=value ...]
"""
from pathlib import Path

import numpy as np

from afrjax.observer import true_cylinder_afr
from afrjax.report.experiment import run_experiment
from afrjax.report.figures import airflow_fit_figure, close, estimation_figure
from afrjax.workflows.openwam import openwam_validation

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "openwam"
#: the per-engine settings a user gives (README, OpenWAM): sensor data sheet, fuel
DEFAULTS = ["sensor.time_constant_s=0.05", "engine.fuel_mg=28.382", "identify.rls=false"]
CASES = {"noisy (0.02)": dict(clean=False, added_noise_std=0.0, r=4e-4),
         "noise-free": dict(clean=True, added_noise_std=0.0, r=4e-4),
         "noise-free + 0.05": dict(clean=True, added_noise_std=0.05, r=2.5e-3)}


def body(cfg, run):
    from afrjax.config import load_config, to_container

    out = {}
    for name, case in CASES.items():
        c = load_config([f"observer.r={case['r']}"], base=to_container(cfg))
        m = openwam_validation(c, DATA, clean=case["clean"], added_noise_std=case["added_noise_std"])
        a = m.pop("_arrays")
        out[name] = m
        e = m["errors"]
        print(f"{name:>18}: fitness {m['identified']['fitness']:.3f} (noise floor {m['floors']['noise']:.2f}, "
              f"steady-set floor {m['floors']['steady_sets']:.2f}); K {np.round(m['identified']['K'], 4)}; "
              + "; ".join(f"{k} {100 * v['all_segments']['steady_max_vs_window_mean']:.2f} % "
                          f"(steps only {100 * v['steps_only']['steady_max_vs_window_mean']:.2f} %)"
                          for k, v in e.items()))
        if name == "noisy (0.02)":
            fit, bench, steps = a["fit"], a["bench"], a["steps"]
            fig = airflow_fit_figure(bench.durations_deg, bench.flow_kg_h, fit.coeffs, label="OpenWAM bench",
                                     title=f"OpenWAM air flow at 1600 rpm: cubic, max error {100 * fit.max_rel_error:.2f} %")
            run.savefig(fig, "openwam_fig4_airflow.png")
            close(fig)
            true = true_cylinder_afr(steps.afr_cylinder, steps.cylinder, steps.n_cyl)
            ivo = true_cylinder_afr(steps.ivo_duration_deg, steps.cylinder, steps.n_cyl)
            t = steps.time_s if steps.time_s is not None else np.arange(steps.n_events) * 0.01875
            fig = estimation_figure(t, true, a["estimates"], steps.firing_order, ivo=ivo,
                                    title="OpenWAM valve steps: trapped-charge A/F and estimates")
            run.savefig(fig, "openwam_fig5_estimation.png")
            close(fig)
            import matplotlib.pyplot as plt
            fig, ax = plt.subplots(figsize=(6, 3.5))
            ax.bar(np.arange(1, 5) - 0.15, a["params"].c, width=0.3, label="afrjax DE on OpenWAM")
            ax.bar(np.arange(1, 5) + 0.15, [0.516, 0.278, 0.132, 0.074], width=0.3, label="paper Table 2 (DE)")
            ax.set_xlabel("tap j (events back + 1)")
            ax.set_ylabel("c_j")
            ax.set_title("Table 2 analogue: identified mixing taps (OpenWAM)")
            ax.legend()
            fig.tight_layout()
            run.savefig(fig, "openwam_table2_taps.png")
            close(fig)
    return {"cases": out}


if __name__ == "__main__":
    raise SystemExit(run_experiment("openwam_validation", body, defaults=DEFAULTS))
