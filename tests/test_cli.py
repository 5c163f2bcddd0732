"""The ipower-cvx command end to end on the bundled sample, in a subprocess as a user runs it."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import SoftmaxPolicy, load_policy
from ipower_cvx.simulators.bandit import SAMPLE, BanditSimulator
from reference import run


def softmax_weights(frame, theta, names):
    """pi(a | x) / propensity for a softmax theta, written out with numpy alone."""
    X = np.column_stack([frame[names].to_numpy(), np.ones(len(frame))])
    z = X @ np.asarray(theta).T
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    return p[np.arange(len(frame)), frame["action"]] / frame["propensity"].to_numpy()


def test_fit_json_and_files(sample_path, tmp_path):
    out = tmp_path / "policy.json"
    proc = run("fit", sample_path, "--policy", "softmax", "--iterations", 3, "--cv", 0.99,
               "--cap", 20, "--out", out, "--json")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)  # exactly one JSON object on stdout
    assert set(payload) >= {"policy", "history", "estimates"}
    history = payload["history"]
    assert [h["iteration"] for h in history] == [0, 1, 2, 3]
    for key in ("iteration", "status", "surrogate", "ips", "snips", "ess", "max_weight", "baseline",
                "solve_seconds"):
        assert key in history[-1]
    assert history[-1]["status"] in ("optimal", "optimal_inaccurate")
    # the saved policy is the one printed, and its IPS on the sample is the history's last IPS
    policy = load_policy(out)
    assert policy.to_dict() == payload["policy"]
    frame = pd.read_parquet(sample_path)
    w = np.minimum(softmax_weights(frame, policy.theta, list(policy.features)), 20.0)
    assert history[-1]["ips"] == pytest.approx(np.mean(frame["reward"].to_numpy() * w), rel=1e-9)
    csv = pd.read_csv(tmp_path / "policy.history.csv")
    assert list(csv["iteration"]) == [0, 1, 2, 3]
    # the progress table and the summary go to stderr
    assert "logging policy: IPS" in proc.stderr and "new policy" in proc.stderr
    # the learned policy is truly better on the simulator the sample came from, by more than
    # one iteration gets (T = 1: +0.052, T = 3: +0.161)
    sim = BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                          SAMPLE["n_contexts"], seed=SAMPLE["seed"])
    assert sim.true_value(policy) > sim.true_value(sim.logging_policy) + 0.1


def test_evaluate_matches_independent_ips(sample_path, tmp_path):
    policy_path = tmp_path / "p.json"
    names = [f"x_{j}" for j in range(4)]
    theta = np.random.default_rng(0).normal(scale=0.3, size=(5, 5))
    SoftmaxPolicy(theta, features=names, n_actions=5).save(policy_path)
    proc = run("evaluate", policy_path, sample_path, "--json")
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    frame = pd.read_parquet(sample_path)
    w = softmax_weights(frame, theta, names)
    r = frame["reward"].to_numpy()
    assert got["ips"] == pytest.approx(np.mean(w * r))
    assert got["snips"] == pytest.approx(np.sum(w * r) / np.sum(w))
    assert got["ess"] == pytest.approx(w.sum() ** 2 / (w @ w))
    assert got["ci_low"] < got["ips"] < got["ci_high"]


def test_schema_lists_every_column():
    proc = run("schema")
    assert proc.returncode == 0
    for column in ("rollout", "step", "x_*", "action", "propensity", "reward", "cost"):
        assert column in proc.stdout


@pytest.mark.parametrize("args, message", [
    (["fit", "missing.parquet", "--policy", "softmax"], "no such file"),
    (["fit", "bad.parquet", "--policy", "softmax"], "column 'reward'"),
    (["fit", "logs.parquet", "--policy", "tree"], "invalid choice"),
    (["fit", "logs.parquet", "--policy", "softmax", "--cv", "2"], "cv = 2.0"),
    (["fit", "logs.parquet", "--policy", "softmax", "--cap", "-3"], "--cap"),
    (["fit", "logs.parquet", "--policy", "logistic"], "n_actions = 2"),
    (["fit", "logs.parquet", "--policy", "softmax", "--solver", "nope"], "not an installed CVXPY solver"),
    (["evaluate", "nope.json", "logs.parquet"], "no such policy file"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_exits_2_with_one_line_and_no_output(sample_path, tmp_path, args, message):
    frame = pd.read_parquet(sample_path).head(50)
    frame.to_parquet(tmp_path / "logs.parquet")
    frame.assign(reward=np.where(np.arange(50) == 7, np.nan, frame["reward"])).to_parquet(
        tmp_path / "bad.parquet")
    proc = run(*args, "--out", "out.json", cwd=tmp_path) if args[0] == "fit" else run(*args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "out.json").exists() and not list(tmp_path.glob(".*tmp"))


def test_fit_streamed_and_on_dask_equal_in_memory(sample_path):
    common = ("fit", sample_path, "--policy", "softmax", "--iterations", 2, "--strategy", "model",
              "--json")
    memory = json.loads(run(*common).stdout)
    for extra in (("--stream", "--batch-rows", 700), ("--scheduler", "local", "--workers", 2)):
        proc = run(*common, *extra)
        assert proc.returncode == 0, proc.stderr
        other = json.loads(proc.stdout)
        np.testing.assert_allclose(other["policy"]["theta"], memory["policy"]["theta"],
                                   rtol=0, atol=1e-9)


def test_exact_strategy_on_a_streamed_log_is_a_usage_error(sample_path):
    proc = run("fit", sample_path, "--policy", "softmax", "--strategy", "exact", "--stream")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "strategy = 'exact'" in proc.stderr


@pytest.mark.parametrize("command", [[], ["fit"], ["evaluate"], ["act"], ["plot"], ["schema"],
                                     ["cartpole"], ["cartpole", "log"]])
def test_every_help_prints_and_exits_0(command, capsys):
    """Found late: fit --help raised on an empty argparse group (one made per setdefault)."""
    from ipower_cvx import cli

    with pytest.raises(SystemExit) as done:
        cli.main([*command, "--help"])
    out = capsys.readouterr().out
    assert done.value.code == 0 and out.startswith("usage: ipower-cvx"), out
    if command == ["fit"]:
        assert "--policy" in out and "--storage-option" in out
