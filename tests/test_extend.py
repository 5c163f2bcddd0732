"""Extending the package without changing it: a toy family, a toy objective and a toy
constraint, each defined here alone and fitted end to end (docs/design.md, "How to extend").
Each fit is checked against an independent answer: a closed-form relation to a built-in fit,
or the constrained argmax solved again in plain CVXPY."""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import pytest

from conftest import make_logs
from ipower_cvx import IPower, Policy, SolverError
from ipower_cvx.bounds import AffineConstraint
from ipower_cvx.estimators import importance_weights
from ipower_cvx.objectives import Objective, VariancePenalised
from ipower_cvx.policies import FAMILIES, DiscretePolicy


# ------------------------------------------------------------------ a toy family
class SteepLogistic(DiscretePolicy):
    """pi(1 | x) = sigmoid(2 theta . x): the logistic family with its logits doubled. The
    fit with ridge l2 is the logistic fit with ridge l2 / 4, at theta / 2, iterate by iterate
    (theta_logistic = 2 theta, and l2 ||theta||^2 = (l2 / 4) ||2 theta||^2)."""

    family = "steep_logistic"
    n_actions = 2

    def __init__(self, theta=None, *, features, intercept=True):
        super().__init__(features, intercept)
        self.theta = np.zeros(self.n_inputs) if theta is None else np.asarray(theta, float)

    @property
    def params(self):
        return self.theta.copy()

    def with_params(self, params):
        return SteepLogistic(params, features=self.features, intercept=self.intercept)

    def _z(self, phi, actions):
        return (2.0 * np.asarray(actions, float) - 1.0) * 2.0 * (phi @ self.theta)

    def log_prob(self, phi, actions):
        return -np.logaddexp(0.0, -self._z(phi, actions))

    def grad_log_prob(self, phi, actions):
        sign = 2.0 * np.asarray(actions, float) - 1.0
        return (2.0 * sign / (1.0 + np.exp(self._z(phi, actions))))[:, None] * phi

    def weighted_hessian(self, phi, actions, weights):
        p = 1.0 / (1.0 + np.exp(-self._z(phi, actions)))
        return -(phi.T * (4.0 * weights * p * (1.0 - p))) @ phi

    def log_prob_expr(self, params, phi, actions):
        sign = 2.0 * np.asarray(actions, float) - 1.0
        return -cp.logistic(-2.0 * cp.multiply(sign, phi @ params))

    def probabilities(self, phi):
        p1 = 1.0 / (1.0 + np.exp(-2.0 * (phi @ self.theta)))
        return np.column_stack([1.0 - p1, p1])

    def argmax(self, phi):
        return (phi @ self.theta > 0).astype(np.int64)

    def sample(self, X, rng):
        phi = self.design(X)
        actions = (rng.random(phi.shape[0]) < self.probabilities(phi)[:, 1]).astype(float)
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist()}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        return cls(theta, features=features, intercept=intercept)


@pytest.mark.parametrize("strategy", ["exact", "model"])
def test_a_family_defined_here_fits_end_to_end(strategy, monkeypatch, tmp_path):
    monkeypatch.setitem(FAMILIES, SteepLogistic.family, SteepLogistic)
    data, _ = make_logs("logistic", seed=4)
    kwargs = dict(iterations=3, cap=20.0, cv=0.9, strategy=strategy)
    toy = IPower(policy="steep_logistic", l2=4e-3, **kwargs).fit(data)
    logistic = IPower(policy="logistic", l2=1e-3, **kwargs).fit(data)
    np.testing.assert_allclose(2.0 * toy.path_, logistic.path_, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(toy.history_["ips"], logistic.history_["ips"], rtol=1e-8)
    # the family's JSON round-trips through the registry
    toy.policy_.save(tmp_path / "toy.json")
    back = Policy.load(tmp_path / "toy.json")
    assert isinstance(back, SteepLogistic)
    np.testing.assert_array_equal(back.params, toy.policy_.params)


# ------------------------------------------------------------------ a toy objective
class HalfIPS(Objective):
    """Half the importance-sampled estimate at baseline 0: (1/2N) sum_i m_i R_i w_i. Its
    argmax with ridge l2 is the ips argmax (cv = 0) with ridge 2 l2, iterate by iterate."""

    name = "half_ips"

    def value(self, estimator, state, cap, baseline):
        return 0.5 * state.estimate.ips

    def surrogate(self, estimator, state, *, cap, cv, baseline, l2):
        w = importance_weights(estimator.log_weights_of(state), cap)
        coef = 0.5 * estimator.counts * estimator.returns * w / estimator.n_logged
        loglik = estimator.log_weights_of(state) + estimator.logging_loglik
        return estimator.bound(state.params, loglik, coef, 0.0, l2)


@pytest.mark.parametrize("case", ["softmax", "gaussian"])
def test_an_objective_defined_here_fits_end_to_end(case):
    data, _ = make_logs(case, seed=5)
    family = dict(policy=case, sigma=0.8 if case == "gaussian" else None)
    toy = IPower(objective=HalfIPS(), iterations=3, cap=None, l2=1e-3, **family).fit(data)
    ips = IPower(objective="ips", iterations=3, cap=None, cv=0.0, l2=2e-3, **family).fit(data)
    np.testing.assert_allclose(toy.path_, ips.path_, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(toy.history_["objective"], 0.5 * ips.history_["ips"], rtol=1e-8)


def test_an_objective_is_given_by_name_or_as_an_instance():
    data, _ = make_logs("softmax", seed=6)
    by_name = IPower(objective="crm", variance_penalty=2.0, iterations=2).fit(data)
    instance = IPower(objective=VariancePenalised(2.0), iterations=2).fit(data)
    np.testing.assert_array_equal(by_name.path_, instance.path_)
    with pytest.raises(Exception, match="objective = 'nope'"):
        IPower(objective="nope").fit(data)


# ------------------------------------------------------------------ a toy constraint
@dataclass(frozen=True)
class ParamCap:
    """theta_j <= level: an affine constraint on one parameter (no cost column)."""

    j: int
    level: float
    conservative = False

    @property
    def name(self):
        return f"theta_{self.j}"

    def resolved(self, estimator):
        return self

    def at(self, estimator, state, cap):
        row = np.zeros((1, state.params.size))
        row[0, self.j] = 1.0
        return AffineConstraint(row, np.array([self.level]))

    def value(self, estimator, state, cap):
        return float(state.params[self.j])

    def infeasible(self, estimator, t):
        return SolverError(f"theta_{self.j} <= {self.level} cannot be met", "infeasible",
                           "raise the level")

    def support(self, estimator):
        return "any level is feasible"

    def gate_estimate(self, safety, policy):
        return None  # nothing to bound on the safety data

    def describe(self):
        return f"theta_{self.j}<={self.level:g}"


@pytest.mark.parametrize("strategy", ["exact", "model"])
def test_a_constraint_defined_here_fits_end_to_end(strategy):
    """One step (T = 1) from theta = 0 at baseline 0: with c_i = R_i w_i / N, the bound is
    sum_{c_i >= 0} c_i sum_t log sigmoid((2a_t - 1) theta . x_t)
    + sum_{c_i < 0} c_i exp(g_i . theta) - l2 ||theta||^2, g_i = sum_t (2a_t - 1) x_t / 2 (the
    gradient of l_i at 0), maximised under theta_j <= r: written again here in CVXPY."""
    data, _ = make_logs("logistic", seed=7)
    kwargs = dict(policy="logistic", iterations=1, cap=None, baseline=0.0, l2=1e-2)
    free = IPower(**kwargs).fit(data)
    j = int(np.argmax(free.policy_.params))
    level = 0.5 * float(free.policy_.params[j])  # half the free optimum's: it binds
    assert level > 0
    opt = IPower(strategy=strategy, constraints=[ParamCap(j, level)], **kwargs).fit(data)
    phi = np.column_stack([data.features, np.ones(data.n_steps)])
    sign = 2.0 * data.actions - 1.0
    l0 = data.lengths * np.log(0.5)  # log pi_0(a | x) = log 1/2 at every step
    c = data.returns * np.exp(l0 - data.logging_loglik) / data.n_rollouts
    g = np.add.reduceat(0.5 * sign[:, None] * phi, data.starts, axis=0)
    theta = cp.Variable(phi.shape[1])
    step_c = np.repeat(np.maximum(c, 0.0), data.lengths)
    terms = [step_c @ (-cp.logistic(-cp.multiply(sign, phi @ theta)))]
    if (c < 0).any():
        terms.append(c[c < 0] @ cp.exp(g[c < 0] @ theta))
    objective = cp.sum(cp.hstack(terms)) - 1e-2 * cp.sum_squares(theta)
    cp.Problem(cp.Maximize(objective), [theta[j] <= level]).solve(solver="CLARABEL")
    np.testing.assert_allclose(opt.policy_.params, theta.value, rtol=1e-5, atol=1e-6)
    assert opt.policy_.params[j] == pytest.approx(level, rel=1e-7)
    assert opt.history_["cost"].iloc[-1] == pytest.approx(level, rel=1e-7)
    assert opt.history_["dual"].iloc[-1] > 0  # binding
