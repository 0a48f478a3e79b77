"""Identification on tustin against zoh data: the seed spread of c and the rank diagnosis.

Tustin's numerator 1 + z^-1 vanishes at z = -1, so on steady-state sets the direction
c_1 - c_2 + c_3 - c_4 (the alternating pattern in firing order) is not determined:
independent DE seeds scatter along it, and the identifiability check says so.

    python experiments/discretisation_identifiability.py [identify.n_seeds=8] [sensor.noise_std=0.01] [...]
"""
import matplotlib.pyplot as plt
import numpy as np

from afrjax.config import load_config, to_container
from afrjax.workflows.scenarios import simulate_log
from afrjax.workflows.identify import identify_from_config as identify
from afrjax.report.experiment import run_experiment


def body(cfg, run):
    out, seeds = {}, {}
    for disc in ("zoh", "tustin"):
        c = load_config([f"sensor.discretisation={disc}", "scenario=identification"], base=to_container(cfg))
        res = identify(simulate_log(c), c)
        names = list(res.names)
        idx = [names.index(f"c_{j + 1}") for j in range(len(res.c))]
        seeds[disc] = np.asarray(res.seed_params)[:, idx]
        ident = res.identifiability
        out[disc] = {"c": res.c, "c_seeds": seeds[disc], "c_seed_spread": seeds[disc].std(axis=0),
                     "K": res.K, "rank": ident.rank, "n_free": ident.n_free, "undetermined": ident.undetermined,
                     "condition_number": ident.condition_number, "warnings": res.warnings,
                     "fitness": res.fitness, "seed_fitness": res.seed_fitness}
        print(f"{disc:>6}: rank {ident.rank}/{ident.n_free}, condition {ident.condition_number:.3g}, "
              f"c spread over seeds {np.array2string(seeds[disc].std(axis=0), precision=4)}")
        for w in res.warnings:
            print(f"        warning: {w}")
    truth = np.asarray(cfg.mixing.c)
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    alt = np.array([1, -1, 1, -1])[:len(truth)]
    for disc, mark in (("zoh", "o"), ("tustin", "x")):
        s = seeds[disc]
        ax.plot(s[:, 0], (s - truth) @ alt, mark, ms=8, label=f"{disc}: one DE seed each")
    ax.plot(truth[0], 0, "k*", ms=12, label="truth")
    ax.set_xlabel("identified c_1 [-]")
    ax.set_ylabel("c_1 - c_2 + c_3 - c_4 minus its true value [-]")
    ax.set_title("Seeds on tustin data scatter along the hidden direction")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    run.savefig(fig, "discretisation_identifiability.png")
    plt.close(fig)
    return out


if __name__ == "__main__":
    raise SystemExit(run_experiment("discretisation_identifiability", body,
                                    defaults=["plant=event", "identify.n_seeds=8", "identify.polish=false"]))
