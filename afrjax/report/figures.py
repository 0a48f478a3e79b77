"""Figures (matplotlib, Agg): each readable on its own, with title, units and legend."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def label_axes(ax, xlabel=None, ylabel=None, *, title=None, legend=None, zero_line: bool = False):
    """Finish a panel: a zero line (residual panels), axis labels, title, legend (``legend``:
    its font size, or ``True`` for the default), light grid."""
    if zero_line:
        ax.axhline(0, color="k", lw=0.5)
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if legend:
        ax.legend(**({} if legend is True else {"fontsize": legend}))
    ax.grid(alpha=0.3)


def airflow_fit_figure(d, measured, coeffs, *, true=None, label="bench points", title=None):
    """Air mass flow against valve duration with the fitted cubic (the paper's Fig. 4)."""
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(6.5, 6), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1.2]})
    grid = np.linspace(min(d), max(d), 300)
    ax.plot(d, measured, "o", label=label)
    ax.plot(grid, np.polyval(coeffs, grid), "-", label="least-squares cubic")
    if true is not None:
        ax.plot(d, true, "k:", lw=1, label="engine's true curve")
    ax.set_ylabel("air mass flow [kg/h]")
    ax.set_title(title or "Air mass flow against intake-valve open duration")
    ax.legend()
    ax.grid(alpha=0.3)
    rel = 100 * (np.polyval(coeffs, d) - measured) / measured
    ax_err.bar(d, rel, width=(max(d) - min(d)) / len(d) * 0.6)
    label_axes(ax_err, "intake-valve open duration [deg CA]", "fit error [%]", zero_line=True)
    fig.tight_layout()
    return fig


def estimation_figure(time_s, afr_true, estimates: dict, firing_order, *, ivo=None, title=None):
    """Per cylinder: true and estimated A/F over time (the paper's Fig. 5).

    ``afr_true``: (n_events, n_cyl) true A/F of each cylinder (latest cycle), cylinder order;
    ``estimates``: label -> (n_events, n_cyl); ``ivo``: optional (n_events, n_cyl) durations.
    """
    n_cyl = afr_true.shape[1]
    rows = n_cyl + (1 if ivo is not None else 0)
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.9 * rows + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    i0 = 0
    if ivo is not None:
        for c in range(n_cyl):
            axes[0].plot(time_s, ivo[:, c], label=f"#{c + 1}")
        axes[0].set_ylabel("IVO duration\n[deg CA]")
        axes[0].legend(ncol=n_cyl, fontsize=8, loc="upper right")
        axes[0].set_title(title or "Individual-cylinder A/F: true and estimated")
        i0 = 1
    styles = ["-", "--", "-.", ":"]
    for c in range(n_cyl):
        ax = axes[i0 + c]
        ax.plot(time_s, afr_true[:, c], "k-", lw=1.2, label="true")
        for j, (label, est) in enumerate(estimates.items()):
            ax.plot(time_s, est[:, c], styles[j % 4], lw=1, label=label)
        ax.set_ylabel(f"cyl. #{c + 1}\nA/F [-]")
        ax.grid(alpha=0.3)
        if c == 0:
            ax.legend(ncol=1 + len(estimates), fontsize=8, loc="upper right")
    if ivo is None:
        axes[0].set_title(title or "Individual-cylinder A/F: true and estimated")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def close(fig) -> None:
    plt.close(fig)


def model_fit_figure(time_s, measured, predicted, *, title, sets=None, max_time_s=None):
    """A sensor trace against the identified model's prediction, with the residual."""
    sel = slice(None) if max_time_s is None else np.asarray(time_s) <= max_time_s
    t, y, yh = np.asarray(time_s)[sel], np.asarray(measured)[sel], np.asarray(predicted)[sel]
    fig, (ax, ax_r) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1.2]})
    ax.plot(t, y, ".", ms=2.5, label="sensor (measured)")
    ax.plot(t, yh, "-", lw=1, label="identified event model")
    if sets is not None:
        s = np.asarray(sets)[sel]
        for k in np.nonzero(np.diff(s))[0]:
            ax.axvline(t[k + 1], color="0.8", lw=0.6, zorder=0)
    ax.set_ylabel("A/F [-]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax_r.plot(t, y - yh, ".", ms=2)
    label_axes(ax_r, "time [s]", "residual [A/F]", zero_line=True)
    fig.tight_layout()
    return fig
