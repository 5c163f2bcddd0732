"""Budget constraints: the linearised form met at convergence, the conservative one at every
iterate, the dual against a finite difference, both strategies, typed errors, the simulator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import FAMILY_CASES, make_logs
from ipower_cvx import Budget, BudgetError, IPower, LoggedData, LogValidationError
from ipower_cvx.estimators import OffPolicyEstimator
from ipower_cvx.constraints import combine
from ipower_cvx.program import solve_model, solve_surrogate
from ipower_cvx.simulators.auction import SAMPLE, AuctionSimulator
from reference import run
from reference import estimated_cost, with_costs


FAMILY = {"logistic": "logistic", "softmax": "softmax", "gaussian": "gaussian",
          "gaussian_learned": "gaussian"}


def _fit_kwargs(case):
    return dict(policy=FAMILY[case], sigma=0.8 if case == "gaussian" else None, l2=1e-2)


@pytest.mark.parametrize("strategy", ["exact", "model"])
@pytest.mark.parametrize("case", ["logistic", "softmax", "gaussian"])
def test_linearised_equality_is_met_at_convergence(case, strategy):
    data, logging = with_costs(case, seed=3, n_rollouts=40)
    # from the logging policy, as a budget relative to its cost suggests
    # the outer loop converges linearly here (about 0.85 per iteration); the exact strategy's
    # inner optima carry Clarabel's noise, ~3e-11 relative in the estimates (measured), under
    # which a stop at 1e-13 is a matter of luck; the model strategy resolves float precision
    tol = 1e-13 if strategy == "model" else 1e-10
    opt = IPower(iterations=200, cap=None, cv=0.5, tol=tol, constraints=[Budget(ratio=0.97, equality=True)],
                 strategy=strategy, init=logging, **_fit_kwargs(case)).fit(data)
    assert opt.stop_reason_.startswith("relative improvement"), opt.stop_reason_
    budget = 0.97 * data.total_costs[:, 0].mean()
    assert opt.budget_level_ == pytest.approx(budget, rel=1e-12)
    cost = estimated_cost(data, opt.policy_, opt.policy_.params)
    assert cost == pytest.approx(budget, rel=1e-4)
    assert opt.history_["cost"].iloc[-1] == pytest.approx(cost, rel=1e-9)


@pytest.mark.parametrize("signed_costs", [False, True], ids=["costs>=0", "signed"])
@pytest.mark.parametrize("case", FAMILY_CASES)
def test_conservative_iterates_all_meet_the_budget(case, signed_costs):
    data, _ = with_costs(case, seed=5, signed_costs=signed_costs, n_rollouts=30)
    if signed_costs:
        assert (data.total_costs[:, 0] < 0).any() and (data.total_costs[:, 0] > 0).any()
    budget = 0.95 * data.total_costs[:, 0].mean()
    opt = IPower(iterations=6, cap=None, cv=0.9, constraints=[Budget(level=budget, form="conservative")],
                 **_fit_kwargs(case)).fit(data)
    assert opt.strategy_ == "exact"
    for params in opt.path_[1:]:
        assert estimated_cost(data, opt.policy_, params) <= budget * (1 + 1e-7)
    assert (opt.history_["ips"].iloc[-1] > opt.history_["ips"].iloc[0])


def _inner(case, budget_factor, strategy, constraint="linearised"):
    data, logging = with_costs(case, seed=8, n_rollouts=40)
    objective = OffPolicyEstimator(data, logging)
    s = objective.surrogate(logging.params, cap=None, cv=0.9, l2=1e-2)
    budget = budget_factor * data.total_costs[:, 0].mean()
    bound = objective.cost_bound(logging.params, budget, cap=None,
                                 conservative=constraint == "conservative")
    c = combine([bound if constraint == "conservative" else bound.linearised()])
    return (solve_surrogate(s, constraint=c) if strategy == "exact"
            else solve_model(s, constraint=c))


@pytest.mark.parametrize("strategy,constraint", [("exact", "linearised"), ("model", "linearised"),
                                                 ("exact", "conservative")])
@pytest.mark.parametrize("case", ["logistic", "softmax", "gaussian"])
def test_dual_is_the_derivative_of_the_optimum_in_the_budget(case, strategy, constraint):
    # the conservative bound is tight at the anchor and rises away from it: a budget just under
    # the logging policy's cost keeps it feasible
    factor, h = (0.9 if constraint == "linearised" else 0.999), 1e-5
    at = _inner(case, factor, strategy, constraint)
    assert at.dual > 0  # the budget binds
    data, _ = with_costs(case, seed=8, n_rollouts=40)
    step = h * data.total_costs[:, 0].mean()
    up, down = (_inner(case, factor * (1 + s * h), strategy, constraint) for s in (1, -1))
    slope = (up.value - down.value) / (2 * factor * step)
    assert at.dual == pytest.approx(slope, rel=1e-3 if constraint == "linearised" else 2e-2)


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_model_strategy_meets_exact_under_the_linearised_budget(case):
    data, _ = with_costs(case, seed=9, n_rollouts=40)
    kwargs = dict(iterations=3, cap=20.0, cv=0.99, constraints=[Budget(ratio=0.95)], **_fit_kwargs(case))
    exact = IPower(strategy="exact", **kwargs).fit(data)
    model = IPower(strategy="model", **kwargs).fit(data)
    scale = np.abs(exact.path_).max()
    np.testing.assert_allclose(model.path_, exact.path_, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(model.history_["dual"][1:], exact.history_["dual"][1:], rtol=1e-5)


def test_an_unreachable_budget_is_a_typed_error():
    data, _ = with_costs("logistic", seed=2, n_rollouts=30)
    low = data.total_costs[:, 0].min()
    with pytest.raises(BudgetError, match=f"between {low:g} and") as info:
        IPower("logistic", iterations=2, constraints=[Budget(level=0.5 * low)]).fit(data)
    assert info.value.budget == 0.5 * low
    # a budget inside the range that the conservative bound cannot reach near the data
    with pytest.raises(BudgetError, match="infeasible at iteration 1"):
        IPower("logistic", iterations=2,
               constraints=[Budget(level=1.0001 * low, form="conservative")]).fit(data)


def test_a_budget_needs_a_cost_column():
    data, _ = make_logs("logistic", seed=1)
    with pytest.raises(LogValidationError, match="'cost'"):
        IPower("logistic", constraints=[Budget(level=1.0)]).fit(data)
    with pytest.raises(ValueError, match="conservative budget constraint needs strategy"):
        IPower("logistic", constraints=[Budget(level=1.0, form="conservative")],
               strategy="model").fit(
            with_costs("logistic", 1)[0])


def test_cli_budget_json_and_errors(tmp_path, sample_path):
    auction = sample_path.parent / "auction_logs.parquet"
    proc = run("fit", auction, "--policy", "gaussian", "--sigma", 0.3, "--no-intercept",
               "--iterations", 3, "--budget-ratio", 1, "--json")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    assert {"cost", "dual"} <= set(payload["history"][1])
    assert {"budget", "logging_cost", "new_cost"} <= set(payload["estimates"])
    proc = run("fit", sample_path, "--policy", "softmax", "--budget", 1)
    assert proc.returncode == 2 and "'cost'" in proc.stderr and proc.stderr.count("\n") == 1
    proc = run("fit", auction, "--policy", "gaussian", "--sigma", 0.3, "--budget", -1)
    assert proc.returncode == 2 and "budget -1" in proc.stderr and proc.stderr.count("\n") == 1
    proc = run("fit", auction, "--policy", "gaussian", "--equality")
    assert proc.returncode == 2 and "--budget" in proc.stderr


def test_on_the_auction_the_true_value_rises_at_constant_true_cost():
    sim = AuctionSimulator(SAMPLE["n_segments"], seed=SAMPLE["seed"])
    data = LoggedData.from_frame(sim.sample(20_000, seed=SAMPLE["seed"] + 1))
    opt = IPower("gaussian", iterations=10, sigma=0.3, intercept=False, cap=20.0, cv=0.99,
                 constraints=[Budget(ratio=1.0)], min_ess=0.5 * data.n_rollouts).fit(data)
    logging = sim.logging_policy
    assert sim.true_value(opt.policy_) > 1.02 * sim.true_value(logging)
    assert sim.true_cost(opt.policy_) == pytest.approx(sim.true_cost(logging), rel=0.03)


def test_auction_truth_matches_monte_carlo():
    sim = AuctionSimulator(4, seed=3)
    policy = sim.logging_policy.with_params(np.array([0.2, -0.1, 0.0, 0.3]))
    frame = sim.sample(400_000, seed=4, policy=policy)
    for column, truth in (("reward", sim.true_value(policy)), ("cost", sim.true_cost(policy))):
        se = frame[column].std() / np.sqrt(len(frame))
        assert abs(frame[column].mean() - truth) < 4 * se


@pytest.mark.parametrize("cap", [20.0, 1.1])
def test_a_budget_holds_the_uncapped_cost_whatever_the_cap(cap):
    """The cap bounds the value's weights only: a capped cost estimate is biased low, the
    wrong way for a constraint. The cost each iterate reports (and the fit's cost_estimate_)
    is the uncapped IPS of the costs, recomputed here with scipy's normal density."""
    from scipy import stats

    path = Path(__file__).resolve().parent.parent / "data_samples" / "auction_logs.parquet"
    frame = pd.read_parquet(path)
    opt = IPower("gaussian", iterations=3, cap=cap,
                 constraints=[Budget("cost", ratio=0.9)]).fit(LoggedData.from_parquet(path))
    X = np.column_stack([frame[[f"x_{j}" for j in range(6)]].to_numpy(), np.ones(len(frame))])
    largest = 0.0
    for params, reported in zip(opt.path_[1:], opt.history_["cost"].iloc[1:]):
        policy = opt.policy_.with_params(params)
        w = stats.norm.pdf(frame["action"], X @ policy.theta, policy.sigma) / frame["propensity"]
        assert reported == pytest.approx(float(np.mean(frame["cost"] * w)), rel=1e-9)
        largest = max(largest, float(w.max()))
    assert cap == 20.0 or largest > cap  # a cap of 1.1 binds: a capped cost would differ
    w = stats.norm.pdf(frame["action"], X @ opt.policy_.theta, opt.policy_.sigma) / \
        frame["propensity"]
    assert opt.cost_estimate_.ips == pytest.approx(float(np.mean(frame["cost"] * w)), rel=1e-9)
    assert opt.logging_cost_estimate_.ips == pytest.approx(frame["cost"].mean(), rel=1e-12)
