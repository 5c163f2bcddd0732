"""Hive-partitioned folders (``logs/rollout=3/part.parquet``) read as pyarrow reads them: the
partition keys are columns, in memory, streamed and on Dask, with the same rules; the fit
equals the fit of the same log in one file."""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pandas as pd
import pytest

from conftest import make_logs
from ipower_cvx import IPower, LoggedData, LogValidationError, cli
from ipower_cvx.datapass import ParquetStream


def _rollout_logs(tmp_path):
    data, _ = make_logs("softmax", seed=3, n_rollouts=30)
    frame = data.to_frame()
    whole = tmp_path / "whole.parquet"
    frame.to_parquet(whole, index=False)
    folder = tmp_path / "hive"
    frame.to_parquet(folder, partition_cols=["rollout"], index=False)
    return frame, whole, folder


def test_a_log_partitioned_by_rollout_fits_as_the_same_log_in_one_file(tmp_path):
    frame, whole, folder = _rollout_logs(tmp_path)
    assert next(folder.iterdir()).name.startswith("rollout=")
    hive = LoggedData.from_parquet(folder)
    assert hive.n_rollouts == frame["rollout"].nunique() == 30  # not 1 step per rollout
    kwargs = dict(policy="softmax", iterations=3, strategy="model")
    expected = IPower(**kwargs).fit(LoggedData.from_parquet(whole)).path_
    np.testing.assert_array_equal(IPower(**kwargs).fit(hive).path_, expected)
    streamed = IPower(**kwargs).fit(ParquetStream(folder, batch_rows=7)).path_
    np.testing.assert_allclose(streamed, expected, rtol=1e-9, atol=1e-11)


def test_a_partitioned_log_on_dask(tmp_path, dask_scheduler):
    pytest.importorskip("distributed")
    from ipower_cvx.datapass import DaskSource

    _, whole, folder = _rollout_logs(tmp_path)
    kwargs = dict(policy="softmax", iterations=2, strategy="model")
    expected = IPower(**kwargs).fit(LoggedData.from_parquet(whole)).path_
    source = DaskSource(folder, scheduler=dask_scheduler)
    try:
        np.testing.assert_allclose(IPower(**kwargs).fit(source).path_, expected, rtol=1e-9,
                                   atol=1e-11)
    finally:
        source.close()


def test_a_partition_key_can_mark_the_held_out_rollouts(tmp_path, sample_path):
    frame = pd.read_parquet(sample_path)
    frame["late"] = (np.arange(len(frame)) >= 2000).astype(int)
    whole = tmp_path / "whole.parquet"
    frame.to_parquet(whole, index=False)
    folder = tmp_path / "by_late"
    frame.to_parquet(folder, partition_cols=["late"], index=False)
    kwargs = dict(policy="softmax", iterations=2, holdout_column="late")
    one = IPower(**kwargs).fit(LoggedData.from_parquet(whole, holdout_column="late"))
    hive = IPower(**kwargs).fit(LoggedData.from_parquet(folder, holdout_column="late"))
    assert hive.holdout_estimate_.n_rollouts == one.holdout_estimate_.n_rollouts == 1000
    np.testing.assert_allclose(hive.path_, one.path_, rtol=1e-9, atol=1e-12)


def _fit_line(path, *flags):
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main(["fit", str(path), "--policy", "softmax", "--iterations", "1", *flags])
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and len(lines) == 1, err.getvalue()
    return lines[0]


@pytest.mark.parametrize("stream", [[], ["--stream"]], ids=["memory", "streamed"])
def test_partition_keys_follow_the_rules_in_one_line(tmp_path, stream):
    frame, _, folder = _rollout_logs(tmp_path)
    # a key whose values are not all numbers is a string column, and the rollout column's
    # rule says so, as for a string column in the files
    text = tmp_path / "text"
    frame.to_parquet(text, partition_cols=["rollout"], index=False)
    (text / "rollout=0").rename(text / "rollout=0x")
    line = _fit_line(text, *stream)
    assert "column 'rollout': must be numeric, found dtype str" in line
    # parts in folders of other keys
    mixed = tmp_path / "mixed"
    frame.to_parquet(mixed, partition_cols=["rollout"], index=False)
    odd = mixed / "day=3"
    odd.mkdir()
    next((mixed / "rollout=1").iterdir()).rename(odd / "part.parquet")
    line = _fit_line(mixed, *stream)
    assert "partition keys" in line
    # a key that is also a column of the files
    dup = tmp_path / "dup"
    (dup / "step=9").mkdir(parents=True)
    frame.to_parquet(dup / "step=9" / "part.parquet", index=False)
    line = _fit_line(dup, *stream)
    assert "column 'step': is both a partition key" in line


def test_the_key_types_are_inferred():
    from ipower_cvx.storage import _key_type

    import pyarrow as pa

    assert _key_type("k", ["0", "12", "-3"]) == pa.int64()
    assert _key_type("k", ["0", "1.5"]) == pa.float64()
    assert _key_type("k", ["0", "monday"]) == pa.string()
    with pytest.raises(LogValidationError, match="int64"):
        _key_type("k", [str(2 ** 70)])
