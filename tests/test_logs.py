"""The schema's rules: each bad input is a typed error naming column, rule, count and first row."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import IPower, LoggedData, LogReadError, LogValidationError


def _frame(n=6, **overrides):
    rng = np.random.default_rng(0)
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "x_1": rng.normal(size=n),
                          "action": np.arange(n) % 3, "propensity": np.full(n, 0.4),
                          "reward": rng.normal(size=n)})
    for key, value in overrides.items():
        frame[key] = value
    return frame


def test_propensity_and_its_logarithm_together_read_the_logarithm():
    """``act`` writes both columns: the logarithm is read (a propensity that underflows to 0
    beside a finite logarithm is no error), the two are checked to agree."""
    logp = np.log(np.full(6, 0.4)) + np.array([0, 0, 0, 0, 0, -800.0])
    data = LoggedData.from_frame(_frame(propensity=np.exp(logp), log_propensity=logp))
    np.testing.assert_array_equal(data.log_propensities, logp)


def _with(column, row, value, frame=None):
    frame = _frame() if frame is None else frame
    frame[column] = frame[column].astype(object if isinstance(value, str) else float)
    frame.loc[row, column] = value
    return frame


@pytest.mark.parametrize("frame, column, match, n_bad, first", [
    (_frame().drop(columns="reward"), "reward", "missing", 0, None),
    (_frame().drop(columns="action"), "action", "missing", 0, None),
    (_frame().drop(columns="propensity"), "propensity", "missing", 0, None),
    (_frame().drop(columns=["x_0", "x_1"]), "x_*", "no feature columns", 0, None),
    (_with("propensity", 3, 0.9, _frame(log_propensity=np.log(0.4))), "propensity",
     "must equal exp", 1, 3),
    (_with("reward", 3, np.nan), "reward", "finite", 1, 3),
    (_with("reward", 2, np.inf), "reward", "finite", 1, 2),
    (_with("x_1", 4, -np.inf), "x_1", "finite", 1, 4),
    (_with("propensity", 1, np.nan), "propensity", "finite", 1, 1),
    (_with("propensity", 5, 0.0), "propensity", "> 0", 1, 5),
    (_with("propensity", 2, -0.3), "propensity", "> 0", 1, 2),
    (_with("x_0", 2, "abc"), "x_0", "numeric", 1, 2),
    (_frame(rollout=[0, 0, 1, 1, 2, 2], step=[0, 1, 0, 0, 0, 1]), "step", "once", 1, 2),
    (_frame(rollout=[0, 0.5, 1, 1, 2, 2]), "rollout", "whole", 1, 1),
    (_frame().iloc[:0], "*", "empty", 0, None),
])
def test_bad_logs(frame, column, match, n_bad, first):
    with pytest.raises(LogValidationError, match=match) as info:
        LoggedData.from_frame(frame)
    err = info.value
    assert err.column == column and err.n_bad == n_bad and err.first_row == first
    if first is not None:
        assert f"row {first}" in str(err) and column in str(err)


@pytest.mark.parametrize("overrides, policy, column, match, first", [
    ({"propensity": [0.4, 0.4, 1.5, 0.4, 0.4, 0.4]}, "softmax", "propensity", "<= 1", 2),
    ({"action": [0, 1, 2, -1, 1, 0]}, "softmax", "action", ">= 0", 3),
    ({"action": [0, 1, 0.5, 1, 1, 0]}, "softmax", "action", "whole", 2),
    ({"action": [0, 1, 2, 1, 1, 0]}, "logistic", "action", "< n_actions = 2", 2),
])
def test_actions_checked_against_the_family(overrides, policy, column, match, first):
    data = LoggedData.from_frame(_frame(**overrides))
    with pytest.raises(LogValidationError, match=match) as info:
        IPower(policy=policy, iterations=1).fit(data)
    assert info.value.column == column and info.value.first_row == first


def test_softmax_n_actions_out_of_range():
    data = LoggedData.from_frame(_frame())
    with pytest.raises(LogValidationError, match="< n_actions = 2"):
        IPower(policy="softmax", n_actions=2).fit(data)


def test_named_features_and_costs():
    frame = _frame(speed=np.arange(6.0), cost=np.ones(6))
    data = LoggedData.from_frame(frame, features=["speed", "x_0"])
    assert data.feature_names == ("speed", "x_0")
    np.testing.assert_array_equal(data.features[:, 0], np.arange(6.0))
    np.testing.assert_array_equal(data.total_costs, np.ones((6, 1)))  # one cost column
    with pytest.raises(LogValidationError, match="missing"):
        LoggedData.from_frame(frame, features=["nope"])


def test_multi_step_rollouts_sorted_and_summed():
    frame = _frame(rollout=[7, 3, 7, 3, 3, 9], step=[1, 2, 0, 0, 1, 0])
    data = LoggedData.from_frame(frame)
    assert data.n_rollouts == 3 and list(data.rollout_ids) == [3, 7, 9]
    np.testing.assert_array_equal(data.lengths, [3, 2, 1])
    r = frame["reward"].to_numpy()
    np.testing.assert_allclose(data.returns, [r[1] + r[3] + r[4], r[0] + r[2], r[5]])
    np.testing.assert_allclose(data.logging_loglik, np.log(0.4) * np.array([3, 2, 1]))
    # within rollout 3 the steps are in step order: rows 3 (step 0), 4 (step 1), 1 (step 2)
    np.testing.assert_array_equal(data.source_rows[:3], [3, 4, 1])


def test_bandit_rows_are_their_own_rollouts():
    data = LoggedData.from_frame(_frame())
    assert data.n_rollouts == data.n_steps == 6


def test_parquet_round_trip(tmp_path):
    frame = _frame(rollout=[0, 0, 1, 1, 2, 2], step=[0, 1, 0, 1, 0, 1], cost=np.arange(6.0))
    path = tmp_path / "logs.parquet"
    LoggedData.from_frame(frame).to_parquet(path)
    back = LoggedData.from_parquet(path)
    np.testing.assert_allclose(back.log_propensities, np.log(0.4))
    np.testing.assert_allclose(back.returns, LoggedData.from_frame(frame).returns)
    assert back.total_costs is not None and not list(tmp_path.glob(".*tmp"))


def test_unreadable_files(tmp_path):
    with pytest.raises(LogReadError, match="no such file"):
        LoggedData.from_parquet(tmp_path / "missing.parquet")
    bad = tmp_path / "bad.parquet"
    bad.write_text("rollout,action\n1,2\n")
    with pytest.raises(LogReadError, match="not a readable Parquet file"):
        LoggedData.from_parquet(bad)


def test_from_obp_dict():
    rng = np.random.default_rng(1)
    n = 50
    feedback = {"n_rounds": n, "n_actions": 3, "context": rng.normal(size=(n, 4)),
                "action": rng.integers(0, 3, n), "position": np.zeros(n, dtype=int),
                "reward": rng.integers(0, 2, n), "pscore": np.full(n, 1 / 3)}
    data = LoggedData.from_obp(feedback)
    assert data.n_steps == n and data.feature_names == ("x_0", "x_1", "x_2", "x_3")
    np.testing.assert_allclose(data.features, feedback["context"])
    np.testing.assert_allclose(data.log_propensities, np.log(1 / 3))
    with pytest.raises(LogValidationError, match="len_list"):
        LoggedData.from_obp({**feedback, "position": np.arange(n) % 2})
    with pytest.raises(LogValidationError, match="pscore"):
        LoggedData.from_obp({k: v for k, v in feedback.items() if k != "pscore"})


def _rollout_frame(ids):
    n = len(ids)
    return pd.DataFrame({"rollout": ids, "step": np.zeros(n, dtype=np.int64),
                         "x_0": np.linspace(0, 1, n), "action": np.zeros(n, dtype=np.int64),
                         "propensity": np.full(n, 0.5), "reward": np.arange(n, dtype=float)})


def test_integer_rollout_ids_are_exact_beyond_float_precision(tmp_path):
    # 2^53 and 2^53 + 1 are one float64: read through floats, these four rollouts became two
    big = 2**53
    ids = np.array([big, big + 1, big + 2, big + 3], dtype=np.int64)
    frame = _rollout_frame(ids)
    data = LoggedData.from_frame(frame)
    assert data.n_rollouts == 4 and list(data.rollout_ids) == list(ids)
    path = tmp_path / "big_ids.parquet"
    frame.to_parquet(path, index=False)
    from ipower_cvx.datapass import ParquetStream

    streamed = ParquetStream(path, batch_rows=2)
    assert streamed.n_rollouts == 4 and list(streamed.totals.ids) == list(ids)
    np.testing.assert_array_equal(streamed.totals.returns, data.returns)


@pytest.mark.parametrize("ids, rule", [
    (np.array([2**64 - 1, 1], dtype=np.uint64), "at most"),
    (np.array([2.0**60, 1.0]), r"above 2\^53"),
])
def test_ids_that_cannot_be_held_exactly_are_refused(ids, rule):
    with pytest.raises(LogValidationError, match=rule) as info:
        LoggedData.from_frame(_rollout_frame(ids))
    assert info.value.column == "rollout" and info.value.first_row == 0
