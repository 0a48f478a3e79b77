"""Fig. 5 analogue: valve-closing steps; per cylinder, true and estimated A/F for the
paper's and the augmented observer, with parameters identified on the same plant.

    python experiments/fig5_estimation.py [plant=engine|event] [key=value ...]
"""
from afrjax.report.experiment import run_experiment
from afrjax.workflows.reproduce import metrics, reproduce, table, write_figures


def body(cfg, run):
    rep = reproduce(cfg, progress=lambda name: print(f"  {name}", flush=True))
    m = metrics(rep, cfg)
    m["figures"] = write_figures(rep, cfg, run)
    print(table(m))
    return m


if __name__ == "__main__":
    raise SystemExit(run_experiment("fig5_estimation", body, defaults=["plant=engine"]))
