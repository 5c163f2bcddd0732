"""Choosing the iterate a fit returns, and its form, among the history's rows: the last one,
or the one whose held-out lower confidence bound is highest (:mod:`ipower_cvx.split`'s
selection part)."""

from __future__ import annotations

import numpy as np

#: the history column holding each form's held-out lower bound
_LOWER = {"stochastic": "holdout_ci_low", "greedy": "holdout_greedy_ci_low"}
_FORMS = {"stochastic": ("stochastic",), "greedy": ("greedy",), "auto": ("stochastic", "greedy")}


def choose(rows: list, select: str, deploy: str, held_out: bool) -> tuple[int, str, str]:
    """The history row (:class:`~ipower_cvx.history.HistoryRow`) to return, its form
    (stochastic or greedy), and why: with ``select`` "holdout" the accepted iterate (and, under
    ``deploy`` "auto", form) whose held-out lower bound is highest, ties to the earlier iterate
    and the stochastic form; with "last" the last accepted iterate ("auto" choosing its form on
    held-out data). Without ``held_out`` data, the last iterate in the first form asked."""
    accepted = [r.iteration for r in rows if r.accepted]
    forms = _FORMS[deploy]
    if not held_out:
        return accepted[-1], forms[0], "the last accepted iterate"
    candidates = [(t, form) for t in (accepted if select == "holdout" else accepted[-1:])
                  for form in forms]

    def lower(candidate):
        t, form = candidate
        return np.nan_to_num(getattr(rows[t], _LOWER[form]), nan=-np.inf), -t, form == "stochastic"

    t, form = max(candidates, key=lower)
    if len(candidates) == 1:
        return t, form, f"the last accepted iterate ({form})"
    which = "iterates and forms" if len(forms) > 1 else "iterates"
    return t, form, (f"the highest held-out lower bound ({getattr(rows[t], _LOWER[form]):.5g}) "
                     f"among {len(candidates)} {which}")
