"""The model strategy (a trust-region sequence of programs over the parameters) reaches the exact
strategy's optimum: unconstrained, under an affine constraint, and through whole fits."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import optimize

from conftest import FAMILY_CASES, make_logs
from ipower_cvx import IPower, LoggedData, SoftmaxPolicy
from ipower_cvx.estimators import OffPolicyEstimator
from ipower_cvx.constraints import AffineConstraint
from ipower_cvx.program import solve_model, solve_surrogate
from ipower_cvx.program.model import ridge_bound
from reference import reference_surrogate, scipy_argmax


def _surrogate(case, signed, seed=11, n_rollouts=40, cap=20.0):
    data, logging = make_logs(case, seed=seed, n_rollouts=n_rollouts, signed=signed)
    s = OffPolicyEstimator(data, logging).surrogate(logging.params, cap=cap,
                                                    cv=0.9 if signed else 0.0, l2=1e-2)
    assert (s.coef < 0).any() == signed
    return s


def _close(a, b, rtol=1e-6):
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * np.abs(b).max())


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("signed", [False, True], ids=["positive", "signed"])
@pytest.mark.parametrize("hessian", ["dense", "free"])
@pytest.mark.parametrize("cap", [20.0, None], ids=["cap", "uncapped"])
def test_model_reaches_exact_optimum(case, signed, hessian, cap):
    s = _surrogate(case, signed, cap=cap)
    exact, model = solve_surrogate(s), solve_model(s, hessian=hessian)
    _close(model.params, exact.params)
    _close(model.params, scipy_argmax(s))
    assert model.value == pytest.approx(exact.value, rel=1e-10)


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_the_ridge_bounds_the_newton_decrement(case):
    """The certificate the model strategy stops on without building a step: g^T M^{-1} g / 2,
    solved with the dense curvature, never exceeds ||g||^2 / (4 l2), at random points of a
    signed bound."""
    s = _surrogate(case, signed=True)
    rng = np.random.default_rng(2)
    for _ in range(5):
        theta = s.anchor + 0.3 * rng.normal(size=s.anchor.size)
        if case == "gaussian_learned":
            theta[-1] = abs(theta[-1]) + 0.1  # a positive precision
        g, m = s.gradient(theta), -s.hessian(theta)
        assert 0.5 * g @ np.linalg.solve(m, g) <= ridge_bound(g, s.l2) * (1 + 1e-12)
        # and it is the decrement itself where the data add no curvature (M = 2 l2 I)
        ridge_only = 2 * s.l2 * np.eye(g.size)
        assert ridge_bound(g, s.l2) == pytest.approx(0.5 * g @ np.linalg.solve(ridge_only, g))


def _wide_softmax_surrogate(signed: bool):
    """A softmax over 25 actions and 19 features plus intercept: 500 parameters, 80 rounds."""
    rng = np.random.default_rng(21)
    names = [f"x_{j}" for j in range(19)]
    logging = SoftmaxPolicy(0.3 * rng.normal(size=(25, 20)), features=names, n_actions=25)
    X = rng.normal(size=(80, 19))
    actions, logp = logging.sample(X, rng)
    frame = pd.DataFrame(X, columns=names)
    frame["action"], frame["log_propensity"] = actions, logp
    frame["reward"] = rng.normal(size=80) + (0.3 if signed else 3.0)
    data = LoggedData.from_frame(frame)
    start = SoftmaxPolicy(features=names, n_actions=25)
    return OffPolicyEstimator(data, start).surrogate(start.params, cap=20.0,
                                                      cv=0.9 if signed else 0.0, l2=1e-2)


@pytest.mark.parametrize("signed", [False, True], ids=["positive", "signed"])
def test_wide_softmax_model_reaches_exact_optimum(signed):
    """p = 500: the Hessian-free steps (the default at this size) and the dense ones reach the
    optimum of the exact program, one CVXPY program over every logged row."""
    s = _wide_softmax_surrogate(signed)
    assert s.anchor.size == 500 and (s.coef < 0).any() == signed
    exact = solve_surrogate(s)
    for hessian in ("auto", "dense"):
        model = solve_model(s, hessian=hessian)
        _close(model.params, exact.params)
        assert model.value == pytest.approx(exact.value, rel=1e-10)


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("signed", [False, True], ids=["positive", "signed"])
@pytest.mark.parametrize("hessian", ["dense", "free"])
def test_model_from_another_start_reaches_exact_optimum(case, signed, hessian):
    """Started away from the anchor (where another method stopped), the trust region reaches
    the exact program's optimum all the same."""
    s = _surrogate(case, signed)
    start = s.anchor + 0.2 * np.random.default_rng(4).normal(size=s.anchor.size)
    if case == "gaussian_learned":
        start[-1] = abs(start[-1]) + 0.1  # a positive precision
    model, exact = solve_model(s, hessian=hessian, start=start), solve_surrogate(s)
    _close(model.params, exact.params)
    assert model.value == pytest.approx(exact.value, rel=1e-10)


def _binding_constraint(s, unconstrained, equality):
    """A random affine constraint that cuts the unconstrained optimum off (so it binds)."""
    rng = np.random.default_rng(3)
    coef = rng.normal(size=(1, s.anchor.size))
    coef *= np.sign(coef @ (unconstrained - s.anchor))  # the anchor is feasible, the optimum not
    # halfway between the anchor (feasible) and the unconstrained optimum
    rhs = coef @ (s.anchor + unconstrained) / 2
    return AffineConstraint(coef=coef, rhs=rhs, equality=equality)


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("equality", [False, True], ids=["le", "eq"])
@pytest.mark.parametrize("hessian", ["dense", "free"])
def test_model_reaches_exact_optimum_under_affine_constraint(case, equality, hessian):
    s = _surrogate(case, signed=True)
    constraint = _binding_constraint(s, solve_surrogate(s).params, equality)
    exact = solve_surrogate(s, constraint=constraint)
    model = solve_model(s, constraint=constraint, hessian=hessian)
    _close(model.params, exact.params)
    np.testing.assert_allclose(constraint.coef @ model.params, constraint.rhs, rtol=1e-8)

    # scipy on the surrogate written again, with the constraint as scipy takes it
    value = reference_surrogate(s)
    kind = "eq" if equality else "ineq"
    result = optimize.minimize(lambda p: -value(p), s.anchor, jac=lambda p: -s.gradient(p),
                               method="SLSQP", constraints=[{
                                   "type": kind, "fun": lambda p: constraint.rhs - constraint.coef @ p,
                                   "jac": lambda p: -constraint.coef}],
                               options={"ftol": 1e-15, "maxiter": 1000})
    _close(model.params, result.x, rtol=1e-5)
    assert model.value >= value(result.x) - 1e-9 * abs(value(result.x))


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_fits_agree_across_strategies(case):
    data, _ = make_logs(case, seed=5, n_rollouts=40, signed=True)
    kwargs = dict(policy=case.split("_")[0], iterations=4, cap=20.0, cv=0.99, l2=1e-2,
                  sigma=None if case != "gaussian" else 0.8)
    exact = IPower(strategy="exact", **kwargs).fit(data)
    model = IPower(strategy="model", **kwargs).fit(data)
    assert (exact.strategy_, model.strategy_) == ("exact", "model")
    for a, b in zip(model.path_, exact.path_):
        _close(a, b)


def test_auto_strategy_chooses_by_size():
    small, _ = make_logs("logistic", seed=1, n_rollouts=30)
    big, _ = make_logs("logistic", seed=1, n_rollouts=400)
    assert IPower("logistic", iterations=1).fit(small).strategy_ == "exact"
    assert IPower("logistic", iterations=1).fit(big).strategy_ == "model"


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_model_starts_outside_the_constraint(case):
    """An anchor that breaks the constraint (a logging policy over budget) is left in the first
    steps; here the optimum itself is feasible, so the answer is the unconstrained one."""
    s = _surrogate(case, signed=True)
    unconstrained = solve_surrogate(s).params
    inside = _binding_constraint(s, unconstrained, equality=False)
    flipped = AffineConstraint(coef=-inside.coef, rhs=-inside.rhs)
    assert (flipped.coef @ s.anchor > flipped.rhs).all()
    _close(solve_model(s, constraint=flipped).params, unconstrained)


@pytest.mark.parametrize("case", ["logistic", "softmax"])
def test_two_binding_rows_have_a_multiplier_each(case):
    """Every row of an affine constraint gets its own multiplier, from either strategy: each is
    the derivative of the optimal value in that row's right-hand side (a central finite
    difference of exact solves). Equalities, so that both rows bind."""
    s = _surrogate(case, signed=True)
    free = solve_surrogate(s).params
    rng = np.random.default_rng(4)
    coef = rng.normal(size=(2, s.anchor.size))
    coef *= np.sign(coef @ (free - s.anchor))[:, None]  # both rows cut the free optimum off
    rhs = coef @ (s.anchor + free) / 2
    rows = AffineConstraint(coef=coef, rhs=rhs, equality=True)
    exact, model = solve_surrogate(s, constraint=rows), solve_model(s, constraint=rows)
    np.testing.assert_allclose(coef @ exact.params, rhs, rtol=1e-7)
    assert exact.duals.shape == model.duals.shape == (2,)
    np.testing.assert_allclose(model.duals, exact.duals, rtol=1e-5)
    h = 1e-5 * (1 + np.abs(rhs))
    for j in range(2):
        step = np.eye(2)[j] * h[j]
        up = solve_surrogate(s, constraint=AffineConstraint(coef, rhs + step, True)).value
        down = solve_surrogate(s, constraint=AffineConstraint(coef, rhs - step, True)).value
        assert exact.duals[j] == pytest.approx((up - down) / (2 * h[j]), rel=1e-3)
    assert exact.dual == exact.duals[0] and np.abs(exact.duals).min() > 1e-6  # both matter


def test_the_closed_form_step_is_the_model_programs_optimum():
    """Without constraint rows the model step has a closed form (trust_region_step): the KKT
    point eta = c / (tau + lambda), lambda >= 0, on the ball when lambda > 0; its value at
    least Clarabel's on the same program, to Clarabel's tolerance (its interior point may sit
    1e-7 outside the ball, or 1e-6 short of the optimum)."""
    from ipower_cvx.program.model import model_program, trust_region_step

    rng = np.random.default_rng(0)
    for _ in range(100):
        k = int(rng.integers(1, 9))
        c = rng.normal(size=k) * 10 ** rng.uniform(-3, 3)
        tau = 10 ** rng.uniform(-4, 4, k)
        s = float(np.linalg.norm(c / tau))
        radius = s * 10 ** rng.uniform(-3, 0.5)
        eta = trust_region_step(c, tau, radius)
        lam = np.median(c / eta - tau)  # one multiplier for every coordinate
        np.testing.assert_allclose(c / eta - tau, lam, atol=1e-8 * (1 + abs(lam)))
        assert lam >= -1e-8 * float(tau.max())
        assert np.linalg.norm(eta) <= radius * (1 + 1e-12)
        if lam > 1e-8 * float(tau.max()):
            assert np.linalg.norm(eta) == pytest.approx(radius, rel=1e-12)
        u = model_program(1 << max(k - 1, 0).bit_length()).solve(
            c / s, np.sqrt(tau), radius / s, np.zeros(0), np.zeros(0), np.zeros(0, bool),
            "CLARABEL")[0]
        value = lambda e: c @ e - 0.5 * tau @ e**2  # noqa: E731
        assert value(eta) >= value(s * u) - 1e-6 * abs(value(s * u))
