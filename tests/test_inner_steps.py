"""--inner-steps N (the paper's protocol, issue 37): N Newton steps on the bound from its anchor
per outer iteration instead of its maximum, checked against the same steps written out in numpy
on a logistic log (log terms and exp-affine terms both, from the closed-form bound)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.special import expit, log_expit

from ipower_cvx import Budget, IPower


def _log(n=400, seed=0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    p1 = expit(0.5 * x[:, 0] - 0.3 * x[:, 1] + 0.1)
    a = (rng.random(n) < p1).astype(np.int64)
    reward = x[:, 1] + 0.8 * (a == (x[:, 0] > 0)) - 0.3  # signed: both kinds of term
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "action": a,
                         "propensity": np.where(a == 1, p1, 1 - p1), "reward": reward})


def numpy_newton(df: pd.DataFrame, iterations: int, steps: int, l2: float) -> list[np.ndarray]:
    """The outer loop with cap None and cv 0 (b = 0), each inner step ``steps`` damped Newton
    steps on L_nu(theta) = sum_{c >= 0} c (1 + l(theta) - l(nu)) + sum_{c < 0} c exp(g(nu) .
    (theta - nu)) - l2 |theta|^2, c = R w(nu) / N, written from the formulas."""
    phi = np.column_stack([df[["x_0", "x_1"]].to_numpy(), np.ones(len(df))])
    sign = 2.0 * df["action"].to_numpy() - 1.0
    reward, logged = df["reward"].to_numpy(), np.log(df["propensity"].to_numpy())
    theta, path = np.zeros(3), [np.zeros(3)]
    for _ in range(iterations):
        nu = theta
        z_nu = sign * (phi @ nu)
        c = reward * np.exp(log_expit(z_nu) - logged) / len(df)
        pos = c >= 0
        slopes = (sign * expit(-z_nu))[:, None] * phi  # grad of l at nu

        def value(t):
            z = sign * (phi @ t)
            return (c[pos] @ (1 + log_expit(z[pos]) - log_expit(z_nu[pos]))
                    + c[~pos] @ np.exp(slopes[~pos] @ (t - nu)) - l2 * t @ t)

        def derivatives(t):
            z = sign * (phi @ t)
            e = c[~pos] * np.exp(slopes[~pos] @ (t - nu))
            grad = (c[pos] * sign[pos] * expit(-z[pos])) @ phi[pos] + e @ slopes[~pos] - 2 * l2 * t
            curv = c[pos] * expit(z[pos]) * expit(-z[pos])
            hess = (-(phi[pos].T * curv) @ phi[pos] + (slopes[~pos].T * e) @ slopes[~pos]
                    - 2 * l2 * np.eye(3))
            return grad, hess

        t, v = nu.copy(), value(nu)
        for _ in range(steps):
            grad, hess = derivatives(t)
            d = np.linalg.solve(-hess, grad)
            for halving in range(51):
                trial = t + d / 2 ** halving
                if value(trial) >= v:
                    break
            t, v = trial, value(trial)
        theta = t
        path.append(theta)
    return path


@pytest.mark.parametrize("strategy", ["exact", "model"])
@pytest.mark.parametrize("steps", [1, 5])
def test_inner_steps_are_the_newton_steps_written_out(strategy, steps):
    df = _log()
    assert (df["reward"] < 0).any() and (df["reward"] > 0).any()
    fit = IPower(policy="logistic", iterations=4, inner_steps=steps, cap=None, cv=0.0, l2=1e-2,
                 tol=0.0, strategy=strategy).fit(df)
    expected = numpy_newton(df, 4, steps, 1e-2)
    # one step: the same arithmetic to 1e-12; five: the last steps are tiny, and whether one
    # is halved is decided at the rounding of L (its two sums are taken in other orders)
    np.testing.assert_allclose(fit.path_, np.array(expected), rtol=0,
                               atol=1e-12 if steps == 1 else 1e-8)
    assert set(fit.history_["status"].iloc[1:]) == {"newton"}


def test_many_steps_reach_the_maximum_and_one_does_not():
    """Newton's steps converge to the bound's maximum: 30 of them end where the exact strategy
    ends, one step does not."""
    df = _log(seed=1)
    exact = IPower(policy="logistic", iterations=2, cap=None, cv=0.0, l2=1e-2, tol=0.0,
                   strategy="exact").fit(df).path_
    many = IPower(policy="logistic", iterations=2, inner_steps=30, cap=None, cv=0.0, l2=1e-2,
                  tol=0.0).fit(df).path_
    one = IPower(policy="logistic", iterations=2, inner_steps=1, cap=None, cv=0.0, l2=1e-2,
                 tol=0.0).fit(df).path_
    np.testing.assert_allclose(many, exact, atol=1e-7)
    assert np.abs(one - exact).max() > 1e-4


def test_inner_steps_refuse_a_budget():
    df = _log().assign(cost=1.0)
    with pytest.raises(Exception, match="inner_steps takes unconstrained Newton steps"):
        IPower(policy="logistic", inner_steps=5, constraints=[Budget("cost", 1.0)]).fit(df)
