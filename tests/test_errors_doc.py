"""docs/errors.md's argument and output-path rules, one case each: the command exits 2 with one
``ipower-cvx`` line holding the documented words, and writes nothing. Run in process (the
loader's and the columns' rules are tested in test_hostile.py and test_logs.py)."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import Budget, IPower, LoggedData, ParameterError, cli


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A small bandit log with a cost column, a rollout log, and a policy of other features."""
    folder = tmp_path_factory.mktemp("errors")
    rng = np.random.default_rng(0)
    n = 60
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "x_1": rng.normal(size=n),
                          "action": rng.integers(0, 3, n), "propensity": np.full(n, 1 / 3),
                          "reward": rng.random(n), "cost": rng.random(n)})
    frame.to_parquet(folder / "logs.parquet", index=False)
    rollouts = frame.assign(rollout=np.repeat(np.arange(20), 3), step=np.tile(np.arange(3), 20))
    rollouts.to_parquet(folder / "rollouts.parquet", index=False)
    (folder / "other.json").write_text(json.dumps({
        "family": "softmax", "theta": [[0.0, 0.0]] * 3, "features": ["z"], "intercept": True,
        "n_actions": 3}))
    (folder / "out").mkdir()
    return folder


def _fit(folder: Path, *flags: str) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main(["fit", str(folder / "logs.parquet"), "--policy", "softmax",
                         "--iterations", "1", *flags])
    return code, err.getvalue()


#: (flags, the documented words), in docs/errors.md's order
ARGUMENTS = [
    (["--iterations", "99999999999999999999"], "iterations = 99999999999999999999: must be at most 100000"),
    (["--cap", "-1"], "--cap -1: must be a positive number or 'none'"),
    (["--cv", "2"], "cv = 2.0: must be in [0, 1]"),
    (["--l2", "-1"], "l2 = -1.0: must be >= 0"),
    (["--tol", "nan"], "tol = nan: must be finite"),
    (["--min-ess", "-3"], "min_ess = -3.0: must be >= 0"),
    (["--n-actions", "1"], "n_actions = 1: must be >= 2"),
    (["--batch-rows", "0"], "argument --batch-rows: 0: from 1 to 2,147,483,647 rows"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--wait-workers", "inf"], "--wait-workers inf: must be a finite number of seconds >= 0"),
    (["--budget", "1", "--budget-ratio", "1"], "not allowed with argument"),
    (["--equality"], "--constraint and --equality need --budget or --budget-ratio"),
    (["--constraint", "conservative"], "--constraint and --equality need --budget or --budget-ratio"),
    (["--budget", "cost<=x"], "--budget 'cost<=x': 'x' is not a number"),
    (["--budget", "won<=1"], "column 'won': cost column is missing"),
    (["--strategy", "exact", "--stream"], "strategy = 'exact' needs the log in memory"),
    (["--solver", "X"], "solver = 'X': not an installed CVXPY solver"),
    (["--objective", "dr"], "objective = 'dr' needs reward_model: one of"),
    (["--q-columns", "q_0,q_1,q_9"], "column 'q_0': q column is missing"),
    (["--variance-penalty", "-1"], "variance_penalty = -1.0: must be >= 0"),
    (["--sigma", "0.5"], "sigma = 0.5: not a setting of the softmax family"),
    (["--offset-column", "x_1"], "column 'x_1': a softmax offset must be a list column"),
    (["--offset-column", "prod"], "column 'prod': the offset column is missing"),
    (["--base-policy", "nope.json"], "nope.json: no such policy file"),
    (["--checkpoint", "s3://bucket/fit.ckpt"], "checkpoint = 's3://bucket/fit.ckpt': must be a "
     "local file path"),
]


@pytest.mark.parametrize("flags, words", ARGUMENTS, ids=[" ".join(f) for f, _ in ARGUMENTS])
def test_each_argument_rule_is_one_line(logs, flags, words):
    code, err = _fit(logs, *flags)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert words in lines[0], lines[0]


def test_the_family_and_log_rules(logs):
    for path, flags, words in [
        ("logs.parquet", ["--policy", "gaussian", "--sigma", "1e-300"],
         "sigma = 1e-300: must be between 1e-150 and 1e+150"),
        ("logs.parquet", ["--policy", "softmax", "--init", str(logs / "other.json")],
         "init takes features ['z'], the data have ['x_0', 'x_1']"),
        ("rollouts.parquet", ["--policy", "softmax", "--reward-model", "ridge"],
         "a reward model (objective = 'dr' or the DR estimates) needs a one-step (bandit) log "
         "in memory"),
    ]:
        err = io.StringIO()
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            code = cli.main(["fit", str(logs / path), "--iterations", "1", *flags])
        lines = err.getvalue().strip().splitlines()
        assert code == 2 and len(lines) == 1 and words in lines[0], err.getvalue()


OUTPUTS = [
    (["--out", "{d}/a/b/p.json"], "folder {d}/a/b does not exist"),
    (["--out", "{d}/out"], "--out {d}/out: is a folder, not a file"),
    (["--out", "{d}/logs.parquet"], "would overwrite the input"),
    (["--out", "{d}/p.json", "--history", "{d}/p.json"], "the same file as --out"),
]


@pytest.mark.parametrize("flags, words", OUTPUTS, ids=[w for _, w in OUTPUTS])
def test_each_output_rule_is_checked_before_any_work(logs, flags, words):
    before = sorted(p.name for p in logs.rglob("*"))
    code, err = _fit(logs, *(f.format(d=logs) for f in flags))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and words.format(d=logs) in lines[0], err
    assert sorted(p.name for p in logs.rglob("*")) == before


def test_budgets_in_python_follow_the_same_rules(logs):
    data = LoggedData.from_parquet(logs / "logs.parquet")
    for kwargs, words in [(dict(), "give level or ratio, one of them"),
                          (dict(level=1.0, ratio=1.0), "give level or ratio, one of them"),
                          (dict(level=1.0, form="conservative", equality=True),
                           "equality needs form = 'linearised'")]:
        with pytest.raises(ParameterError, match=words):
            Budget("cost", **kwargs)
    with pytest.raises(ParameterError, match="one budget per cost column"):
        IPower(constraints=[Budget("cost", 1.0), Budget("cost", 0.5)]).fit(data)
    with pytest.raises(Exception, match="a budget's cost column is not among those read"):
        IPower(constraints=[Budget("won", 1.0)]).fit(data)
