"""Estimation error against sensor noise and sensor time constant (one vmapped call).

    python experiments/noise_sweep.py [plant=event|engine] [experiment.noise_stds=[...]]
        [experiment.time_constants_s=[...]] [key=value ...]
"""
import jax
import matplotlib.pyplot as plt
import numpy as np

from afrjax.report.experiment import run_experiment
from afrjax.workflows.sweeps import noise_sweep


def body(cfg, run):
    res = noise_sweep(cfg, key=jax.random.PRNGKey(cfg.seed))
    noise, tcs = np.asarray(res["noise_stds"]), np.asarray(res["time_constants_s"])
    key = "steady_max_vs_mean" if cfg.plant == "engine" else "steady_max"
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, kind in zip(axes, ("augmented", "paper")):
        err = 100 * np.asarray(res[kind][key])
        for i, n in enumerate(noise):
            ax.plot(1e3 * tcs, err[i], "o-", label=f"noise {n:g} A/F")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("sensor time constant [ms]")
        ax.set_title(f"{kind} observer ({cfg.plant} plant)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("max steady-state error [%]" + (" (vs window mean)" if key.endswith("mean") else ""))
    axes[0].legend(fontsize=8)
    fig.suptitle("Individual-cylinder estimation error against sensor noise and lag (ivct-steps)")
    fig.tight_layout()
    run.savefig(fig, "noise_sweep.png")
    plt.close(fig)
    for i, n in enumerate(noise):
        row = "  ".join(f"{100 * v:6.2f}" for v in res["augmented"][key][i])
        print(f"noise {n:5.3f} A/F | augmented max error [%] over T = {tcs.tolist()} s: {row}")
    return res


if __name__ == "__main__":
    raise SystemExit(run_experiment("noise_sweep", body))
