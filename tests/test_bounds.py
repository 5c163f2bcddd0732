"""Lemmas 1-4 of the paper on random small problems of every family (property-based).

The estimator is recomputed here from its definition, J_hat(theta) = b + (1/N) sum_i (R_i - b)
exp(l_i(theta) - l_0i), with l_i summed from scipy's log-densities, not from the code under test.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import approx_fprime

from conftest import FAMILY_CASES, make_logs, random_params
from ipower_cvx.estimators import OffPolicyEstimator, importance_weights, optimal_baseline
from ipower_cvx.program import build_problem
from reference import reference_log_prob
from reference import reference_estimate

cases = st.sampled_from(FAMILY_CASES)
seeds = st.integers(0, 10**6)


def _problem(case, seed, signed=True):
    data, logging = make_logs(case, seed, signed=signed)
    rng = np.random.default_rng(seed + 1)
    objective = OffPolicyEstimator(data, logging)
    return objective, logging, rng


@settings(max_examples=40, deadline=None)
@given(case=cases, seed=seeds, cv=st.floats(0, 1), l2=st.sampled_from([0.0, 1e-3, 0.1]))
def test_lower_bound_below_estimator_tight_at_anchor(case, seed, cv, l2):
    objective, logging, rng = _problem(case, seed)
    anchor = random_params(logging, rng, scale=0.3)
    s = objective.surrogate(anchor, cap=None, cv=cv, l2=l2)
    b = s.baseline

    def regularised(p):
        return reference_estimate(objective, p, b) - l2 * p @ p

    # equality and equal gradients at the anchor (Lemmas 2 and 4)
    assert s.value(anchor) == pytest.approx(regularised(anchor), rel=1e-9, abs=1e-12)
    assert s.anchor_value == pytest.approx(regularised(anchor), rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(s.gradient(anchor), approx_fprime(anchor, regularised, 1e-7),
                               rtol=1e-4, atol=1e-6)
    # below everywhere (Lemmas 1, 3 and 4 together)
    for _ in range(20):
        theta = random_params(logging, rng, scale=1.0)
        assert s.value(theta) <= regularised(theta) + 1e-10 * (1 + abs(regularised(theta)))


@settings(max_examples=30, deadline=None)
@given(case=cases, seed=seeds)
def test_log_term_below_and_exp_affine_term_above(case, seed):
    """Lemma 1: p_nu(1 + log p_theta / p_nu) <= p_theta; Lemma 4: p_nu exp(g.(theta-nu)) >= p_theta."""
    objective, logging, rng = _problem(case, seed)
    nu = random_params(logging, rng, scale=0.3)
    data = objective.data
    l_nu = np.add.reduceat(reference_log_prob(logging, nu, objective.phi, data.actions), data.starts)
    g = objective.loglik_grad(nu)
    for _ in range(10):
        theta = random_params(logging, rng, scale=1.0)
        l_theta = np.add.reduceat(reference_log_prob(logging, theta, objective.phi, data.actions),
                                  data.starts)
        p_nu, p_theta = np.exp(l_nu), np.exp(l_theta)
        assert np.all(p_nu * (1 + l_theta - l_nu) <= p_theta * (1 + 1e-10) + 1e-300)
        assert np.all(p_nu * np.exp(g @ (theta - nu)) >= p_theta * (1 - 1e-10))


@settings(max_examples=25, deadline=None)
@given(case=cases, seed=seeds, cv=st.floats(0, 1))
def test_inner_program_is_dcp_and_concave(case, seed, cv):
    objective, logging, rng = _problem(case, seed)
    s = objective.surrogate(random_params(logging, rng, 0.3), cap=20.0, cv=cv, l2=1e-3)
    problem, _ = build_problem(s)
    assert problem.is_dcp()
    # the numpy Hessian is negative semidefinite where the bound is concave
    assert np.linalg.eigvalsh(s.hessian(random_params(logging, rng))).max() <= 1e-9


def test_signed_coefficients_give_both_kinds_of_terms():
    objective, logging, _ = _problem("softmax", 3)
    s = objective.surrogate(logging.params, cap=None, cv=1.0)
    assert s.log_mask.any() and (~s.log_mask).any()
    assert s.exp_grad.shape == ((~s.log_mask).sum(), logging.n_params)


def test_weights_and_baseline_closed_forms():
    log_w = np.log(np.array([0.5, 2.0, 40.0]))
    np.testing.assert_allclose(importance_weights(log_w, cap=20.0), [0.5, 2.0, 20.0])
    np.testing.assert_allclose(importance_weights(log_w, cap=None), [0.5, 2.0, 40.0])
    R = np.array([1.0, -2.0, 3.0])
    w = np.array([0.5, 2.0, 4.0])
    # b* minimises sum ((R - b) w)^2: derivative zero at sum R w^2 / sum w^2
    b = optimal_baseline(R, w)
    assert b == pytest.approx((R @ w**2) / (w @ w))
    assert optimal_baseline(R, np.ones(3)) == pytest.approx(R.mean())
    # the huge log weights of long rollouts stay finite with a cap, and are refused without one
    huge = np.array([800.0, -900.0])
    np.testing.assert_allclose(importance_weights(huge, cap=20.0), [20.0, np.exp(-900.0)])
    with pytest.raises(ValueError, match="set a cap"):
        importance_weights(huge, cap=None)
