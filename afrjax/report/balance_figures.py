"""Figures of the closed-loop balancing and the imbalance diagnosis (matplotlib, Agg)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .figures import label_axes  # noqa: E402


def balance_figure(trace, target_afr: float, *, settle_tol: float = 0.005, actuator: str = "fuel",
                   start_cycle: int | None = None, title: str | None = None):
    """Per-cylinder A/F (true and estimated) and the corrections over the cycles.

    **Arguments:** ``trace``: an unbatched :class:`~afrjax.control.closed_loop.LoopTrace`;
    ``target_afr``; ``settle_tol``: the band drawn around the target; ``actuator``: labels
    the corrections (and adds the valve durations for ``"valve"``); ``start_cycle``: marks
    where the controller starts.
    """
    L = np.asarray(trace.afr_expected, dtype=float)
    E = np.asarray(trace.afr_est, dtype=float)
    corr = 100 * np.asarray(trace.correction, dtype=float)
    lam = 100 * np.asarray(trace.lambda_correction, dtype=float)
    n_cycles, n_cyl = L.shape
    cyc = np.arange(n_cycles)
    rows = 3 if actuator == "valve" else 2
    fig, axes = plt.subplots(rows, 1, figsize=(10, 2.8 * rows + 0.6), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ax = axes[0]
    ax.axhspan(target_afr * (1 - settle_tol), target_afr * (1 + settle_tol), color="0.85",
               label=f"target ± {100 * settle_tol:g} %")
    for i in range(n_cyl):
        ax.plot(cyc, L[:, i], "-", color=colors[i % len(colors)], lw=1.4, label=f"cyl. {i + 1} true")
        ax.plot(cyc, E[:, i], ":", color=colors[i % len(colors)], lw=1.0, label=f"cyl. {i + 1} estimate")
    ax.axhline(target_afr, color="k", lw=0.6)
    ax.set_ylabel("A/F [-]")
    ax.set_title(title or "Closed-loop cylinder balancing: A/F of every cylinder")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    ax = axes[1]
    what = "air" if actuator == "valve" else "fuel"
    for i in range(n_cyl):
        ax.plot(cyc, corr[:, i], color=colors[i % len(colors)], label=f"cyl. {i + 1} ({what})")
    ax.plot(cyc, lam, "k--", lw=1.0, label="global lambda loop (fuel)")
    ax.set_ylabel("correction [%]")
    ax.set_title(f"Per-cylinder corrections (relative {what}, sum 0) and the global lambda correction")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    if actuator == "valve":
        ax = axes[2]
        ivo = np.asarray(trace.ivo_duration_deg, dtype=float)
        for i in range(n_cyl):
            ax.plot(cyc, ivo[:, i], color=colors[i % len(colors)], label=f"cyl. {i + 1}")
        ax.set_ylabel("IVO duration [deg CA]")
        ax.set_title("Intake-valve open durations commanded")
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.grid(alpha=0.3)
    if start_cycle is not None:
        for ax in axes:
            ax.axvline(start_cycle, color="0.4", lw=0.8, ls="-.")
    axes[-1].set_xlabel("engine cycle [-]")
    fig.tight_layout()
    return fig


def settling_figure(settle_cycles: dict, *, title: str | None = None):
    """Histogram of settling times over seeds, one series per label (NaN: not settled, counted in the legend)."""
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    finite = [np.asarray(v, float)[np.isfinite(v)] for v in settle_cycles.values()]
    top = max([x.max() for x in finite if x.size] + [1.0])
    bins = np.linspace(0, top + 1, 25)
    for (label, v), x in zip(settle_cycles.items(), finite):
        never = int(np.sum(~np.isfinite(np.asarray(v, float))))
        ax.hist(x, bins=bins, alpha=0.6, label=f"{label} ({never} not settled within the run)")
    label_axes(ax, "settling time [cycles]", "seeds [-]", title=title or "Settling time over seeds", legend=8)
    fig.tight_layout()
    return fig


def diagnosis_figure(indices: dict, threshold: float, *, title: str | None = None):
    """Histograms of the engine imbalance index per group, with the threshold.

    **Arguments:** ``indices``: label -> 1-d array of engine indices (fractions).
    """
    fig, ax = plt.subplots(figsize=(7, 3.8))
    allv = np.concatenate([np.asarray(v, float) for v in indices.values()])
    bins = np.linspace(0, 100 * allv.max() * 1.05, 40)
    for label, v in indices.items():
        ax.hist(100 * np.asarray(v, float), bins=bins, alpha=0.55, label=label)
    ax.axvline(100 * threshold, color="k", ls="--", label=f"threshold {100 * threshold:.1f} %")
    label_axes(ax, "engine imbalance index max_i |L_i / mean of the others - 1| [%]", "engines [-]",
               title=title or "Cylinder-imbalance monitor: healthy and faulty engines", legend=8)
    fig.tight_layout()
    return fig


def tuning_figure(cost, *, title: str | None = None):
    """The tuning cost over the optimiser's steps."""
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.plot(np.arange(len(cost)), cost, "o-")
    ax.set_xlabel("Adam step [-]")
    ax.set_ylabel("cost: mean (L_i / L_target - 1)^2 [%^2]")
    ax.set_title(title or "Gradient tuning of the controller gains")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
