"""The outer loop: the MM property, real improvement on a simulator that knows the truth, stops."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import FAMILY_CASES, make_logs
from ipower_cvx import IPower, LoggedData, NotFittedError
from ipower_cvx.simulators.bandit import BanditSimulator
from reference import reference_estimate
from ipower_cvx.estimators import OffPolicyEstimator


def _fit_kwargs(case):
    if case == "gaussian":
        return {"policy": "gaussian", "sigma": 0.8}
    if case == "gaussian_learned":
        return {"policy": "gaussian"}
    return {"policy": case}


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("signed", [False, True], ids=["positive", "signed"])
def test_mm_property_estimate_never_decreases(case, signed):
    """Without cap and with b = 0 fixed, J_hat(theta_t) - l2 ||theta_t||^2 never decreases."""
    data, _ = make_logs(case, seed=3, n_rollouts=20, signed=signed)
    l2 = 1e-2
    opt = IPower(iterations=6, cap=None, baseline=0.0, l2=l2, tol=0.0, **_fit_kwargs(case)).fit(data)
    objective = OffPolicyEstimator(data, opt.policy_)
    # recompute the regularised estimate at each iterate from its definition
    values = np.array([reference_estimate(objective, p, 0.0) - l2 * p @ p for p in opt.path_])
    assert len(values) == 7 and np.all(opt.history_["accepted"])
    assert np.all(np.diff(values) >= -1e-9 * (1 + np.abs(values[:-1]))), values
    assert values[-1] > values[0]
    # and the history's IPS column (b = 0, no cap) is that same estimator
    np.testing.assert_allclose(opt.history_["ips"], values + l2 * (opt.path_**2).sum(axis=1), rtol=1e-9)


def test_true_value_rises_over_logging_policy():
    sim = BanditSimulator("softmax", n_features=3, n_actions=4, n_contexts=50, seed=4)
    data = LoggedData.from_frame(sim.sample(2000, seed=5))
    opt = IPower(policy="softmax", iterations=5, cap=20.0, cv=0.99).fit(data)
    logging_value, new_value = sim.true_value(sim.logging_policy), sim.true_value(opt.policy_)
    assert new_value > logging_value + 0.08  # one iteration gets +0.028, five +0.118
    # the IPS estimate of the logging policy (weights 1) is the mean return, within its CI of truth
    est = opt.logging_estimate_
    assert est.ci_low < logging_value < est.ci_high


@pytest.mark.parametrize("family, kwargs", [("logistic", {}), ("gaussian", {"sigma": 1.0}),
                                            ("gaussian", {})], ids=["logistic", "gaussian", "learned_sigma"])
def test_true_value_rises_other_families(family, kwargs):
    sim = BanditSimulator(family, n_features=3, n_contexts=100, seed=3)
    data = LoggedData.from_frame(sim.sample(2000, seed=4))
    # the learned-sigma case is a log on which Clarabel's default settings fail from iteration 5
    opt = IPower(policy=family, iterations=8, cap=20.0, cv=0.99, **kwargs).fit(data)
    # the best value reachable in the family: the best action everywhere; for a Gaussian the
    # mean on target with the given sigma, or sigma -> 0 when learned
    if family == "logistic":
        best = sim.mean_rewards(sim.contexts).max(axis=1).mean()
    else:
        sigma = kwargs.get("sigma", 0.0)
        best = sim.width / np.sqrt(sim.width**2 + sigma**2)
    logging = sim.true_value(sim.logging_policy)
    assert sim.true_value(opt.policy_) - logging > 0.5 * (best - logging)
    assert set(opt.history_["status"][1:]) <= {"optimal", "optimal_inaccurate"}


def test_min_ess_stops_and_keeps_last_good_iterate():
    data, _ = make_logs("softmax", seed=2, n_rollouts=40, signed=True)
    free = IPower(policy="softmax", iterations=6, cap=None, cv=0.5, l2=1e-3, tol=0.0).fit(data)
    ess = free.history_["ess"].to_numpy()
    floor = float(ess[1] + ess[2]) / 2 if ess[2] < ess[1] else float(ess[1:].min()) + 1e-9
    opt = IPower(policy="softmax", iterations=6, cap=None, cv=0.5, l2=1e-3, tol=0.0,
                 min_ess=floor).fit(data)
    last = opt.history_.iloc[-1]
    assert not last["accepted"] and last["ess"] < floor
    assert "min_ess" in opt.stop_reason_
    kept = opt.history_[opt.history_["accepted"]].iloc[-1]
    assert kept["ess"] >= floor
    np.testing.assert_allclose(opt.estimate_.ess, kept["ess"])


def test_tolerance_stops_early():
    data, _ = make_logs("logistic", seed=2, n_rollouts=30, signed=False)
    opt = IPower(policy="logistic", iterations=200, cap=None, cv=0.0, l2=0.1, tol=1e-6).fit(data)
    assert opt.n_iter_ < 200 and "tol" in opt.stop_reason_


def test_init_policy_is_the_starting_point():
    data, logging = make_logs("softmax", seed=6, n_rollouts=20)
    opt = IPower(policy="softmax", iterations=1, init=logging, cap=None, cv=0.0).fit(data)
    first = opt.history_.iloc[0]
    # starting at the logging policy every weight is 1: the IPS estimate is the mean return
    assert first["ips"] == pytest.approx(data.returns.mean())
    assert first["ess"] == pytest.approx(data.n_rollouts)


def test_unfitted_and_bad_arguments():
    opt = IPower()
    with pytest.raises(NotFittedError, match="fit"):
        _ = opt.policy_
    data, _ = make_logs("softmax", seed=1)
    for kwargs, match in [({"cv": 1.5}, "cv"), ({"iterations": 0}, "iterations"),
                          ({"cap": -1.0}, "cap"), ({"policy": "tree"}, "policy"),
                          ({"l2": -1.0}, "l2"), ({"iterations": 2.5}, "whole")]:
        with pytest.raises(ValueError, match=match):
            IPower(**kwargs).fit(data)


def test_auto_falls_back_on_the_model_strategy_when_the_exact_program_fails(monkeypatch):
    """Under "auto" a step the exact program cannot verify is taken by the model strategy, with
    the model strategy's own answer; asked for "exact", the failure is the caller's to see."""
    from ipower_cvx import SolverError, optimizer

    data, _ = make_logs("softmax", seed=3)
    model = IPower(policy="softmax", iterations=2, strategy="model").fit(data)

    def failing(*args, **kwargs):
        raise SolverError("no verified optimum", "optimal_inaccurate", "Try another solver")

    monkeypatch.setattr(optimizer, "solve_surrogate", failing)
    auto = IPower(policy="softmax", iterations=2).fit(data)
    np.testing.assert_allclose(auto.policy_.params, model.policy_.params, rtol=0, atol=1e-12)
    with pytest.raises(SolverError, match="no verified optimum"):
        IPower(policy="softmax", iterations=2, strategy="exact").fit(data)


def test_the_scikit_learn_estimator_protocol():
    from sklearn.base import clone

    opt = IPower(policy="logistic", iterations=3, cap=None, holdout=0.3, select="holdout")
    params = opt.get_params()
    assert params["policy"] == "logistic" and params["holdout"] == 0.3 and params["cap"] is None
    twin = clone(opt)
    assert twin is not opt and twin.get_params() == params
    assert opt.set_params(iterations=5) is opt and opt.iterations == 5
    with pytest.raises(ValueError, match="no parameter 'iteration'"):
        opt.set_params(iteration=5)
    assert repr(IPower(policy="logistic", cap=None)) == "IPower(policy='logistic', cap=None)"
    data, _ = make_logs("logistic", seed=2)
    fitted = IPower(policy="logistic", iterations=1).fit(data)
    assert fitted.cost_estimate_ is None and fitted.logging_cost_estimate_ is None  # no costs
    assert fitted.gate_ is None and fitted.holdout_estimate_ is None
    assert fitted.budget_level_ is None and np.isnan(fitted.estimate_.dr)  # no reward model
    # the checked values are the ones fit uses: a whole float is a count, the arguments stay
    as_floats = IPower(policy="logistic", iterations=2.0, n_actions=None, seed=3.0).fit(data)
    as_ints = IPower(policy="logistic", iterations=2, seed=3).fit(data)
    np.testing.assert_array_equal(as_floats.path_, as_ints.path_)
    assert as_floats.get_params()["iterations"] == 2.0 and len(as_floats.path_) == 3


def test_a_solver_installed_after_the_first_fit_is_found(monkeypatch, request):
    """The list of installed solvers is kept between fits and made again for a solver not
    on it: against CVXPY's own list, as it changes."""
    import cvxpy as cp

    from ipower_cvx import ParameterError
    from ipower_cvx.params import _check_solver, _installed_solvers

    request.addfinalizer(_installed_solvers.cache_clear)  # (the monkeypatched list goes too)
    _check_solver("CLARABEL")
    listed = cp.installed_solvers()
    monkeypatch.setattr(cp, "installed_solvers", lambda: listed + ["NEWLY_INSTALLED"])
    _check_solver("newly_installed")
    with pytest.raises(ParameterError, match="not an installed CVXPY solver"):
        _check_solver("NOT_INSTALLED")
