"""Is the observer's innovation gate free on clean data? (the default of observer.gate_chi2)

    python experiments/gate_default.py [experiment.n_repeats=4] [key=value ...]

For both plants and ``experiment.n_repeats`` seeds: the demo's pipeline (simulate, identify
the sensor and then K and c, on the plant of that seed), then the augmented observer on the
clean ``ivct-steps`` log with the gate off (``observer.gate_chi2=0``) and at 4 sigma (16),
and on the same log with 1 % of the samples multiplied by 1.5 (sensor spikes). Scores: the
maximum steady-state error (event plant: against the per-event truth; engine: against the
steady windows' mean true A/F, see :func:`afrjax.observer.estimation_errors`).
"""
import numpy as np

from afrjax.config import load_config, to_container
from afrjax.observer import estimate_log, estimation_errors
from afrjax.report.experiment import run_experiment
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.reproduce import reproduce


def spiked(log, seed: int, share: float = 0.01, factor: float = 1.5):
    rng = np.random.default_rng(seed)
    y = np.array(log.afr_sensor, dtype=float)
    idx = rng.choice(len(y), size=max(1, int(share * len(y))), replace=False)
    y[idx] *= factor
    return log.with_sensor(y)


def body(cfg, run):
    rows = []
    for plant in ("event", "engine"):
        for seed in range(cfg.experiment.n_repeats):
            c = load_config([f"plant={plant}", f"seed={seed}"], base=to_container(cfg))
            rep = reproduce(c)
            ivct = rep.logs["ivct-steps"]
            key = "steady_max_vs_mean" if plant == "engine" else "steady_max"
            row = {"plant": plant, "seed": seed}
            for name, log in (("clean", ivct), ("spikes", spiked(ivct, seed))):
                for gate in (0.0, 16.0):
                    o = observer_settings_from_config(load_config([f"observer.gate_chi2={gate}"], base=to_container(c)))
                    est = estimate_log(log, rep.model, o, warn=False)
                    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log, settle_tol=o.settle_tol)
                    row[f"{name}_gate{gate:g}_pct"] = 100 * getattr(e, key)
            row["clean_cost_pp"] = row["clean_gate16_pct"] - row["clean_gate0_pct"]
            rows.append(row)
            print(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
                  flush=True)
    worst = max(r["clean_cost_pp"] for r in rows)
    print(f"largest rise of the clean error with the gate: {worst:+.4f} percentage points")
    return {"rows": rows, "max_clean_cost_pp": worst}


if __name__ == "__main__":
    raise SystemExit(run_experiment("gate_default", body))
