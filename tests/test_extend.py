"""Extending the package without changing it: a toy family, a toy objective and a toy
constraint, each defined here alone and fitted end to end (docs/design.md, "How to extend").
Each fit is checked against an independent answer: a closed-form relation to a built-in fit,
or the constrained argmax solved again in plain CVXPY."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import pandas as pd
import pytest

from conftest import make_logs
from ipower_cvx import (Budget, IPower, LoggedData, ParameterError, SolverError, cli, load_policy,
                        register_family)
from ipower_cvx.estimators import OffPolicyEstimator
from ipower_cvx.constraints import AffineConstraint
from ipower_cvx.estimators import importance_weights
from ipower_cvx.extend import register_objective
from ipower_cvx.objectives import OBJECTIVES, Objective, VariancePenalised
from ipower_cvx.params import PARAMS
from ipower_cvx.policies import FAMILIES, DiscretePolicy
from ipower_cvx.split import SELECTION, Split


# ------------------------------------------------------------------ a family with a setting
class ScaledLogistic(DiscretePolicy):
    """pi(1 | x) = sigmoid(s theta . x), its logit scale s a hyperparameter of its own
    (``logit_scale``, ``--logit-scale``). Its fit with ridge l2 is the logistic fit with ridge
    l2 / s^2, at theta / s, iterate by iterate."""

    family = "scaled_logistic"
    n_actions = 2
    hyperparameters = (dict(name="logit_scale", default=None, help="scaled_logistic only: "
                            "the logits' scale s (1 unless given).", low=0, open_low=True,
                            optional=True),)

    def __init__(self, theta=None, *, features, intercept=True, scale=1.0):
        super().__init__(features, intercept)
        self.theta = np.zeros(self.n_inputs) if theta is None else np.asarray(theta, float)
        self.scale = float(scale)

    @classmethod
    def starting(cls, features, intercept, logged, train, logit_scale=None, **others):
        policy = cls(features=features, intercept=intercept, scale=logit_scale or 1.0)
        policy.check_actions(logged)
        return policy

    @property
    def params(self):
        return self.theta.copy()

    def with_params(self, params):
        return type(self)(params, features=self.features, intercept=self.intercept,
                          scale=self.scale)

    def _z(self, phi, actions):
        return (2.0 * np.asarray(actions, float) - 1.0) * self.scale * (phi @ self.theta)

    def log_prob(self, phi, actions):
        return -np.logaddexp(0.0, -self._z(phi, actions))

    def grad_log_prob(self, phi, actions):
        sign = 2.0 * np.asarray(actions, float) - 1.0
        return (self.scale * sign / (1.0 + np.exp(self._z(phi, actions))))[:, None] * phi

    def weighted_hessian(self, phi, actions, weights):
        p = 1.0 / (1.0 + np.exp(-self._z(phi, actions)))
        return -(phi.T * (self.scale ** 2 * weights * p * (1.0 - p))) @ phi

    def log_prob_expr(self, params, phi, actions):
        sign = 2.0 * np.asarray(actions, float) - 1.0
        return -cp.logistic(-self.scale * cp.multiply(sign, phi @ params))

    def probabilities(self, phi):
        p1 = 1.0 / (1.0 + np.exp(-self.scale * (phi @ self.theta)))
        return np.column_stack([1.0 - p1, p1])

    def argmax(self, phi):
        return (phi @ self.theta > 0).astype(np.int64)

    def sample(self, X, rng):
        phi = self.design(X)
        actions = (rng.random(phi.shape[0]) < self.probabilities(phi)[:, 1]).astype(float)
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist(), "logit_scale": self.scale}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        return cls(theta, features=features, intercept=intercept, scale=spec["logit_scale"])


# ------------------------------------------------------------------ a toy family
class SteepLogistic(ScaledLogistic):
    """pi(1 | x) = sigmoid(2 theta . x): the logistic family with its logits doubled, no
    setting of its own. The fit with ridge l2 is the logistic fit with ridge l2 / 4, at
    theta / 2, iterate by iterate (theta_logistic = 2 theta, and l2 ||theta||^2 =
    (l2 / 4) ||2 theta||^2)."""

    family = "steep_logistic"
    hyperparameters = ()

    def __init__(self, theta=None, *, features, intercept=True, scale=2.0):
        super().__init__(theta, features=features, intercept=intercept, scale=2.0)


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
    back = load_policy(tmp_path / "toy.json")
    assert isinstance(back, SteepLogistic)
    np.testing.assert_array_equal(back.params, toy.policy_.params)


# ------------------------------------------------------------------ a toy objective
class HalfIPS(Objective):
    """Half the importance-sampled estimate at baseline 0: (1/2N) sum_i m_i R_i w_i. Its
    argmax with ridge l2 is the ips argmax (cv = 0) with ridge 2 l2, iterate by iterate."""

    name = "half_ips"

    def value(self, estimator, state, cap, baseline):
        return 0.5 * state.estimate.ips

    def surrogate(self, estimator, state, bound):
        w = importance_weights(estimator.log_weights_of(state), bound.cap)
        coef = 0.5 * estimator.counts * estimator.returns * w / estimator.n_logged
        loglik = estimator.log_weights_of(state) + estimator.logging_loglik
        return estimator.bound(state.params, loglik, coef, 0.0, bound.l2)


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
    # under the names the constraint gives by default: its value, multiplier and level
    assert opt.history_[f"theta_{j}"].iloc[-1] == pytest.approx(level, rel=1e-7)
    assert opt.history_[f"dual_theta_{j}"].iloc[-1] > 0  # binding
    assert opt.history_[f"level_theta_{j}"].iloc[-1] == level
    assert "cost" not in opt.history_  # no budget, no cost column


def _bandit_log(path, rows=2000, seed=0):
    """x_0, x_1, two actions logged uniformly; the reward is 1 mostly when the action is
    x_0 > 0: much to gain over the logger."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(rows, 2))
    action = rng.integers(0, 2, rows)
    good = action == (x[:, 0] > 0)
    frame = pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "action": action,
                          "propensity": np.full(rows, 0.5),
                          "reward": (rng.random(rows) < np.where(good, 0.8, 0.2)).astype(float)})
    frame.to_parquet(path, index=False)
    return frame


def _cli_run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_a_family_registered_after_import_brings_its_hyperparameter(tmp_path, monkeypatch):
    assert "logit_scale" not in PARAMS
    register_family(ScaledLogistic)
    monkeypatch.setitem(FAMILIES, ScaledLogistic.family, ScaledLogistic)  # removed after
    assert "logit_scale" in PARAMS  # an IPower argument and a fit flag from now on
    # fitted from Python: the logistic fit at l2 / s^2, at theta / s
    data, _ = make_logs("logistic", seed=4)
    kwargs = dict(iterations=3, cap=20.0, cv=0.9)
    scaled = IPower("scaled_logistic", logit_scale=2.0, l2=4e-3, **kwargs).fit(data)
    logistic = IPower("logistic", l2=1e-3, **kwargs).fit(data)
    np.testing.assert_allclose(2.0 * scaled.path_, logistic.path_, rtol=1e-6, atol=1e-8)
    with pytest.raises(ParameterError, match="logit_scale = 2.0: not a setting of the "
                                             "logistic family"):
        IPower("logistic", logit_scale=2.0).fit(data)
    # from the command line: held out and gated, saved, loaded, acted on
    frame = _bandit_log(tmp_path / "logs.parquet")
    code, out, err = _cli_run("fit", tmp_path / "logs.parquet", "--policy", "scaled_logistic",
                              "--logit-scale", 2, "--iterations", 3, "--holdout", 0.5,
                              "--safety", 0.2, "--out", tmp_path / "p.json", "--json")
    assert code == 0, err
    payload = json.loads(out)
    assert payload["gate"]["passed"] and payload["policy"]["logit_scale"] == 2.0
    policy = load_policy(tmp_path / "p.json")
    assert isinstance(policy, ScaledLogistic) and policy.scale == 2.0
    # the held-out estimate is the IPS of sigmoid(2 theta . x) on the selection part
    theta = np.array(payload["policy"]["theta"])
    p1 = 1.0 / (1.0 + np.exp(-2.0 * (frame[["x_0", "x_1"]].to_numpy() @ theta[:2] + theta[2])))
    pi = np.where(frame["action"] == 1, p1, 1.0 - p1)
    parts = Split(holdout=0.5, seed=0, safety=True).parts(np.arange(len(frame)))
    held = parts == SELECTION
    w = pi[held] / 0.5
    assert payload["estimates"]["holdout_new"]["ips"] == pytest.approx(
        float(np.mean(frame["reward"].to_numpy()[held] * w)), rel=1e-10)
    contexts = frame[["x_0", "x_1"]]
    contexts.to_parquet(tmp_path / "contexts.parquet", index=False)
    code, _, err = _cli_run("act", tmp_path / "p.json", tmp_path / "contexts.parquet",
                            "--out", tmp_path / "d.parquet", "--seed", 1)
    assert code == 0, err
    decided = pd.read_parquet(tmp_path / "d.parquet")
    expected = np.where(decided["action"] == 1, p1, 1.0 - p1)
    np.testing.assert_allclose(decided["propensity"], expected, rtol=1e-12)
    # its share of action 1 follows sigmoid(2 theta . x): within 4 binomial sd
    assert abs(decided["action"].sum() - p1.sum()) < 4 * np.sqrt((p1 * (1 - p1)).sum())


# ------------------------------------------------------------------ an objective's own parameter
@dataclass(frozen=True)
class ScaledIPS(Objective):
    """c times the importance-sampled estimate at baseline 0, its factor c a parameter of its
    own (``ips_factor``, ``--ips-factor``). Its argmax with ridge l2 is the ips argmax (cv = 0)
    with ridge l2 / c, iterate by iterate."""

    ips_factor: float = 1.0
    name = "scaled_ips"
    parameters = (dict(name="ips_factor", default=None, help="scaled_ips only: the factor c "
                       "(1 unless given).", low=0, open_low=True, optional=True),)

    def value(self, estimator, state, cap, baseline):
        return self.ips_factor * state.estimate.ips

    def surrogate(self, estimator, state, bound):
        w = importance_weights(estimator.log_weights_of(state), bound.cap)
        coef = self.ips_factor * estimator.counts * estimator.returns * w / estimator.n_logged
        loglik = estimator.log_weights_of(state) + estimator.logging_loglik
        return estimator.bound(state.params, loglik, coef, 0.0, bound.l2)


def test_an_objective_with_its_own_parameter_by_name_and_as_an_instance(tmp_path,
                                                                         monkeypatch):
    register_objective(ScaledIPS)
    monkeypatch.setitem(OBJECTIVES, ScaledIPS.name, ScaledIPS)  # removed after
    data, _ = make_logs("softmax", seed=5)
    common = dict(iterations=3, cap=None, l2=1e-3)
    by_name = IPower(objective="scaled_ips", ips_factor=0.5, **common).fit(data)
    instance = IPower(objective=ScaledIPS(0.5), **common).fit(data)
    ips = IPower(objective="ips", iterations=3, cap=None, cv=0.0, l2=2e-3).fit(data)
    np.testing.assert_allclose(by_name.path_, ips.path_, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(instance.path_, by_name.path_)
    # the instance holds its own factor: another beside it is refused, not ignored
    with pytest.raises(ParameterError, match="the instance holds its own ips_factor"):
        IPower(objective=ScaledIPS(0.5), ips_factor=0.25, **common).fit(data)
    with pytest.raises(ParameterError, match="ips_factor = 0.5: not a setting of the objective"):
        IPower(objective="ips", ips_factor=0.5).fit(data)
    # and on the command line, its flag from the table
    data.to_parquet(tmp_path / "logs.parquet")
    code, out, err = _cli_run("fit", tmp_path / "logs.parquet", "--policy", "softmax",
                              "--objective", "scaled_ips", "--ips-factor", 0.5,
                              "--iterations", 3, "--cap", "none", "--l2", 1e-3, "--json")
    assert code == 0, err
    np.testing.assert_allclose(np.ravel(json.loads(out)["policy"]["theta"]),
                               by_name.policy_.params, rtol=1e-9, atol=1e-12)


def test_the_built_in_objective_owns_its_parameter():
    data, _ = make_logs("softmax", seed=6)
    with pytest.raises(ParameterError, match="the instance holds its own variance_penalty"):
        IPower(objective=VariancePenalised(2.0), variance_penalty=5.0).fit(data)
    with pytest.raises(ParameterError, match="not a setting of the objective 'ips'"):
        IPower(variance_penalty=5.0).fit(data)


def test_several_constraints_of_a_users_kind_fail_as_one_typed_error():
    """constraints.infeasible made the first constraint's error type again from a message
    alone: a TypeError for an error that takes more (SolverError). Now one typed error that
    names them all."""
    from ipower_cvx.constraints import infeasible

    error = infeasible((ParamCap(0, 1.0), ParamCap(1, 2.0)), None, 3)
    assert isinstance(error, SolverError) and error.status == "infeasible"
    assert "theta_0<=1, theta_1<=2" in str(error) and "iteration 3" in str(error)


# ------------------------------------------------------------------ a constraint that is no cost
@dataclass(frozen=True)
class ActionShareFloor:
    """The estimated share of the (one-step) rollouts on which the policy plays ``action``,
    s(theta) = (1/N) sum_i m_i 1{a_i = action} w_i(theta), held at or above ``level`` (an item
    kept in view): no cost column, its own history columns and plot label. Linearised at each
    anchor nu: s(nu) + g . (theta - nu) >= level, g = (1/N) sum_i m_i 1{a_i = action} w_i(nu)
    grad l_i(nu), an affine row both strategies keep exact."""

    action: int
    level: float
    conservative = False

    @property
    def name(self):
        return f"share_{self.action}"

    @property
    def label(self):
        return f"share of action {self.action}"

    def history_columns(self, several):
        return self.name, f"dual_{self.name}", f"level_{self.name}"

    def resolved(self, estimator):
        return self

    def _terms(self, estimator, state, cap):
        w = importance_weights(estimator.log_weights_of(state), cap)
        hit = estimator.actions.astype(int) == self.action
        return estimator.counts * hit * w / estimator.n_logged

    def value(self, estimator, state, cap):
        return float(self._terms(estimator, state, cap).sum())

    def at(self, estimator, state, cap):
        k = self._terms(estimator, state, cap)
        _, g, _ = estimator.source.weighted_loglik(estimator.policy.with_params(state.params),
                                                   k, order=1)
        # -g . theta <= -(level - s(nu) + g . nu)
        return AffineConstraint(-g[None, :], np.array([-(self.level - k.sum()
                                                         + g @ state.params)]))

    def infeasible(self, estimator, t):
        return SolverError(f"share of action {self.action} >= {self.level} cannot be met",
                           "infeasible", "lower the floor")

    def support(self, estimator):
        return "any share the logged actions reach"

    def gate_estimate(self, safety, policy):
        return None  # the gate holds the value alone here

    def describe(self):
        return f"share_{self.action}>={self.level:g}"


@pytest.mark.parametrize("strategy", ["exact", "model"])
def test_a_floor_on_an_actions_share_binds_with_its_own_columns(strategy, sample_path,
                                                                 tmp_path):
    from ipower_cvx.plot import constraint_panels, plot_history, read_history

    pytest.importorskip("matplotlib")
    data = LoggedData.from_parquet(sample_path)
    common = dict(policy="softmax", iterations=1, cap=None, cv=0.0, l2=1e-3, strategy=strategy)
    free = IPower(**common).fit(data)
    action = 2
    def share(policy):  # the estimated share, recomputed from the policy alone
        estimator = OffPolicyEstimator(data, policy)
        return ActionShareFloor(action, 0.0).value(estimator, estimator.at(policy.params, None),
                                                   None)

    free_share = share(free.policy_)
    floor = free_share + 0.05  # above the free optimum's share: it binds

    def step(level):
        return IPower(constraints=[ActionShareFloor(action, level)], **common).fit(data)

    opt = step(floor)
    history = opt.history_
    # its own columns: the share met at the floor, its multiplier, its level; no cost
    assert history[f"share_{action}"].iloc[-1] == pytest.approx(share(opt.policy_), rel=1e-9)
    assert history[f"level_share_{action}"].iloc[-1] == floor
    dual = history[f"dual_share_{action}"].iloc[-1]
    assert dual > 0 and "cost" not in history
    # the linearised row is met at the step (exact at the anchor, theta = 0 here, to first
    # order beyond): the share moved from the free optimum's towards the floor
    assert history[f"share_{action}"].iloc[-1] > free_share
    # the multiplier is the derivative of the step's optimum in the floor: -d S* / d level
    h = 1e-4
    slope = (step(floor + h).history_["surrogate"].iloc[-1]
             - step(floor - h).history_["surrogate"].iloc[-1]) / (2 * h)
    assert -slope == pytest.approx(dual, rel=2e-3)
    # the plot draws it under its own label, from the fit and from the CSV read back
    ax = plot_history(history)
    panel = ax.figure.axes[2]
    assert panel.get_ylabel() == f"share of action {action}"
    history.to_csv(tmp_path / "h.csv", index=False)
    assert constraint_panels(read_history(tmp_path / "h.csv")) == [
        (f"share_{action}", f"level_share_{action}", f"share_{action}")]



def test_a_constraint_may_bring_its_own_gate_bound():
    """The gate asks each constraint for its bound (trust.gate_check): a floor's is a lower
    bound at or above its level; without one, a budget's upper Student-t bound at or under it,
    both against scipy's t quantile."""
    from scipy import stats

    from ipower_cvx.estimators import estimate
    from ipower_cvx.trust import gate_check

    values = np.random.default_rng(0).random(200)
    est = estimate(values, np.zeros(200))  # weights 1: the mean and its sd
    half = stats.t.ppf(1 - 0.05, 199) * values.std(ddof=1) / np.sqrt(200)

    class Floor:
        level = 0.45

        def gate_bound(self, estimate, delta):
            lower = estimate.ips - stats.t.ppf(1 - delta, estimate.n_rollouts - 1) * \
                estimate.y_sd / np.sqrt(estimate.n_rollouts)
            return lower, lower >= self.level

    bound, ok = gate_check(Floor(), est, 0.05)
    assert bound == pytest.approx(values.mean() - half, rel=1e-12)
    assert ok == (values.mean() - half >= 0.45)
    budget = Budget("cost", level=0.55)
    bound, ok = gate_check(budget, est, 0.05)
    assert bound == pytest.approx(values.mean() + half, rel=1e-12)
    assert ok == (values.mean() + half <= 0.55)
