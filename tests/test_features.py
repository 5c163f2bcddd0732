"""Categorical features (ipower_cvx.features): one-hot and hashed designs against the same
matrix built by hand, the hash against constants, the encoding through the policy file and
onto new data, the back ends against each other, and the refusals."""

from __future__ import annotations

import hashlib
import io
import json
import struct
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import IPower, LoggedData, LogValidationError, ParameterError, cli, decide, load_policy
from ipower_cvx.features import Encoding, Features, bucket

COUNTRIES = ["DE", "FR", "US", "JP"]


def _log(n: int = 1500, seed: int = 0) -> pd.DataFrame:
    """A 3-action bandit whose best action follows a string, a dictionary-encoded, an integer
    and a boolean column; uniform logging."""
    rng = np.random.default_rng(seed)
    country = rng.choice(COUNTRIES[:3], n)
    frame = pd.DataFrame({
        "x_0": rng.normal(size=n),
        "country": country,
        "site": pd.Categorical(rng.choice(["a.com", "b.org"], n)),
        "size": rng.integers(0, 3, n),
        "mobile": rng.random(n) < 0.4,
    })
    frame["action"] = rng.integers(0, 3, n)
    frame["propensity"] = 1 / 3
    best = np.where(country == "FR", 0, np.where(frame["mobile"], 1, 2))
    frame["reward"] = (frame["action"] == best).astype(float) + 0.1 * rng.random(n)
    return frame


def _one_hot_by_hand(frame: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """The numeric x_0, then each column's levels in sorted text order ("false" < "true")."""
    out = frame[["x_0"]].copy()
    for name in columns:
        text = frame[name].astype(str).str.lower() if frame[name].dtype == bool \
            else frame[name].astype(str)
        for level in sorted(text.unique()):
            out[f"{name}={level}"] = (text == level).astype(float)
    return out


def _hashed_by_hand(frame: pd.DataFrame, columns: list[str], bits: int) -> np.ndarray:
    """Each value's bucket and sign straight from hashlib, added up per row."""
    out = np.zeros((len(frame), 1 << bits))
    for name in columns:
        values = frame[name].astype(str).str.lower() if frame[name].dtype == bool \
            else frame[name].astype(str)
        for i, value in enumerate(values):
            digest = hashlib.blake2b(f"{name}\0{value}".encode(), digest_size=8).digest()
            (h,) = struct.unpack("<Q", digest)
            out[i, h % (1 << bits)] += -1.0 if h >> 63 else 1.0
    return out


def _outcomes(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[["action", "propensity", "reward"]]


CATEGORICAL = ["country", "site", "size", "mobile"]


def test_a_one_hot_fit_is_the_fit_on_the_matrix_built_by_hand():
    frame = _log()
    data = LoggedData.from_frame(frame, features=Encoding(tuple(CATEGORICAL)))
    hand = pd.concat([_one_hot_by_hand(frame, CATEGORICAL), _outcomes(frame)], axis=1)
    names = [c for c in hand.columns if c not in ("action", "propensity", "reward")]
    assert list(data.feature_names) == names
    by_hand = LoggedData.from_frame(hand, features=names)
    np.testing.assert_array_equal(data.features, by_hand.features)
    fits = [IPower(policy="softmax", iterations=3).fit(d) for d in (data, by_hand)]
    np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, atol=1e-8)


def test_a_hashed_fit_is_the_fit_on_the_hashed_matrix_built_by_hand():
    frame = _log()
    frame = frame.assign(action=frame["action"] % 2, propensity=0.5)  # a logistic policy
    data = LoggedData.from_frame(frame, features=Encoding(tuple(CATEGORICAL), hash_bits=3))
    hashed = _hashed_by_hand(frame, CATEGORICAL, 3)
    np.testing.assert_array_equal(data.features[:, 1:], hashed)
    names = ["x_0"] + [f"h{k}" for k in range(8)]
    hand = pd.concat([frame[["x_0"]], pd.DataFrame(hashed, columns=names[1:]),
                      _outcomes(frame)], axis=1)
    by_hand = LoggedData.from_frame(hand, features=names)
    fits = [IPower(policy="logistic", iterations=3).fit(d) for d in (data, by_hand)]
    np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, atol=1e-8)


def test_the_hash_is_stable():
    """Constants from BLAKE2b as docs/design.md specifies it (2^12 buckets): any change of
    the function, the key's bytes or the bit order moves them."""
    expected = {("country", "FR"): (1185, -1.0), ("country", "DE"): (2455, 1.0),
                ("url", "https://example.com/a"): (1724, 1.0), ("size", "3"): (3380, -1.0),
                ("mobile", "true"): (3910, -1.0), ("pays", "é"): (2019, 1.0)}
    for (column, value), (b, sign) in expected.items():
        assert bucket(column, value, 12) == (b, sign)
        assert bucket(column, value, 4) == (b % 16, sign)


def test_the_encoding_round_trips_and_unseen_levels_get_zeros(tmp_path):
    frame = _log()
    opt = IPower(policy="softmax", iterations=2, categorical=CATEGORICAL).fit(frame)
    opt.policy_.save(tmp_path / "p.json")
    loaded = load_policy(tmp_path / "p.json")
    assert isinstance(loaded.features, Features) and loaded.features == opt.policy_.features
    assert loaded.features.levels == opt.policy_.features.levels
    np.testing.assert_array_equal(loaded.theta, opt.policy_.theta)
    new = _log(40, seed=5).drop(columns=["action", "propensity", "reward"])
    new.loc[:6, "country"] = "JP"  # unseen at fit time
    decided = decide(loaded, new, seed=3, probabilities=True)
    X = _one_hot_by_hand(new, CATEGORICAL).reindex(columns=list(loaded.features), fill_value=0.0)
    assert X.loc[:6, [c for c in X.columns if c.startswith("country=")]].to_numpy().sum() == 0
    z = np.hstack([X.to_numpy(), np.ones((len(X), 1))]) @ loaded.theta.T
    p = np.exp(z - z.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(decided[[f"probability_{k}" for k in range(3)]].to_numpy(), p,
                               rtol=1e-12)
    new.to_parquet(tmp_path / "contexts.parquet", index=False)
    code, _, err = _cli("act", tmp_path / "p.json", tmp_path / "contexts.parquet", "--out",
                        tmp_path / "decisions.parquet")
    assert code == 0 and "7 of 40 rows hold a categorical level unseen" in err, err


def test_evaluate_and_init_apply_the_policy_files_encoding(tmp_path):
    frame = _log()
    frame.to_parquet(tmp_path / "logs.parquet", index=False)
    code, _, err = _cli("fit", tmp_path / "logs.parquet", "--policy", "softmax", "--iterations",
                        2, "--categorical", ",".join(CATEGORICAL), "--out", tmp_path / "p.json")
    assert code == 0, err
    policy = load_policy(tmp_path / "p.json")
    code, out, _ = _cli("evaluate", tmp_path / "p.json", tmp_path / "logs.parquet", "--json")
    data = LoggedData.from_frame(frame, features=policy.features)
    from ipower_cvx import evaluate

    assert json.loads(out)["ips"] == pytest.approx(evaluate(policy, data)[0].ips, rel=1e-12)
    # a later log without one level: --init keeps the fitted levels (and the parameters' shape)
    later = _log(600, seed=2)
    later = later[later["country"] != "US"]
    later.to_parquet(tmp_path / "later.parquet", index=False)
    code, _, err = _cli("fit", tmp_path / "later.parquet", "--policy", "softmax", "--iterations",
                        1, "--init", tmp_path / "p.json", "--out", tmp_path / "q.json")
    assert code == 0, err
    assert load_policy(tmp_path / "q.json").features == policy.features


@pytest.mark.parametrize("back_end", ["stream", "dask"])
@pytest.mark.parametrize("bits", [None, 4])
def test_in_memory_streamed_and_dask_agree(tmp_path, back_end, bits, request):
    if back_end == "dask":
        pytest.importorskip("distributed")
    from ipower_cvx.datapass import open_source

    frame = _log(1200)
    # the last piece holds a level that no other piece does
    frame.loc[1190:, "country"] = "JP"
    frame.to_parquet(tmp_path / "logs.parquet", index=False, row_group_size=300)
    encoding = Encoding(tuple(CATEGORICAL), hash_bits=bits)
    where = ({"stream": True, "batch_rows": 300} if back_end == "stream"
             else {"scheduler": request.getfixturevalue("dask_scheduler")})
    source = open_source(tmp_path / "logs.parquet", features=encoding, **where)
    try:
        data = LoggedData.from_frame(frame, features=encoding)
        assert source.feature_names == data.feature_names
        assert ("country=JP" in data.feature_names) == (bits is None)
        fits = [IPower(policy="softmax", iterations=2).fit(d) for d in (source, data)]
        np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, rtol=1e-9,
                                   atol=1e-12)
    finally:
        source.close()


def test_the_refusals_name_the_column_and_the_row(tmp_path):
    frame = _log(200)
    with pytest.raises(LogValidationError, match="column 'x_0': a categorical column must "
                       "hold strings, booleans or integers, found double"):
        LoggedData.from_frame(frame, features=Encoding(("x_0",), numeric=()))
    holes = frame.assign(country=frame["country"].where(frame.index != 17, None))
    with pytest.raises(LogValidationError, match="'country': must not be missing.*row 17"):
        LoggedData.from_frame(holes, features=Encoding(("country",)))
    with pytest.raises(LogValidationError, match="'city': categorical column is missing"):
        LoggedData.from_frame(frame, features=Encoding(("city",)))
    with pytest.raises(ParameterError, match="both a numeric feature and categorical"):
        Encoding(("country",), numeric=("country",))
    frame.to_parquet(tmp_path / "logs.parquet", index=False, row_group_size=50)
    holes.to_parquet(tmp_path / "holes.parquet", index=False, row_group_size=50)
    from ipower_cvx.datapass import open_source

    with pytest.raises(LogValidationError) as streamed:
        open_source(tmp_path / "holes.parquet", features=Encoding(("country",)), stream=True,
                    batch_rows=50)
    assert "row 17" in str(streamed.value)
    for argv, words in [(["--categorical", "country,size", "--max-levels", 2],
                         "column 'country': 3 levels, more than max_levels = 2: hash it"),
                        (["--hash-bits", 4], "hash_bits hashes the categorical columns: name them"),
                        (["--categorical", "country", "--hash-bits", 40],
                         "hash_bits = 40: must be an integer in [1, 22]")]:
        for more in ([], ["--stream"]):
            code, _, err = _cli("fit", tmp_path / "logs.parquet", "--policy", "softmax",
                                *argv, *more)
            assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err


def _cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_large_strings_and_a_folder_key_are_categorical_columns(tmp_path):
    """A large_string column and a Hive folder key (day=mon/...) as categorical columns: the
    same design in memory and streamed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ipower_cvx.datapass import open_source

    frame = _log(400)
    for day, part in (("mon", frame.iloc[:250]), ("tue", frame.iloc[250:])):
        (tmp_path / f"day={day}").mkdir()
        table = pa.Table.from_pandas(part[["x_0", "country", "action", "propensity", "reward"]],
                                     preserve_index=False)
        table = table.set_column(1, "country", table.column("country").cast(pa.large_string()))
        pq.write_table(table, tmp_path / f"day={day}" / "part.parquet")
    encoding = Encoding(("country", "day"))
    data = LoggedData.from_parquet(tmp_path, features=encoding)
    assert list(data.feature_names) == ["x_0", "country=DE", "country=FR", "country=US",
                                        "day=mon", "day=tue"]
    np.testing.assert_array_equal(data.features[:, 4], (np.arange(400) < 250).astype(float))
    source = open_source(tmp_path, features=encoding, stream=True, batch_rows=100)
    fits = [IPower(policy="softmax", iterations=1).fit(d) for d in (source, data)]
    np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, rtol=1e-9,
                               atol=1e-12)
