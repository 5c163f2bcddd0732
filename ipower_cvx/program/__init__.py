"""The inner step: argmax_theta L_nu(theta) as a disciplined convex program, solved by Clarabel.

Two strategies reach the same optimum: :mod:`~ipower_cvx.program.exact` (one program holding
every logged step) and :mod:`~ipower_cvx.program.model` (a trust-region sequence of programs over
the parameters, fed by data passes). Both take a bound's terms and a constraint as objects
(:mod:`ipower_cvx.terms`, :class:`~ipower_cvx.constraints.AffineConstraint`,
:class:`~ipower_cvx.constraints.CostBound`), retry through :mod:`~ipower_cvx.program.solves` and
check their answer with :mod:`~ipower_cvx.program.verify`.

The exact program is built from a :class:`~ipower_cvx.bounds.Surrogate` (it never reads files):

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
4. shorter still (0.5), without equilibration;
5. SCS at tight tolerances (``SCS_FALLBACK``), when installed: slower, but it solves the
   conservative budget programs on which every Clarabel setting above stops early.

A candidate counts when CVXPY reports ``optimal`` or ``optimal_inaccurate`` *and* verification
passes; otherwise the next attempt runs. ``infeasible``, ``unbounded`` or no verified point after
every attempt raise :class:`~ipower_cvx.errors.SolverError`, saying what to change.
"""

from .exact import build_problem, solve_surrogate
from .model import (DENSE_MAX_PARAMS, KRYLOV_MAX, MODEL_TOL, ModelProgram, model_memory_bytes,
                    model_program, solve_model, uses_dense_hessian)
from .solves import CLARABEL_ATTEMPTS, SCS_FALLBACK, Constraint, InnerSolution
from .verify import SOLVER_TOL, VERIFY_TOL

__all__ = ["CLARABEL_ATTEMPTS", "DENSE_MAX_PARAMS", "KRYLOV_MAX", "MODEL_TOL", "SCS_FALLBACK",
           "SOLVER_TOL", "VERIFY_TOL", "Constraint", "InnerSolution", "ModelProgram",
           "build_problem", "model_memory_bytes", "model_program", "solve_model",
           "solve_surrogate", "uses_dense_hessian"]
