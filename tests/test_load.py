"""The fast way in: Arrow columns straight to numpy, checks by reductions, the design matrix
written once, the work shared by threads. Each is checked against the plain pandas route
(``LoggedData.from_frame`` on ``pd.read_parquet``) or a direct numpy computation."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ipower_cvx import LoggedData, LogisticPolicy, LogValidationError, SoftmaxPolicy
from ipower_cvx import _threads, datapass, estimates
from ipower_cvx.datapass import compress
from ipower_cvx.estimates import WeightMoments, estimate


@pytest.fixture
def threaded(monkeypatch):
    """Threads from the first row, as a 10^7-row log would use them."""
    monkeypatch.setattr(_threads, "MIN_ROWS", 1)
    monkeypatch.setattr(_threads, "cores", lambda: 2)


def _frame(n: int, seed: int = 0, rollouts: bool = False, costs: bool = False) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "x_1": rng.integers(-3, 4, n),
                          "x_2": rng.normal(size=n).astype(np.float32)})
    if rollouts:  # shuffled steps of rollouts of 1-4 steps
        ids = np.repeat(np.arange(n), rng.integers(1, 5, n))[:n]
        steps = np.concatenate([np.arange(c) for c in np.bincount(ids)])
        order = rng.permutation(n)
        frame.insert(0, "rollout", ids[order])
        frame.insert(1, "step", steps[order])
    frame["action"] = rng.integers(0, 3, n)
    frame["propensity"] = rng.uniform(0.1, 1.0, n)
    frame["reward"] = rng.normal(size=n)
    if costs:
        frame["cost"] = rng.random(n)
    return frame


def _write(frame: pd.DataFrame, path, row_group_size: int) -> None:
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path,
                   row_group_size=row_group_size)


def _same(a: LoggedData, b: LoggedData) -> None:
    for name in ("features", "actions", "log_propensities", "rewards", "rollout_ids",
                 "starts", "source_rows", "lengths"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.costs is None) == (b.costs is None)
    if a.costs is not None:
        np.testing.assert_array_equal(a.costs, b.costs)
    assert a.feature_names == b.feature_names


@pytest.mark.parametrize("rollouts", [False, True])
@pytest.mark.parametrize("costs", [False, True])
def test_arrow_route_equals_the_pandas_route(rollouts, costs, tmp_path, threaded):
    frame = _frame(1000, rollouts=rollouts, costs=costs)
    path = tmp_path / "log.parquet"
    _write(frame, path, row_group_size=128)  # many chunks, which the design reads as they are
    fast = LoggedData.from_parquet(path)
    slow = LoggedData.from_frame(pd.read_parquet(path))
    _same(fast, slow)
    assert fast.distinct_steps == slow.distinct_steps  # told while reading / on first use
    # the design matrix: the features, then ones; the features a view of it
    design = fast.design(True)
    np.testing.assert_array_equal(design, np.column_stack([fast.features, np.ones(1000)]))
    assert np.shares_memory(design, fast.features)


def test_nullable_and_odd_types_take_the_pandas_rules(tmp_path):
    frame = _frame(50)
    frame["x_1"] = pd.array(frame["x_1"], dtype="Int64")  # nullable, no missing value
    frame["reward"] = frame["reward"].astype(np.float32)
    path = tmp_path / "log.parquet"
    frame.to_parquet(path, index=False)
    _same(LoggedData.from_parquet(path), LoggedData.from_frame(pd.read_parquet(path)))


def test_the_callers_frame_is_never_written(threaded):
    frame = _frame(300)
    before = frame.copy()
    LoggedData.from_frame(frame)
    pd.testing.assert_frame_equal(frame, before)


def _broken(rule: str, n: int = 700) -> pd.DataFrame:
    frame = _frame(n, seed=1)
    row = 517  # in the fifth of six row groups
    if rule == "nan feature":
        frame.loc[row, "x_0"] = np.nan
    elif rule == "inf feature":
        frame.loc[row, "x_2"] = np.inf
    elif rule == "huge feature":
        frame.loc[row, "x_0"] = 1e200
    elif rule == "huge reward":
        frame.loc[row, "reward"] = -1e160
    elif rule == "zero propensity":
        frame.loc[row, "propensity"] = 0.0
    elif rule == "missing action":
        frame["action"] = pd.array(frame["action"], dtype="Int64")
        frame.loc[row, "action"] = pd.NA
    elif rule == "text feature":
        frame["x_1"] = frame["x_1"].astype(str)
        frame.loc[row, "x_1"] = "abc"
    return frame


@pytest.mark.parametrize("rule", ["nan feature", "inf feature", "huge feature", "huge reward",
                                  "zero propensity", "missing action", "text feature"])
def test_a_broken_rule_is_named_as_the_pandas_route_names_it(rule, tmp_path, threaded):
    path = tmp_path / "log.parquet"
    _write(_broken(rule), path, row_group_size=128)
    with pytest.raises(LogValidationError) as expected:
        LoggedData.from_frame(pd.read_parquet(path))
    with pytest.raises(LogValidationError) as got:
        LoggedData.from_parquet(path)
    assert (got.value.column, got.value.rule, got.value.n_bad, got.value.first_row) == (
        expected.value.column, expected.value.rule, expected.value.n_bad,
        expected.value.first_row)
    assert got.value.first_row == 517


def test_the_first_broken_column_in_schema_order_is_reported(threaded):
    frame = _frame(300)
    frame.loc[7, "reward"] = np.nan   # checked after the features
    frame.loc[250, "x_2"] = np.inf    # a feature: reported first, whichever thread ends first
    with pytest.raises(LogValidationError) as info:
        LoggedData.from_frame(frame)
    assert (info.value.column, info.value.first_row) == ("x_2", 250)


def test_a_column_named_twice_in_a_frame_is_refused():
    frame = pd.concat([_frame(5), _frame(5)[["x_0"]]], axis=1)
    with pytest.raises(LogValidationError, match="twice") as info:
        LoggedData.from_frame(frame)
    assert info.value.column == "x_0"


@pytest.mark.parametrize("rows", [1, 1 << 20])  # in the calling thread, and on threads
def test_tasks_keep_order_and_the_first_failure(rows):
    def fail(message):
        raise ValueError(message)

    with _threads.Tasks(rows) as tasks:
        squares = [tasks.submit(lambda k=k: k * k) for k in range(5)]
        assert [task.result() for task in squares] == [0, 1, 4, 9, 16]
        failures = [tasks.submit(lambda: 1), tasks.submit(fail, "first"),
                    tasks.submit(fail, "second")]
        with pytest.raises(ValueError, match="first"):
            for task in failures:
                task.result()


# ------------------------------------------------------------------ duplicate rows
def _reference_counts(data: LoggedData) -> list[int]:
    keys = np.column_stack([data.features, data.actions, data.log_propensities, data.rewards])
    return sorted(np.unique(keys, axis=0, return_counts=True)[1].tolist())


def test_a_repeated_row_among_continuous_ones_is_still_merged():
    frame = _frame(5000, seed=3)
    frame.loc[4321] = frame.loc[17]  # one repeat: no sample of the rows need contain it
    data = LoggedData.from_frame(frame)
    merged, counts = compress(data)
    assert merged.n_steps == 4999 and sorted(counts.astype(int).tolist()) == _reference_counts(data)


def test_a_column_without_repeats_settles_it_without_hashing(monkeypatch):
    def no_hash(columns):
        raise AssertionError("hashed")

    monkeypatch.setattr(datapass.memory, "_row_hashes", no_hash)
    assert compress(LoggedData.from_frame(_frame(5000, seed=4))) is None


# ------------------------------------------------------------------ estimates by blocks
@pytest.mark.parametrize("cap", [None, 2.0])
@pytest.mark.parametrize("with_counts", [False, True])
def test_moments_by_blocks_equal_the_moments_at_once(cap, with_counts, monkeypatch):
    rng = np.random.default_rng(5)
    n = 10_000
    values, log_w = rng.normal(size=n), rng.normal(scale=2.0, size=n)
    counts = rng.integers(1, 4, n).astype(float) if with_counts else None
    whole = WeightMoments.of(values, log_w, cap, counts).estimate()
    monkeypatch.setattr(estimates, "_BLOCK", 333)
    blocks = WeightMoments.of(values, log_w, cap, counts).estimate()
    for field in ("ips", "snips", "cv", "ess", "max_weight", "ci_low", "snips_ci_high"):
        assert getattr(blocks, field) == pytest.approx(getattr(whole, field), rel=1e-12)
    # and both as the closed forms say, on the rows repeated by their counts
    m = np.ones(n) if counts is None else counts
    w = np.exp(log_w if cap is None else np.minimum(log_w, np.log(cap)))
    assert blocks.ips == pytest.approx((m * values * w).sum() / m.sum(), rel=1e-12)
    assert blocks.ess == pytest.approx((m * w).sum() ** 2 / (m * w * w).sum(), rel=1e-12)


def test_an_overflowing_weight_is_named_by_its_rollout_among_all(monkeypatch):
    monkeypatch.setattr(estimates, "_BLOCK", 100)
    log_w = np.zeros(1000)
    log_w[765] = 800.0
    with pytest.raises(LogValidationError, match="rollout 765"):
        estimate(np.ones(1000), log_w)


# ------------------------------------------------------------------ the uniform start
def test_the_uniform_policy_takes_no_product_and_is_exact():
    rng = np.random.default_rng(6)
    phi = np.column_stack([rng.normal(size=(50, 3)), np.ones(50)])
    for policy, k in ((LogisticPolicy(features=["a", "b", "c"]), 2),
                      (SoftmaxPolicy(features=["a", "b", "c"], n_actions=7), 7)):
        actions = rng.integers(0, k, 50)
        np.testing.assert_array_equal(policy.log_prob(phi, actions), np.full(50, -np.log(k)))
        # the probabilities, computed without the shortcut, say the same
        np.testing.assert_allclose(np.log(policy.probabilities(phi)[np.arange(50), actions]),
                                   -np.log(k), rtol=1e-15)
