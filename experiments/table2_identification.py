"""Table 2 analogue: DE (with seed spread) and per-exhaust-phase RLS on the identification
sets, beside the paper's values and the plant's effective taps.

    python experiments/table2_identification.py [plant=engine|event] [identify.n_seeds=8] [key=value ...]
"""
import matplotlib.pyplot as plt
import numpy as np

from afrjax.workflows.scenarios import simulate_log
from afrjax.workflows.identify import identify_log
from afrjax.report.experiment import run_experiment
from afrjax.workflows.reproduce import PAPER_TABLE2_DE, PAPER_TABLE2_RLS_C1, with_scenario


def body(cfg, run):
    step = simulate_log(with_scenario(cfg, "sensor-step"))
    sets = simulate_log(with_scenario(cfg, "identification"))
    sensor = identify_log(step, cfg, variant="sensor-step")
    model = identify_log(sets, cfg, variant="model", sensor=sensor)
    if cfg.plant == "engine":
        from afrjax.workflows.models import effective_taps_from_config

        eff = np.asarray(effective_taps_from_config(cfg, n_taps=len(model.c)).c)
    else:
        eff = np.asarray(cfg.mixing.c)
    spread = model.extra["seed_spread"]
    c_spread = np.asarray(spread.get("c", [np.nan] * len(model.c)), dtype=float)
    rows = {"paper DE": np.asarray(PAPER_TABLE2_DE), "afrjax DE": model.c, "plant effective": eff}
    print("                  " + "  ".join(f"{f'c_{j + 1}':>8}" for j in range(len(model.c))))
    for name, c in rows.items():
        print(f"{name:<18}" + "  ".join(f"{v:8.3f}" for v in c))
    print(f"{'DE seed spread':<18}" + "  ".join(f"{v:8.4f}" for v in c_spread))
    if model.c_phase is not None:
        for i, r in enumerate(np.asarray(model.c_phase)):
            print(f"{f'afrjax RLS #{i + 1}':<18}" + "  ".join(f"{v:8.3f}" for v in r))
    print("paper RLS c_1 per cylinder: " + ", ".join(f"{v:.3f}" for v in PAPER_TABLE2_RLS_C1))
    fig, ax = plt.subplots(figsize=(8, 4))
    j = np.arange(len(model.c))
    width = 0.8 / (3 + (0 if model.c_phase is None else len(model.c_phase)))
    bars = list(rows.items()) + ([] if model.c_phase is None else
                                 [(f"afrjax RLS #{i + 1}", r) for i, r in enumerate(np.asarray(model.c_phase))])
    for b, (name, c) in enumerate(bars):
        ax.bar(j + b * width, c, width, label=name,
               yerr=c_spread if name == "afrjax DE" else None, capsize=2)
    ax.set_xticks(j + width * (len(bars) - 1) / 2, [f"c_{i + 1}" for i in j])
    ax.set_ylabel("mixing coefficient [-]")
    ax.set_title(f"Table 2 analogue ({cfg.plant} plant, {len(np.unique(sets.set))} steady sets)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    run.savefig(fig, "table2_identification.png")
    plt.close(fig)
    return {"c_de": model.c, "c_de_seed_spread": c_spread, "K_de": model.K, "c_phase_rls": model.c_phase,
            "effective_c": eff, "paper_c_de": list(PAPER_TABLE2_DE), "paper_c1_rls": list(PAPER_TABLE2_RLS_C1),
            "sensor": {"time_constant_s": sensor.time_constant_s, "delay_events": sensor.delay_events},
            "fitness": model.extra.get("fitness"), "warnings": model.extra.get("warnings", []),
            "seed_fitness": model.extra.get("seed_fitness")}


if __name__ == "__main__":
    raise SystemExit(run_experiment("table2_identification", body, defaults=["plant=engine"]))
