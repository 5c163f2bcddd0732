"""The shared verification of an inner optimum, in numpy on the exact surrogate: damped
Newton steps (in the null space of the binding rows of an affine constraint), the stationarity
of the Lagrangian under the conservative one, and the multipliers from the KKT conditions."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import null_space

if TYPE_CHECKING:
    from ..bounds import Surrogate
    from ..constraints import AffineConstraint, CostBound

#: accepted Newton decrement (squared, halved: an estimate of L* - L(theta)), relative to scale
VERIFY_TOL = 1e-20
#: relative decrement under which Newton's method converges quadratically (full steps)
NEWTON_REGION = 1e-8
#: a stalled decrement under this is the rounding noise of the sums (see at_noise_floor)
NOISE_FLOOR = 1e-16
_MAX_POLISH_STEPS = 30
#: the largest Newton decrement (relative, an estimate of L* - L) accepted at the solver's point
SOLVER_TOL = 1e-6


def kkt_duals(grad_objective: np.ndarray, rows: np.ndarray, binding: np.ndarray) -> np.ndarray:
    """The multipliers alpha of grad L = sum_j alpha_j a_j over the constraint rows a_j (m,
    n_params) that bind (least squares; 0 for the others): one per row."""
    duals = np.zeros(rows.shape[0])
    if binding.any():
        duals[binding] = np.linalg.lstsq(rows[binding].T, grad_objective, rcond=None)[0]
    return duals


def affine_duals(grad_objective: np.ndarray, constraint: AffineConstraint, theta: np.ndarray
                 ) -> np.ndarray:
    """:func:`kkt_duals` of an affine constraint at theta."""
    return kkt_duals(grad_objective, constraint.coef, binding(constraint, theta))


def at_noise_floor(decrement: float, previous: float | None) -> bool:
    """Newton's decrement stopped shrinking at a level float sums cannot resolve further.

    Near the optimum each Newton step squares the decrement; once the gradient is at the
    rounding noise of its sum over many steps, it stalls instead. Under ``NOISE_FLOOR`` a
    stall is the end: nothing smaller can be verified."""
    return previous is not None and decrement <= NOISE_FLOOR and decrement > 0.5 * previous


def violation(constraint: AffineConstraint | None, theta: np.ndarray) -> float:
    """By how much theta breaks the constraint beyond rounding (0 when it holds)."""
    if constraint is None:
        return 0.0
    excess = constraint.coef @ theta - constraint.rhs
    excess = np.where(constraint.equality, np.abs(excess), excess)
    tolerance = 1e-9 * (1.0 + np.abs(constraint.rhs) + np.abs(constraint.coef) @ np.abs(theta))
    return float(np.max(np.maximum(excess - tolerance, 0.0)))


def binding(constraint: AffineConstraint, theta: np.ndarray) -> np.ndarray:
    """Which rows of ``constraint`` bind at theta (equalities always)."""
    slack = constraint.rhs - constraint.coef @ theta
    return np.asarray(constraint.equality) | (slack <= 1e-6 * (1.0 + np.abs(constraint.rhs)))


def active(constraint: AffineConstraint | None, theta: np.ndarray | None) -> np.ndarray | None:
    """The rows of ``constraint`` that bind at theta, or None."""
    if constraint is None or theta is None:
        return None
    binds = binding(constraint, theta)
    return constraint.coef[binds] if binds.any() else None


def polish(surrogate: Surrogate, start: np.ndarray, active: np.ndarray | None = None
            ) -> tuple[np.ndarray, float, float, int] | None:
    """Damped Newton steps on the exact surrogate from ``start`` (within the null space of the
    ``active`` constraint rows, so that binding constraints stay as they are).

    Returns (params, value, initial relative decrement, steps), or None when the point cannot
    be verified (the decrement stays above tolerance, or the value is not finite).
    """
    scale = surrogate.scale
    basis = None if active is None else null_space(active)
    params = np.asarray(start, dtype=np.float64).copy()
    try:
        value = surrogate.varying(params)
    except ValueError:  # outside the family's domain (a learned sigma <= 0)
        return None
    first = previous = None
    for step in range(_MAX_POLISH_STEPS + 1):
        grad, hess = surrogate.derivatives(params)
        if basis is None:
            direction = np.linalg.lstsq(-hess, grad, rcond=None)[0]
        else:
            direction = basis @ np.linalg.lstsq(-basis.T @ hess @ basis, basis.T @ grad,
                                                rcond=None)[0]
        decrement = float(grad @ direction) / 2 / scale
        if not np.isfinite(value) or not np.isfinite(decrement):
            return None
        if first is None:
            first = decrement
            if first > SOLVER_TOL:
                # verification, not a second solver: the solver's own point must be near-optimal
                return None
        if decrement <= VERIFY_TOL or at_noise_floor(decrement, previous):
            return params, surrogate.constant + value, first, step
        previous = decrement
        if step == _MAX_POLISH_STEPS:
            return None
        # backtracking on the exact surrogate (Armijo); this close to the optimum the increase
        # is below float resolution, so a full Newton step only has to not lose value
        sufficient = 0.25 if decrement > NEWTON_REGION else 0.0
        t = 1.0
        while t > 1e-10:
            trial = params + t * direction
            try:
                trial_value = surrogate.varying(trial)
            except ValueError:
                trial_value = -np.inf
            slack = 0.0 if sufficient else surrogate.rounding(params)
            if trial_value >= value + sufficient * t * float(grad @ direction) - slack:
                break
            t /= 2
        else:
            return None
        params, value = trial, trial_value
    return None


def verify_conservative(surrogate: Surrogate, bounds: Sequence[CostBound], theta: np.ndarray
                        ) -> tuple[np.ndarray, float, float, int, np.ndarray] | None:
    """Check a solver's point under (curved) conservative constraints, without moving it:
    feasible, and a stationary point of the Lagrangian L - sum_j alpha_j C_j (concave) to
    SOLVER_TOL. Returns (theta, value, decrement, 0, the multipliers alpha_j)."""
    try:
        value = surrogate.value(theta)
        costs = [bound.conservative(theta) for bound in bounds]
    except ValueError:
        return None
    levels = np.array([bound.budget for bound in bounds])
    slack = levels - np.array([cost for cost, _ in costs])
    if (slack < -1e-7 * np.maximum(1.0, np.abs(levels))).any():
        return None
    binds = slack <= 1e-6 * np.maximum(1.0, np.abs(levels))
    gradients = np.array([grad for _, grad in costs])
    grad, hess = surrogate.derivatives(theta)
    alpha = np.maximum(kkt_duals(grad, gradients, binds), 0.0)
    # the conservative bounds' Hessians are PSD; leaving them out of the Newton system only
    # makes the check stricter (a smaller curvature, a larger decrement)
    lagrangian = grad - alpha @ gradients
    decrement = float(lagrangian @ np.linalg.lstsq(-hess, lagrangian, rcond=None)[0]) / 2
    decrement /= surrogate.scale
    if not np.isfinite(decrement) or decrement > SOLVER_TOL:
        return None
    return theta, value, decrement, 0, alpha
