"""Cartpole: what the adapter logs (propensities, no terminal or post-termination step, seeds),
evaluation against an independent gymnasium loop, and the reproduction harness."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

gymnasium = pytest.importorskip("gymnasium")

from ipower_cvx import LoggedData, LogisticPolicy  # noqa: E402
from ipower_cvx.adapters.cartpole import evaluate, linear_policy, roll_out  # noqa: E402
from ipower_cvx.experiments.cartpole import Protocol, reproduce  # noqa: E402
from reference import run  # noqa: E402

THETA = np.array([0.1, 0.5, 4.0, 1.0])  # balances for a while: rollouts of very different lengths
X_LIMIT, ANGLE_LIMIT = 2.4, 12 * 2 * np.pi / 360  # gymnasium's termination thresholds


@pytest.fixture(scope="module")
def logged():
    return roll_out(linear_policy(THETA), n_rollouts=30, horizon=120, seed=5)


def test_propensities_are_the_policys(logged):
    steps = logged.steps
    s = steps[["x_0", "x_1", "x_2", "x_3"]].to_numpy()
    p_right = 1 / (1 + np.exp(-(s @ THETA)))
    expected = np.where(steps["action"] == 1, p_right, 1 - p_right)
    np.testing.assert_allclose(steps["propensity"], expected, rtol=1e-12)
    assert set(steps["action"].unique()) <= {0, 1} and (steps["reward"] == 1).all()


def test_no_terminal_state_and_no_step_after_termination(logged):
    steps, horizon = logged.steps, 120
    lengths = steps.groupby("rollout").size()
    np.testing.assert_array_equal(lengths.to_numpy(), logged.returns)
    assert (lengths < horizon).any() and (lengths == horizon).any()
    # every logged state is alive
    assert (steps["x_0"].abs() <= X_LIMIT).all() and (steps["x_2"].abs() <= ANGLE_LIMIT).all()
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    for _, group in steps.groupby("rollout"):
        states = group[["x_0", "x_1", "x_2", "x_3"]].to_numpy()
        np.testing.assert_array_equal(group["step"], np.arange(len(group)))
        for t in range(len(group)):
            # replay each logged step with gymnasium's own single-env dynamics
            env.state, env.steps_beyond_terminated = states[t].copy(), None
            nxt, _, terminated, _, _ = env.step(int(group["action"].iloc[t]))
            if t + 1 < len(group):  # the next logged state follows from this one: no reset
                assert not terminated
                np.testing.assert_allclose(states[t + 1], nxt, atol=1e-5)
            elif len(group) < horizon:  # the last logged step is the one that terminated
                assert terminated


def test_a_seed_reproduces_the_rows():
    a = roll_out(linear_policy(THETA), 10, 60, seed=9).steps
    b = roll_out(linear_policy(THETA), 10, 60, seed=9).steps
    pd.testing.assert_frame_equal(a, b)
    c = roll_out(linear_policy(THETA), 10, 60, seed=10).steps
    assert not (len(a) == len(c) and np.allclose(a["x_0"], c["x_0"]))


def test_logged_rollouts_load_in_the_schema(logged):
    data = LoggedData.from_frame(logged.steps)
    np.testing.assert_array_equal(data.returns, logged.returns)


def test_evaluate_agrees_with_an_independent_gymnasium_loop():
    policy = linear_policy(THETA)
    result = evaluate(policy, n_rollouts=300, seed=1, horizon=200)
    env = gymnasium.make("CartPole-v1", max_episode_steps=200)
    rng = np.random.default_rng(123)
    returns = []
    for episode in range(300):
        state, _ = env.reset(seed=10_000 + episode)
        total, done = 0.0, False
        while not done:
            action = int(rng.random() < 1 / (1 + np.exp(-(state @ THETA))))
            state, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    se = np.hypot(result["stderr"], returns.std(ddof=1) / np.sqrt(returns.size))
    assert abs(result["mean_return"] - returns.mean()) < 4 * se
    # the standard error against the independent rollouts' own: two estimates of one sd from
    # 300 draws each differ by a few percent (relative sd of a sample sd ~ 1/sqrt(2n) = 4%)
    assert result["stderr"] == pytest.approx(returns.std(ddof=1) / np.sqrt(returns.size),
                                             rel=0.25)


def test_cli_log_and_evaluate(tmp_path):
    out = tmp_path / "cart.parquet"
    proc = run("cartpole", "log", "--theta", ",".join(map(str, THETA)), "--rollouts", 8,
               "--horizon", 50, "--seed", 3, "--out", out)
    assert proc.returncode == 0, proc.stderr
    pd.testing.assert_frame_equal(pd.read_parquet(out), roll_out(linear_policy(THETA), 8, 50, 3).steps)
    policy = tmp_path / "p.json"
    LogisticPolicy(THETA, features=["x_0", "x_1", "x_2", "x_3"], intercept=False).save(policy)
    proc = run("cartpole", "evaluate", policy, "--rollouts", 12, "--seed", 4, "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    expected = evaluate(linear_policy(THETA), 12, 4)
    assert result["mean_return"] == expected["mean_return"]
    assert result["stderr"] == pytest.approx(expected["stderr"], rel=1e-12)


def test_cli_rejects_a_policy_cartpole_cannot_run(tmp_path):
    policy = tmp_path / "p.json"
    LogisticPolicy(np.zeros(3), features=["a", "b"], intercept=True).save(policy)
    proc = run("cartpole", "evaluate", policy, "--rollouts", 5, "--seed", 1)
    assert proc.returncode == 2 and "x_0" in proc.stderr and "Traceback" not in proc.stderr


SMALL = Protocol(batches=3, rollouts=6, horizon=60)


def test_reproduce_is_deterministic_parallel_and_resumable(tmp_path):
    grid = dict(iterations=(1, 3), cvs=(0.0, 0.99), repetitions=2)
    serial = reproduce(tmp_path / "a", protocol=SMALL, jobs=1, **grid)
    parallel = reproduce(tmp_path / "b", protocol=SMALL, jobs=2, **grid)
    key = ["iterations", "cv", "repetition", "batch"]
    pd.testing.assert_frame_equal(serial.sort_values(key, ignore_index=True),
                                  parallel.sort_values(key, ignore_index=True))
    assert len(serial) == 2 * 2 * 2 * 3
    # batch 0 runs theta = 0 with the same seeds in every cell
    assert serial[serial["batch"] == 0].groupby("repetition")["mean_return"].nunique().eq(1).all()
    for name in ("cartpole.csv", "summary.csv", "by_cv.png", "by_T.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    summary = pd.read_csv(tmp_path / "a" / "summary.csv")
    cell = serial[(serial["iterations"] == 3) & (serial["cv"] == 0.99) & (serial["batch"] == 2)]
    row = summary[(summary["iterations"] == 3) & (summary["cv"] == 0.99) & (summary["batch"] == 2)]
    assert row["mean"].item() == pytest.approx(cell["mean_return"].mean())
    assert row["stderr"].item() == pytest.approx(cell["mean_return"].std(ddof=1) / np.sqrt(2))

    # resume: only the missing repetition runs again, and it comes back the same
    runs = sorted((tmp_path / "a" / "runs").rglob("*.csv"))
    kept = {p: p.stat().st_mtime_ns for p in runs[1:]}
    removed = runs[0].read_text()
    runs[0].unlink()
    again = reproduce(tmp_path / "a", protocol=SMALL, jobs=1, **grid)
    assert runs[0].read_text() == removed
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    pd.testing.assert_frame_equal(again, serial)
    with pytest.raises(ValueError, match="horizon"):
        reproduce(tmp_path / "a", protocol=Protocol(batches=3, rollouts=6, horizon=61), **grid)


def test_reproduce_without_matplotlib_says_it_skipped_the_figures(tmp_path, monkeypatch, capsys):
    import sys

    from ipower_cvx import cli

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    code = cli.main(["cartpole", "reproduce", "--iterations", "1", "--cv", "0",
                     "--repetitions", "1", "--batches", "2", "--rollouts", "3", "--horizon", "20",
                     "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 0
    assert "figures skipped: they need matplotlib" in err and "by_cv.png" not in err
    assert (tmp_path / "summary.csv").exists() and not list(tmp_path.glob("*.png"))


def test_reproduce_takes_the_papers_inner_steps(tmp_path):
    """--inner-steps N: the grid's fits take N Newton steps (another answer than the exact
    maximum's), recorded in the protocol, and a run of other steps is not resumed."""
    import json

    from ipower_cvx import cli

    argv = ["cartpole", "reproduce", "--iterations", "2", "--cv", "0.5", "--repetitions", "1",
            "--batches", "3", "--rollouts", "4", "--horizon", "200"]
    assert cli.main([*argv, "--inner-steps", "1", "--out", str(tmp_path / "newton")]) == 0
    assert cli.main([*argv, "--out", str(tmp_path / "exact")]) == 0
    assert json.loads((tmp_path / "newton" / "protocol.json").read_text())["inner_steps"] == 1
    assert cli.main([*argv, "--inner-steps", "5", "--out", str(tmp_path / "newton")]) == 2
    newton = pd.read_csv(tmp_path / "newton" / "cartpole.csv")
    exact = pd.read_csv(tmp_path / "exact" / "cartpole.csv")
    assert newton["mean_return"].iloc[0] == exact["mean_return"].iloc[0]  # the same first batch
    # later batches are rolled out by the retrained policies: one Newton step is not the maximum
    assert not np.array_equal(newton["mean_return"].iloc[1:], exact["mean_return"].iloc[1:])
