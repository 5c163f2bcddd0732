"""A figure of a fit's history: training and held-out estimates per iteration with their 95%
intervals, the ESS on a second axis, the selected iterate marked (needs matplotlib)."""

from __future__ import annotations

import os

import pandas as pd

from .errors import MissingExtraError


def plot_history(history: pd.DataFrame, ax=None, truth=None):
    """Draw ``history`` (``IPower.history_``, or its CSV read back) on ``ax`` (a new figure by
    default) and return the axes. ``truth``: optional true values per iteration (a simulator's),
    drawn on the same axes."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError("plots need matplotlib: pip install 'ipower-cvx[plot]'") from None
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4))
    t = history["iteration"]
    series = [("ips", "ci_low", "ci_high", "train IPS (capped)", "tab:blue")]
    if "holdout_ips" in history:
        series.append(("holdout_ips", "holdout_ci_low", "holdout_ci_high",
                       "held-out IPS (uncapped)", "tab:orange"))
    for mean, low, high, label, colour in series:
        ax.plot(t, history[mean], marker="o", color=colour, label=label)
        if low in history:
            ax.fill_between(t, history[low], history[high], color=colour, alpha=0.2)
    if truth is not None:
        ax.plot(t, truth, color="black", linestyle="--", label="true value")
    if "selected" in history and history["selected"].any():
        chosen = history.loc[history["selected"].astype(bool), "iteration"].iloc[0]
        ax.axvline(chosen, color="grey", linestyle=":", label=f"selected iterate {chosen}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("estimated value")
    ess = ax.twinx()
    ess.plot(t, history["ess"], color="tab:green", alpha=0.6, label="train ESS")
    if "holdout_ess" in history:
        ess.plot(t, history["holdout_ess"], color="tab:red", alpha=0.6, label="held-out ESS")
    ess.set_ylabel("effective sample size")
    lines, labels = ax.get_legend_handles_labels()
    more, more_labels = ess.get_legend_handles_labels()
    ax.legend(lines + more, labels + more_labels, fontsize="small", loc="best")
    return ax


def save_history_plot(history_csv: str | os.PathLike, out: str | os.PathLike) -> None:
    """Read a history CSV and write its figure to ``out`` (atomically)."""
    from ._atomic import atomic_path

    ax = plot_history(pd.read_csv(history_csv))
    with atomic_path(out) as tmp:
        ax.figure.savefig(tmp, dpi=120, bbox_inches="tight", format=os.path.splitext(str(out))[1][1:] or "png")
