"""Budgets: keep the estimated cost per rollout C_hat(theta) = (1/N) sum_i S_i w_i(theta) at or
under a level B while the reward is maximised (paper, Extensions).

A :class:`Budget` is what the user states (the level, or a ratio of the logging policy's mean
cost; the form; equality). At each anchor it gives the inner program its constraint
(:meth:`Budget.at`): the linearised form, affine and exact at the anchor (so met at
convergence, by either strategy), or the conservative convex upper bound, met at every iterate
(exact strategy). The program reads the constraint's expression, linearisation and
verification from the objects of :mod:`ipower_cvx.bounds`; the multiplier comes back as the
history's ``dual``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .errors import BudgetError, LogValidationError

FORMS = ("linearised", "conservative")


@dataclass(frozen=True)
class Budget:
    """C_hat(theta) <= B (or == B with ``equality``, linearised only).

    Parameters
    ----------
    level : float, optional
        B.
    ratio : float, optional
        B = ratio x the logging policy's mean cost per rollout (instead of ``level``).
    form : {"linearised", "conservative"}
    equality : bool
    """

    level: float | None = None
    ratio: float | None = None
    form: str = "linearised"
    equality: bool = False

    @property
    def conservative(self) -> bool:
        return self.form == "conservative"

    def resolved(self, estimator) -> Budget:
        """This budget with B set from the training log's costs, checked to lie where a
        policy's mean cost can: a mixture of the logged rollouts' costs."""
        costs = estimator.costs
        if costs is None:
            raise LogValidationError("cost", "a budget needs a cost column (name it with "
                                     "cost_column / --cost-column)")
        level = (float(self.level) if self.level is not None else
                 float(self.ratio * (estimator.counts @ costs) / estimator.n_logged))
        budget = replace(self, level=level)
        if level < costs.min() or (self.equality and level > costs.max()):
            raise budget.infeasible(estimator, None)
        return budget

    def at(self, estimator, state, cap: float | None):
        """The inner program's constraint at the anchor of ``state``."""
        assert self.level is not None  # resolved before the loop
        bound = estimator.cost_bound(state.params, self.level, cap=cap,
                                     anchor_log_weights=state.log_weights,
                                     conservative=self.conservative)
        return bound if self.conservative else bound.linearised(self.equality)

    def infeasible(self, estimator, t: int | None) -> BudgetError:
        """The typed error when no policy near the data meets B: at iteration ``t``, or
        (``t`` None) before the loop, where B lies outside the logged costs."""
        costs, m = estimator.costs, estimator.counts
        assert costs is not None and self.level is not None
        mean = float(m @ costs / estimator.n_logged)
        where = (f"the {self.form} constraint is infeasible at iteration {t}" if t
                 else "it lies outside the logged costs")
        return BudgetError(
            f"budget {self.level:g}: no policy near the data meets it ({where}); the data "
            f"support mean costs per rollout between {costs.min():g} and {costs.max():g}, "
            f"the logging policy's is {mean:g}", self.level, float(costs.min()),
            float(costs.max()))
