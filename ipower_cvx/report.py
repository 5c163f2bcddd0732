"""The review before deploying: one self-contained HTML file (figures embedded as PNG, nothing
fetched when it is opened) that opens with the decision (what was learned, its gain over the
logging policy with a paired interval, the gate's verdict, the form deployed), then the
estimates, the settings the user chose (the rest folded), the history, the policy's actions
beside the logging policy's, the importance weights and, with a budget, the cost against B
(needs matplotlib).

:func:`fit_payload` is ``fit --json``'s object; the report's estimates table is built from
it, so that both say the same numbers. :func:`fit_review` and :func:`policy_review` gather a
fit's and a saved policy's review, :func:`write_report` writes either.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from .errors import MemoryLimitError, MissingExtraError, install_hint

#: how the tables print a number (the test reads them back at this precision)
DIGITS = 4
#: the columns of the estimates table, from each Estimate's dict, and their headers
ESTIMATE_COLUMNS = {"ips": "IPS", "ci_low": "95% low", "ci_high": "95% high", "snips": "SNIPS",
                    "ess": "ESS", "max_weight": "largest weight", "n_rollouts": "rollouts",
                    "dr": "DR", "dr_ci_low": "DR 95% low", "dr_ci_high": "DR 95% high"}
#: each estimate of fit --json's "estimates", as the table names its row
ROWS = {"logging": "logging policy (train, weights capped)",
        "new": "new policy (train, weights capped)",
        "holdout_logging": "logging policy (held out, uncapped)",
        "holdout_new": "new policy (held out, uncapped)",
        "greedy": "its argmax form (train, weights capped)",
        "holdout_greedy": "its argmax form (held out, uncapped)",
        "logging_cost": "cost, logging policy (train, uncapped)",
        "new_cost": "cost, new policy (train, uncapped)"}
#: the rows' names when the argmax form is what was deployed: "new" is it, "greedy" repeats it
GREEDY_ROWS = {**ROWS, "new": "new policy, argmax form (train, weights capped)",
               "holdout_new": "new policy, argmax form (held out, uncapped)"}
#: the gate's fields, as its table names them
GATE_FIELDS = {"passed": "passed", "delta": "delta (1 - confidence)",
               "value_lower": "new policy's value, lower bound",
               "logging_upper": "logging policy's value, upper bound",
               "n_rollouts": "safety rollouts"}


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


def _signed(value: float) -> str:
    return ("+" if value >= 0 else "") + number(value)


def estimates_table(estimates: dict, deployed: str | None = None) -> pd.DataFrame:
    """One row per estimate of ``estimates`` (fit --json's, or a review's own), the columns
    that any of them fills, under :data:`ESTIMATE_COLUMNS`' headers. When the argmax form was
    deployed its rows are the new policy's, once (:data:`GREEDY_ROWS`)."""
    names = GREEDY_ROWS if deployed == "greedy" else ROWS
    skipped = {"greedy", "holdout_greedy"} if deployed == "greedy" else set()
    rows = {names.get(key, key): value for key, value in estimates.items()
            if isinstance(value, dict) and "ips" in value and key not in skipped}
    frame = pd.DataFrame.from_dict(rows, orient="index")
    shown = [c for c in ESTIMATE_COLUMNS if c in frame
             and frame[c].map(lambda v: v is not None and not (isinstance(v, float)
                                                                and math.isnan(v))).any()]
    return frame[shown].rename(columns=ESTIMATE_COLUMNS)


def gate_table(gate: dict) -> dict:
    """The gate's verdict and bounds under readable names, one line per budget's bound."""
    rows = {GATE_FIELDS[k]: gate[k] for k in GATE_FIELDS}
    for cost in gate.get("costs", []):
        rows[f"cost '{cost['column']}', upper bound"] = cost["cost_upper"]
        rows[f"cost '{cost['column']}', budget B"] = cost["budget"]
    return rows


def _figure_uri(fig) -> str:
    """A matplotlib figure as a PNG data URI (and closed)."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=96, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def weights_figure(policy, data, rows: str) -> tuple[Any, dict]:
    """The histogram of log10 w over ``data`` (``rows`` names which rollouts they are), with
    the ESS and the largest weight (uncapped)."""
    import matplotlib.pyplot as plt

    from .evaluation import log_weights

    w = np.exp(log_weights(policy, data))
    ess = float(w.sum() ** 2 / (w ** 2).sum()) if w.any() else 0.0
    summary = {"rollouts": int(w.size), "ESS": ess, "largest weight": float(w.max()),
               "rollouts with weight 0": int((w == 0).sum())}
    fig, ax = plt.subplots(figsize=(7, 3))
    positive = w[w > 0]
    if positive.size:
        ax.hist(np.log10(positive), bins=50, color="tab:blue")
    ax.set_xlabel("log10 importance weight pi / pi_0 (uncapped; weight-0 rollouts not drawn)")
    ax.set_ylabel("rollouts")
    ax.set_title(f"{rows}: ESS {number(ess)} of {w.size}, largest weight {number(w.max())}",
                 fontsize="medium")
    return fig, summary


def actions_figure(policy, data):
    """The policy's action distribution over the log's contexts beside the logged one:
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
    else:  # the family's own density, averaged over the log's contexts
        grid = np.linspace(data.actions.min(), data.actions.max(), 200)
        density = [float(np.exp(policy.log_prob(phi, np.full(phi.shape[0], a))).mean())
                   for a in grid]
        ax.hist(data.actions, bins=50, density=True, alpha=0.5,
                label="logged actions (the logging policy)")
        ax.plot(grid, density, color="tab:orange",
                label="new policy (density over the log's contexts)")
        ax.set_xlabel("action")
        ax.set_ylabel("density")
    ax.set_title(f"every step of the log ({data.n_steps} steps)", fontsize="medium")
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
               label=f"budget B = {number(estimates['budget'])}")
    ax.set_yticks([0, 1], ["logging policy", "new policy"])
    ax.set_xlabel("estimated cost per rollout (train, uncapped), 95% interval")
    ax.legend(fontsize="small")
    return fig


# ------------------------------------------------------------------ what a review holds
@dataclass
class Review:
    """What one report shows, gathered by :func:`fit_review` or :func:`policy_review`."""

    title: str
    #: the opening: (what, the finding), in order
    decision: list[tuple[str, str]]
    estimates: pd.DataFrame
    #: what the estimates' rows are (capped or not, which rollouts)
    estimates_note: str
    #: the settings the user chose, and (folded) all the others
    chosen: dict
    others: dict
    policy: Any
    #: the log in memory for the figures, the rollouts the weights figure is on, and why not
    data: Any = None
    weights_part: np.ndarray | None = None
    weights_rows: str = "all rollouts of the log"
    note: str | None = None
    gate: dict | None = None
    history: pd.DataFrame | None = None
    #: fit --json's estimates, for the cost figure (with a budget)
    budget_estimates: dict = field(default_factory=dict)


def _family(policy) -> str:
    """'a softmax policy over 5 actions (25 parameters, features x_0, x_1)'."""
    over = f" over {policy.n_actions} actions" if policy.discrete else ""
    names = list(policy.features)
    shown = ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
    return f"a {policy.family} policy{over} ({policy.n_params} parameters; features {shown})"


def _form(policy) -> str:
    if policy.greedy:
        return ("greedy: each context gets its most probable action (the next log will say "
                "nothing of the others)")
    return "stochastic: actions are sampled (the next log keeps exploring)"


def _gain_line(gain, new: dict | None, logging: dict | None, rows: str, caveat: str = ""
               ) -> str:
    """'+0.2587 [+0.1836, +0.3339] on 1489 held-out rollouts, ...': the gain with its paired
    interval, or the difference of the two estimates when the rows were not in memory."""
    if new is None or logging is None:
        return "-"
    if gain is not None:
        text = (f"{_signed(gain.gain)} [{_signed(gain.ci_low)}, {_signed(gain.ci_high)}] on "
                f"{gain.n_rollouts} {rows} (paired 95% interval)")
    else:
        text = (f"{_signed(new['ips'] - logging['ips'])} on {logging['n_rollouts']} {rows} "
                "(the log did not fit in memory: no paired interval)")
    text += f": {number(new['ips'])} against {number(logging['ips'])}"
    return f"{text}; {caveat}" if caveat else text


def _settings_of(opt, read: dict, typed: set[str] | None) -> tuple[dict, dict]:
    """The settings the user chose, and the others: the estimator's parameters with ``read``
    (how the log was read, where the estimator does not hold it) in place of its own.
    ``typed``: the names the command line gave; None (Python): those away from their
    defaults."""
    from .params import PARAMS

    def shown(v):
        return v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)

    values = {k: v for k, v in opt.get_params().items() if k != "callback"}
    values.update(read)
    chosen: dict[str, Any] = {}
    others: dict[str, Any] = {}
    for name, value in values.items():
        if typed is not None:
            same = name not in typed
        else:
            default = PARAMS[name].default if name in PARAMS else None
            try:
                same = bool(value == default) or (value in ((), []) and default in ((), []))
            except (TypeError, ValueError):
                same = value is default
        (others if same else chosen)[name] = shown(value)
    return chosen, others


def fit_review(opt, logs_name: str, data=None, note: str | None = None,
               command: str | None = None, read: dict | None = None,
               typed: set[str] | None = None) -> Review:
    """A fitted :class:`~ipower_cvx.IPower`'s review. ``data``: the log in memory (None: the
    figures are left out, ``note`` says why); ``command``: the command line that ran it,
    ``typed`` the settings it named, ``read`` how it read the log (see
    :func:`_settings_of`)."""
    from .evaluation import gain, held_out_part

    payload = fit_payload(opt)
    estimates = payload["estimates"]
    held, caveat = opt.holdout_estimate_ is not None, ""
    part = (held_out_part(data, opt.split_) if held and data is not None else None)
    if held:
        rows, measured = "held-out rollouts, uncapped", (
            None if data is None else gain(opt.policy_, data, part, "holdout"))
        new, logging = estimates["holdout_new"], estimates["holdout_logging"]
        if opt.select == "holdout" or opt.stop_on_holdout:
            caveat = ("optimistic: the iterate was chosen on these rollouts (--safety DELTA "
                      "keeps a part that the gate alone sees)")
    else:
        rows = "training rollouts, " + ("uncapped" if opt.cap is None else
                                        f"weights capped at {number(opt.cap)}")
        caveat = ("optimistic: the fit chose the policy on these rollouts (--holdout F gives "
                  "an unbiased gain)")
        measured = None if data is None else gain(opt.policy_, data, None, "all", opt.cap)
        new, logging = estimates["new"], estimates["logging"]
    decision = [("learned", f"{_family(opt.policy_)}, from "
                            f"{opt.logging_estimate_.n_rollouts} training rollouts"),
                ("selected", f"iterate {opt.selected_iteration_}: {opt.selection_} (stopped: "
                             f"{opt.stop_reason_})"),
                ("gain over the logging policy", _gain_line(measured, new, logging, rows, caveat)),
                ("deployed form", _form(opt.policy_))]
    if opt.gate_ is not None:
        verdict = "passed" if opt.gate_.passed else "FAILED: no policy file written"
        decision.append(("safety gate", f"{verdict}: {opt.gate_.describe()}"))
    else:
        decision.append(("safety gate", "not run (--safety DELTA runs it on a part of its own)"))
    if opt.constraints_ and estimates.get("new_cost"):
        cost, base = estimates["new_cost"], estimates["logging_cost"]
        decision.append(("cost", f"{number(cost['ips'])} [{number(cost['ci_low'])}, "
                                 f"{number(cost['ci_high'])}] per rollout against B = "
                                 f"{number(estimates['budget'])} (logging policy: "
                                 f"{number(base['ips'])}; train, uncapped)"))
    chosen, others = _settings_of(opt, read or {}, typed)
    chosen = {"command": command, **chosen} if command else {"logs": logs_name, **chosen}
    cap = "uncapped" if opt.cap is None else f"capped at {number(opt.cap)}"
    note_text = (f"Train estimates have their weights {cap}; held-out ones are uncapped. "
                 "95% intervals." if held else
                 f"On the training rollouts, weights {cap}: nothing was held out. 95% intervals.")
    return Review(title=f"ipower-cvx fit of {os.path.basename(str(logs_name).rstrip('/'))}",
                  decision=decision, estimates=estimates_table(estimates, opt.deployed_),
                  estimates_note=note_text, chosen=chosen, others=others, policy=opt.policy_,
                  data=data, weights_part=part,
                  weights_rows="the held-out rollouts" if part is not None else
                  "all rollouts of the log", note=note, gate=payload["gate"], history=opt.history_,
                  budget_estimates=estimates if opt.constraints_ else {})


def policy_review(policy, logs_name: str, data, cap: float | None = None,
                  holdout: float | None = None, seed: int = 0,
                  holdout_column: str | None = None, history: pd.DataFrame | None = None,
                  policy_name: str = "the policy") -> Review:
    """A saved policy's review on a log in memory: its estimate beside the logging policy's on
    the same rollouts (all of them, or the held-out part of a fit's split), the gain, the
    figures."""
    from .estimators import OffPolicyEstimator
    from .evaluation import gain, held_out_part
    from .split import Split

    part, name = None, "the rollouts"
    if holdout is not None or holdout_column is not None:
        part = held_out_part(data, Split(holdout=holdout or 0.0, seed=seed,
                                         column=holdout_column))
        if not part.any():
            from .errors import ParameterError

            raise ParameterError("the held-out part of the split is empty")
        name = "the held-out rollouts"
    on = data if part is None else data.select(part)
    estimator = OffPolicyEstimator(on, policy)
    est, base = estimator.estimate_of(policy, cap), estimator.logging_estimate(cap)
    capped = "uncapped" if cap is None else f"weights capped at {number(cap)}"
    labels = {"logging": f"logging policy ({name}, {capped})",
              "new": f"{policy_name} ({name}, {capped})"}
    table = estimates_table({labels["logging"]: base.to_dict(), labels["new"]: est.to_dict()})
    measured = gain(policy, data, part, "holdout" if part is not None else "all", cap)
    decision = [("policy", f"{_family(policy)}: {policy_name}"),
                ("gain over the logging policy",
                 _gain_line(measured, est.to_dict(), base.to_dict(), f"{name[4:]}, {capped}")),
                ("form", _form(policy))]
    chosen = {"policy": policy_name, "logs": logs_name, "cap": cap, "holdout": holdout,
              "seed": seed if holdout is not None else None, "holdout column": holdout_column}
    chosen = {k: v for k, v in chosen.items() if v is not None}
    note = (f"Both rows are on the same {on.n_rollouts} rollouts ({name}), {capped}. "
            "95% intervals.")
    return Review(title=f"ipower-cvx report of {policy_name}", decision=decision,
                  estimates=table, estimates_note=note, chosen=chosen, others={},
                  policy=policy, data=data, weights_part=part,
                  weights_rows=name if part is not None else "all rollouts of the log",
                  history=history)


# ------------------------------------------------------------------ the page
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


def _decision(rows: list[tuple[str, str]]) -> str:
    items = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
                    for k, v in rows)
    return f"<table class='decision'>{items}</table>"


STYLE = ("body{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}"
         "h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.8em;border-bottom:1px solid #ccc}"
         "table.numbers{border-collapse:collapse;font-size:.9em}"
         "table.numbers td,table.numbers th{padding:.25em .6em;text-align:right;"
         "border-bottom:1px solid #eee}img{max-width:100%}.note{color:#555}"
         "table.decision{border-collapse:collapse;background:#f5f7fa;width:100%}"
         "table.decision th{text-align:left;vertical-align:top;padding:.4em .8em;"
         "white-space:nowrap}table.decision td{padding:.4em .8em}"
         ".settings{display:grid;grid-template-columns:repeat(3,1fr);gap:.2em 1.5em;"
         "font-size:.85em}.settings b{font-weight:600;margin-right:.4em}"
         "code{font-size:.85em;word-break:break-all}summary{cursor:pointer;margin:.6em 0}")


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


def write_report(out: str | os.PathLike, review: Review) -> None:
    """Write ``review``'s page (atomically)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
    except ImportError:
        raise MissingExtraError("the report needs matplotlib: "
                                f"{install_hint('plot', 'matplotlib')}") from None
    chosen = dict(review.chosen)
    command = chosen.pop("command", None)
    parts = [f"<h1>{html.escape(review.title)}</h1>", "<h2>Decision</h2>",
             _decision(review.decision), "<h2>Estimates</h2>",
             f"<p class='note'>{html.escape(review.estimates_note)}</p>",
             _table(review.estimates)]
    if review.gate is not None:
        parts += ["<h2>Deploy gate</h2>", _pairs(gate_table(review.gate))]
    parts.append("<h2>Settings</h2>")
    if command:
        parts.append(f"<p>Run as <code>{html.escape(command)}</code></p>")
    parts.append(_settings(chosen))
    if review.others:
        parts += ["<details><summary>The other settings</summary>",
                  _settings(review.others), "</details>"]
    if review.history is not None:
        from .plot import plot_history

        parts += ["<h2>History</h2>", _image(plot_history(review.history).figure, "history")]
    if review.data is not None:
        on = (review.data if review.weights_part is None
              else review.data.select(review.weights_part))
        fig, summary = weights_figure(review.policy, on, review.weights_rows)
        parts += ["<h2>Actions</h2>", _image(actions_figure(review.policy, review.data),
                                             "actions"),
                  f"<h2>Importance weights on {html.escape(review.weights_rows)}</h2>",
                  _image(fig, "weights"), _pairs(summary)]
    elif review.note:
        parts.append(f"<p class='note'>{html.escape(review.note)}</p>")
    if review.budget_estimates.get("new_cost"):
        parts += ["<h2>Budget</h2>", _image(cost_figure(review.budget_estimates), "cost")]
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'>"
            f"<title>{html.escape(review.title)}</title><style>{STYLE}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")
    from ._atomic import write_text

    write_text(out, page)


def _image(fig, name: str) -> str:
    return f"<img alt='{name}' src='{_figure_uri(fig)}'>"
