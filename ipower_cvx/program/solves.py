"""What both strategies share: the solver settings tried in turn, the retry loop over them,
the typed error when none works, and the verified solution they return."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeAlias

import cvxpy as cp
import numpy as np

from ..errors import SolverError, first_line

if TYPE_CHECKING:
    from ..constraints import AffineConstraint, ConservativeBounds

#: Clarabel settings tried in order (see the module docstring).
CLARABEL_ATTEMPTS: tuple[dict, ...] = (
    {"iterative_refinement_enable": False},
    {},
    {"max_step_fraction": 0.8, "max_iter": 500},
    {"max_step_fraction": 0.5, "max_iter": 1000, "equilibrate_enable": False},
)

#: the exact strategy's last resort after Clarabel's attempts: SCS (first-order, slower) at
#: tight tolerances; seen needed on conservative budget programs of the auction simulator,
#: where every Clarabel setting stops at InsufficientProgress
SCS_FALLBACK = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}


def attempts(solver: str, first: bool = True, scs: bool = False) -> list[tuple[str, dict]]:
    """(solver, settings) pairs to try in turn: every setting of :data:`CLARABEL_ATTEMPTS` (from
    the second with ``first`` False), then SCS (``scs``, when installed), or the one solver."""
    if solver != "CLARABEL":
        return [(solver, {})]
    out = [("CLARABEL", settings) for settings in CLARABEL_ATTEMPTS[0 if first else 1:]]
    if scs and "SCS" in cp.installed_solvers():
        out.append(("SCS", SCS_FALLBACK))
    return out


def solve_in_turn(problem: cp.Problem, tries: list[tuple[str, dict]],
                  accept: Callable[[str], Any]) -> tuple[Any, list[str]]:
    """Solve ``problem`` with each of ``tries`` until ``accept(status)`` returns something
    other than None: (that, the statuses seen). A solver's exception is a status too."""
    statuses: list[str] = []
    for name, settings in tries:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an inaccurate status is the caller's to judge
                # no warm start: after a failed solve CVXPY would reuse the failed state
                problem.solve(solver=name, warm_start=False, **settings)
        except (cp.error.SolverError, ValueError) as exc:
            # CVXPY refuses data that are not finite with a ValueError (weights that underflow
            # to subnormals make the scaled terms overflow): a solver status, not a bug
            statuses.append(f"solver_error ({first_line(exc)})")
            continue
        statuses.append(problem.status)
        result = accept(problem.status)
        if result is not None:
            return result, statuses
    return None, statuses


def _tally(statuses: list[str]) -> str:
    """The statuses of the attempts, a repeated one counted rather than repeated."""
    counts = dict.fromkeys(statuses, 0)
    for status in statuses:
        counts[status] += 1
    return ", ".join(s if n == 1 else f"{n} x {s}" for s, n in counts.items())


def failure(what: str, statuses: list[str], solver: str, advice: str) -> SolverError:
    """The typed error after every attempt failed."""
    return SolverError(f"{what} after {len(statuses)} solves with {solver} (statuses: "
                       f"{_tally(statuses)})", statuses[-1], advice)


#: the advice on an infeasible program, from either strategy
INFEASIBLE_ADVICE = "Loosen the constraints (a larger budget) or check the cost column"


@dataclass(frozen=True)
class InnerSolution:
    """The verified argmax of one surrogate.

    Attributes
    ----------
    params : ndarray (n_params,)
        theta_t.
    value : float
        L_nu(theta_t).
    status : str
        CVXPY's status for the accepted solve (``optimal`` or ``optimal_inaccurate``).
    attempts : int
        Solves it took (1 when the first settings worked).
    newton_decrement : float
        lambda^2 / 2 at the solver's point before polishing, relative to the objective's scale:
        how far from optimal the solver's own answer was.
    polish_steps : int
        Newton steps taken in verification (exact strategy) or trust-region steps (model).
    solve_seconds : float
        Wall time of the build, the solves and the verification.
    dual : float
        The first constraint row's Lagrange multiplier at theta_t (the budget's): the increase
        of the optimal L_nu per unit of extra budget (0 when it does not bind; NaN without a
        constraint). ``duals`` holds every row's.
    """

    params: np.ndarray
    value: float
    status: str
    attempts: int
    newton_decrement: float
    polish_steps: int
    solve_seconds: float
    dual: float = float("nan")
    duals: np.ndarray | None = None


#: the budgets at one anchor as the programs take them: affine rows (linearised), or the
#: conservative bounds (:func:`~ipower_cvx.bounds.combine`)
Constraint: TypeAlias = "AffineConstraint | ConservativeBounds"
