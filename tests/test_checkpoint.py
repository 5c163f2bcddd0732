"""--checkpoint (issue 35, item 5): a long fit stopped and resumed ends where the straight fit
ends, a checkpoint of other data or settings is refused in one line, and SIGTERM mid-fit leaves
a checkpoint that resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import Budget, IPower, load_policy
from ipower_cvx.simulators.bandit import BanditSimulator
from reference import run


def _continuous_log(n=1500, seed=0) -> pd.DataFrame:
    """A softmax log with continuous contexts: no two rows alike, so no row is merged."""
    world = BanditSimulator(n_contexts=n, seed=seed)
    df = world.sample(n, seed=seed)
    return df.assign(cost=np.abs(df["x_0"]) + 0.1 * df["action"])


@pytest.mark.parametrize("settings", [
    dict(strategy="exact"),
    dict(strategy="model", holdout=0.3, select="holdout"),
    dict(strategy="exact", constraints=[Budget("cost", ratio=1.0)])])
def test_a_stopped_and_resumed_fit_is_the_straight_fit(tmp_path, settings):
    df = _continuous_log()
    straight = IPower(policy="softmax", iterations=7, **settings).fit(df)
    checkpoint = tmp_path / "fit.ckpt"
    IPower(policy="softmax", iterations=3, checkpoint=checkpoint, **settings).fit(df)
    resumed = IPower(policy="softmax", iterations=7, checkpoint=checkpoint, **settings).fit(df)
    assert np.abs(resumed.path_ - straight.path_).max() <= 1e-10
    assert np.abs(resumed.policy_.params - straight.policy_.params).max() <= 1e-10
    assert resumed.selected_iteration_ == straight.selected_iteration_
    timing = ["solve_seconds", "passes"]
    pd.testing.assert_frame_equal(resumed.history_.drop(columns=timing),
                                  straight.history_.drop(columns=timing), rtol=1e-10)
    # resumed again with as many iterations: nothing left to do, the same answer
    again = IPower(policy="softmax", iterations=7, checkpoint=checkpoint, **settings).fit(df)
    assert np.array_equal(again.policy_.params, resumed.policy_.params)


@pytest.mark.parametrize("extra", [["--stream"], ["--scheduler", "local", "--workers", "1"]])
def test_a_streamed_or_distributed_fit_resumes_to_the_straight_one(tmp_path, extra):
    logs = tmp_path / "logs.parquet"
    _continuous_log(1200).to_parquet(logs)
    checkpoint, out, straight = tmp_path / "fit.ckpt", tmp_path / "p.json", tmp_path / "s.json"
    base = ("fit", logs, "--policy", "softmax", *extra)
    assert run(*base, "--iterations", 5, "--out", straight).returncode == 0
    assert run(*base, "--iterations", 2, "--checkpoint", checkpoint, "--out", out).returncode == 0
    proc = run(*base, "--iterations", 5, "--checkpoint", checkpoint, "--out", out)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(load_policy(out).params, load_policy(straight).params, rtol=0,
                               atol=1e-10)


def test_a_fit_that_had_stopped_resumes_as_it_stopped(tmp_path):
    df = _continuous_log(600)
    checkpoint = tmp_path / "fit.ckpt"
    first = IPower(policy="softmax", iterations=500, tol=1e-3, checkpoint=checkpoint).fit(df)
    assert first.n_iter_ < 500 and "tol" in first.stop_reason_
    later = IPower(policy="softmax", iterations=900, tol=1e-3, checkpoint=checkpoint).fit(df)
    assert later.stop_reason_ == first.stop_reason_
    assert np.array_equal(later.path_, first.path_)


def test_a_checkpoint_of_another_fit_is_refused_in_one_line(tmp_path):
    df = _continuous_log(800)
    logs, other = tmp_path / "logs.parquet", tmp_path / "other.parquet"
    df.to_parquet(logs)
    changed = df.copy()
    changed.loc[17, "reward"] += 0.5  # one row: the same size and columns
    changed.to_parquet(other)
    checkpoint = tmp_path / "fit.ckpt"
    base = ("fit", logs, "--policy", "softmax", "--checkpoint", checkpoint, "--out",
            tmp_path / "p.json")
    assert run(*base, "--iterations", 4).returncode == 0
    refused = {"settings": (base + ("--iterations", 6, "--cap", 5), "cap = 20.0"),
               "data": (("fit", other, *base[2:], "--iterations", 6), "other data"),
               "fewer": (base + ("--iterations", 2), "4 iterations in")}
    for argv, says in refused.values():
        proc = run(*argv)
        assert proc.returncode == 2, proc.stderr
        assert says in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    checkpoint.write_bytes(b"not a checkpoint")
    proc = run(*base, "--iterations", 6)
    assert proc.returncode == 2 and "not a checkpoint" in proc.stderr


def test_sigterm_mid_fit_leaves_a_checkpoint_that_resumes(tmp_path):
    world = BanditSimulator(n_features=10, n_actions=10, n_contexts=20000, seed=3)
    df = world.sample(20000, seed=3)
    logs = tmp_path / "logs.parquet"
    df.to_parquet(logs)
    checkpoint, out = tmp_path / "fit.ckpt", tmp_path / "p.json"
    argv = [sys.executable, "-m", "ipower_cvx", "fit", str(logs), "--policy", "softmax",
            "--iterations", "60", "--tol", "0", "--strategy", "model", "--checkpoint",
            str(checkpoint), "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not checkpoint.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err  # killed mid-fit, not finished
    assert not out.exists() and checkpoint.exists()
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []  # no temporary left
    resumed = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    straight = IPower(policy="softmax", iterations=60, tol=0.0, strategy="model").fit(df)
    np.testing.assert_allclose(load_policy(out).params, straight.policy_.params, rtol=0,
                               atol=1e-10)
