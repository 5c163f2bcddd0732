"""A figure of a fit's history: every candidate form's estimates per iteration with their 95%
intervals, the logging policy's value they are compared with, the selected (iteration, form) at
its own value, the ESS from 0 and, below, each constraint's value against its level, under its
own label (a budget's cost against B; needs matplotlib)."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from .errors import MissingExtraError, ParameterError, install_hint


#: (estimate, interval's ends, label, colour) of each series the estimates panel may draw
SERIES = (("ips", "ci_low", "ci_high", "train IPS (weights capped)", "tab:blue"),
          ("holdout_ips", "holdout_ci_low", "holdout_ci_high", "held-out IPS (uncapped)",
           "tab:orange"),
          ("holdout_greedy_ips", "holdout_greedy_ci_low", "holdout_greedy_ci_high",
           "held-out IPS of the argmax form (uncapped)", "tab:purple"))
#: (column, label, colour) of the logging policy's values, drawn level across the iterations
LOGGING = (("logging_ips", "logging policy (train)", "tab:blue"),
           ("holdout_logging_ips", "logging policy (held out)", "tab:orange"))
#: the column that holds each form's held-out value (what the selected marker sits on)
FORM_VALUE = {"stochastic": "holdout_ips", "greedy": "holdout_greedy_ips"}


def require_matplotlib(what: str) -> None:
    """Before any work: matplotlib is installed (``what`` names what needs it)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise MissingExtraError(f"{what} needs matplotlib: {install_hint('plot', 'matplotlib')}"
                                ) from None


def check_figure_path(path: str | os.PathLike) -> None:
    """Before any work: ``path``'s suffix is a format matplotlib writes (png, pdf, svg...)."""
    require_matplotlib("a figure")
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    suffix = os.path.splitext(str(path))[1].lstrip(".").lower()
    if suffix not in formats:
        raise ParameterError(f"--out {path}: a figure's format is its suffix, one of "
                             f"{', '.join(sorted(formats))}; not {'.' + suffix if suffix else 'none'}")


def selected_point(history: pd.DataFrame) -> tuple[int, str, float] | None:
    """(iteration, form, value) of the selected iterate: its form's held-out IPS where there is
    a holdout, else its training IPS; None when nothing is marked selected."""
    if "selected" not in history or not history["selected"].astype(bool).any():
        return None
    row = history.loc[history["selected"].astype(bool)].iloc[0]
    form = row.get("selected_form") if isinstance(row.get("selected_form"), str) else ""
    form = form or "stochastic"
    column = FORM_VALUE[form] if FORM_VALUE[form] in history else "ips"
    return int(row["iteration"]), form, float(row[column])


def plot_history(history: pd.DataFrame, ax=None, truth=None):
    """Draw ``history`` (``IPower.history_``, or its CSV read back) and return the estimates'
    axes: every candidate form's estimate with its 95% interval (train capped, held out
    uncapped; the argmax form's where it was a candidate), the logging policy's value on each
    part (dotted; histories from before it was recorded have none), the selected (iteration, form)
    marked at its own value, and below, the ESS on an axis from 0 and, with a budget, the
    cost against B. ``ax``: draw the estimates alone on these axes; ``truth``: optional true
    values per iteration (a simulator's)."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError(f"plots need matplotlib: {install_hint('plot', 'matplotlib')}"
                                ) from None
    drawn = constraint_panels(history)
    below: list = []
    if ax is None:
        rows = 2 + len(drawn)
        _, axes = plt.subplots(rows, 1, figsize=(7, 2.6 * rows + 1), sharex=True,
                               gridspec_kw={"height_ratios": [2] + [1] * (rows - 1)})
        ax, below = axes[0], list(axes[1:])
    t = history["iteration"]
    for mean, low, high, label, colour in SERIES:
        if mean not in history:
            continue
        ax.plot(t, history[mean], marker="o", color=colour, label=label)
        if low in history and high in history:
            ax.fill_between(t, history[low], history[high], color=colour, alpha=0.15)
    for column, label, colour in LOGGING:
        if column in history and history[column].notna().any():
            ax.axhline(float(history[column].dropna().iloc[0]), color=colour, linestyle=":",
                       label=label)
    if truth is not None:
        ax.plot(t, truth, color="black", linestyle="--", label="true value")
    chosen = selected_point(history)
    if chosen is not None:
        iteration, form, value = chosen
        ax.plot([iteration], [value], marker="*", markersize=16, color="crimson",
                linestyle="none", label=f"selected: iterate {iteration}, {form} form")
    ax.set_ylabel("estimated value")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1))  # off the lines
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations
    if not below:  # the caller's axes: the estimates alone
        ax.set_xlabel("iteration")
        return ax
    ess = below[0]
    ess.plot(t, history["ess"], marker=".", color="tab:green", label="train ESS")
    if "holdout_ess" in history:
        ess.plot(t, history["holdout_ess"], marker=".", color="tab:red", label="held-out ESS")
    counts = [history[c] for c in ("ess", "holdout_ess") if c in history]
    ess.set_ylim(0, 1.05 * float(np.nanmax(np.concatenate(counts))) or 1.0)  # a count: from 0
    ess.set_ylabel("effective sample size")
    ess.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1))
    for panel, (column, level_column, label) in zip(below[1:], drawn):
        is_cost = column == "cost" or column.startswith("cost_")  # a budget's: as named before
        panel.plot(t, history[column], marker=".", color="tab:brown",
                   label="train cost estimate (uncapped)" if is_cost
                   else f"train estimate of {label} (weights capped)")
        level = float(history[level_column].dropna().iloc[-1])  # the start's row has none
        panel.axhline(level, color="black", linestyle="--",
                      label=f"budget B = {level:.4g}" if is_cost else f"level = {level:.4g}")
        panel.set_ylabel("cost per rollout" if is_cost else label)
        panel.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1))
    below[-1].set_xlabel("iteration")
    return ax


def constraint_panels(history: pd.DataFrame) -> list[tuple[str, str, str]]:
    """(value column, level column, label) of each constraint the history holds: as the fit
    named them (``history.attrs["panels"]``), or, for a CSV read back, found by name: a
    budget's ``cost`` beside ``budget``, and any ``NAME`` beside ``level_NAME``."""
    named = [p for p in history.attrs.get("panels", ()) if p[0] in history and p[1] in history]
    if named:
        return [tuple(p) for p in named]  # type: ignore[misc]
    found = [("cost", "budget", "cost per rollout")] if {"cost", "budget"} <= set(history) \
        else []
    found += [(c[len("level_"):], c, c[len("level_"):]) for c in history
              if c.startswith("level_") and c[len("level_"):] in history]
    return [p for p in found if history[p[1]].notna().any()]


#: the columns a history must have to be drawn, and those that, present, must be numbers
REQUIRED = ("iteration", "ips", "ess")
NUMERIC = ("iteration", "ips", "ci_low", "ci_high", "ess", "holdout_ips", "holdout_ci_low",
           "holdout_ci_high", "holdout_ess", "holdout_greedy_ips", "holdout_greedy_ci_low",
           "holdout_greedy_ci_high", "cost", "budget", "logging_ips", "holdout_logging_ips")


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
    if "selected_form" in frame:
        forms = frame["selected_form"].fillna("").astype(str)
        known = forms.isin(["", *FORM_VALUE])
        if not known.all():
            raise LogValidationError("selected_form", "must be stochastic, greedy or empty",
                                     int((~known).sum()), int(np.flatnonzero(~known.to_numpy())[0]))
        frame["selected_form"] = forms
    return frame


def save_history_plot(history_csv: str | os.PathLike, out: str | os.PathLike) -> None:
    """Read a history CSV (checked by :func:`read_history`) and write its figure to ``out``
    (atomically)."""
    from ._atomic import atomic_path

    ax = plot_history(read_history(history_csv))
    with atomic_path(out) as tmp:
        ax.figure.savefig(tmp, dpi=120, bbox_inches="tight", format=os.path.splitext(str(out))[1][1:] or "png")
