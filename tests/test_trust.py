"""Held-out data, the choice of the iterate and the deploy gate (ipower_cvx.trust), each
checked against its definition recomputed here with numpy and scipy."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from ipower_cvx import IPower, LoggedData
from ipower_cvx.estimators import estimate
from ipower_cvx.simulators.bandit import BanditSimulator
from ipower_cvx.split import SAFETY, SELECTION, TRAIN, Split
from ipower_cvx.trust import bernstein_lower, logging_upper_bound, value_lower_bound


def _rollout_logs(n_rollouts=400, seed=0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 4, n_rollouts)
    n = int(lengths.sum())
    ids = rng.choice(10**12, size=n_rollouts, replace=False)  # large, sparse ids
    frame = pd.DataFrame({"rollout": np.repeat(ids, lengths),
                          "x_0": rng.normal(size=n), "action": rng.integers(0, 2, n),
                          "propensity": 0.5, "reward": rng.random(n)})
    frame["step"] = frame.groupby("rollout").cumcount()
    return frame


def test_the_split_is_by_rollout_seeded_and_of_the_asked_fraction():
    frame = _rollout_logs()
    data = LoggedData.from_frame(frame)
    split = Split(holdout=0.3, seed=7, safety=True)
    parts = split.parts(data.rollout_ids)
    # a pure function of (id, seed): the same on any subset, in any order
    order = np.random.default_rng(1).permutation(data.n_rollouts)
    np.testing.assert_array_equal(split.parts(data.rollout_ids[order]), parts[order])
    assert not np.array_equal(Split(holdout=0.3, seed=8, safety=True).parts(data.rollout_ids),
                              parts)
    # fractions within 4 binomial standard deviations of 0.7 / 0.15 / 0.15
    n = data.n_rollouts
    for code, p in ((TRAIN, 0.7), (SELECTION, 0.15), (SAFETY, 0.15)):
        assert abs((parts == code).sum() - n * p) < 4 * math.sqrt(n * p * (1 - p))
    # by rollout: every step of a rollout lands in its rollout's part
    held = data.select(parts == SELECTION)
    assert set(held.rollout_ids) == set(data.rollout_ids[parts == SELECTION])
    assert held.n_steps == int(data.lengths[parts == SELECTION].sum())


def test_a_holdout_column_is_honoured_and_checked(tmp_path):
    frame = _rollout_logs()
    marked_ids = frame["rollout"].drop_duplicates().sample(frac=0.25, random_state=0)
    frame["late"] = frame["rollout"].isin(marked_ids).astype(int)
    data = LoggedData.from_frame(frame, holdout_column="late")
    parts = Split(column="late").parts(data.rollout_ids, data.marked)
    np.testing.assert_array_equal(parts == SELECTION, np.isin(data.rollout_ids, marked_ids))
    frame.loc[frame.index[frame["step"] == 1][0], "late"] = 2
    with pytest.raises(Exception, match="'late': must be a boolean or 0/1"):
        LoggedData.from_frame(frame, holdout_column="late")
    frame["late"] = (frame["step"] == 1).astype(int)  # not constant within a rollout
    with pytest.raises(Exception, match="must be the same on every step of a rollout"):
        LoggedData.from_frame(frame, holdout_column="late")


@pytest.fixture
def sample_data(sample_path):
    return LoggedData.from_parquet(sample_path)


def test_held_out_estimates_are_ips_on_the_held_out_rollouts(sample_data):
    opt = IPower(policy="softmax", iterations=3, holdout=0.3, seed=5).fit(sample_data)
    held = sample_data.select(Split(holdout=0.3, seed=5).parts(sample_data.rollout_ids)
                              == SELECTION)
    last = opt.history_.iloc[-1]
    policy = opt.policy_.with_params(opt.path_[-1])
    w = np.exp(policy.log_prob(policy.design(held.features), held.actions)
               - held.log_propensities)
    y = held.rewards * w
    assert last["holdout_ips"] == pytest.approx(y.mean(), rel=1e-10)
    half = stats.t.ppf(0.975, y.size - 1) * y.std(ddof=1) / math.sqrt(y.size)
    assert last["holdout_ci_low"] == pytest.approx(y.mean() - half, rel=1e-9)
    assert last["holdout_ess"] == pytest.approx(w.sum() ** 2 / (w ** 2).sum(), rel=1e-10)
    # the loop never saw them: the train estimates are on the other rollouts
    assert opt.n_rows_ + held.n_rollouts <= sample_data.n_rollouts


@pytest.mark.parametrize("cap", [None, 5.0])
def test_the_argmax_form_is_estimated_beside_the_stochastic_one(sample_data, cap):
    """IPS of 1{a = argmax_k theta_k . x} r / p0, in numpy from theta, on each part."""
    opt = IPower(policy="softmax", iterations=3, holdout=0.3, seed=5, cap=cap).fit(sample_data)
    parts = Split(holdout=0.3, seed=5).parts(sample_data.rollout_ids)
    phi = np.hstack([sample_data.features, np.ones((sample_data.n_steps, 1))])
    best = np.argmax(phi @ opt.policy_.theta.T, axis=1)
    w = (sample_data.actions == best) / np.exp(sample_data.log_propensities)
    train = parts == TRAIN
    capped = np.minimum(w[train], np.inf if cap is None else cap)
    assert opt.greedy_estimate_.ips == pytest.approx(
        (sample_data.rewards[train] * capped).mean(), rel=1e-10)
    held = parts == SELECTION
    assert opt.greedy_holdout_estimate_.ips == pytest.approx(
        (sample_data.rewards[held] * w[held]).mean(), rel=1e-10)
    assert opt.deployed_ == "stochastic"  # the default: the argmax form is reported, not used


def test_a_continuous_family_has_no_argmax_form(tmp_path):
    rng = np.random.default_rng(0)
    n = 200
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "action": rng.normal(size=n),
                          "propensity": 0.4, "reward": rng.random(n)})
    opt = IPower(policy="gaussian", iterations=1).fit(LoggedData.from_frame(frame))
    assert opt.greedy_estimate_ is None and opt.greedy_holdout_estimate_ is None


def test_select_holdout_returns_the_best_held_out_lower_bound(sample_data):
    opt = IPower(policy="softmax", iterations=8, holdout=0.3, select="holdout",
                 cv=0.0, cap=None).fit(sample_data)
    history = opt.history_
    best = int(history.loc[history["accepted"], "holdout_ci_low"].idxmax())
    assert opt.selected_iteration_ == history.loc[best, "iteration"]
    np.testing.assert_array_equal(opt.policy_.params, opt.path_[opt.selected_iteration_])


def test_stop_on_holdout_stops_once_the_lower_bound_stalls(sample_data):
    opt = IPower(policy="softmax", iterations=60, tol=0, holdout=0.3, cap=None, cv=0.0,
                 l2=0.0, stop_on_holdout=2).fit(sample_data)
    lows = opt.history_["holdout_ci_low"].to_numpy()
    # uncapped at l2 = 0 the held-out bound peaks early and falls: the rule must end the fit,
    # at the first iterate whose best is two iterations old, and not before
    assert "held-out lower bound" in opt.stop_reason_ and len(lows) < 61
    assert len(lows) - 1 - int(np.argmax(lows)) == 2
    assert all(len(lows[:k]) - 1 - int(np.argmax(lows[:k])) < 2 for k in range(1, len(lows)))


def test_the_stall_rule_counts_from_the_best_accepted_iterate():
    from ipower_cvx.history import HistoryRow
    from ipower_cvx.loop import HeldOutStall

    def rows(*lows, rejected=()):
        return [HistoryRow(iteration=t, status="optimal", holdout_ci_low=low,
                           accepted=t not in rejected) for t, low in enumerate(lows)]

    rule = HeldOutStall(2)
    assert rule.reason(rows(1.0, 2.0, 3.0, 2.5), 0, 0) is None  # best one iterate old
    assert "not improved for 2" in rule.reason(rows(1.0, 2.0, 3.0, 2.5, 2.4), 0, 0)
    assert rule.reason(rows(1.0, 3.0, 2.0, 2.9, rejected=(2,)), 0, 0) is None
    assert rule.reason(rows(1.0, float("nan"), float("nan")), 0, 0) is not None


def test_bounds_equal_their_definitions():
    """With returns in [0, 1] the standard deviation used is the sample one, exactly."""
    rng = np.random.default_rng(0)
    n, cap, delta = 500, 5.0, 0.1
    r = rng.random(n)
    log_w = rng.normal(scale=0.7, size=n)
    est = estimate(r, log_w, cap)
    x = np.minimum(np.exp(log_w), cap) * r  # (R - 0) / (1 - 0)
    assert value_lower_bound(est, 0.0, 1.0, cap, delta, "t") == pytest.approx(
        x.mean() - stats.t.ppf(1 - delta, n - 1) * x.std(ddof=1) / math.sqrt(n), rel=1e-10)
    log = math.log(2 / delta)
    assert value_lower_bound(est, 0.0, 1.0, cap, delta, "bernstein") == pytest.approx(
        x.mean() - math.sqrt(2 * x.var(ddof=1) * log / n) - 7 * cap * log / (3 * (n - 1)),
        rel=1e-10)
    on_policy = estimate(r, np.zeros(n))
    assert logging_upper_bound(on_policy, 0.0, 1.0, delta, "t") == pytest.approx(
        r.mean() + stats.t.ppf(1 - delta, n - 1) * r.std(ddof=1) / math.sqrt(n), rel=1e-10)
    assert bernstein_lower(0.5, 0.1, 1, 1.0, delta) == -math.inf


def _null_logs(seed: int, n: int = 1200) -> LoggedData:
    """Rewards independent of context and action: every policy has the logging policy's value,
    so any pass of the gate claims an improvement that does not exist."""
    sim = BanditSimulator("softmax", n_features=3, n_actions=4, seed=seed)
    sim.beta[:] = 0.0
    sim.alpha[:] = -0.4
    return LoggedData.from_frame(sim.sample(n, seed=seed + 1))


def _optimal_logs(seed: int, n: int = 1200) -> LoggedData:
    """A Gaussian logging policy whose mean is the reward's peak: with sigma fixed at the
    logging policy's, no policy of the family is better."""
    from ipower_cvx import GaussianPolicy

    sim = BanditSimulator("gaussian", n_features=3, seed=seed)
    sim.logging_policy = GaussianPolicy(np.append(sim.gamma, 0.0), features=sim.features,
                                        sigma=1.0)
    return LoggedData.from_frame(sim.sample(n, seed=seed + 1))


@pytest.mark.parametrize("logs, fit", [
    (_null_logs, dict(policy="softmax")),
    (_optimal_logs, dict(policy="gaussian", sigma=1.0)),
], ids=["rewards independent of the action", "logging policy optimal"])
def test_the_gate_passes_no_more_often_than_delta_when_nothing_can_be_improved(logs, fit):
    """100 seeds at delta = 0.2: passes ~ Binomial(100, <= 0.2), so more than 33 has
    probability under 0.1%; a gate that erred twice as often (0.4) would pass more than 33
    times with probability 0.92, and fail this test (benchmarks/safety.py runs 500 seeds)."""
    delta, seeds, most = 0.2, 100, 33
    assert stats.binom.sf(most, seeds, delta) < 1e-3
    assert stats.binom.cdf(most, seeds, 2 * delta) < 0.1  # the test's power against 2 delta
    passes = sum(IPower(**fit, iterations=3, safety=delta, seed=seed).fit(logs(seed)).gate_.passed
                 for seed in range(seeds))
    assert passes <= most


def test_a_failed_gate_exits_3_and_writes_nothing(sample_path, tmp_path):
    out = tmp_path / "p.json"
    run = lambda *a: subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                                     "--policy", "softmax", "--iterations", "4", "--out",
                                     str(out), *a], capture_output=True, text=True, timeout=300)
    refused = run("--safety", "0.05", "--safety-bound", "bernstein")
    assert refused.returncode == 3, refused.stderr
    messages = [l for l in refused.stderr.splitlines() if l.startswith("ipower-cvx:")]
    assert len(messages) == 1 and "safety gate failed" in messages[0]
    assert "lower bound on the new policy's value" in messages[0]
    assert "the logging policy's upper bound" in messages[0]
    assert list(tmp_path.iterdir()) == []
    passed = run("--safety", "0.05", "--json")
    assert passed.returncode == 0, passed.stderr
    payload = json.loads(passed.stdout)
    assert payload["gate"]["passed"] and payload["gate"]["value_lower"] > payload["gate"]["logging_upper"]
    assert out.exists()


def test_the_split_and_held_out_estimates_agree_in_every_back_end(sample_path, dask_scheduler):
    run = lambda *a: json.loads(subprocess.run(
        [sys.executable, "-m", "ipower_cvx", "fit", str(sample_path), "--policy", "softmax",
         "--iterations", "3", "--holdout", "0.25", "--seed", "3", "--json", *a],
        capture_output=True, text=True, timeout=300, check=True).stdout)
    memory = run()
    for other in (run("--stream", "--batch-rows", "700"),
                  run("--scheduler", dask_scheduler, "--batch-rows", "700")):
        for a, b in zip(memory["history"], other["history"]):
            assert b["holdout_ips"] == pytest.approx(a["holdout_ips"], rel=1e-7)
            assert b["holdout_ess"] == pytest.approx(a["holdout_ess"], rel=1e-7)
        assert other["estimates"]["holdout_logging"]["n_rollouts"] == \
            memory["estimates"]["holdout_logging"]["n_rollouts"]


def test_plot_writes_the_history_figure(sample_path, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "p.json"
    fit = subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                          "--policy", "softmax", "--iterations", "3", "--holdout", "0.3",
                          "--select", "holdout", "--out", str(out)], capture_output=True,
                         text=True, timeout=300)
    assert fit.returncode == 0, fit.stderr
    history = pd.read_csv(tmp_path / "p.history.csv")
    assert history["selected"].sum() == 1  # the selected iterate is marked in the history
    figure = tmp_path / "fig.png"
    plot = subprocess.run([sys.executable, "-m", "ipower_cvx", "plot",
                           str(tmp_path / "p.history.csv"), "--out", str(figure)],
                          capture_output=True, text=True, timeout=300)
    assert plot.returncode == 0, plot.stderr
    import matplotlib.image

    image = matplotlib.image.imread(figure)  # a whole PNG, not only its magic bytes
    assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0  # not blank
    # what is drawn is the history: each curve's points are its column
    from ipower_cvx.plot import plot_history

    ax = plot_history(history)
    drawn = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
    np.testing.assert_array_equal(drawn["train IPS (weights capped)"], history["ips"])
    np.testing.assert_array_equal(drawn["held-out IPS (uncapped)"], history["holdout_ips"])
    chosen = int(history.loc[history["selected"], "iteration"].iloc[0])
    assert f"selected: iterate {chosen}, stochastic form" in drawn
    ess = {line.get_label(): line.get_ydata() for line in ax.figure.axes[1].get_lines()}
    np.testing.assert_array_equal(ess["train ESS"], history["ess"])
    missing = subprocess.run([sys.executable, "-m", "ipower_cvx", "plot", str(tmp_path / "no.csv"),
                              "--out", str(tmp_path / "f.png")], capture_output=True, text=True)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1


def test_the_greedy_form_is_the_argmax_and_round_trips(tmp_path):
    from ipower_cvx import SoftmaxPolicy, load_policy, policy_from_dict
    from ipower_cvx.policies import GreedyPolicy, LogisticPolicy

    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 2))
    base = SoftmaxPolicy(rng.normal(size=(4, 3)), features=["a", "b"], n_actions=4)
    greedy = GreedyPolicy(base)
    choice = base.predict_proba(X).argmax(axis=1)
    np.testing.assert_array_equal(greedy.predict_proba(X), np.eye(4)[choice])
    phi = base.design(X)
    np.testing.assert_array_equal(greedy.log_prob(phi, choice), np.zeros(50))
    assert np.isneginf(greedy.log_prob(phi, (choice + 1) % 4)).all()
    greedy.save(tmp_path / "g.json")
    loaded = load_policy(tmp_path / "g.json")
    assert isinstance(loaded, GreedyPolicy)
    np.testing.assert_array_equal(loaded.predict_proba(X), greedy.predict_proba(X))
    logistic = LogisticPolicy(rng.normal(size=3), features=["a", "b"])
    np.testing.assert_array_equal(GreedyPolicy(logistic).predict_proba(X)[:, 1],
                                  logistic.predict_proba(X)[:, 1] > 0.5)
    with pytest.raises(Exception, match="'deploy'"):
        policy_from_dict({**greedy.to_dict(), "deploy": "sometimes"})


def test_deploy_auto_returns_the_better_held_out_form(sample_data):
    opt = IPower(policy="softmax", iterations=5, holdout=0.4, select="holdout",
                 deploy="auto").fit(sample_data)
    h = opt.history_
    # every candidate's held-out lower bound, stochastic and greedy, recomputed from the history
    lows = {(t, form): h.loc[t, col] for t in h["iteration"]
            for form, col in (("stochastic", "holdout_ci_low"), ("greedy", "holdout_greedy_ci_low"))}
    best = max(lows.values())
    assert lows[opt.selected_iteration_, opt.deployed_] == best
    # the greedy estimate is IPS with indicator weights on the held-out rollouts
    held = sample_data.select(Split(holdout=0.4).parts(sample_data.rollout_ids) == SELECTION)
    base = opt.policy_ if opt.deployed_ == "stochastic" else opt.policy_.base
    for t in h["iteration"]:
        choice = base.with_params(opt.path_[t]).predict_proba(held.features).argmax(axis=1)
        w = (choice == held.actions) / np.exp(held.log_propensities)
        assert h.loc[t, "holdout_greedy_ips"] == pytest.approx(np.mean(w * held.rewards),
                                                               rel=1e-10, abs=1e-15)
    with pytest.raises(ValueError, match="only a discrete policy"):
        IPower(policy="gaussian", deploy="greedy").fit(sample_data)


def test_evaluate_on_the_held_out_part_is_the_fits_held_out_estimate(sample_path, tmp_path):
    out = tmp_path / "p.json"
    run = lambda *a: subprocess.run([sys.executable, "-m", "ipower_cvx", *a], capture_output=True,
                                    text=True, timeout=300, check=True).stdout
    fit = json.loads(run("fit", str(sample_path), "--policy", "softmax", "--iterations", "3",
                         "--holdout", "0.4", "--seed", "9", "--out", str(out), "--json"))
    held = json.loads(run("evaluate", str(out), str(sample_path), "--holdout", "0.4", "--seed",
                          "9", "--json"))
    assert held["data"] == "holdout"
    assert held["n_rollouts"] == fit["estimates"]["holdout_new"]["n_rollouts"]
    assert held["ips"] == pytest.approx(fit["estimates"]["holdout_new"]["ips"], rel=1e-10)
    whole = json.loads(run("evaluate", str(out), str(sample_path), "--json"))
    assert whole["data"] == "all" and whole["n_rollouts"] == 3000


def test_a_holdout_column_splits_alike_in_memory_and_streamed(sample_path, tmp_path):
    frame = pd.read_parquet(sample_path)
    frame["late"] = (np.arange(len(frame)) >= 2000).astype(int)  # the last third, by time
    path = tmp_path / "timed.parquet"
    frame.to_parquet(path, index=False)
    run = lambda *a: json.loads(subprocess.run(
        [sys.executable, "-m", "ipower_cvx", "fit", str(path), "--policy", "softmax",
         "--iterations", "2", "--holdout-column", "late", "--json", *a],
        capture_output=True, text=True, timeout=300, check=True).stdout)
    memory, streamed = run(), run("--stream", "--batch-rows", "700")
    assert memory["estimates"]["holdout_new"]["n_rollouts"] == 1000
    for a, b in zip(memory["history"], streamed["history"]):
        assert b["holdout_ips"] == pytest.approx(a["holdout_ips"], rel=1e-7)


def test_the_public_evaluate(sample_data):
    from ipower_cvx import evaluate

    opt = IPower(policy="softmax", iterations=2, holdout=0.3, seed=4).fit(sample_data)
    est, part = evaluate(opt.policy_, sample_data, holdout=0.3, seed=4)
    assert part == "holdout" and est.ips == pytest.approx(opt.holdout_estimate_.ips, rel=1e-12)
    whole, part = evaluate(opt.policy_, sample_data)
    policy = opt.policy_
    w = np.exp(policy.log_prob(policy.design(sample_data.features), sample_data.actions)
               - sample_data.log_propensities)
    assert part == "all" and whole.ips == pytest.approx(np.mean(w * sample_data.rewards), rel=1e-10)
    with pytest.raises(ValueError, match="read the log with"):
        evaluate(opt.policy_, sample_data, holdout_column="late")
