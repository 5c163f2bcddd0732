"""The three data-pass back ends agree, rollouts split across pieces included; merging identical
bandit rows changes nothing but the size."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import make_logs
from reference import run
from ipower_cvx import IPower, LoggedData, LogValidationError
from ipower_cvx.datapass import InMemory, ParquetStream, compress, open_source


def _write(frame: pd.DataFrame, path, row_group_size: int) -> None:
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path,
                   row_group_size=row_group_size)


@pytest.fixture(scope="module")
def rollout_logs(tmp_path_factory):
    """Softmax rollouts of 1-6 steps in a file whose row groups (7 rows) split rollouts."""
    data, _ = make_logs("softmax", seed=4, n_rollouts=60, max_steps=6, signed=True)
    path = tmp_path_factory.mktemp("logs") / "rollouts.parquet"
    _write(data.to_frame(), path, row_group_size=7)
    assert pq.ParquetFile(path).metadata.num_row_groups > 10
    return data, path


FIT = dict(policy="softmax", iterations=3, cap=20.0, cv=0.99, l2=1e-2, strategy="model")


def test_streamed_passes_equal_in_memory(rollout_logs):
    data, path = rollout_logs
    memory, stream = InMemory(data), ParquetStream(path, batch_rows=5)
    np.testing.assert_allclose(stream.totals.returns, memory.totals.returns, rtol=1e-12)
    np.testing.assert_allclose(stream.totals.logging_loglik, memory.totals.logging_loglik, rtol=1e-12)
    policy = IPower(**FIT).fit(data).policy_
    np.testing.assert_allclose(stream.loglik(policy), data.rollout_sum(
        policy.log_prob(policy.design(data.features), data.actions)), rtol=1e-12)
    weights = np.random.default_rng(0).normal(size=data.n_rollouts)
    for a, b in zip(stream.weighted_loglik(policy, weights), memory.weighted_loglik(policy, weights)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_fits_agree_in_memory_streamed_and_on_dask(rollout_logs):
    pytest.importorskip("dask.distributed")
    data, path = rollout_logs
    reference = IPower(**FIT).fit(data)
    streamed = IPower(**FIT).fit(ParquetStream(path, batch_rows=5))
    dask = open_source(path, scheduler="local", workers=2)
    try:
        distributed = IPower(**FIT).fit(dask)
    finally:
        dask.close()
    for other in (streamed, distributed):
        np.testing.assert_allclose(other.path_, reference.path_, rtol=0,
                                   atol=1e-9 * np.abs(reference.path_).max())
        np.testing.assert_allclose(other.history_["ips"], reference.history_["ips"], rtol=1e-9)


def test_streamed_validation_names_the_row_of_the_file(tmp_path):
    data, _ = make_logs("logistic", seed=2, n_rollouts=50, max_steps=1)
    frame = data.to_frame().drop(columns=["rollout", "step"])
    frame.loc[37, "reward"] = np.nan
    path = tmp_path / "bad.parquet"
    _write(frame, path, row_group_size=10)
    with pytest.raises(LogValidationError, match="row 37"):
        ParquetStream(path, batch_rows=10)


def _repeated_bandit(seed: int = 0) -> LoggedData:
    """A bandit log over 6 categorical contexts with 0/1 rewards: rows repeat."""
    rng = np.random.default_rng(seed)
    n = 400
    context = rng.integers(0, 6, n)
    frame = pd.DataFrame(np.eye(6)[context][:, :5], columns=[f"x_{j}" for j in range(5)])
    frame["action"] = rng.integers(0, 3, n)
    frame["propensity"] = 1 / 3
    frame["reward"] = (rng.random(n) < 0.2 + 0.2 * (frame["action"] == context % 3)).astype(float)
    frame["cost"] = frame["action"] * 0.5
    return LoggedData.from_frame(frame)


def test_merging_identical_rows_is_exact():
    data = _repeated_bandit()
    merged, counts = compress(data)
    assert merged.n_steps < data.n_steps / 5 and counts.sum() == data.n_steps
    kwargs = dict(policy="softmax", iterations=4, cap=None, cv=0.99, l2=1e-3)
    full = IPower(compress=False, **kwargs).fit(data)
    small = IPower(compress=True, **kwargs).fit(data)
    assert small.n_rows_ == merged.n_steps and full.n_rows_ == data.n_steps
    np.testing.assert_allclose(small.path_, full.path_, rtol=0, atol=1e-8)
    for key in ("ips", "snips", "cv_estimate", "ess", "baseline"):
        np.testing.assert_allclose(small.history_[key], full.history_[key], rtol=1e-9)
    a, b = small.estimate_.to_dict(), full.estimate_.to_dict()
    for key in a:  # the DR fields are NaN in both: no reward model
        assert a[key] == pytest.approx(b[key], rel=1e-9, nan_ok=True), key


def test_nothing_to_merge_returns_none():
    data, _ = make_logs("logistic", seed=2, n_rollouts=30, max_steps=1)
    assert compress(data) is None
    rollouts, _ = make_logs("logistic", seed=2, n_rollouts=30, max_steps=4)
    assert compress(rollouts) is None


def test_dask_joins_a_running_scheduler_by_address(rollout_logs):
    distributed = pytest.importorskip("dask.distributed")
    data, path = rollout_logs
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        source = open_source(path, scheduler=cluster.scheduler_address)
        try:
            np.testing.assert_allclose(source.totals.returns, data.returns, rtol=1e-12)
            fit = IPower(**{**FIT, "iterations": 1}).fit(source)
        finally:
            source.close()
        assert len(cluster.scheduler.workers) == 1  # closing the client left the cluster up
    reference = IPower(**{**FIT, "iterations": 1}).fit(data)
    np.testing.assert_allclose(fit.path_, reference.path_, rtol=0,
                               atol=1e-9 * np.abs(reference.path_).max())


def test_a_piece_cache_gives_the_same_fit_and_is_removed(sample_path, tmp_path, monkeypatch):
    """--cache-dir: the later passes read the decoded pieces back from one file (the Parquet
    file is not decoded again), the fit is the same to the last bit, and the file goes with
    the source; too little disk is one line before any file is written."""
    from ipower_cvx import datapass

    plain = IPower(iterations=3).fit(ParquetStream(sample_path, batch_rows=700))
    source = ParquetStream(sample_path, batch_rows=700, cache_dir=tmp_path)
    decoded = []
    real = datapass.parquet._batches
    monkeypatch.setattr(datapass.parquet, "_batches", lambda *a: decoded.append(1) or real(*a))
    cached = IPower(iterations=3).fit(source)
    np.testing.assert_array_equal(cached.path_, plain.path_)
    assert len(decoded) == 1  # the Parquet file decoded by the pass that wrote the cache only
    assert len(list(tmp_path.iterdir())) == 1
    source.close()
    assert list(tmp_path.iterdir()) == []
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(1, 1, 1000))
    with pytest.raises(ValueError, match="GiB free"):
        IPower(iterations=1).fit(ParquetStream(sample_path, cache_dir=tmp_path))
    assert list(tmp_path.iterdir()) == []
    proc = run("fit", sample_path, "--policy", "softmax", "--cache-dir", tmp_path)
    assert proc.returncode == 2 and "--cache-dir needs --stream" in proc.stderr
