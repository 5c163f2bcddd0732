"""Shapes of real logs, small: duplicate rows found by hashing, the memory guards, the number of
passes per iterate."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import IPower, LoggedData, SoftmaxPolicy
from ipower_cvx import datapass
from ipower_cvx.datapass import compress
from ipower_cvx.errors import MemoryLimitError


def _reference_groups(data: LoggedData) -> list[list[int]]:
    """Groups of identical rows by np.unique over the rows' values: the exact answer."""
    keys = np.column_stack([data.features, data.actions, data.log_propensities, data.rewards]
                           + ([] if data.costs is None else [data.costs]))  # (n, m) columns
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    groups: dict[int, list[int]] = {}
    for row, g in enumerate(inverse.ravel()):
        groups.setdefault(int(g), []).append(row)
    return sorted(groups.values())


def _groups(data: LoggedData, merged: LoggedData, counts: np.ndarray) -> list[list[int]]:
    """The groups compress formed, rebuilt from the merged rows' values."""
    rows = {}
    for i in range(merged.n_steps):
        key = (tuple(merged.features[i]), merged.actions[i], merged.log_propensities[i],
               merged.rewards[i], None if merged.costs is None else tuple(merged.costs[i]))
        rows[key] = []
    for i in range(data.n_steps):
        key = (tuple(data.features[i]), data.actions[i], data.log_propensities[i],
               data.rewards[i], None if data.costs is None else tuple(data.costs[i]))
        rows[key].append(i)
    groups = sorted(rows.values())
    assert sorted(len(g) for g in groups) == sorted(counts.astype(int).tolist())
    return groups


def _repeating_log(seed: int, n: int = 600, with_cost: bool = True) -> LoggedData:
    rng = np.random.default_rng(seed)
    context = rng.integers(0, 5, n)
    frame = pd.DataFrame({"x_0": context * 0.5, "x_1": (context % 2).astype(float)})
    frame["action"] = rng.integers(0, 3, n)
    frame["propensity"] = np.where(frame["action"] == 0, 0.5, 0.25)
    frame["reward"] = rng.integers(0, 2, n).astype(float)
    if with_cost:
        frame["cost"] = rng.integers(0, 2, n) * 0.5
    return LoggedData.from_frame(frame)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("with_cost", [False, True])
def test_hashing_merges_exactly_the_identical_rows(seed, with_cost):
    data = _repeating_log(seed, with_cost=with_cost)
    merged, counts = compress(data)
    assert _groups(data, merged, counts) == _reference_groups(data)
    # each group is kept at its first row, groups in input order
    assert list(merged.source_rows) == sorted(min(g) for g in _reference_groups(data))


def test_a_hash_collision_never_merges_different_rows(monkeypatch):
    data = _repeating_log(5)
    # every row hashed alike: the full comparison must still tell the rows apart
    monkeypatch.setattr(datapass.memory, "_row_hashes", lambda columns: np.zeros(len(columns[0]), np.uint64))
    merged, counts = compress(data)
    # the counts kept for each distinct row add up to how often it occurs: nothing different
    # was merged into it, nothing was lost
    key = lambda d, i: (tuple(d.features[i]), d.actions[i], d.rewards[i], tuple(d.costs[i]))  # noqa: E731
    kept: dict = {}
    for i, count in enumerate(counts):
        kept[key(merged, i)] = kept.get(key(merged, i), 0) + count
    assert kept == {key(data, g[0]): len(g) for g in _reference_groups(data)}


def test_no_repeats_no_merge():
    rng = np.random.default_rng(0)
    frame = pd.DataFrame(rng.normal(size=(500, 3)), columns=["x_0", "x_1", "x_2"])
    frame["action"], frame["propensity"], frame["reward"] = rng.integers(0, 2, 500), 0.5, 1.0
    assert compress(LoggedData.from_frame(frame)) is None


def _wide_log(tmp_path, n=300):
    rng = np.random.default_rng(1)
    names = [f"x_{j}" for j in range(9)]
    logging = SoftmaxPolicy(0.3 * rng.normal(size=(40, 10)), features=names, n_actions=40)
    X = rng.normal(size=(n, 9))
    actions, logp = logging.sample(X, rng)
    frame = pd.DataFrame(X, columns=names)
    frame["action"] = actions.astype(int)
    frame["propensity"] = np.exp(logp)
    frame["reward"] = rng.random(n)
    path = tmp_path / "wide.parquet"
    frame.to_parquet(path, index=False)
    return path


def test_in_memory_log_over_the_memory_limit_is_refused(tmp_path, monkeypatch):
    path = _wide_log(tmp_path)
    LoggedData.from_parquet(path)  # fits in the machine's memory
    monkeypatch.setenv("IPOWER_CVX_MEMORY", "100K")
    with pytest.raises(MemoryLimitError, match=r"300 rows x 12 columns .*--stream"):
        LoggedData.from_parquet(path)


def _run(*args, env_limit=None):
    import os

    env = dict(os.environ)
    if env_limit:
        env["IPOWER_CVX_MEMORY"] = env_limit
    return subprocess.run([sys.executable, "-m", "ipower_cvx", *map(str, args)],
                          capture_output=True, text=True, timeout=300, env=env)


def test_cli_streams_a_log_that_would_not_fit(tmp_path):
    path = _wide_log(tmp_path, n=3000)  # 2.2 MiB in memory; the model's own arrays 1.1 MiB
    # pieces of 500 rows: a pass's temporaries (6 floats per row and action) fit in the limit
    common = ("fit", path, "--policy", "softmax", "--iterations", 2, "--cv", 0, "--json",
              "--batch-rows", 500)
    streamed = _run(*common, "--stream")
    guarded = _run(*common, env_limit="1.5M")
    assert guarded.returncode == 0, guarded.stderr
    notes = [line for line in guarded.stderr.splitlines() if "streaming it instead" in line]
    assert len(notes) == 1 and "3,000 rows x 12 columns" in notes[0]
    np.testing.assert_allclose(json.loads(guarded.stdout)["policy"]["theta"],
                               json.loads(streamed.stdout)["policy"]["theta"], rtol=0, atol=1e-9)
    # the exact strategy needs the log in memory: a typed error, one line, exit 2
    exact = _run(*common, "--strategy", "exact", env_limit="1.5M")
    assert exact.returncode == 2 and exact.stderr.strip().count("\n") == 0
    assert "--stream" in exact.stderr


def test_parameter_count_over_the_memory_limit_is_refused_before_a_pass(tmp_path, monkeypatch):
    data = LoggedData.from_parquet(_wide_log(tmp_path))
    monkeypatch.setenv("IPOWER_CVX_MEMORY", "1M")
    calls = []
    monkeypatch.setattr(datapass.InMemory, "_map",
                        lambda self, fn, *a: calls.append(fn.__name__) or
                        [fn(c, *a) for c in self.chunks])
    with pytest.raises(MemoryLimitError, match=r"softmax policy of 400 parameters"):
        IPower(policy="softmax", strategy="model", n_actions=40).fit(data)
    assert "_chunk_weighted" not in calls and "_chunk_loglik" not in calls


def _ids_as_actions(n_actions: int) -> LoggedData:
    """Three rows whose largest action is an id, not an index: a softmax over n_actions."""
    frame = pd.DataFrame({"x_0": [0.1, 0.2, 0.3], "action": [0, 1, n_actions - 1],
                          "propensity": 0.5, "reward": [1.0, 0.0, 1.0]})
    return LoggedData.from_frame(frame)


def test_pass_and_exact_program_memory_are_checked_before_a_pass(monkeypatch):
    """A softmax over 37 million actions (action ids in the action column) is refused before
    the first pass; so is the exact program at a p whose p^2 canonicalisation cannot be held."""
    calls = []
    monkeypatch.setattr(datapass.InMemory, "_map",
                        lambda self, fn, *a: calls.append(fn.__name__) or
                        [fn(c, *a) for c in self.chunks])
    monkeypatch.setenv("IPOWER_CVX_MEMORY", "8G")  # the pass needs ~12.6 GB
    with pytest.raises(MemoryLimitError, match=r"softmax policy over 37,463,509 actions"):
        IPower(policy="softmax").fit(_ids_as_actions(37_463_509))
    monkeypatch.setenv("IPOWER_CVX_MEMORY", "64M")  # exact at p = 2,000 needs ~128 MB
    with pytest.raises(MemoryLimitError, match=r"exact strategy .* 2,000 parameters"):
        IPower(policy="softmax", strategy="exact").fit(_ids_as_actions(1_000))
    assert "_chunk_loglik" not in calls and "_chunk_weighted" not in calls


def test_auto_takes_the_model_strategy_for_many_parameters():
    data = _ids_as_actions(200)  # 3 steps, 400 parameters
    assert IPower(policy="softmax", iterations=1).fit(data).strategy_ == "model"
    assert IPower(policy="softmax", iterations=1).fit(_ids_as_actions(5)).strategy_ == "exact"


def test_gradient_passes_form_no_hessian():
    """order < 2 returns no Hessian, and a piece without weighted steps adds scalar zeros: no
    p x p array is made (it was, at p = 40,000, 12.8 GB of zeros)."""
    from ipower_cvx import SoftmaxPolicy

    data = _ids_as_actions(50)
    source = datapass.InMemory(data, batch_rows=1)  # three pieces
    policy = SoftmaxPolicy(features=data.feature_names, n_actions=50)
    weights = np.array([0.0, 2.0, 0.0])  # two pieces hold no weighted step
    value, grad, hess = source.weighted_loglik(policy, weights, order=1)
    assert hess is None and grad.shape == (policy.n_params,)
    full = datapass.InMemory(data).weighted_loglik(policy, weights, order=2)
    np.testing.assert_allclose(grad, full[1], rtol=0, atol=1e-15)
    assert value == pytest.approx(full[0], abs=1e-15)
    np.testing.assert_allclose(source.weighted_loglik(policy, weights, order=2)[2], full[2],
                               rtol=0, atol=1e-15)
