"""The objectives beyond IPS (snips, dr, crm), each against its definition recomputed here with
scipy's log-densities: the bound lies below it and touches it at the anchor (with equal
gradients), the MM property over whole fits, model and exact strategies agree, a budget
binds; and the reward models' cross-fitting and the DR estimate's interval."""

from __future__ import annotations

from types import SimpleNamespace

import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from conftest import FAMILY_CASES, make_logs, random_params
from ipower_cvx import Budget, IPower, LoggedData
from ipower_cvx.estimators import BoundSettings, OffPolicyEstimator
from ipower_cvx.objectives import DoublyRobust, VariancePenalised, doubly_robust, resolve_objective
from ipower_cvx.program import solve_model, solve_surrogate
from ipower_cvx.reward_models import ContinuousQ, QTable, RewardModel
from reference import estimated_cost, with_costs
from test_budget import _fit_kwargs
from reference import run
from reference import reference_log_prob

FAST = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _log_weights(data, policy, params):
    """l_i(theta) - l_0i per rollout, from scipy's log-densities."""
    phi = policy.design(data.features)
    steps = reference_log_prob(policy, params, phi, data.actions)
    return np.add.reduceat(steps, data.starts) - data.logging_loglik


def _snips(data, policy, params):
    w = np.exp(_log_weights(data, policy, params))
    return float(data.returns @ w / w.sum())


def _crm(data, policy, params, b, lam):
    """mu - lambda sqrt(V / N), X_i = (R_i - b) w_i, V the population variance of X."""
    x = (data.returns - b) * np.exp(_log_weights(data, policy, params))
    return float(b + x.mean() - lam * np.sqrt(x.var() / x.size))


def _probabilities(policy, params, phi):
    k = getattr(policy, "n_actions", 2)
    logp = [reference_log_prob(policy, params, phi, np.full(phi.shape[0], a, dtype=float))
            for a in range(k)]
    return np.exp(np.column_stack(logp))


def _dr(data, policy, params, q, nu=None):
    """DR at params; for real actions, the sum over actions is the M draws from pi_nu
    (mean(nu) + sigma(nu) z), importance-weighted to params: the function the bound at nu
    minorises."""
    w = np.exp(_log_weights(data, policy, params))
    phi = policy.design(data.features)
    if isinstance(q, ContinuousQ):
        nu = params if nu is None else nu
        if policy.learn_sigma:  # natural parameters (v, tau): mean v . x / tau, sd tau^-1/2
            mean, sd = phi @ nu[:-1] / nu[-1], nu[-1] ** -0.5
        else:
            mean, sd = phi @ nu, policy.sigma
        draws = mean[:, None] + sd * q.noise
        rows = np.repeat(np.arange(len(phi)), draws.shape[1])
        ratio = np.exp(reference_log_prob(policy, params, phi[rows], draws.ravel())
                       - reference_log_prob(policy, nu, phi[rows], draws.ravel()))
        direct = (q.predict(draws) * ratio.reshape(draws.shape)).mean(axis=1)
        return float(np.mean(w * (data.returns - q.logged) + direct))
    a = data.actions.astype(int)
    direct = (_probabilities(policy, params, phi) * q).sum(axis=1)
    return float(np.mean(w * (data.returns - q[np.arange(a.size), a]) + direct))


def _one_step(case: str, seed: int, n: int = 30):
    """A bandit log (every rollout one step) with signed rewards, and q: a random table for
    discrete actions, a signed smooth function of (x, a) with 8 draws per context for real
    ones."""
    data, logging = make_logs(case, seed=seed, n_rollouts=n, max_steps=1)
    rng = np.random.default_rng(seed)
    if logging.discrete:
        return data, logging, rng.normal(0.3, 1.0, size=(data.n_steps, logging.n_actions))
    x0 = data.features[:, :1]
    predict = lambda actions: 0.2 + np.cos(actions) * (1 + 0.5 * x0) - 0.4  # noqa: E731
    q = ContinuousQ(predict, predict(data.actions[:, None])[:, 0],
                    rng.standard_normal((data.n_steps, 8)))
    return data, logging, q


OBJECTIVE_CASES = [(name, case) for name in ("snips", "crm", "dr") for case in FAMILY_CASES]


def _setup(name, case, seed):
    if name == "dr":
        data, logging, q = _one_step(case, seed)
        goal = DoublyRobust(q)
    else:
        data, logging = make_logs(case, seed=seed, n_rollouts=15)
        goal = (VariancePenalised(1.5) if name == "crm"
                else resolve_objective(name, SimpleNamespace()))
        q = None
    return data, logging, goal, q


def _truth(name, data, policy, params, q, b, nu):
    """The function the bound at nu minorises, at params, from the definitions above (for
    snips the Dinkelbach function b + mean (R - b) w, whose sign decides SNIPS against b)."""
    if name == "dr":
        return _dr(data, policy, params, q, nu)
    if name == "crm":
        return _crm(data, policy, params, b, 1.5)
    w = np.exp(_log_weights(data, policy, params))
    return float(b + np.mean((data.returns - b) * w))


@pytest.mark.parametrize("name,case", OBJECTIVE_CASES)
@FAST
@given(seed=st.integers(0, 10_000), spread=st.floats(0.01, 1.5), cv=st.sampled_from([0.0, 0.7]))
def test_bound_lies_below_its_objective_and_touches_it_at_the_anchor(name, case, seed, spread, cv):
    data, logging, goal, q = _setup(name, case, seed)
    rng = np.random.default_rng(seed + 1)
    objective = OffPolicyEstimator(data, logging)
    nu = random_params(logging, rng, scale=0.2)
    state = objective.at(nu, None)
    s = goal.surrogate(objective, state, BoundSettings(None, cv, None, 0.0))
    b = s.baseline
    at_nu = _truth(name, data, logging, nu, q, b, nu)
    assert s.value(nu) == pytest.approx(at_nu, rel=1e-9, abs=1e-12)
    assert s.anchor_value == pytest.approx(at_nu, rel=1e-9, abs=1e-12)
    if name == "snips":
        assert b == pytest.approx(_snips(data, logging, nu), rel=1e-12)
    else:
        assert goal.value(objective, state, None, b) == pytest.approx(at_nu, rel=1e-9)
    # tight: equal gradients at nu (central differences of the definition)
    h = 1e-6
    fd = np.array([(_truth(name, data, logging, nu + h * e, q, b, nu)
                    - _truth(name, data, logging, nu - h * e, q, b, nu)) / (2 * h)
                   for e in np.eye(nu.size)])
    np.testing.assert_allclose(s.gradient(nu), fd, rtol=1e-5, atol=1e-6 * max(1, abs(at_nu)))
    for _ in range(5):
        theta = random_params(logging.with_params(nu), rng, scale=spread)
        truth = _truth(name, data, logging, theta, q, b, nu)
        assert s.value(theta) <= truth + 1e-9 * max(1.0, abs(truth))
        if name == "snips" and s.value(theta) > s.value(nu) + 1e-12:
            # Dinkelbach: a bound above its anchor value means SNIPS above SNIPS(nu)
            assert _snips(data, logging, theta) >= _snips(data, logging, nu) - 1e-12


def _definition(name, data, policy, params, q, b, lam):
    if name == "snips":
        return _snips(data, policy, params)
    if name == "crm":
        return _crm(data, policy, params, b, lam)
    return _dr(data, policy, params, q)


@pytest.mark.parametrize("name,case", [("snips", "logistic"), ("snips", "gaussian"),
                                       ("crm", "softmax"), ("crm", "gaussian"),
                                       ("crm", "logistic"), ("dr", "softmax"),
                                       ("dr", "logistic")])
def test_the_objective_never_decreases_across_iterations(name, case):
    """The MM property, uncapped and with a fixed baseline: each iterate's objective (minus
    the ridge term, except for snips, whose Dinkelbach step is monotone only at l2 = 0: so
    families identifiable without a ridge), recomputed from its definition along path_, never
    falls."""
    if name == "dr":
        data, logging, q = _one_step(case, seed=4, n=60)
        extra = dict(reward_model=QTable(q))
    else:
        data, logging = make_logs(case, seed=4, n_rollouts=40)
        q, extra = None, {}
    l2 = 0.0 if name == "snips" else 1e-3
    kwargs = _fit_kwargs(case) | {"l2": l2} | extra
    own = {"variance_penalty": 2.0} if name == "crm" else {}  # crm's own: refused elsewhere
    opt = IPower(iterations=8, cap=None, cv=0.0, baseline=0.2, tol=0.0, init=logging,
                 objective=name, **own, **kwargs).fit(data)
    values = [_definition(name, data, logging, p, q, 0.2, 2.0) - l2 * p @ p for p in opt.path_]
    assert len(values) == 9
    assert np.all(np.diff(values) >= -1e-9 * np.maximum(1, np.abs(values[1:]))), values
    assert values[-1] > values[0] + 1e-3  # it moved
    # the history's objective column is the same function
    np.testing.assert_allclose(opt.history_["objective"] - l2 * (opt.path_ ** 2).sum(axis=1),
                               values, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name,case", OBJECTIVE_CASES)
def test_model_and_exact_strategies_agree(name, case):
    data, logging, goal, q = _setup(name, case, seed=11)
    objective = OffPolicyEstimator(data, logging)
    state = objective.at(logging.params, 20.0)
    s = goal.surrogate(objective, state, BoundSettings(20.0, 0.5, None, 1e-2))
    exact, model = solve_surrogate(s), solve_model(s)
    scale = max(1.0, float(np.abs(exact.params).max()))
    np.testing.assert_allclose(model.params, exact.params, rtol=1e-6, atol=1e-6 * scale)
    assert model.value == pytest.approx(exact.value, rel=1e-9, abs=1e-12)
    assert exact.value >= s.anchor_value - 1e-12


@pytest.mark.parametrize("name", ["snips", "crm", "dr"])
def test_a_budget_binds_with_every_objective(name):
    data, logging = with_costs("softmax", seed=3, n_rollouts=40, max_steps=1 if name == "dr" else 3)
    extra = {}
    if name == "dr":
        extra["reward_model"] = QTable(np.random.default_rng(0).normal(size=(data.n_steps, 3)))
    # cv = 0: crm's variance is that of R w, fixed, so the iterates settle (a control variate
    # recomputed at each anchor moves crm's objective with it)
    opt = IPower(iterations=400, cap=None, cv=0.0, tol=1e-13, constraints=[Budget(ratio=0.97, equality=True)],
                 init=logging, objective=name, **_fit_kwargs("softmax"), **extra).fit(data)
    assert opt.stop_reason_.startswith("relative improvement"), opt.stop_reason_
    budget = 0.97 * data.total_costs[:, 0].mean()
    assert estimated_cost(data, opt.policy_, opt.policy_.params) == pytest.approx(budget, rel=1e-4)


# ------------------------------------------------------------------ estimates
def test_dr_estimate_and_interval_match_their_definition():
    data, logging, q = _one_step("softmax", seed=5, n=50)
    objective = OffPolicyEstimator(data, logging)
    theta = random_params(logging, np.random.default_rng(2))
    value, low, high = doubly_robust(objective, logging.with_params(theta), q, None)
    w = np.exp(_log_weights(data, logging, theta))
    a = data.actions.astype(int)
    y = w * (data.returns - q[np.arange(a.size), a]) + (
        _probabilities(logging, theta, logging.design(data.features)) * q).sum(axis=1)
    mean, se = y.mean(), y.std(ddof=1) / np.sqrt(y.size)
    t = stats.t.ppf(0.975, df=y.size - 1)
    assert value == pytest.approx(mean, rel=1e-12)
    assert (low, high) == pytest.approx((mean - t * se, mean + t * se), rel=1e-12)
    # a perfect reward model with the logging policy's own weights: DR is the direct method
    assert doubly_robust(objective, logging, q, None)[0] == pytest.approx(
        _dr(data, logging, logging.params, q), rel=1e-12)


def test_snips_interval_matches_the_delta_method():
    data, logging = make_logs("softmax", seed=8, n_rollouts=60, max_steps=2)
    objective = OffPolicyEstimator(data, logging)
    theta = random_params(logging, np.random.default_rng(3))
    est = objective.at(theta, None).estimate
    w = np.exp(_log_weights(data, logging, theta))
    r = data.returns
    snips = r @ w / w.sum()
    # delta method for a ratio of means: se = sqrt(sum w^2 (R - snips)^2) / sum w
    se = np.sqrt(np.sum(w ** 2 * (r - snips) ** 2)) / w.sum()
    t = stats.t.ppf(0.975, df=r.size - 1)
    assert est.snips == pytest.approx(snips, rel=1e-12)
    assert (est.snips_ci_low, est.snips_ci_high) == pytest.approx(
        (snips - t * se, snips + t * se), rel=1e-10)


# ------------------------------------------------------------------ reward models
def _bandit_frame(n=400, seed=0, k=3):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    a = rng.integers(0, k, n)
    reward = x[:, 0] * (a == 1) - 0.5 * x[:, 1] * (a == 2) + 0.1 * rng.normal(size=n)
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "action": a,
                         "propensity": np.full(n, 1 / k), "reward": reward})


@pytest.mark.parametrize("kind", ["ridge", "hgb"])
def test_cross_fitting_scores_each_row_with_a_model_that_never_saw_it(kind):
    from sklearn.ensemble import HistGradientBoostingRegressor
    from sklearn.linear_model import Ridge

    data = LoggedData.from_frame(_bandit_frame())
    model = RewardModel(kind, folds=4, seed=3)
    q = model.cross_fitted(data, 3)
    folds = np.random.default_rng(3).permutation(data.n_steps) % 4
    x, a, r = data.features, data.actions.astype(int), data.rewards
    for fold in range(4):
        fit, score = folds != fold, folds == fold
        for action in range(3):
            if kind == "ridge":  # one linear function per action, shared penalty
                onehot = np.eye(3)[a[fit]]
                design = np.hstack([x[fit], onehot, (onehot[:, :, None] * x[fit][:, None, :])
                                    .reshape(fit.sum(), -1)])
                ref = Ridge(alpha=1.0).fit(design, r[fit])
                probe = np.eye(3)[np.full(score.sum(), action)]
                probe = np.hstack([x[score], probe, (probe[:, :, None] * x[score][:, None, :])
                                   .reshape(score.sum(), -1)])
                expected = ref.predict(probe)
            else:
                ref = HistGradientBoostingRegressor(categorical_features=[2], random_state=3)
                ref.fit(np.column_stack([x[fit], a[fit]]), r[fit])
                expected = ref.predict(np.column_stack([x[score], np.full(score.sum(), action)]))
            np.testing.assert_allclose(q[score, action], expected, rtol=1e-9, atol=1e-12)
    # and it has learned the rewards' shape: better than the mean
    truth = np.column_stack([np.zeros(len(x)), x[:, 0], -0.5 * x[:, 1]])
    assert np.mean((q - truth) ** 2) < 0.5 * np.mean((truth - truth.mean()) ** 2)


def test_logistic_reward_model_needs_binary_rewards():
    from ipower_cvx import LogValidationError

    data = LoggedData.from_frame(_bandit_frame())
    with pytest.raises(LogValidationError, match="rewards 0 or 1"):
        RewardModel("logistic").cross_fitted(data, 3)


def test_dr_fit_needs_a_reward_model_and_a_one_step_log():
    data, logging = make_logs("softmax", seed=1, n_rollouts=10)
    with pytest.raises(ValueError, match="needs reward_model"):
        IPower(objective="dr").fit(data)
    with pytest.raises(ValueError, match="one-step"):
        IPower(objective="dr", reward_model="ridge").fit(data)
    with pytest.raises(ValueError, match="precomputed q columns"):
        IPower(policy="gaussian", objective="dr", reward_model=QTable(np.zeros((3, 2)))).fit(data)
    with pytest.raises(ValueError, match="objective = 'x'"):
        IPower(objective="x").fit(data)


def test_dr_fit_from_the_cli_with_q_columns_and_a_reward_model(tmp_path):
    frame = _bandit_frame(n=300)
    frame["q_0"], frame["q_1"], frame["q_2"] = 0.0, frame["x_0"], -0.5 * frame["x_1"]
    path = tmp_path / "logs.parquet"
    frame.to_parquet(path)
    out = tmp_path / "policy.json"
    proc = run("fit", path, "--policy", "softmax", "--iterations", 2, "--objective", "dr",
               "--q-columns", "q_0,q_1,q_2", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert " DR " in proc.stderr and "objective" in proc.stderr
    # the written policy's DR, recomputed from the same q columns
    from ipower_cvx import load_policy

    policy = load_policy(out)
    data = LoggedData.from_frame(frame)
    q = frame[["q_0", "q_1", "q_2"]].to_numpy()
    expected = _dr(data, policy, policy.params, q[data.source_rows])
    proc = run("evaluate", out, path, "--q-columns", "q_0,q_1,q_2", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["dr"] == pytest.approx(expected, rel=1e-10)
    proc = run("fit", path, "--policy", "softmax", "--objective", "dr", "--q-columns", "q_0,q_9")
    assert proc.returncode == 2 and "q_9" in proc.stderr and "Traceback" not in proc.stderr
    proc = run("evaluate", out, path, "--reward-model", "ridge")
    assert proc.returncode == 0 and " DR " in proc.stdout, proc.stderr


@pytest.mark.parametrize("name", ["snips", "crm"])
def test_streamed_fits_equal_the_in_memory_ones(name, sample_path):
    """snips streams row by row (its bound is the ips one), crm per rollout: both reach the
    in-memory fit's iterates."""
    from ipower_cvx import ParquetStream

    memory = IPower(iterations=3, objective=name, compress=False, strategy="model").fit(
        LoggedData.from_parquet(sample_path))
    streamed = IPower(iterations=3, objective=name).fit(ParquetStream(sample_path, batch_rows=700))
    np.testing.assert_allclose(streamed.path_, memory.path_, rtol=0, atol=1e-10)
    np.testing.assert_allclose(streamed.history_["objective"], memory.history_["objective"],
                               rtol=1e-10)
    with pytest.raises(ValueError, match="in memory"):
        IPower(iterations=1, objective="dr", reward_model="ridge").fit(ParquetStream(sample_path))


def test_real_actions_cross_fit_and_their_dr_is_the_definition():
    """A Gaussian policy's reward model: q at any action of row i comes from the model fitted
    on the other folds ([x, a, a^2, a x] ridge, refitted here); the fit's DR column is the
    definition with the model's draws."""
    from sklearn.linear_model import Ridge

    from ipower_cvx.simulators.bandit import BanditSimulator

    sim = BanditSimulator("gaussian", n_features=2, n_contexts=60, seed=2)
    data = LoggedData.from_frame(sim.sample(300, seed=3))
    q, (held,) = RewardModel("ridge", folds=3, seed=1).continuous(data, others=[data])
    folds = np.random.default_rng(1).permutation(data.n_steps) % 3
    probe = np.random.default_rng(0).normal(size=(data.n_steps, 4))
    x = data.features

    def design(features, actions):
        a = actions[:, None]
        return np.hstack([features, a, a * a, a * features])

    for fold in range(3):
        fit, score = folds != fold, folds == fold
        ref = Ridge(alpha=1.0).fit(design(x[fit], data.actions[fit]), data.rewards[fit])
        expected = ref.predict(design(np.repeat(x[score], 4, axis=0),
                                      probe[score].ravel())).reshape(-1, 4)
        np.testing.assert_allclose(q.predict(probe)[score], expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q.logged, q.predict(data.actions[:, None])[:, 0], rtol=1e-12)
    assert not np.allclose(held.predict(probe), q.predict(probe))  # one model, not the folds'

    opt = IPower(policy="gaussian", sigma=1.0, iterations=3, objective="dr", cap=None,
                 reward_model="ridge", seed=1).fit(data)
    fitted = RewardModel("ridge", seed=1).continuous(data)[0]
    last = opt.policy_
    expected = _dr(data, last, last.params, fitted)  # draws from the policy itself: ratio 1
    assert opt.history_["dr"].iloc[-1] == pytest.approx(expected, rel=1e-9)
    assert opt.history_["objective"].iloc[-1] == pytest.approx(expected, rel=1e-9)


def test_soft_label_terms_equal_one_row_per_action():
    """The softmax DR terms from one row per context equal the log terms over the (x_i, a)
    rows written out, in value, gradient, Hessian (and blocks), products and CVXPY value."""
    import cvxpy as cp

    from ipower_cvx.terms import RowLogTerms, SoftLabelTerms

    data, logging, _ = _one_step("softmax", seed=3, n=20)
    rng = np.random.default_rng(5)
    phi = logging.design(data.features)
    k = logging.n_actions
    labels = rng.uniform(0, 1, size=(phi.shape[0], k)) * (rng.random((phi.shape[0], k)) < 0.7)
    nu = random_params(logging, rng)
    logp = logging.with_params(nu).log_probabilities(phi)
    soft = SoftLabelTerms(logging, phi, labels, logp)
    context, action = np.nonzero(labels > 0)
    rows = RowLogTerms(logging, phi[context], action.astype(float), labels[context, action],
                       logp[context, action])
    theta = random_params(logging, rng)
    for index in (None, logging.param_blocks):
        a, b = soft.model(theta, 2, index), rows.model(theta, 2, index)
        assert a[0] == pytest.approx(b[0], rel=1e-12)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(a[2], b[2], rtol=1e-10, atol=1e-12)
    vectors = rng.normal(size=(logging.n_params, 2))
    # the products at a point, then at another: what the first kept must not serve the second
    for point in (theta, random_params(logging, rng)):
        expected = rows.model(point, 2)[2] @ vectors
        for terms in (soft, rows):
            np.testing.assert_allclose(terms.hvp(point, vectors), expected, rtol=1e-10,
                                       atol=1e-12)
    for attr in ("constant", "anchor_value", "size", "term_size"):
        assert getattr(soft, attr) == pytest.approx(getattr(rows, attr), rel=1e-12)
    var = cp.Variable(logging.n_params)
    var.value = theta
    assert soft.expr(var, 2.0).value == pytest.approx(rows.expr(var, 2.0).value, rel=1e-10)
    assert soft.expr(var).is_concave()


@pytest.mark.parametrize("case", ["softmax", "logistic"])
@FAST
@given(seed=st.integers(0, 10_000), spread=st.floats(0.05, 1.5), cv=st.sampled_from([0.0, 0.7]))
def test_the_reanchored_direct_term_bound(case, seed, spread, cv):
    """DR with its direct term re-anchored at mu and the logged rows' terms at nu: below the
    DR objective everywhere, and at theta = mu the logged terms' bound at nu plus the exact
    direct term, each computed by hand (so maximising it in turn never lowers f)."""
    data, logging, goal, q = _setup("dr", case, seed)
    rng = np.random.default_rng(seed + 2)
    objective = OffPolicyEstimator(data, logging)
    nu = random_params(logging, rng, scale=0.2)
    mu = random_params(logging.with_params(nu), rng, scale=spread)
    state = objective.at(nu, None)
    at_nu = goal.surrogate(objective, state, BoundSettings(None, cv, None, 0.0))
    at_mu = goal.reanchored(objective, state, at_nu, mu, BoundSettings(None, cv, None, 0.0))
    phi = logging.design(data.features)
    low = q.min(axis=1)

    def direct_bound(anchor, theta):  # sum_a p_anchor (q - low) (1 + log p_theta - log p_anchor)
        p, p_theta = _probabilities(logging, anchor, phi), _probabilities(logging, theta, phi)
        return float(np.mean((p * (q - low[:, None]) * (1 + np.log(p_theta) - np.log(p))).sum(1)
                             + low))

    direct = float(np.mean((_probabilities(logging, mu, phi) * q).sum(axis=1)))
    expected = at_nu.value(mu) - direct_bound(nu, mu) + direct
    assert at_mu.value(mu) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    for _ in range(5):
        theta = random_params(logging.with_params(mu), rng, scale=spread)
        truth = _dr(data, logging, theta, q)
        assert at_mu.value(theta) <= truth + 1e-9 * max(1.0, abs(truth))
        assert at_mu.value(theta) - at_nu.value(theta) == pytest.approx(
            direct_bound(mu, theta) - direct_bound(nu, theta), rel=1e-8, abs=1e-11)
