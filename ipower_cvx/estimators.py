"""The estimators of one log, as functions of the parameters: what the outer loop asks at each
anchor (its estimates, the log weights, the objective's bound, a budget's cost row).

:class:`OffPolicyEstimator` keeps a vector per rollout (any log, any back end);
:class:`RowwiseEstimator` keeps nothing of the log's length on the driver (one-step logs,
streamed or on Dask), recomputing each row's terms in every pass. Both build the bound of
:mod:`ipower_cvx.bounds` and the estimates of :mod:`ipower_cvx.estimates` (IPS, SNIPS, the
control variate, ESS, intervals), which this module also names.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from .bounds import RowBound, RowwiseSurrogate, Surrogate, _log_prob
from .constraints import CostBound
from .datapass import DataSource, design_of, open_source
from .errors import LogValidationError
from .estimates import (LEVEL, Estimate, WeightMoments, estimate,  # noqa: F401 (named here)
                        importance_weights, optimal_baseline)
from .logs import LoggedData
from .policies import Policy
from .terms import PolicyAt, Term


@dataclass(frozen=True)
class BoundSettings:
    """How an objective's bound is built at each anchor: the weights' ``cap`` (None: the
    exact bound), the control variate as a fraction ``cv`` of b* or a fixed ``baseline``, and
    the ridge ``l2``."""

    cap: float | None
    cv: float = 0.0
    baseline: float | None = None
    l2: float = 0.0

    def of_estimator(self) -> dict[str, Any]:
        """The keywords :meth:`OffPolicyEstimator.surrogate` takes."""
        return dict(cap=self.cap, cv=self.cv, baseline=self.baseline, l2=self.l2)


@dataclass(frozen=True, eq=False)
class AnchorState:
    """What one pass at theta tells the outer loop: the estimates, and (for an objective that
    keeps per-rollout vectors) the log weights l_i(theta) - l_0i."""

    params: np.ndarray
    estimate: Estimate
    log_weights: np.ndarray | None = None


class OffPolicyEstimator(PolicyAt):
    """The importance-sampled estimator of one logged data set, as a function of ``params``.

    Parameters
    ----------
    logs : LoggedData or DataSource
        The log: in memory, or any back end of :mod:`ipower_cvx.datapass`.
    policy : Policy
        Fixes the family, the features and the intercept; its own parameters are not used.
    """

    def __init__(self, logs: LoggedData | DataSource, policy: Policy):
        self.source = open_source(logs)
        self.policy = policy
        totals = self.source.totals
        self.returns = totals.returns
        self.logging_loglik = totals.logging_loglik
        self.counts = totals.counts
        #: the counts as the estimators take them: None when every rollout counts once
        self.multiplicities = totals.counts if totals.merged else None
        self.n_logged = totals.n_logged

    @property
    def data(self) -> LoggedData:
        """The steps, for the exact program (in-memory logs only)."""
        return self.source.data

    @cached_property
    def phi(self) -> np.ndarray:
        return design_of(self.policy, self.data)

    @property
    def actions(self) -> np.ndarray:
        return self.data.actions

    @property
    def n_rollouts(self) -> int:
        return self.source.n_rollouts

    def loglik(self, params: np.ndarray) -> np.ndarray:
        """l_i(theta), shape (n_rollouts,)."""
        return self.source.loglik(self.policy.with_params(params))

    def loglik_grad(self, params: np.ndarray, selected: np.ndarray | None = None) -> np.ndarray:
        """grad l_i(theta) of the selected rollouts (all by default), shape (n, n_params)."""
        if selected is None:
            selected = np.ones(self.n_rollouts, dtype=bool)
        return self.source.loglik_grad(self.policy.with_params(params), selected)

    def log_weights(self, params: np.ndarray) -> np.ndarray:
        """log of the uncapped importance weights l_i(theta) - l_0i, shape (n_rollouts,)."""
        return self.loglik(params) - self.logging_loglik

    @property
    def return_range(self) -> tuple[float, float]:
        return self.source.return_range

    def at(self, params: np.ndarray, cap: float | None) -> AnchorState:
        """One pass at theta: its log weights and estimates."""
        log_w = self.log_weights(params)
        return AnchorState(params=np.asarray(params, dtype=np.float64), log_weights=log_w,
                           estimate=estimate(self.returns, log_w, cap, self.multiplicities))

    def estimate_of(self, policy: Policy, cap: float | None, cost: int | None = None
                    ) -> Estimate:
        """The estimates of any policy over the same features (a greedy one among them), of the
        returns or (``cost``, a cost column's index) of the costs."""
        return estimate(self._values(cost), self.source.loglik(policy) - self.logging_loglik,
                        cap, self.multiplicities)

    def logging_estimate(self, cap: float | None, cost: int | None = None) -> Estimate:
        """The logging policy's estimate (all weights 1) of the returns, or of a cost."""
        values = self._values(cost)
        return WeightMoments.of(values, None, cap, self.multiplicities).estimate()

    def cost_estimate(self, state: AnchorState, cap: float | None, cost: int = 0) -> Estimate:
        return estimate(self._values(cost), self.log_weights_of(state), cap,
                        self.multiplicities)

    def _values(self, cost: int | None) -> np.ndarray:
        """R_i, or S_i of the cost column ``cost``."""
        if cost is None:
            return self.returns
        if self.costs is None:
            raise LogValidationError("cost", "a cost estimate needs a cost column")
        return self.costs[:, cost]

    @staticmethod
    def log_weights_of(state: AnchorState) -> np.ndarray:
        """The log weights a state of :meth:`at` holds."""
        if state.log_weights is None:
            raise TypeError("this state holds no per-rollout log weights (a row-wise objective)")
        return state.log_weights

    def surrogate(self, anchor: np.ndarray, *, cap: float | None, cv: float = 0.0,
                  baseline: float | None = None, l2: float = 0.0,
                  anchor_log_weights: np.ndarray | None = None,
                  state: AnchorState | None = None) -> Surrogate:
        """The lower bound L_nu anchored at ``anchor``.

        The control variate is ``baseline`` when given, else ``cv * b*`` with b* from the
        (capped) weights at the anchor. ``anchor_log_weights`` (``log_weights(anchor)``), or the
        ``state`` of :meth:`at` holding them, when the caller has them already, saves a pass.
        """
        if state is not None:
            anchor_log_weights = state.log_weights
        anchor = np.asarray(anchor, dtype=np.float64)
        loglik = (self.loglik(anchor) if anchor_log_weights is None
                  else anchor_log_weights + self.logging_loglik)
        w = importance_weights(loglik - self.logging_loglik, cap)
        b = (float(baseline) if baseline is not None
             else cv * optimal_baseline(self.returns, w, self.counts))
        coef = self.counts * (self.returns - b) * w / self.n_logged
        return self.bound(anchor, loglik, coef, b, l2)

    def bound(self, anchor: np.ndarray, anchor_loglik: np.ndarray, coef: np.ndarray,
              baseline: float, l2: float, extra: tuple[Term, ...] = (), offset: float = 0.0,
              exp_grad: np.ndarray | None = None) -> Surrogate:
        """The bound b + offset + sum_i c_i r_i(theta) (each ratio r_i bounded by the sign of
        c_i) + the ``extra`` terms - l2 ||theta||^2, for any per-rollout coefficients c_i;
        ``exp_grad``, grad l_i(nu) of the rollouts with c_i < 0, when the caller has them."""
        exp_rollouts = coef < 0
        if exp_grad is None:
            exp_grad = (self.loglik_grad(anchor, exp_rollouts) if exp_rollouts.any()
                        else np.zeros((0, anchor.size)))
        return Surrogate(estimator=self, anchor=anchor, baseline=float(baseline), coef=coef,
                         anchor_loglik=anchor_loglik, exp_grad=exp_grad, l2=float(l2),
                         extra=tuple(extra), offset=float(offset))

    @property
    def costs(self) -> np.ndarray | None:
        """S_i of every cost column, shape (n_rollouts, n_costs), or None without costs."""
        return self.source.totals.costs

    def cost_bound(self, anchor: np.ndarray, budget: float, *, cap: float | None,
                   cost: int = 0, anchor_log_weights: np.ndarray | None = None,
                   conservative: bool = False) -> CostBound:
        """The bounds at ``anchor`` of the estimator of the cost column ``cost`` (weights
        capped as the rewards' are)."""
        costs = self._values(cost)
        anchor = np.asarray(anchor, dtype=np.float64)
        loglik = (self.loglik(anchor) if anchor_log_weights is None
                  else anchor_log_weights + self.logging_loglik)
        w = importance_weights(loglik - self.logging_loglik, cap)
        coef = self.counts * costs * w / self.n_logged
        policy = self.policy.with_params(anchor)
        gradient = self.source.weighted_loglik(policy, coef, order=1)[1]
        exp = coef > 0
        exp_grad = (self.loglik_grad(anchor, exp) if conservative and exp.any()
                    else np.zeros((0, anchor.size)))
        return CostBound(estimator=self, anchor=anchor, budget=float(budget), coef=coef,
                         gradient=gradient, anchor_loglik=loglik, exp_grad=exp_grad)


# ------------------------------------------------------------------ one-step logs, row by row
def _chunk_row_moments(chunk, policy: Policy | None, cap: float | None, cost: int | None):
    """The :class:`WeightMoments` of a one-step piece (policy None: the logging policy), of
    the rewards or of the cost column ``cost``."""
    d = chunk.data
    log_w = None if policy is None else _log_prob(chunk, policy) - d.log_propensities
    return WeightMoments.of(d.rewards if cost is None else d.costs[:, cost], log_w, cap,
                            chunk.counts)



class RowwiseEstimator(PolicyAt):
    """The importance-sampled estimator of a one-step log (every rollout a single row) read
    streamed or on Dask, with nothing of the log's length on the driver (or in memory, where
    the per-rollout bound's exp-affine gradients would outgrow the rows): estimates come from
    :class:`~ipower_cvx.estimates.WeightMoments` summed over the pieces, the bound from
    :class:`RowwiseSurrogate`. The same interface as :class:`OffPolicyEstimator` (``at``,
    ``surrogate``, ``logging_estimate``, ``cost_estimate``), budgets excepted."""

    def __init__(self, source: DataSource, policy: Policy):
        if not source.one_step:
            raise TypeError("RowwiseEstimator takes a log whose rollouts are single rows")
        self.source, self.policy = source, policy
        # (in memory, merged rows count their multiplicities; streamed, each row once)
        self.n_logged = source.totals.n_logged if source.in_memory else source.n_rollouts
        self.return_range = source.return_range
        self.costs = None  # no per-rollout vectors: budgets need OffPolicyEstimator

    def _moments(self, params, cap: float | None, cost: int | None = None) -> Estimate:
        policy = None if params is None else self.policy_at(params)
        return self.estimate_of(policy, cap, cost)

    def estimate_of(self, policy: Policy | None, cap: float | None, cost: int | None = None
                    ) -> Estimate:
        """The estimates of any policy over the same features (None: the logging policy)."""
        return WeightMoments.total(
            self.source.run_pass(_chunk_row_moments, policy, cap, cost)).estimate()

    def at(self, params: np.ndarray, cap: float | None) -> AnchorState:
        return AnchorState(params=np.asarray(params, dtype=np.float64),
                           estimate=self._moments(params, cap))

    def logging_estimate(self, cap: float | None, cost: int | None = None) -> Estimate:
        return self._moments(None, cap, cost)

    def cost_estimate(self, state: AnchorState, cap: float | None, cost: int = 0) -> Estimate:
        return self._moments(state.params, cap, cost)

    def surrogate(self, anchor: np.ndarray, *, cap: float | None, cv: float = 0.0,
                  baseline: float | None = None, l2: float = 0.0,
                  state: AnchorState | None = None) -> RowwiseSurrogate:
        """L_nu at ``anchor``: b from ``state`` (``at(anchor, cap)``, computed when not given);
        the bound's sums come with its first pass at the anchor."""
        anchor = np.asarray(anchor, dtype=np.float64)
        if baseline is None:
            state = state if state is not None else self.at(anchor, cap)
            b = cv * state.estimate.baseline
        else:
            b = float(baseline)
        bound = RowBound(self.policy_at(anchor), b, cap, float(self.n_logged))
        return RowwiseSurrogate(estimator=self, bound=bound, l2=float(l2))
