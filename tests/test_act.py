"""``act`` and ``ipower_cvx.scoring``: the decisions a saved policy takes on new contexts, checked
against the distribution recomputed in numpy from the policy's JSON alone."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ipower_cvx import LoggedData, ParameterError, cli, decide, load_policy

K, D = 4, 3


def _cli(*argv) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main([str(a) for a in argv])
    return code, err.getvalue()


@pytest.fixture
def files(tmp_path) -> dict[str, Path]:
    """A softmax, a logistic and a Gaussian policy over x_0..x_2 (with an intercept), and 5,000
    contexts with an id column."""
    rng = np.random.default_rng(7)
    features = [f"x_{j}" for j in range(D)]
    specs = {
        "softmax": {"family": "softmax", "n_actions": K,
                    "theta": rng.normal(scale=0.8, size=(K, D + 1)).tolist()},
        "logistic": {"family": "logistic", "theta": rng.normal(size=D + 1).tolist()},
        "gaussian": {"family": "gaussian", "sigma": 0.7,
                     "theta": rng.normal(size=D + 1).tolist()},
    }
    out = {}
    for name, spec in specs.items():
        out[name] = tmp_path / f"{name}.json"
        out[name].write_text(json.dumps({**spec, "features": features, "intercept": True}))
    n = 5000
    contexts = pd.DataFrame(rng.normal(size=(n, D)), columns=features)
    contexts.insert(0, "id", np.arange(n) * 7 + 3)
    out["contexts"] = tmp_path / "contexts.parquet"
    contexts.to_parquet(out["contexts"], index=False, row_group_size=1200)
    return out


def _numpy_probabilities(spec: dict, X: np.ndarray) -> np.ndarray:
    """The family's probabilities from the JSON, written out here: softmax or logistic."""
    phi = np.hstack([X, np.ones((len(X), 1))])
    theta = np.asarray(spec["theta"])
    if spec["family"] == "logistic":
        p1 = 1 / (1 + np.exp(-(phi @ theta)))
        return np.column_stack([1 - p1, p1])
    z = phi @ theta.T
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def _act(files, tmp_path, *flags, policy="softmax", name="out.parquet") -> pd.DataFrame:
    out = tmp_path / name
    code, err = _cli("act", files[policy], files["contexts"], "--out", out, *flags)
    assert code == 0, err
    return pd.read_parquet(out)


@pytest.mark.parametrize("policy", ["softmax", "logistic"])
@pytest.mark.parametrize("epsilon", [0.0, 0.3])
def test_propensities_are_the_policys_probabilities(files, tmp_path, policy, epsilon):
    spec = json.loads(files[policy].read_text())
    decisions = _act(files, tmp_path, "--epsilon", epsilon, "--probabilities", policy=policy)
    contexts = pd.read_parquet(files["contexts"])
    pd.testing.assert_frame_equal(decisions[contexts.columns], contexts)  # passed through
    k = 2 if policy == "logistic" else K
    p = (1 - epsilon) * _numpy_probabilities(spec, contexts.to_numpy()[:, 1:]) + epsilon / k
    rows = np.arange(len(p))
    assert decisions["action"].dtype == np.int64
    np.testing.assert_allclose(decisions["propensity"], p[rows, decisions["action"]], rtol=1e-12)
    np.testing.assert_allclose(decisions["log_propensity"], np.log(p[rows, decisions["action"]]),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(decisions[[f"probability_{a}" for a in range(k)]], p, rtol=1e-12)
    if epsilon:
        assert decisions["propensity"].min() >= epsilon / k * (1 - 1e-12)  # the floor


def test_sampled_frequencies_match_the_probabilities(files, tmp_path):
    """Per action, the count over 5,000 contexts against the sum of its probabilities, within
    4 sd of the sum of independent Bernoulli draws."""
    spec = json.loads(files["softmax"].read_text())
    decisions = _act(files, tmp_path, "--seed", 11)
    p = _numpy_probabilities(spec, pd.read_parquet(files["contexts"]).to_numpy()[:, 1:])
    counts = np.bincount(decisions["action"], minlength=K)
    sd = np.sqrt((p * (1 - p)).sum(axis=0))
    assert np.all(np.abs(counts - p.sum(axis=0)) <= 4 * sd), (counts, p.sum(axis=0), sd)


def test_a_gaussian_policy_writes_its_density(files, tmp_path):
    spec = json.loads(files["gaussian"].read_text())
    decisions = _act(files, tmp_path, policy="gaussian")
    X = pd.read_parquet(files["contexts"]).to_numpy()[:, 1:]
    mean = np.hstack([X, np.ones((len(X), 1))]) @ np.asarray(spec["theta"])
    a, sigma = decisions["action"].to_numpy(), spec["sigma"]
    density = np.exp(-0.5 * ((a - mean) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    assert decisions["action"].dtype == np.float64
    np.testing.assert_allclose(decisions["propensity"], density, rtol=1e-10)
    z = (a - mean) / sigma  # standardised draws: mean 0, sd 1 within 4 standard errors
    assert abs(z.mean()) < 4 / math.sqrt(len(z)) and abs(z.std() - 1) < 4 / math.sqrt(2 * len(z))
    code, err = _cli("act", files["gaussian"], files["contexts"], "--out", tmp_path / "g.parquet",
                     "--epsilon", 0.1)
    assert code == 2 and "has no epsilon" in err and not (tmp_path / "g.parquet").exists()


def test_greedy_takes_the_argmax_and_says_what_it_gives_up(files, tmp_path):
    spec = json.loads(files["softmax"].read_text())
    X = pd.read_parquet(files["contexts"]).to_numpy()[:, 1:]
    best = np.argmax(_numpy_probabilities(spec, X), axis=1)
    code, err = _cli("act", files["softmax"], files["contexts"], "--out", tmp_path / "g.parquet",
                     "--greedy")
    assert code == 0 and "cannot teach the next round" in err
    greedy = pd.read_parquet(tmp_path / "g.parquet")
    np.testing.assert_array_equal(greedy["action"], best)
    np.testing.assert_array_equal(greedy["propensity"], 1.0)
    mixed = _act(files, tmp_path, "--greedy", "--epsilon", 0.2, name="m.parquet")
    expected = np.where(mixed["action"] == best, 0.8 + 0.2 / K, 0.2 / K)
    np.testing.assert_allclose(mixed["propensity"], expected, rtol=1e-12)


def test_the_same_seed_gives_the_same_file_whatever_the_batches(files, tmp_path):
    tables = []
    for name, rows in [("a.parquet", 65536), ("b.parquet", 333), ("c.parquet", 1)]:
        _act(files, tmp_path, "--seed", 5, "--batch-rows", rows, name=name)
        tables.append(pq.read_table(tmp_path / name))
    assert tables[0].equals(tables[1]) and tables[0].equals(tables[2])
    other = _act(files, tmp_path, "--seed", 6, name="d.parquet")
    assert not np.array_equal(other["action"], tables[0].column("action").to_numpy())


def test_the_python_api_gives_the_commands_decisions(files, tmp_path):
    contexts = pd.read_parquet(files["contexts"])
    policy = load_policy(files["softmax"])
    frame = decide(policy, contexts, seed=4, epsilon=0.1)
    from_file = _act(files, tmp_path, "--seed", 4, "--epsilon", 0.1)
    pd.testing.assert_frame_equal(frame, from_file)
    table = decide(policy, pa.Table.from_pandas(contexts, preserve_index=False), seed=4, epsilon=0.1)
    assert isinstance(table, pa.Table) and table.to_pandas().equals(from_file)
    with pytest.raises(ParameterError, match="DataFrame or a pyarrow Table"):
        decide(policy, contexts.to_numpy())
    with pytest.raises(ParameterError, match="seed"):
        decide(policy, contexts, seed=-1)


def test_the_decisions_with_rewards_are_the_next_rounds_log(files, tmp_path):
    decisions = _act(files, tmp_path)
    rewards = np.random.default_rng(0).random(len(decisions))
    logged = LoggedData.from_frame(decisions.assign(reward=rewards))
    np.testing.assert_array_equal(logged.log_propensities, decisions["log_propensity"])
    assert logged.integer_actions and logged.feature_names == ("x_0", "x_1", "x_2")


@pytest.mark.parametrize("change, column, words", [
    (lambda c: c.drop(columns="x_1"), "x_1", "missing from the contexts"),
    (lambda c: c.assign(x_2=c["x_2"].astype(str)), "x_2", "must be numeric"),
    (lambda c: c.assign(action=0), "action", "is a column act writes"),
    (lambda c: c.assign(x_0=np.where(np.arange(len(c)) == 4321, np.nan, c["x_0"])), "x_0",
     "must be finite (no NaN, no inf, no missing): 1 row breaks it, the first is row 4321"),
])
def test_contexts_that_do_not_fit_the_policy_are_one_line(files, tmp_path, change, column, words):
    bad = tmp_path / "bad.parquet"
    change(pd.read_parquet(files["contexts"])).to_parquet(bad, index=False, row_group_size=1000)
    out = tmp_path / "out.parquet"
    code, err = _cli("act", files["softmax"], bad, "--out", out, "--batch-rows", 500)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"column '{column}'" in err and words in err, err
    assert not out.exists() and not list(tmp_path.glob(".out.parquet*"))


def test_bad_flags_are_one_line(files, tmp_path):
    out = tmp_path / "out.parquet"
    for flags, words in [(["--epsilon", "1.5"], "epsilon = 1.5"), (["--seed", "-3"], "'-3'"),
                         (["--batch-rows", "0"], "--batch-rows: 0: from 1")]:
        code, err = _cli("act", files["softmax"], files["contexts"], "--out", out, *flags)
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_scoring_imports_numpy_not_cvxpy_pandas_or_scipy(files):
    code = ("import sys; from ipower_cvx.scoring import Scorer; import numpy as np; "
            f"s = Scorer.load({str(files['softmax'])!r}, epsilon=0.1); "
            "d = s.decide(np.zeros((3, 3)), np.random.default_rng(0)); "
            "print(sorted(m for m in ('cvxpy', 'pandas', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out


def test_ten_million_contexts_stream_in_under_a_gibibyte(tmp_path):
    """The command's own peak RSS, in a child process (memory follows --batch-rows)."""
    path, n, batch = tmp_path / "many.parquet", 10 ** 7, 10 ** 6
    rng = np.random.default_rng(0)
    with pq.ParquetWriter(path, pa.schema([("x_0", pa.float64()), ("x_1", pa.float64())])) as w:
        for _ in range(n // batch):
            w.write_table(pa.table({"x_0": rng.normal(size=batch), "x_1": rng.normal(size=batch)}))
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps({"family": "softmax", "n_actions": 3, "features": ["x_0", "x_1"],
                                  "intercept": True, "theta": [[0.1, 0.2, 0.0]] * 3}))
    argv = ["act", str(policy), str(path), "--out", str(tmp_path / "d.parquet")]
    child = subprocess.run([sys.executable, "-c", "import resource, sys; "
                            "from ipower_cvx.cli import main; code = main(sys.argv[1:]); "
                            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); "
                            "sys.exit(code)", *argv], capture_output=True, text=True)
    assert child.returncode == 0, child.stderr
    peak_kib = int(child.stdout.split()[-1])
    assert peak_kib < 2 ** 20, f"peak RSS {peak_kib / 2 ** 20:.2f} GiB"
    assert pq.read_metadata(tmp_path / "d.parquet").num_rows == n
