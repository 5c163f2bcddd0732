"""The review before deploying: one self-contained HTML file (figures embedded as PNG, nothing
fetched when it is opened) with the run's settings, the estimates table (the numbers of
``fit --json``), the history, the new policy's actions beside the logging policy's, the
importance weights, and with a budget the cost against B (needs matplotlib).

:func:`fit_payload` is ``fit --json``'s object; the report's estimates table is built from
it, so that both say the same numbers.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from typing import Any

import numpy as np
import pandas as pd

from .errors import MemoryLimitError, MissingExtraError, install_hint

#: how the tables print a number (the test reads them back at this precision)
DIGITS = 6
#: the columns of the estimates table, from each Estimate's dict
ESTIMATE_COLUMNS = ("ips", "ci_low", "ci_high", "snips", "ess", "max_weight", "n_rollouts",
                    "dr", "dr_ci_low", "dr_ci_high")
#: each estimate of fit --json's "estimates", as the table names its row
ROWS = {"logging": "logging policy (train, weights capped)",
        "new": "new policy (train, weights capped)",
        "holdout_logging": "logging policy (held out, uncapped)",
        "holdout_new": "new policy (held out, uncapped)",
        "greedy": "its argmax form (train, weights capped)",
        "holdout_greedy": "its argmax form (held out, uncapped)",
        "logging_cost": "cost, logging policy (train)",
        "new_cost": "cost, new policy (train)"}


def _as_dict(est) -> dict | None:
    return None if est is None else est.to_dict()


def fit_payload(opt) -> dict:
    """``fit --json``'s one object: the policy, the history, every estimate, the choice and
    the gate."""
    estimates: dict = {"logging": opt.logging_estimate_.to_dict(),
                       "new": opt.estimate_.to_dict()}
    if opt.constraints_:
        estimates.update(budgets=[dict(column=b.column, level=b.level, form=b.form,
                                       equality=b.equality) for b in opt.constraints_],
                         budget=opt.budget_level_,
                         logging_cost=_as_dict(opt.logging_cost_estimate_),
                         new_cost=_as_dict(opt.cost_estimate_))
    if opt.holdout_estimate_ is not None:
        estimates.update(holdout_logging=_as_dict(opt.logging_holdout_estimate_),
                         holdout_new=_as_dict(opt.holdout_estimate_))
    if opt.greedy_estimate_ is not None:
        estimates.update(greedy=opt.greedy_estimate_.to_dict(),
                         holdout_greedy=_as_dict(opt.greedy_holdout_estimate_))
    return {"policy": opt.policy_.to_dict(), "history": opt.history_.to_dict("records"),
            "estimates": estimates, "stop_reason": opt.stop_reason_,
            "selected_iteration": opt.selected_iteration_, "deployed": opt.deployed_,
            "gate": None if opt.gate_ is None else opt.gate_.to_dict()}


def number(value: Any) -> str:
    """A table cell: a number at :data:`DIGITS` significant digits, '-' for none."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.{DIGITS}g}"
    return str(value)


def estimates_table(estimates: dict) -> pd.DataFrame:
    """One row per estimate of ``estimates`` (fit --json's, or evaluate's one under "policy"),
    the columns that any of them fills."""
    rows = {ROWS.get(key, key): value for key, value in estimates.items()
            if isinstance(value, dict) and "ips" in value}
    frame = pd.DataFrame.from_dict(rows, orient="index")
    shown = [c for c in ESTIMATE_COLUMNS if c in frame
             and frame[c].map(lambda v: v is not None and not (isinstance(v, float)
                                                                and math.isnan(v))).any()]
    return frame[shown]


def _figure_uri(fig) -> str:
    """A matplotlib figure as a PNG data URI (and closed)."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=96, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _weights(policy, data) -> np.ndarray:
    """Each rollout's importance weight pi / pi_0 on the log (uncapped)."""
    loglik = data.rollout_sum(policy.log_prob(policy.design(data.design(False)), data.actions))
    return np.exp(loglik - data.logging_loglik)


def weights_figure(policy, data) -> tuple[Any, dict]:
    """The histogram of log10 w over the log, with the ESS and the largest weight."""
    import matplotlib.pyplot as plt

    w = _weights(policy, data)
    ess = float(w.sum() ** 2 / (w ** 2).sum()) if w.any() else 0.0
    summary = {"rollouts": int(w.size), "ESS": ess, "largest weight": float(w.max()),
               "rollouts with weight 0": int((w == 0).sum())}
    fig, ax = plt.subplots(figsize=(7, 3))
    positive = w[w > 0]
    if positive.size:
        ax.hist(np.log10(positive), bins=50, color="tab:blue")
    ax.set_xlabel("log10 importance weight pi / pi_0 (uncapped; weight-0 rollouts not drawn)")
    ax.set_ylabel("rollouts")
    ax.set_title(f"ESS {ess:.1f} of {w.size}, largest weight {w.max():.4g}", fontsize="medium")
    return fig, summary


def actions_figure(policy, data):
    """The new policy's action distribution over the log's contexts beside the logged one:
    per action for a discrete family, the density for a Gaussian."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3))
    phi = policy.design(data.design(False))
    if policy.discrete:
        k = policy.n_actions
        new = policy.probabilities(phi).mean(axis=0)
        logged = np.bincount(data.actions.astype(np.int64), minlength=k) / data.n_steps
        at = np.arange(k)
        ax.bar(at - 0.2, logged, width=0.4, label="logged actions (the logging policy)")
        ax.bar(at + 0.2, new, width=0.4, label="new policy (mean probability)")
        ax.set_xlabel("action")
        ax.set_ylabel("share of steps")
    else:
        grid = np.linspace(data.actions.min(), data.actions.max(), 200)
        mean, sigma = phi @ policy.theta, policy.sigma
        density = np.exp(-(grid[None, :] - mean[:, None]) ** 2 / (2 * sigma ** 2)).mean(axis=0)
        ax.hist(data.actions, bins=50, density=True, alpha=0.5,
                label="logged actions (the logging policy)")
        ax.plot(grid, density / (sigma * math.sqrt(2 * math.pi)), color="tab:orange",
                label="new policy (density over the log's contexts)")
        ax.set_xlabel("action")
        ax.set_ylabel("density")
    ax.legend(fontsize="small")
    return fig


def cost_figure(estimates: dict):
    """The cost estimates of the logging and the new policy, with their intervals, against B."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.6))
    for y, key in enumerate(("logging_cost", "new_cost")):
        est = estimates[key]
        ax.errorbar([est["ips"]], [y], xerr=[[est["ips"] - est["ci_low"]],
                                             [est["ci_high"] - est["ips"]]], fmt="o", capsize=4)
    ax.axvline(estimates["budget"], color="black", linestyle="--",
               label=f"budget B = {estimates['budget']:.4g}")
    ax.set_yticks([0, 1], ["logging policy", "new policy"])
    ax.set_xlabel("estimated cost per rollout (train, weights capped), 95% interval")
    ax.legend(fontsize="small")
    return fig


def _table(frame: pd.DataFrame) -> str:
    return frame.to_html(formatters={c: number for c in frame.columns}, border=0,
                         classes="numbers", escape=True)


def _pairs(values: dict) -> str:
    return _table(pd.DataFrame({"value": [number(v) for v in values.values()]},
                               index=list(values)))


def _settings(values: dict) -> str:
    """The settings as a grid of name = value (compact: a fit has some thirty)."""
    items = "".join(f"<div><b>{html.escape(str(k))}</b> {html.escape(number(v))}</div>"
                    for k, v in values.items())
    return f"<div class='settings'>{items}</div>"


STYLE = ("body{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}"
         "h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.8em;border-bottom:1px solid #ccc}"
         "table.numbers{border-collapse:collapse;font-size:.9em}"
         "table.numbers td,table.numbers th{padding:.25em .6em;text-align:right;"
         "border-bottom:1px solid #eee}img{max-width:100%}.note{color:#555}"
         ".settings{display:grid;grid-template-columns:repeat(3,1fr);gap:.2em 1.5em;"
         "font-size:.85em}.settings b{font-weight:600;margin-right:.4em}")


def review_data(logs: Any, policy, holdout_column: str | None = None):
    """The log in memory for the figures of actions and weights, read with ``policy``'s
    features; (None, why) when it does not fit in memory."""
    from .logs import LoggedData

    if isinstance(logs, LoggedData):
        return logs, None
    try:
        return LoggedData.from_parquet(logs, features=policy.features,
                                       holdout_column=holdout_column), None
    except MemoryLimitError as exc:
        return None, (f"The log does not fit in memory ({exc.what}): the figures of actions "
                      "and weights are left out.")


def write_report(out: str | os.PathLike, *, title: str, settings: dict, estimates: dict,
                 policy, data=None, note: str | None = None, gate: dict | None = None,
                 history: pd.DataFrame | None = None) -> None:
    """Write the report (atomically): the sections that the arguments give."""
    try:
        import matplotlib

        matplotlib.use("Agg")
    except ImportError:
        raise MissingExtraError("the report needs matplotlib: "
                                f"{install_hint('plot', 'matplotlib')}") from None
    parts = [f"<h1>{html.escape(title)}</h1>", "<h2>Settings</h2>", _settings(settings),
             "<h2>Estimates</h2>", "<p class='note'>Train estimates cap the weights at the "
             "fit's cap; held-out estimates do not. 95% intervals.</p>",
             _table(estimates_table(estimates))]
    if gate is not None:
        parts += ["<h2>Deploy gate</h2>", _pairs(gate)]
    if history is not None:
        from .plot import plot_history

        parts += ["<h2>History</h2>", _image(plot_history(history).figure, "history")]
    if data is not None:
        fig, summary = weights_figure(policy, data)
        parts += ["<h2>Actions</h2>", _image(actions_figure(policy, data), "actions"),
                  "<h2>Importance weights on the log</h2>", _image(fig, "weights"),
                  _pairs(summary)]
    elif note:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")
    if "budget" in estimates and estimates.get("new_cost"):
        parts += ["<h2>Budget</h2>", _image(cost_figure(estimates), "cost")]
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")
    from ._atomic import write_text

    write_text(out, page)


def _image(fig, name: str) -> str:
    return f"<img alt='{name}' src='{_figure_uri(fig)}'>"
