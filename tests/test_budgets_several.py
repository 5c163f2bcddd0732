"""Several budgets at once: two cost columns, each constraint binding, each multiplier the
derivative of the optimal surrogate value in its own level (central finite differences), the
fit meeting both at convergence, and the command line's repeated --budget the same fit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import make_logs
from ipower_cvx import Budget, BudgetError, IPower, LoggedData, ParameterError
from ipower_cvx.estimators import OffPolicyEstimator
from ipower_cvx.constraints import combine
from ipower_cvx.program import solve_model, solve_surrogate
from reference import estimated_cost
from reference import run


def _two_costs(case: str, seed: int, n_rollouts: int = 40):
    """A log with two cost columns that the action moves in different ways."""
    data, logging = make_logs(case, seed=seed, n_rollouts=n_rollouts)
    frame = data.to_frame()
    rng = np.random.default_rng(seed + 100)
    a = frame["action"].to_numpy()
    frame["cost"] = 1.0 + 0.5 * np.tanh(a) + 0.2 * rng.random(len(frame))
    frame["won"] = 1.0 + 0.5 * np.cos(2 * a) + 0.2 * rng.random(len(frame))
    return frame, LoggedData.from_frame(frame, cost_column=["cost", "won"]), logging


#: level factors (x the logged mean cost of each column) at which both budgets bind
FACTORS = {"linearised": {"logistic": (0.9, 0.9), "softmax": (0.97, 0.93),
                          "gaussian": (0.9, 0.9)},
           "conservative": {"logistic": (0.999, 0.999), "softmax": (0.97, 0.93),
                            "gaussian": (0.999, 0.999)}}


def _inner(data, logging, levels, strategy, form):
    objective = OffPolicyEstimator(data, logging)
    s = objective.surrogate(logging.params, cap=None, cv=0.9, l2=1e-2)
    bounds = [objective.cost_bound(logging.params, level, cap=None, cost=k,
                                   conservative=form == "conservative")
              for k, level in enumerate(levels)]
    c = combine([b if form == "conservative" else b.linearised() for b in bounds])
    return solve_surrogate(s, constraint=c) if strategy == "exact" else solve_model(s, constraint=c)


@pytest.mark.parametrize("strategy,form", [("exact", "linearised"), ("model", "linearised"),
                                           ("exact", "conservative")])
@pytest.mark.parametrize("case", ["logistic", "softmax", "gaussian"])
def test_each_multiplier_is_the_derivative_of_the_optimum_in_its_own_level(case, strategy, form):
    _, data, logging = _two_costs(case, seed=8)
    means = data.total_costs.mean(axis=0)
    levels = np.array(FACTORS[form][case]) * means
    at = _inner(data, logging, levels, strategy, form)
    assert (at.duals > 0).all(), at.duals  # both budgets bind
    for k in range(2):
        h = 1e-5 * means[k]
        up, down = (_inner(data, logging, levels + s * h * np.eye(2)[k], strategy, form)
                    for s in (1, -1))
        slope = (up.value - down.value) / (2 * h)
        assert at.duals[k] == pytest.approx(slope, rel=1e-3 if form == "linearised" else 2e-2)


@pytest.mark.parametrize("strategy", ["exact", "model"])
def test_a_fit_meets_an_inequality_and_an_equality_budget_at_convergence(strategy):
    frame, data, logging = _two_costs("logistic", seed=3)
    means = data.total_costs.mean(axis=0)
    budgets = [Budget("cost", 0.95 * means[0]), Budget("won", 0.97 * means[1], equality=True)]
    opt = IPower(policy="logistic", iterations=300, cap=None, cv=0.5, l2=1e-2, tol=1e-11,
                 strategy=strategy, constraints=budgets).fit(data)
    assert "tol" in opt.stop_reason_
    params = opt.policy_.params
    # the estimated costs, recomputed from scipy's log-densities, at the returned policy
    cost = estimated_cost(data, logging, params)
    won = float(np.mean(data.total_costs[:, 1]
                        * _weights(data, logging, params)))
    assert cost <= 0.95 * means[0] * (1 + 1e-6)
    assert won == pytest.approx(0.97 * means[1], rel=1e-6)
    history = opt.history_
    for column in ("cost_cost", "cost_won", "dual_cost", "dual_won"):
        assert column in history
    np.testing.assert_allclose(history["cost"], history["cost_cost"])
    assert history["cost_won"].iloc[-1] == pytest.approx(won, rel=1e-9)
    assert [b.level for b in opt.constraints_] == pytest.approx([0.95 * means[0], 0.97 * means[1]])


def _weights(data, policy, params):
    from reference import reference_log_prob

    phi = policy.design(data.features)
    l = np.add.reduceat(reference_log_prob(policy, params, phi, data.actions), data.starts)
    return np.exp(l - data.logging_loglik)


def test_the_command_line_states_several_budgets(tmp_path):
    frame, data, _ = _two_costs("logistic", seed=3)
    path = tmp_path / "logs.parquet"
    frame.to_parquet(path, index=False)
    means = data.total_costs.mean(axis=0)
    b0, b1 = float(0.95 * means[0]), float(0.97 * means[1])
    proc = run("fit", path, "--policy", "logistic", "--iterations", 3, "--l2", 0.01,
               "--budget", f"cost<={b0!r}", "--budget", f"won=={b1!r}", "--json")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    python = IPower(policy="logistic", iterations=3, l2=1e-2, constraints=[
        Budget("cost", b0), Budget("won", b1, equality=True)]).fit(
        LoggedData.from_parquet(path, cost_column=["cost", "won"]))
    np.testing.assert_allclose(np.ravel(payload["policy"]["theta"]), python.policy_.params,
                               rtol=1e-9, atol=1e-12)
    assert {"cost_cost", "cost_won", "dual_cost", "dual_won"} <= set(payload["history"][-1])
    assert [b["column"] for b in payload["estimates"]["budgets"]] == ["cost", "won"]
    assert "budget won==" in proc.stderr
    # a plain --budget is on --cost-column, as before; COL<=B names its column
    bad = run("fit", path, "--policy", "logistic", "--budget", "nope<=1")
    assert bad.returncode == 2 and "'nope'" in bad.stderr and bad.stderr.count("\n") == 1
    bad = run("fit", path, "--policy", "logistic", "--budget", "cost<=x")
    assert bad.returncode == 2 and "not a number" in bad.stderr and bad.stderr.count("\n") == 1


def test_budgets_are_checked_as_arguments():
    _, data, _ = _two_costs("logistic", seed=3)
    for budgets, match in [([Budget("cost", 1.0), Budget("cost", 2.0)], "one budget per"),
                           ([Budget("cost", 1.0), Budget("won", 1.0, form="conservative")],
                            "same form"), (["cost<=1"], "not a constraint")]:
        with pytest.raises(ParameterError, match=match):
            IPower(policy="logistic", constraints=budgets).fit(data)
    for kwargs, match in [(dict(), "level or ratio"), (dict(level=1.0, ratio=1.0), "level or ratio"),
                          (dict(level=float("nan")), "finite"),
                          (dict(level=1.0, form="conservative", equality=True), "equality")]:
        with pytest.raises(ParameterError, match=match):
            Budget("cost", **kwargs)
    low = data.total_costs[:, 1].min()
    with pytest.raises(BudgetError, match="'won'"):
        IPower(policy="logistic", constraints=[Budget("won", 0.5 * low)]).fit(data)
