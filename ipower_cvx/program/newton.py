"""The paper's inner step: a few Newton steps on the bound, in place of its maximum.

The paper's footnote: each outer iteration took 5 Newton steps from the anchor rather than
maximising the bound exactly. ``inner_steps=N`` (``--inner-steps N``) does the same with either
strategy, on the bound the strategy builds (in memory or passed over by a back end): from
theta = nu, N times

    d = -(H - 2 l2 I)^{-1} (g - 2 l2 theta),   theta <- theta + t d,

g and H the gradient and Hessian of the bound's data terms at theta, t the first of 1, 1/2,
1/4, ... at which the bound does not decrease (a full step on a concave function may overshoot;
a step past the family's domain is -inf). Each step is a pass over the log for the gradient
and Hessian and one per trial t; no budget is kept (the steps are unconstrained), and nothing
is verified: the point is not the bound's maximum, by design.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import SolverError
from .solves import InnerSolution

#: how often a step is halved before the point is taken as the bound's maximum to rounding
MAX_HALVINGS = 50


def newton_steps(surrogate, steps: int) -> InnerSolution:
    """``steps`` damped Newton steps on ``surrogate`` (L_nu minus the ridge) from its anchor."""
    started = time.perf_counter()
    l2 = surrogate.l2

    def evaluate(theta: np.ndarray):
        try:
            value, grad, hess = surrogate.model(theta, order=2)
        except ValueError:  # outside the family's domain
            return -np.inf, None, None
        with np.errstate(invalid="ignore"):
            if not (np.isfinite(value) and np.isfinite(grad).all() and np.isfinite(hess).all()):
                return -np.inf, None, None
        ridge = 2 * l2 * np.eye(theta.size)
        return value - l2 * float(theta @ theta), grad - 2 * l2 * theta, hess - ridge

    theta = np.array(surrogate.anchor, dtype=np.float64)
    value, grad, hess = evaluate(theta)
    if grad is None:
        raise SolverError("the surrogate is not finite at the anchor (outside the family's "
                          "domain, or a degenerate log)", "domain",
                          "Start from a valid policy (--init)")
    taken, decrement = 0, 0.0
    for _ in range(steps):
        direction = np.linalg.solve(-hess, grad)  # -H + 2 l2 I is positive definite
        decrement = float(grad @ direction) / 2  # lambda^2 / 2: L* - L, to second order
        for halving in range(MAX_HALVINGS + 1):
            trial = theta + direction / 2 ** halving
            trial_value, trial_grad, trial_hess = evaluate(trial)
            if trial_grad is not None and trial_value >= value:
                break
        else:
            break  # no step increases L: theta is its maximum to rounding
        theta, value, grad, hess = trial, trial_value, trial_grad, trial_hess
        taken += 1
    return InnerSolution(params=theta, value=value, status="newton", attempts=1,
                         newton_decrement=decrement / surrogate.scale, polish_steps=taken,
                         solve_seconds=time.perf_counter() - started)
