"""Constraints of the fit, as objects: budgets, and any other kind a user defines.

A budget keeps the estimated cost per rollout C_hat_k(theta) = (1/N) sum_i S_ik w_i(theta) of a
cost column k at or under a level B_k while the reward is maximised (paper, Extensions). A
:class:`Budget` is what the user states: the column, the level (or a ratio of the logging
policy's mean cost), the form, equality. ``IPower(constraints=[...])`` takes any number of them.

What the fit asks of a constraint (:class:`Constraint`, a protocol: any class with these
members serves, with no change to the package):

* ``resolved(estimator)``: itself with what depends on the training log settled (a budget's
  ratio turned into B), checked against the data;
* ``at(estimator, state, cap)``: at each anchor, the inner program's constraint: an
  :class:`AffineConstraint` (both strategies keep it exact; a budget's
  linearised form, exact at the anchor, so met at convergence) or a curved
  :class:`CostBound` (the exact strategy; a budget's conservative form, met
  at every iterate). The program reads its expression and verification from that object, and
  gives back one multiplier per constraint;
* ``value(estimator, state, cap)``: the constrained quantity's estimate at an iterate, for the
  history (``cost``, or ``cost_NAME`` beside ``dual_NAME`` with several constraints);
* ``infeasible(estimator, t)`` and ``support(estimator)``: the typed error when no policy near
  the data meets it, and what the data allow;
* ``gate_estimate(safety, policy)``: the estimate the deploy gate bounds, or None when the
  constraint takes no part in the gate;
* ``name``, ``level``, ``conservative`` and ``describe()``.

And, where the defaults do not suit it (:func:`columns_of`, :func:`label_of`,
:func:`ipower_cvx.trust.gate_check`):

* ``history_columns(several)``: the names of its value, multiplier and level in the history
  (a budget's ``cost``, ``dual``, ``budget``; by default ``NAME``, ``dual_NAME``,
  ``level_NAME``);
* ``label``: what the plot calls its value ("cost per rollout"; by default ``describe()``);
* ``gate_bound(estimate, delta)``: (the one-sided 1 - delta bound of its gate estimate,
  whether it meets the level). By default the upper Student-t bound at or under ``level``,
  as a budget's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .errors import BudgetError, IPowerError, LogValidationError, ParameterError, SolverError
from .estimates import UNCAPPED

if TYPE_CHECKING:  # annotations only: the estimator builds these rows
    from .bounds import Surrogate
    from .estimators import OffPolicyEstimator

FORMS = ("linearised", "conservative")


class Constraint(Protocol):
    """What the fit asks of a constraint (see the module's docstring)."""

    name: str
    level: float | None
    conservative: bool

    def resolved(self, estimator) -> Constraint: ...
    def at(self, estimator, state, cap: float | None) -> Any: ...
    def value(self, estimator, state, cap: float | None) -> float: ...
    def infeasible(self, estimator, t: int | None) -> IPowerError: ...
    def support(self, estimator) -> str: ...
    def gate_estimate(self, safety, policy) -> Any: ...
    def describe(self) -> str: ...


@dataclass(frozen=True)
class Budget:
    """C_hat(theta) <= B on the cost column ``column`` (== B with ``equality``, linearised).

    Parameters
    ----------
    column : str
        The cost column (per step; a rollout's cost is the sum).
    level : float, optional
        B.
    ratio : float, optional
        B = ratio x the logging policy's mean cost per rollout (instead of ``level``).
    equality : bool
        Hold the cost at B (the linearised form only: the conservative one is convex).
    form : {"linearised", "conservative"}
    """

    column: str = "cost"
    level: float | None = None
    ratio: float | None = None
    equality: bool = False
    form: str = "linearised"

    def __post_init__(self) -> None:
        where = f"Budget({self.column!r})"
        if not isinstance(self.column, str) or not self.column:
            raise ParameterError(f"{where}: column must be a column name")
        if (self.level is None) == (self.ratio is None):
            raise ParameterError(f"{where}: give level or ratio, one of them")
        for name in ("level", "ratio"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not math.isfinite(value)):
                raise ParameterError(f"{where}: {name} = {value!r}: must be a finite number")
        if self.form not in FORMS:
            raise ParameterError(f"{where}: form = {self.form!r}: must be one of "
                                 f"{', '.join(FORMS)}")
        if self.equality and self.form != "linearised":
            raise ParameterError(f"{where}: equality needs form = 'linearised' (the "
                                 "conservative bound is convex: only '<=' keeps the program "
                                 "convex)")

    @property
    def conservative(self) -> bool:
        return self.form == "conservative"

    @property
    def name(self) -> str:
        return self.column

    def history_columns(self, several: bool) -> tuple[str, str, str]:
        """``cost``, ``dual`` and ``budget`` (each ``_COL`` with several budgets)."""
        if several:
            return f"cost_{self.column}", f"dual_{self.column}", f"budget_{self.column}"
        return "cost", "dual", "budget"

    @property
    def label(self) -> str:
        return f"cost per rollout ('{self.column}')"

    def index(self, estimator) -> int:
        """The position of this budget's column among the log's cost columns."""
        names = estimator.source.cost_columns
        if self.column not in names:
            rule = ("a budget needs a cost column (name it with cost_column / --cost-column)"
                    if not names else f"a budget's cost column is not among those read "
                    f"({', '.join(names)}): read it with cost_column=[...]")
            raise LogValidationError(self.column, rule)
        return names.index(self.column)

    def resolved(self, estimator) -> Budget:
        """This budget with B set from the training log's costs, checked to lie where a
        policy's mean cost can: a mixture of the logged rollouts' costs."""
        costs = estimator.costs[:, self.index(estimator)]  # index() names a missing column
        level = (float(self.level) if self.level is not None else
                 float(self.ratio * (estimator.counts @ costs) / estimator.n_logged))
        budget = replace(self, level=level, ratio=None)
        if level < costs.min() or (self.equality and level > costs.max()):
            raise budget.infeasible(estimator, None)
        return budget

    def at(self, estimator, state, cap: float | None):
        """The inner program's constraint at the anchor of ``state``."""
        assert self.level is not None  # resolved before the loop
        # the cap is the value's: a capped cost estimate is biased low, the wrong way for a
        # constraint, so every budget holds the uncapped estimate (UNCAPPED keeps e^700 finite)
        bound = estimator.cost_bound(state.params, self.level, cap=UNCAPPED,
                                     cost=self.index(estimator),
                                     anchor_log_weights=state.log_weights,
                                     conservative=self.conservative)
        return bound if self.conservative else bound.linearised(self.equality)

    def value(self, estimator, state, cap: float | None) -> float:
        """The iterate's estimated cost on the training part, uncapped whatever the fit's cap
        (the one the budget holds)."""
        return estimator.cost_estimate(state, UNCAPPED, self.index(estimator)).ips

    def gate_estimate(self, safety, policy):
        """The candidate's uncapped cost estimate on the safety part, for the gate's bound."""
        return safety.estimate_of(policy, UNCAPPED, self.index(safety))

    def support(self, estimator) -> str:
        """What the data allow this budget's column: the range of the rollouts' costs, and
        the logging policy's mean."""
        costs, m = estimator.costs[:, self.index(estimator)], estimator.counts
        mean = float(m @ costs / estimator.n_logged)
        return (f"the data support mean '{self.column}' costs per rollout between "
                f"{costs.min():g} and {costs.max():g}, the logging policy's is {mean:g}")

    def infeasible(self, estimator, t: int | None) -> BudgetError:
        """The typed error when no policy near the data meets B: at iteration ``t``, or
        (``t`` None) before the loop, where B lies outside the logged costs."""
        costs = estimator.costs[:, self.index(estimator)]
        assert self.level is not None
        where = (f"the {self.form} constraint is infeasible at iteration {t}" if t
                 else "it lies outside the logged costs")
        return BudgetError(f"budget {self.level:g} on '{self.column}': no policy near the data "
                           f"meets it ({where}); {self.support(estimator)}", self.level,
                           float(costs.min()), float(costs.max()))

    def describe(self) -> str:
        """The budget as the command line states it: ``cost<=0.5``."""
        op = "==" if self.equality else "<="
        level = f"{self.level:g}" if self.level is not None else f"{self.ratio:g} x logged mean"
        return f"{self.column}{op}{level}"


def infeasible(constraints: tuple[Constraint, ...], estimator, t: int | None) -> IPowerError:
    """The typed error when the constraints' program is infeasible at iteration ``t``: one
    constraint's own message, or, for several, what each asks and what the data allow."""
    if len(constraints) == 1:
        return constraints[0].infeasible(estimator, t)
    first = constraints[0].infeasible(estimator, t)
    message = (f"constraints {', '.join(c.describe() for c in constraints)}: no policy near "
               f"the data meets them together (infeasible at iteration {t}); "
               f"{'; '.join(c.support(estimator) for c in constraints)}")
    if isinstance(first, BudgetError):
        return BudgetError(message, first.budget, first.cost_low, first.cost_high)
    # a user's constraint's error may take other arguments than a message: the typed error
    # every constraint's message fits, naming them all
    return SolverError(message, "infeasible", "loosen one of the constraints")


def columns_of(constraint: Constraint, several: bool) -> tuple[str, str, str]:
    """(value, multiplier, level): the constraint's history columns."""
    own = getattr(constraint, "history_columns", None)
    if callable(own):
        return own(several)
    return constraint.name, f"dual_{constraint.name}", f"level_{constraint.name}"


def label_of(constraint: Constraint) -> str:
    """What the plot calls the constraint's value."""
    return getattr(constraint, "label", None) or constraint.describe()


def panels(constraints: tuple[Constraint, ...]) -> tuple[tuple[str, str, str], ...]:
    """(value column, level column, label) of each constraint: what the plot draws."""
    several = len(constraints) > 1
    return tuple((value, level, label_of(c)) for c in constraints
                 for value, _, level in [columns_of(c, several)])


def _aliases(constraints: tuple[Constraint, ...]) -> dict[str, str]:
    """With several constraints, a first budget's columns again under a single budget's names
    (``cost``, ``dual``, ``budget``), which the live table and the plot read."""
    if len(constraints) > 1 and isinstance(constraints[0], Budget):
        return dict(zip(("cost", "dual", "budget"), columns_of(constraints[0], True)))
    return {}


def column_names(constraints: tuple[Constraint, ...]) -> list[str]:
    """Every history column :func:`history_columns` fills, in its order."""
    several = len(constraints) > 1
    return [name for c in constraints for name in columns_of(c, several)] + list(
        _aliases(constraints))


def history_columns(constraints: tuple[Constraint, ...], estimator, state, cap: float | None,
                    duals) -> dict[str, float]:
    """The history's columns of the constraints at an iterate: each one's value, multiplier
    and level, under the names it gives them (:func:`columns_of`)."""
    several = len(constraints) > 1
    out: dict[str, float] = {}
    for c, dual in zip(constraints, duals):
        value, multiplier, level = columns_of(c, several)
        out[value] = c.value(estimator, state, cap)
        out[multiplier] = float(dual)
        out[level] = float(c.level)  # type: ignore[arg-type]  # resolved before the loop
    out.update({alias: out[name] for alias, name in _aliases(constraints).items()})
    return out


def parse_budget(text: str, cost_column: str = "cost", equality: bool = False,
                 form: str = "linearised", ratio: bool = False) -> Budget:
    """A ``--budget`` value: a number (on ``cost_column``), or ``COL<=VALUE`` / ``COL==VALUE``."""
    for op in ("<=", "=="):
        if op in text:
            column, _, value = text.partition(op)
            column = column.strip()
            try:
                number = float(value)
            except ValueError:
                raise ParameterError(f"--budget {text!r}: {value.strip()!r} is not a number") from None
            if not column:
                raise ParameterError(f"--budget {text!r}: name the cost column before {op}")
            return Budget(column, **{"ratio" if ratio else "level": number},
                          equality=op == "==", form=form)
    try:
        number = float(text)
    except ValueError:
        raise ParameterError(f"--budget {text!r}: must be a number, or COL<=VALUE or "
                             "COL==VALUE") from None
    return Budget(cost_column, **{"ratio" if ratio else "level": number}, equality=equality,
                  form=form)


def check_constraints(constraints: Any) -> tuple[Constraint, ...]:
    """``constraints`` checked: objects with a constraint's members, one per name, all of one
    form (the program keeps affine rows and curved bounds apart; mixed forms are refused)."""
    if constraints is None:
        return ()
    if not isinstance(constraints, (list, tuple)):
        constraints = (constraints,)
    out = tuple(constraints)
    for c in out:
        missing = [m for m in Constraint.__annotations__ if not hasattr(c, m)]
        missing += [m for m in ("resolved", "at", "value", "infeasible", "support",
                                "gate_estimate", "describe") if not callable(getattr(c, m, None))]
        if missing:
            raise ParameterError(f"constraints: {c!r} is not a constraint (a Budget, or an "
                                 f"object with {', '.join(missing)})")
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise ParameterError("constraints: one budget per cost column (one constraint per name)")
    if len({c.conservative for c in out}) > 1:
        raise ParameterError("constraints: every budget must have the same form (all "
                             "linearised or all conservative)")
    return out


# ------------------------------------------------------------------ what the programs take
@dataclass(frozen=True, eq=False)
class AffineConstraint:
    """``coef @ theta <= rhs`` row by row (``==`` where ``equality``), kept exact by both
    strategies: the linearised budgets, stacked."""

    coef: np.ndarray  # (m, n_params)
    rhs: np.ndarray  # (m,)
    #: per row (a bool for every row alike)
    equality: np.ndarray | bool = False
    #: both strategies take it (the model strategy keeps only affine constraints exact)
    affine = True

    def __post_init__(self) -> None:
        rows = np.broadcast_to(np.asarray(self.equality, dtype=bool), np.shape(self.rhs))
        object.__setattr__(self, "equality", rows.copy())

    @staticmethod
    def stack(parts: Sequence[AffineConstraint]) -> AffineConstraint:
        """Several constraints as one, their rows in order."""
        return AffineConstraint(np.vstack([p.coef for p in parts]),
                                np.concatenate([p.rhs for p in parts]),
                                np.concatenate([p.equality for p in parts]))

    def expr(self, theta) -> list:
        """The constraints on the CVXPY variable theta: the "==" rows, then the "<=" rows."""
        eq = np.asarray(self.equality)
        out = []
        if eq.any():
            out.append(self.coef[eq] @ theta == self.rhs[eq])
        if not eq.all():
            out.append(self.coef[~eq] @ theta <= self.rhs[~eq])
        return out

    def verify(self, surrogate: Surrogate, theta: np.ndarray):
        """The solver's point polished by Newton steps in the null space of the binding rows,
        with every row's multiplier from the KKT conditions: (params, value, decrement,
        steps, duals), or None when it cannot be verified."""
        from .program.verify import active, polish

        checked = polish(surrogate, theta, active(self, theta))
        if checked is None:
            return None
        return (*checked, self.duals(surrogate.gradient(checked[0]), checked[0]))

    def duals(self, grad_objective: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Every row's multiplier at ``theta`` from the KKT conditions (the objective's
        gradient there)."""
        from .program.verify import affine_duals

        return affine_duals(grad_objective, self, theta)


@dataclass(frozen=True, eq=False)
class CostBound:
    r"""The cost estimator C_hat(theta) = (1/N) sum_i S_i w_i(theta) around the anchor nu, and the
    budget B it must meet (paper, Extensions). With k_i = S_i w_i(nu) / N:

    * linearised: C_hat(nu) + a . (theta - nu) (= or <=) B, a = sum_i k_i g_i. Affine and exact
      at nu, so at convergence (theta = nu) the estimated cost meets B.
    * conservative: sum_{k_i >= 0} k_i exp(g_i . (theta - nu))
      + sum_{k_i < 0} k_i (1 + l_i(theta) - l_i(nu)) <= B, a convex upper bound of C_hat (the
      mirror of Lemmas 3-4; exact without a cap), so every iterate is feasible for the estimator.

    Attributes
    ----------
    coef : ndarray (n_rollouts,)
        k_i.
    gradient : ndarray (n_params,)
        a = grad C_hat(nu).
    exp_grad : ndarray (n_pos, n_params)
        g_i of the rollouts with k_i > 0 (the exp-affine terms of the conservative form).
    """

    estimator: OffPolicyEstimator
    anchor: np.ndarray
    budget: float
    coef: np.ndarray
    gradient: np.ndarray
    anchor_loglik: np.ndarray
    exp_grad: np.ndarray

    @property
    def anchor_cost(self) -> float:
        """C_hat(nu)."""
        return float(self.coef.sum())

    def linearised(self, equality: bool = False) -> AffineConstraint:
        """a . theta (= or <=) B - C_hat(nu) + a . nu."""
        rhs = self.budget - self.anchor_cost + float(self.gradient @ self.anchor)
        return AffineConstraint(coef=self.gradient[None, :], rhs=np.array([rhs]), equality=equality)

    @property
    def exp_mask(self) -> np.ndarray:
        return self.coef > 0

    @property
    def log_term_weights(self) -> np.ndarray:
        """|k_i| of the rollouts with k_i < 0 (0 elsewhere): weights of the log terms."""
        return np.maximum(-self.coef, 0.0)

    @property
    def constant(self) -> float:
        """The part of the conservative bound free of theta: sum_{k<0} k_i (1 - l_i(nu))."""
        m = self.coef < 0
        return float(self.coef[m] @ (1.0 - self.anchor_loglik[m]))

    #: the conservative form is curved: the exact strategy only
    affine = False
    #: every bound's row is an inequality
    equality = np.zeros(1, dtype=bool)

    def expr(self, theta):
        """The conservative bound <= B on the CVXPY variable theta (in-memory logs)."""
        import cvxpy as cp

        obj = self.estimator
        terms = [cp.Constant(self.constant)]
        if self.exp_grad.shape[0]:
            g = self.exp_grad
            terms.append(self.coef[self.exp_mask] @ cp.exp(g @ theta - g @ self.anchor))
        weights = obj.data.per_step(self.log_term_weights)
        rows = weights > 0
        if rows.any():
            terms.append(-obj.policy.weighted_log_prob_expr(theta, obj.phi[rows],
                                                            obj.actions[rows], weights[rows]))
        return cp.sum(cp.hstack(terms)) <= self.budget

    def conservative(self, params: np.ndarray) -> tuple[float, np.ndarray]:
        """The conservative bound at theta and its gradient, in one pass."""
        policy = self.estimator.policy.with_params(params)
        value, grad, _ = self.estimator.source.weighted_loglik(policy, self.log_term_weights, 1)
        value, grad = self.constant - value, -grad
        e = self.coef[self.exp_mask] * np.exp(self.exp_grad @ (params - self.anchor))
        return float(value + e.sum()), grad + e @ self.exp_grad


@dataclass(frozen=True, eq=False)
class ConservativeBounds:
    """Several conservative budgets (:class:`CostBound`), each <= its B: checked at the
    solver's point, not moved (their curvature would have to enter the Newton system)."""

    bounds: tuple[CostBound, ...]
    affine = False

    def expr(self, theta) -> list:
        return [bound.expr(theta) for bound in self.bounds]

    def verify(self, surrogate: Surrogate, theta: np.ndarray):
        """(params, value, decrement, 0, duals) at a feasible stationary point of the
        Lagrangian, or None (see :func:`~ipower_cvx.program.verify.verify_conservative`)."""
        from .program.verify import verify_conservative

        return verify_conservative(surrogate, self.bounds, theta)


def combine(parts: Sequence[AffineConstraint | CostBound]
            ) -> AffineConstraint | ConservativeBounds | None:
    """The budgets' constraints at one anchor as the one object the programs take: affine
    rows stacked, or the conservative bounds together (a fit's budgets share one form)."""
    if not parts:
        return None
    if all(part.affine for part in parts):
        return AffineConstraint.stack(parts)  # type: ignore[arg-type]
    return ConservativeBounds(tuple(parts))  # type: ignore[arg-type]
