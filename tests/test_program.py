"""One inner step's argmax against an independent scipy maximisation of the same surrogate."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import FAMILY_CASES, make_logs
from ipower_cvx import SolverError
from ipower_cvx.estimators import OffPolicyEstimator
from ipower_cvx.program import CLARABEL_ATTEMPTS, build_problem, solve_surrogate
from reference import reference_surrogate, scipy_argmax


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("signed", [False, True], ids=["positive", "signed"])
def test_argmax_matches_scipy(case, signed):
    data, logging = make_logs(case, seed=7, n_rollouts=15, signed=signed)
    objective = OffPolicyEstimator(data, logging)
    s = objective.surrogate(logging.params, cap=None, cv=0.9 if signed else 0.0, l2=1e-2)
    assert (s.coef < 0).any() == signed
    value = reference_surrogate(s)
    assert s.value(s.anchor + 0.1) == pytest.approx(value(s.anchor + 0.1), rel=1e-10)

    expected = scipy_argmax(s)
    solution = solve_surrogate(s)
    assert solution.status in ("optimal", "optimal_inaccurate")
    np.testing.assert_allclose(solution.params, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
    assert solution.value == pytest.approx(value(expected), rel=1e-9)

    # the CVXPY program alone, before the numpy verification, already lands there
    problem, theta = build_problem(s)
    problem.solve(solver="CLARABEL")
    np.testing.assert_allclose(theta.value, expected, rtol=1e-3, atol=1e-4 * np.abs(expected).max())


def test_unbounded_surrogate_is_a_solver_error():
    """A learned-sigma Gaussian fitted to one positive return with l2 = 0: the density at the
    logged action grows without bound as sigma -> 0, so the program is unbounded."""
    data, logging = make_logs("gaussian_learned", seed=1, n_rollouts=1, max_steps=1, signed=False)
    objective = OffPolicyEstimator(data, logging)
    s = objective.surrogate(logging.params, cap=None, baseline=0.0, l2=0.0)
    assert (s.coef > 0).all()
    with pytest.raises(SolverError, match="l2") as info:
        solve_surrogate(s)
    # Clarabel may call such a point optimal or optimal_inaccurate: verification refuses it
    # under every setting tried, and under the SCS fallback
    assert f"after {len(CLARABEL_ATTEMPTS) + 1} solves" in str(info.value)
