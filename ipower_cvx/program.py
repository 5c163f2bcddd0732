"""The inner step: argmax_theta L_nu(theta) as a disciplined convex program, solved by Clarabel.

The program is built from a :class:`~ipower_cvx.bounds.Surrogate` (it never reads files):

    maximize   sum_t w_t log pi_theta(a_t | x_t)           (log terms, w_t = max(c_i, 0) >= 0)
             + sum_{c_i < 0} c_i exp(g_i . (theta - nu))    (exp-affine terms)
             - l2 ||theta||^2

divided by ``sum_i |c_i|`` so that its scale does not depend on the returns or the weights.
Steps whose weight is zero are left out. The problem is checked to be DCP before it is solved.

Why it does not simply trust the solver: on realistic surrogates Clarabel with default settings
can stop at InsufficientProgress or report ``optimal_inaccurate``. Each accepted solution is
therefore *verified* in numpy on the exact surrogate, which is smooth and concave. The solver's
point must already be near-optimal (relative Newton decrement, an estimate of L* - L, at most
``SOLVER_TOL``); damped Newton steps from it must then bring the decrement under ``VERIFY_TOL``;
and the value may not fall below the anchor's. The verified point is returned. The attempts, in
order:

1. Clarabel without iterative refinement (about half the time of the default on large logs);
2. Clarabel with its default settings;
3. Clarabel with a shorter maximum step (0.8 of the way to the cone boundary) and more
   iterations: this rescues the learned-sigma Gaussian surrogates on which the defaults stop
   with InsufficientProgress;
4. shorter still (0.5), without equilibration.

A candidate counts when CVXPY reports ``optimal`` or ``optimal_inaccurate`` *and* verification
passes; otherwise the next attempt runs. ``infeasible``, ``unbounded`` or no verified point after
every attempt raise :class:`~ipower_cvx.errors.SolverError`, saying what to change.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from .bounds import Surrogate
from .errors import SolverError

#: Clarabel settings tried in order (see the module docstring).
CLARABEL_ATTEMPTS: tuple[dict, ...] = (
    {"iterative_refinement_enable": False},
    {},
    {"max_step_fraction": 0.8, "max_iter": 500},
    {"max_step_fraction": 0.5, "max_iter": 1000, "equilibrate_enable": False},
)

#: accepted Newton decrement (squared, halved: an estimate of L* - L(theta)), relative to scale
VERIFY_TOL = 1e-12
_MAX_POLISH_STEPS = 30
#: the largest Newton decrement (relative, an estimate of L* - L) accepted at the solver's point
SOLVER_TOL = 1e-6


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
        Newton steps taken in verification.
    solve_seconds : float
        Wall time of the build, the solves and the verification.
    """

    params: np.ndarray
    value: float
    status: str
    attempts: int
    newton_decrement: float
    polish_steps: int
    solve_seconds: float


def build_problem(surrogate: Surrogate) -> tuple[cp.Problem, cp.Variable]:
    """The CVXPY problem of the inner step (scaled), and its parameter variable."""
    obj = surrogate.objective
    policy = obj.policy
    nu = surrogate.anchor
    scale = surrogate.scale
    theta = cp.Variable(nu.size, name="theta")

    weights = surrogate.step_weights
    rows = weights > 0
    terms = []
    if rows.any():
        terms.append(policy.weighted_log_prob_expr(theta, obj.phi[rows], obj.actions[rows],
                                                   weights[rows] / scale))
    if surrogate.exp_coef.size:
        g = surrogate.exp_grad
        terms.append((surrogate.exp_coef / scale) @ cp.exp(g @ theta - g @ nu))
    if surrogate.l2 > 0:
        terms.append(-(surrogate.l2 / scale) * cp.sum_squares(theta))
    problem = cp.Problem(cp.Maximize(cp.sum(cp.hstack(terms)) if terms else cp.Constant(0.0)))
    if not problem.is_dcp():
        raise SolverError("the inner program is not DCP", "not_dcp",
                          f"this is a bug in the {policy.family} family's CVXPY expression")
    return problem, theta


def _polish(surrogate: Surrogate, start: np.ndarray) -> tuple[np.ndarray, float, float, int] | None:
    """Damped Newton steps on the exact surrogate from ``start``.

    Returns (params, value, initial relative decrement, steps), or None when the point cannot
    be verified (the decrement stays above tolerance, or the value is not finite).
    """
    scale = surrogate.scale
    params = np.asarray(start, dtype=np.float64).copy()
    try:
        value = surrogate.value(params)
    except ValueError:  # outside the family's domain (a learned sigma <= 0)
        return None
    first = None
    for step in range(_MAX_POLISH_STEPS + 1):
        grad, hess = surrogate.gradient(params), surrogate.hessian(params)
        direction = np.linalg.lstsq(-hess, grad, rcond=None)[0]
        decrement = float(grad @ direction) / 2 / scale
        if not np.isfinite(value) or not np.isfinite(decrement):
            return None
        if first is None:
            first = decrement
            if first > SOLVER_TOL:
                # verification, not a second solver: the solver's own point must be near-optimal
                return None
        if decrement <= VERIFY_TOL:
            return params, value, first, step
        if step == _MAX_POLISH_STEPS:
            return None
        t = 1.0
        while t > 1e-10:  # backtracking on the exact surrogate (Armijo)
            trial = params + t * direction
            try:
                trial_value = surrogate.value(trial)
            except ValueError:
                trial_value = -np.inf
            if trial_value >= value + 0.25 * t * float(grad @ direction):
                break
            t /= 2
        else:
            return None
        params, value = trial, trial_value
    return None


def solve_surrogate(surrogate: Surrogate, solver: str = "CLARABEL") -> InnerSolution:
    """Maximise the surrogate; return a verified optimum or raise :class:`SolverError`."""
    started = time.perf_counter()
    problem, theta = build_problem(surrogate)
    anchor_value = surrogate.anchor_value
    solver = solver.upper()
    attempts = CLARABEL_ATTEMPTS if solver == "CLARABEL" else ({},)
    statuses = []
    for attempt, settings in enumerate(attempts, start=1):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an inaccurate status is handled below
                # no warm start: after a failed solve CVXPY would reuse the failed state
                problem.solve(solver=solver, warm_start=False, **settings)
        except cp.error.SolverError as exc:
            statuses.append(f"solver_error ({str(exc).splitlines()[0]})")
            continue
        statuses.append(problem.status)
        if problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            raise SolverError("the inner program is infeasible", problem.status,
                              "Loosen the constraints (a larger budget) or check the cost column")
        if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or theta.value is None:
            continue
        checked = _polish(surrogate, theta.value)
        if checked is None:
            continue
        params, value, decrement, steps = checked
        if value < anchor_value - 1e-9 * max(1.0, abs(anchor_value)):
            continue  # a maximiser can never be worse than the anchor, which is feasible
        return InnerSolution(params=params, value=value, status=problem.status, attempts=attempt,
                             newton_decrement=decrement, polish_steps=steps,
                             solve_seconds=time.perf_counter() - started)
    unbounded = any(s in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE) for s in statuses)
    if unbounded or surrogate.l2 == 0:
        advice = ("The surrogate has no finite maximiser" if unbounded else
                  "With l2 = 0 the surrogate may have no finite maximiser") + ": set l2 > 0 (--l2)"
    else:
        advice = (f"Try another solver (--solver, e.g. SCS), a larger l2 (now {surrogate.l2:g}), "
                  "a cap on the weights, or rescaled features")
    raise SolverError(f"no verified optimum of the inner program after {len(statuses)} solves "
                      f"with {solver} (statuses: {', '.join(statuses)})", statuses[-1], advice)
