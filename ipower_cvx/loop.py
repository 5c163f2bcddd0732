"""Iterative PoWER (Algorithm 1): re-anchor the bound at each new policy.

    theta_t = argmax_theta L_{theta_{t-1}}(theta),   t = 1..T

:class:`OuterLoop` runs it over a prepared fit (:class:`~ipower_cvx.optimizer.Prepared`): at
each iterate one pass gives the training estimates, the held-out evaluator
(:class:`HeldOut`) adds every candidate form's held-out estimates, and the stopping rules
(:class:`Tolerance`, :class:`EssFloor`, :class:`HeldOutStall`) are asked in turn. The loop
writes one :class:`~ipower_cvx.history.HistoryRow` per iterate; choosing among them and the deploy gate come
after it (:mod:`ipower_cvx.trust`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Protocol
from collections.abc import Callable

import numpy as np

from .checkpoint import Checkpoint
from .estimators import AnchorState
from .constraints import combine
from .constraints import columns_of, history_columns, infeasible, panels
from .errors import SolverError
from .estimates import Estimate
from .history import ROW_FIELDS, HistoryRow
from .objectives import doubly_robust, with_dr
from .policies import GreedyPolicy, Policy
from .trust import UNCAPPED as HOLDOUT_CAP

_log = logging.getLogger("ipower_cvx")

#: a feature or return magnitude past which a failed solve is most likely one of scale: the
#: program's data then span more orders of magnitude than the solver's tolerances (~1e-8)
BADLY_SCALED = 1e6
#: the most re-anchorings of an objective's weight-free terms within one step, and the
#: relative gain (of the bound's scale) under which they stop
REANCHOR_MAX = 20
REANCHOR_TOL = 1e-10


# ------------------------------------------------------------------ stopping rules
class StopRule(Protocol):
    """Asked after each iterate; a reason (a sentence) ends the loop. A rule that ``rejects``
    is asked before the iterate is accepted, and a stop then leaves it out of the result."""

    rejects: bool

    def reason(self, rows: list[HistoryRow], before: float, after: float) -> str | None: ...


@dataclass(frozen=True)
class EssFloor:
    """The paper's caution: stop when a new iterate's ESS falls under ``min_ess`` (that
    iterate is kept in the history, ``accepted`` False, but not returned)."""

    min_ess: float
    rejects = True

    def reason(self, rows, before, after):
        row = rows[-1]
        if row.ess < self.min_ess:
            return (f"ESS {row.ess:.1f} fell under min_ess = {self.min_ess:g} at iteration "
                    f"{row.iteration}")
        return None


@dataclass(frozen=True)
class Tolerance:
    """Stop when the regularised objective improves by less than ``tol``, relative."""

    tol: float
    rejects = False

    def reason(self, rows, before, after):
        if abs(after - before) <= self.tol * max(1.0, abs(before)):
            return f"relative improvement under tol = {self.tol:g} at iteration {rows[-1].iteration}"
        return None


@dataclass(frozen=True)
class HeldOutStall:
    """Stop when the held-out lower bound's best is at least ``patience`` iterations old."""

    patience: int
    rejects = False

    def reason(self, rows, before, after):
        lows = [np.nan_to_num(r.holdout_ci_low, nan=-np.inf) for r in rows if r.accepted]
        if len(lows) - 1 - int(np.argmax(lows)) >= self.patience:
            return (f"the held-out lower bound has not improved for {self.patience} "
                    f"iterations (at iteration {rows[-1].iteration})")
        return None


def stopping_rules(tol: float, min_ess: float | None, stop_on_holdout: int | None
                   ) -> list[StopRule]:
    """The rules of a fit's arguments, the rejecting one first."""
    rules: list[StopRule] = []
    if min_ess is not None:
        rules.append(EssFloor(min_ess))
    rules.append(Tolerance(tol))
    if stop_on_holdout:
        rules.append(HeldOutStall(stop_on_holdout))
    return rules


# ------------------------------------------------------------------ held-out estimates
@dataclass
class HeldOut:
    """Every candidate form's estimates of an iterate on the held-out (selection) part,
    uncapped; with a reward model, their DR too. Kept by (iteration, form), so that the
    returned policy's held-out estimate takes no pass of its own."""

    estimator: Any  # the selection part's OffPolicyEstimator
    start: Policy
    greedy: bool  # the argmax form is a candidate too
    q: Any = None
    estimates: dict[tuple[int, str], Estimate] = field(default_factory=dict)

    def logging_estimate(self) -> Estimate:
        return self.estimator.logging_estimate(HOLDOUT_CAP)

    def add(self, row: HistoryRow, params: np.ndarray) -> None:
        state = self.estimator.at(params, HOLDOUT_CAP)
        est = state.estimate
        if self.q is not None:
            est = with_dr(est, doubly_robust(self.estimator, self.start.with_params(params),
                                             self.q, HOLDOUT_CAP, state.log_weights))
            row.holdout_dr, row.holdout_dr_ci_low, row.holdout_dr_ci_high = (
                est.dr, est.dr_ci_low, est.dr_ci_high)
        self.estimates[row.iteration, "stochastic"] = est
        row.holdout_ips, row.holdout_snips, row.holdout_ess = est.ips, est.snips, est.ess
        row.holdout_ci_low, row.holdout_ci_high = est.ci_low, est.ci_high
        if self.greedy:
            form = GreedyPolicy(self.start.with_params(params))
            greedy = self.estimator.estimate_of(form, HOLDOUT_CAP)
            if self.q is not None:
                greedy = with_dr(greedy, doubly_robust(self.estimator, form, self.q,
                                                       HOLDOUT_CAP))
            self.estimates[row.iteration, "greedy"] = greedy
            row.holdout_greedy_ips, row.holdout_greedy_ci_low, row.holdout_greedy_ci_high = (
                greedy.ips, greedy.ci_low, greedy.ci_high)


# ------------------------------------------------------------------ the loop
@dataclass
class LoopResult:
    rows: list[HistoryRow]
    path: list[np.ndarray]  # the parameters of each row
    reason: str
    kept: AnchorState  # the last accepted iterate's state


@dataclass
class OuterLoop:
    """Algorithm 1 over a prepared fit ``fit`` (what it runs on and with which arguments)."""

    fit: Any  # optimizer.Prepared
    rules: list[StopRule]
    held_out: HeldOut | None = None
    callback: Callable[[HistoryRow], None] | None = None
    checkpoint: Checkpoint | None = None

    def run(self) -> LoopResult:
        fit, args = self.fit, self.fit.args
        self.groups = fit.history_groups(self.held_out)
        #: the constraints' columns the table shows beside a budget's fields, and the plot's
        #: panels of them
        several = len(fit.constraints) > 1
        self.shown = tuple(name for c in fit.constraints for name in columns_of(c, several)[:2]
                           if name not in ROW_FIELDS)
        self.panels = panels(fit.constraints)
        state = fit.estimator.at(fit.start.params, args.cap)
        baseline = (float(args.baseline) if args.baseline is not None
                    else args.cv * state.estimate.baseline)
        rows = [self._row(0, "start", state, baseline)]
        rows[0].passes = counted = fit.source.passes
        path, kept = [state.params], state
        reason = f"reached iterations = {args.iterations}"
        checkpoint = self.checkpoint
        resumed = None if checkpoint is None else checkpoint.resume(rows[0], args.iterations)
        if checkpoint is not None and resumed is not None:
            rows, path = resumed.rows, resumed.path
            state = kept = fit.estimator.at(resumed.anchor, args.cap)
            if self.held_out is not None:
                self.held_out.estimates.update(resumed.held_out)
            _log.info("resuming from %s after iteration %d", checkpoint.path, rows[-1].iteration)
        for row in rows:
            self._emit(row)
        if resumed is not None and resumed.stopped is not None:
            return LoopResult(rows, path, resumed.stopped, kept)
        for t in range(rows[-1].iteration + 1, args.iterations + 1):
            surrogate = fit.goal.surrogate(fit.estimator, state, args.bound)
            solution = self._solve(surrogate, state, t)
            if not fit.constraints and args.inner_steps is None:
                solution = self._reanchored(surrogate, solution, state, t)
            new_state = fit.estimator.at(solution.params, args.cap)
            row = self._row(t, solution.status, new_state, surrogate.baseline, solution)
            row.passes, counted = fit.source.passes - counted, fit.source.passes
            rows.append(row)
            path.append(solution.params)
            before = fit.goal.penalised(fit.estimator, state, args.cap, surrogate.baseline,
                                        args.l2)
            after = fit.goal.penalised(fit.estimator, new_state, args.cap, surrogate.baseline,
                                       args.l2)
            # the first rule that answers ends the loop; a rejecting one leaves the iterate out
            hit = next(((rule, why) for rule in self.rules
                        if (why := rule.reason(rows, before, after)) is not None), None)
            row.accepted = hit is None or not hit[0].rejects
            self._emit(row)
            if row.accepted:
                state = kept = new_state
            if self.checkpoint is not None:
                self.checkpoint.save(rows, path, state.params, self._held_estimates(),
                                     None if hit is None else hit[1])
            if hit is not None:
                reason = hit[1]
                break
        return LoopResult(rows, path, reason, kept)

    def _held_estimates(self) -> dict:
        return {} if self.held_out is None else self.held_out.estimates

    def _solve(self, surrogate, state: AnchorState, t: int, start: np.ndarray | None = None):
        """One inner step under the budgets' constraints at this anchor (the model strategy's
        iteration begun at ``start``, default the anchor); solver trouble is re-raised with
        what to change."""
        fit = self.fit
        constraint = combine([b.at(fit.estimator, state, fit.args.cap) for b in fit.constraints])
        try:
            return fit.solve(surrogate, constraint, start)
        except SolverError as exc:
            if fit.constraints and "infeasible" in exc.status:
                raise infeasible(fit.constraints, fit.estimator, t) from None
            cause = scale_cause(fit.source)
            if cause is None:
                raise
            raise SolverError(exc.message, exc.status, f"Likely cause: {cause}") from None

    def _reanchored(self, surrogate, solution, state: AnchorState, t: int):
        """The objective's own re-anchorings within the step (DR's direct term, see
        :meth:`~ipower_cvx.objectives.Objective.reanchored`), until one gains less than the
        solver resolves (REANCHOR_TOL of the bound's scale) or after REANCHOR_MAX."""
        fit, args = self.fit, self.fit.args
        for _ in range(REANCHOR_MAX):
            again = fit.goal.reanchored(fit.estimator, state, surrogate, solution.params,
                                        args.bound)
            if again is None:
                return solution
            before = again.value(solution.params)
            # from where the last re-anchoring ended, next to this one's maximum (the model
            # strategy; the same optimum from any start)
            better = self._solve(again, state, t, start=solution.params)
            gain = again.value(better.params) - before
            if gain > 0:
                solution = better
            if not gain > REANCHOR_TOL * again.scale:
                break
        return solution

    def _row(self, t: int, status: str, state: AnchorState, baseline: float,
             solution=None) -> HistoryRow:
        """The history row of an iterate: the training estimates, the objective's value, the
        budget's cost and multiplier, DR with a reward model, and the held-out estimates."""
        fit, cap = self.fit, self.fit.args.cap
        est, params = state.estimate, state.params
        row = HistoryRow(iteration=t, status=status, groups=self.groups, shown=self.shown,
                         panels=self.panels, ips=est.ips, ci_low=est.ci_low,
                         ci_high=est.ci_high, snips=est.snips, cv_estimate=est.cv, ess=est.ess,
                         max_weight=est.max_weight, param_norm=float(np.linalg.norm(params)),
                         objective=fit.goal.value(fit.estimator, state, cap, baseline))
        if solution is not None:
            row.surrogate, row.baseline = solution.value, baseline
            row.solve_seconds, row.solver_attempts = solution.solve_seconds, solution.attempts
            row.newton_decrement = solution.newton_decrement
            if fit.constraints:  # each under the names it gives: a budget's are fields
                for name, value in history_columns(fit.constraints, fit.estimator, state, cap,
                                                   solution.duals).items():
                    if name in ROW_FIELDS:
                        setattr(row, name, value)
                    else:
                        row.extra[name] = value
        if fit.q is not None:
            row.dr, row.dr_ci_low, row.dr_ci_high = doubly_robust(
                fit.estimator, fit.start.with_params(params), fit.q, cap, state.log_weights)
        if self.held_out is not None:
            self.held_out.add(row, params)
        return row

    def _emit(self, row: HistoryRow) -> None:
        if self.callback is not None:
            self.callback(row)


def scale_cause(source) -> str | None:
    """What to rescale, when the data are scaled badly enough to explain a failed solve."""
    scale = source.feature_scale()
    j = int(np.argmax(scale))
    if scale[j] > BADLY_SCALED:
        return (f"feature '{source.feature_names[j]}' reaches {scale[j]:.3g}, too large for "
                "the solver's tolerances: standardise the features (subtract the mean, divide "
                "by the standard deviation)")
    top = max(abs(r) for r in source.return_range)
    if top > BADLY_SCALED:
        return (f"returns reach {top:.3g}, too large for the solver's tolerances: rescale the "
                "rewards (a positive factor does not change the best policy)")
    return None
