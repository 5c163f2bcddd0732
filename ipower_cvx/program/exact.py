"""The exact strategy: one DCP program holding every logged step, solved by Clarabel (then the
other settings of :data:`~ipower_cvx.program.solves.CLARABEL_ATTEMPTS`, then SCS) and verified
in numpy (:mod:`~ipower_cvx.program.verify`)."""

from __future__ import annotations

import time

import cvxpy as cp

from ..bounds import Surrogate
from ..errors import SolverError
from .solves import (INFEASIBLE_ADVICE, Constraint, InnerSolution, _tally, attempts, failure,
                     solve_in_turn)
from .verify import polish


def build_problem(surrogate: Surrogate, constraint: Constraint | None = None
                  ) -> tuple[cp.Problem, cp.Variable]:
    """The CVXPY problem of the inner step (divided by the bound's scale), and its variable:
    the logged steps' log terms, each further term's expression, the ridge, the constraint's."""
    policy = surrogate.estimator.policy
    scale = surrogate.scale
    theta = cp.Variable(surrogate.anchor.size, name="theta")
    terms = [term.expr(theta, scale) for term in surrogate.terms]
    if surrogate.l2 > 0:
        terms.append(-(surrogate.l2 / scale) * cp.sum_squares(theta))
    constraints = [] if constraint is None else constraint.expr(theta)
    problem = cp.Problem(cp.Maximize(cp.sum(cp.hstack(terms))), constraints)
    if not problem.is_dcp():
        raise SolverError("the inner program is not DCP", "not_dcp",
                          f"this is a bug in the {policy.family} family's CVXPY expression")
    return problem, theta


def solve_surrogate(surrogate: Surrogate, solver: str = "CLARABEL",
                    constraint: Constraint | None = None, fallback: bool = True) -> InnerSolution:
    """Maximise the surrogate; return a verified optimum or raise :class:`SolverError`.

    Under a ``constraint`` the point is verified by the constraint itself (``verify``): an
    affine one polishes it by the projected Newton decrement (the Newton step restricted to
    the null space of the binding rows), the conservative bounds check the Lagrangian's
    stationarity, unpolished; both recompute the multipliers from the KKT conditions. After Clarabel's settings, SCS
    is tried (``fallback``), unless the caller has another way to take the step."""
    started = time.perf_counter()
    problem, theta = build_problem(surrogate, constraint)
    anchor_value = surrogate.anchor_value
    solver = solver.upper()
    tries = attempts(solver, scs=fallback)
    solves = 0

    def accept(status: str):
        """The verified (params, value, decrement, steps, duals), or None to try again."""
        nonlocal solves
        solves += 1
        # an "infeasible" verdict is not trusted at once: the next settings get their chance
        # (seen: Clarabel calling an always-feasible affine equality infeasible)
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or theta.value is None:
            return None
        if constraint is not None:
            return constraint.verify(surrogate, theta.value)
        checked = polish(surrogate, theta.value)
        if checked is None:
            return None
        if checked[1] < anchor_value - 1e-9 * max(1.0, abs(anchor_value)):
            return None  # a maximiser can never be worse than the anchor, which is feasible
        return (*checked, None)

    result, statuses = solve_in_turn(problem, tries, accept)
    if result is not None:
        params, value, decrement, steps, duals = result
        return InnerSolution(params=params, value=value, status=statuses[-1], attempts=solves,
                             newton_decrement=decrement, polish_steps=steps,
                             solve_seconds=time.perf_counter() - started,
                             dual=float("nan") if duals is None else float(duals[0]),
                             duals=duals)
    if cp.INFEASIBLE in statuses:  # a confident verdict; an inaccurate one is a solver failure
        raise SolverError(f"the inner program is infeasible (statuses: {_tally(statuses)})",
                          "infeasible", INFEASIBLE_ADVICE)
    unbounded = any(s in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE) for s in statuses)
    if unbounded or surrogate.l2 == 0:
        advice = ("The surrogate has no finite maximiser" if unbounded else
                  "With l2 = 0 the surrogate may have no finite maximiser") + ": set l2 > 0 (--l2)"
    else:
        advice = (f"Try another solver (--solver, e.g. SCS), a larger l2 (now {surrogate.l2:g}), "
                  "a cap on the weights, or rescaled features")
    raise failure("no verified optimum of the inner program", statuses, solver, advice)
