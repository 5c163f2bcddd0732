"""A figure of a fit's history: training and held-out estimates per iteration with their 95%
intervals, the ESS on a second axis, the selected iterate marked (needs matplotlib)."""

from __future__ import annotations

import os

import numpy as np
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


#: the columns a history must have to be drawn, and those that, present, must be numbers
REQUIRED = ("iteration", "ips", "ess")
NUMERIC = ("iteration", "ips", "ci_low", "ci_high", "ess", "holdout_ips", "holdout_ci_low",
           "holdout_ci_high", "holdout_ess")


def read_history(history_csv: str | os.PathLike) -> pd.DataFrame:
    """A history CSV that ``fit`` wrote, checked: the columns the figure needs, numbers where
    numbers belong, at least one row, ``selected`` True or False. Anything else is one
    :class:`~ipower_cvx.errors.LogValidationError` naming the column and the first bad row."""
    from .errors import LogReadError, LogValidationError

    try:
        frame = pd.read_csv(history_csv)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise LogReadError(f"{history_csv}: not a history CSV ({str(exc).strip()[:80]})") from None
    for column in REQUIRED:
        if column not in frame:
            raise LogValidationError(column, f"missing: {history_csv} is not a fit's history "
                                     "(fit --history writes one)")
    if frame.empty:
        raise LogValidationError("*", f"{history_csv} holds no row: nothing to draw")
    for column in (c for c in NUMERIC if c in frame):
        values = pd.to_numeric(frame[column], errors="coerce")
        bad = values.isna() & frame[column].notna()
        if bad.any():
            raise LogValidationError(column, "must be numeric", int(bad.sum()),
                                     int(np.flatnonzero(bad.to_numpy())[0]))
        frame[column] = values
    if "selected" in frame:
        words = frame["selected"].astype(str).str.strip().str.lower()
        known = words.isin(["true", "false", "1", "0"])
        if not known.all():
            raise LogValidationError("selected", "must be True or False", int((~known).sum()),
                                     int(np.flatnonzero(~known.to_numpy())[0]))
        frame["selected"] = words.isin(["true", "1"])
    return frame


def save_history_plot(history_csv: str | os.PathLike, out: str | os.PathLike) -> None:
    """Read a history CSV (checked by :func:`read_history`) and write its figure to ``out``
    (atomically)."""
    from ._atomic import atomic_path

    ax = plot_history(read_history(history_csv))
    with atomic_path(out) as tmp:
        ax.figure.savefig(tmp, dpi=120, bbox_inches="tight", format=os.path.splitext(str(out))[1][1:] or "png")
