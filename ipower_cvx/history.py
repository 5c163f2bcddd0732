"""The history of a fit: one row per iterate, its columns declared once.

:class:`HistoryRow` is what the outer loop writes, the command line's table prints, ``--json``
and the CSV carry, the plot draws and the selection reads. Each field says, in its metadata,
the group it belongs to (a column appears only when its group applies: a budget's ``cost`` only
with a budget) and how the live table shows it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import pandas as pd

_NAN = float("nan")
_META = "meta"

#: the groups of optional columns: present when the fit has what they measure
BUDGET, REWARD_MODEL, HELD_OUT, HELD_OUT_DR, GREEDY = ("budget", "reward_model", "held_out",
                                                      "held_out_dr", "greedy")


def _col(group: str | None = None, label: str | None = None, width: int = 10,
         fmt: str = ".5g") -> Any:
    """A float column, NaN until set; ``label`` puts it in the live table."""
    return field(default=_NAN, metadata=dict(group=group, label=label, width=width, fmt=fmt))


@dataclass
class HistoryRow:
    """One iterate (row 0: the starting policy). Estimates are on the training part with the
    fit's cap unless ``holdout_`` says held out (uncapped)."""

    iteration: int = field(metadata=dict(group=None, label="iter", width=4, fmt="d"))
    status: str = field(metadata=dict(group=None, label="status", width=18, fmt="s"))
    accepted: bool = field(default=True, metadata=dict(group=None, label=None))
    surrogate: float = _col(label="surrogate")
    ips: float = _col(label="ips")
    ci_low: float = _col()
    ci_high: float = _col()
    snips: float = _col(label="snips")
    cv_estimate: float = _col()
    ess: float = _col(label="ess", width=9, fmt=".1f")
    max_weight: float = _col(label="max_w", width=8, fmt=".4g")
    baseline: float = _col(label="baseline", width=9, fmt=".4g")
    solve_seconds: float = field(default=0.0, metadata=dict(group=None, label="seconds", width=8,
                                                            fmt=".2f"))
    solver_attempts: int = field(default=0, metadata=dict(group=None, label=None))
    newton_decrement: float = _col()
    param_norm: float = _col()
    #: the objective maximised (shown in the table when it is not ips)
    objective: float = _col(group="objective", label="objective")
    passes: int = field(default=0, metadata=dict(group=None, label=None))
    cost: float = _col(BUDGET, "cost", 9)
    dual: float = _col(BUDGET, "dual", 9, ".4g")
    dr: float = _col(REWARD_MODEL, "dr")
    dr_ci_low: float = _col(REWARD_MODEL)
    dr_ci_high: float = _col(REWARD_MODEL)
    holdout_ips: float = _col(HELD_OUT, "ho_ips")
    holdout_snips: float = _col(HELD_OUT)
    holdout_ess: float = _col(HELD_OUT)
    holdout_ci_low: float = _col(HELD_OUT, "ho_low")
    holdout_ci_high: float = _col(HELD_OUT)
    holdout_dr: float = _col(HELD_OUT_DR, "ho_dr")
    holdout_dr_ci_low: float = _col(HELD_OUT_DR)
    holdout_dr_ci_high: float = _col(HELD_OUT_DR)
    holdout_greedy_ips: float = _col(GREEDY)
    holdout_greedy_ci_low: float = _col(GREEDY)
    holdout_greedy_ci_high: float = _col(GREEDY)
    #: columns a fit names itself: with several budgets, each one's ``cost_COL`` and
    #: ``dual_COL`` (:meth:`~ipower_cvx.constraints.Budget.history`)
    extra: dict[str, float] = field(default_factory=dict, repr=False,
                                    metadata=dict(group=_META, label=None))
    #: the optional groups this fit has (not a column): which of the above it fills
    groups: frozenset[str] = field(default=frozenset(), repr=False,
                                   metadata=dict(group=_META, label=None))
    #: extra columns the live table shows (a constraint's own value and multiplier)
    shown: tuple[str, ...] = field(default=(), repr=False,
                                   metadata=dict(group=_META, label=None))
    #: each constraint's (value column, level column, label): what the plot draws
    panels: tuple[tuple[str, str, str], ...] = field(default=(), repr=False,
                                                     metadata=dict(group=_META, label=None))

    def to_dict(self) -> dict[str, Any]:
        """The row's columns of the groups that apply (the others' are left out), then its
        extra columns."""
        shown = self.groups | ALWAYS
        return {**{f.name: getattr(self, f.name) for f in fields(self)
                   if f.metadata["group"] is None or f.metadata["group"] in shown},
                **self.extra}


#: the names of the row's own fields (a constraint's column that is not one goes to ``extra``)
ROW_FIELDS = frozenset(f.name for f in fields(HistoryRow))

#: the "objective" group is always in the frame; its table column only for another objective
ALWAYS = frozenset({"objective"})


def frame(rows: list[HistoryRow]) -> pd.DataFrame:
    """The rows as ``IPower.history_``: one column per field of the groups that apply, and
    in ``attrs["panels"]`` what the plot draws of the constraints (a CSV read back has its
    columns only: :func:`ipower_cvx.plot.constraint_panels` finds them by name)."""
    out = pd.DataFrame([row.to_dict() for row in rows])
    out.attrs["panels"] = rows[0].panels if rows else ()
    return out


def table_columns(groups: frozenset[str], objective: str = "ips"
                  ) -> list[tuple[str, str, int, str]]:
    """(field, label, width, format) of the live table's columns, in the row's order."""
    shown = set(groups) | ({"objective"} if objective != "ips" else set())
    return [(f.name, f.metadata["label"], f.metadata["width"], f.metadata["fmt"])
            for f in fields(HistoryRow)
            if f.metadata.get("label") and (f.metadata["group"] is None
                                             or f.metadata["group"] in shown)]


def table_lines(row: HistoryRow, objective: str = "ips") -> list[str]:
    """The live table's line for ``row`` (after its header, for row 0)."""
    columns = table_columns(row.groups, objective) + [
        (name, name[:12], max(9, min(len(name), 12)), ".5g") for name in row.shown]
    lines = []
    if row.iteration == 0:
        lines.append(" ".join(f"{label:>{width}}" for _, label, width, _ in columns))
    cells = []
    for name, _, width, fmt in columns:
        value = row.extra.get(name, _NAN) if name in row.shown else getattr(row, name)
        missing = isinstance(value, float) and math.isnan(value)
        cells.append(f"{'-':>{width}}" if missing else f"{value:>{width}{fmt}}")
    note = "" if row.accepted else "  (rejected: ESS under min_ess)"
    lines.append(" ".join(cells) + note)
    return lines
