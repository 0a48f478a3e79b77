"""Figures of parameter maps and of the scheduled observer (issue 17)."""
from __future__ import annotations

import numpy as np

from ..plant.airflow import event_period_s

from .figures import label_axes, plt


def params_map_figure(pmap, *, title=None):
    """The map's taps and sensor delay over speed, one line per load.

    Left: every tap ``c_j`` against speed (one colour per tap, one line style per load);
    right: the delay in events at the exhaust BDC (``delay_s / Ts``) and in ms."""
    grid = pmap.stacked()
    speeds = np.asarray(pmap.speed_rpm, float)
    loads = np.asarray(pmap.load, float)
    n_taps = grid.c.shape[-1]
    styles = ["-o", "--s", ":^", "-.v", "-d"]
    fig, (ax_c, ax_d) = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, load in enumerate(loads):
        for t in range(n_taps):
            ax_c.plot(speeds, grid.c[:, j, t], styles[j % len(styles)], color=colours[t % len(colours)],
                      label=f"c{t + 1}" if j == 0 else None, ms=4)
        period = event_period_s(speeds, pmap.n_cyl)
        ax_d.plot(speeds, grid.delay_s[:, j] / period, styles[j % len(styles)], color="k", ms=4,
                  label=f"{pmap.load_key} = {load:g}")
    for j, load in enumerate(loads):  # the line styles' legend
        ax_c.plot([], [], styles[j % len(styles)], color="grey", label=f"{pmap.load_key} {load:g}")
    label_axes(ax_c, "speed [rpm]", "mixing tap", title="taps over speed (one style per load)", legend=7)
    label_axes(ax_d, "speed [rpm]", "sensor delay [events at exhaust BDC]",
               title=f"delay over speed (delay_s {1e3 * grid.delay_s.min():.1f}..{1e3 * grid.delay_s.max():.1f} ms)",
               legend=7)
    fig.suptitle(title or f"Parameter map: {pmap.shape[0]} speeds x {pmap.shape[1]} loads")
    fig.tight_layout()
    return fig


def drive_cycle_figure(time_s, speed_rpm, load, true_afr, estimates: dict, *, cylinder: int = 1,
                       holds=None, title=None):
    """Speed and load over a drive cycle (top), one cylinder's true A/F and its estimates
    (middle), and the largest relative error over the cylinders of each estimate (bottom).

    **Arguments:** ``true_afr``: (n_events, n_cyl); ``estimates``: ``{label: (n_events,
    n_cyl)}``; ``holds``: optional (n_events,) bool, shaded as the steady holds."""
    fig, (ax_op, ax_afr, ax_err) = plt.subplots(3, 1, figsize=(11, 8), sharex=True,
                                                gridspec_kw={"height_ratios": [1.2, 2, 1.4]})
    t = np.asarray(time_s, float)
    ax_op.plot(t, speed_rpm, color="k", lw=1)
    label_axes(ax_op, None, "speed [rpm]", title=title or "Drive cycle on the reference engine")
    ax_l = ax_op.twinx()
    ax_l.plot(t, load, color="tab:orange", lw=1)
    ax_l.set_ylabel("load: mean valve duration [deg CA]", color="tab:orange")
    ax_afr.plot(t, true_afr[:, cylinder - 1], color="k", lw=1.2, label=f"true, cylinder {cylinder}")
    true = np.asarray(true_afr, float)
    for name, est in estimates.items():
        ax_afr.plot(t, est[:, cylinder - 1], lw=0.9, label=name)
        ax_err.plot(t, 100 * np.max(np.abs(est - true) / true, axis=1), lw=0.8, label=name)
    label_axes(ax_afr, None, "A/F", legend=8)
    label_axes(ax_err, "time [s]", "max error over cylinders [%]", legend=8)
    ax_err.set_yscale("log")
    if holds is not None:
        h = np.asarray(holds, bool)
        for ax in (ax_op, ax_afr, ax_err):
            ax.fill_between(t, 0, 1, where=h, color="tab:green", alpha=0.08, transform=ax.get_xaxis_transform(),
                            lw=0)
    fig.tight_layout()
    return fig
