"""The fourth hostile round's cases (outside object storage, which tests/test_storage.py holds
against moto's server): each is the promise of docs/errors.md, one readable line, exit 2 for bad
input and 1 for the machine, nothing written, no input ever replaced."""

from __future__ import annotations

import io
import json
import os
import resource
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import IPower, cli, evaluate, load_policy
from ipower_cvx.errors import ParameterError
from ipower_cvx.objectives import VariancePenalised

ROOT = Path(__file__).resolve().parent.parent
SEGMENTS = ROOT / "data_samples" / "bandit_segments.parquet"


def _cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _run(*argv, env=None, limit_bytes=None) -> subprocess.CompletedProcess:
    """The command in a process of its own (for signals, limits and missing extras)."""
    def limit() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "ipower_cvx", *map(str, argv)],
                          capture_output=True, text=True, timeout=300, preexec_fn=limit,
                          env={**os.environ, **(env or {})})


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def logs(sample_path, tmp_path) -> Path:
    path = tmp_path / "logs.parquet"
    path.write_bytes(sample_path.read_bytes())
    return path


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fitted") / "p.json"
    code, _, err = _cli("fit", ROOT / "data_samples" / "bandit_logs.parquet", "--policy", "softmax", "--iterations", 1,
                        "--out", path)
    assert code == 0, err
    return path


@pytest.mark.parametrize("uri", ["file://{folder}/logs.parquet", "FILE://{folder}/logs.parquet",
                                 "file://{folder}/./logs.parquet"])
def test_a_file_uri_never_replaces_the_input(logs, uri):
    before = logs.read_bytes()
    code, _, err = _cli("fit", logs, "--policy", "softmax", "--iterations", 1, "--out",
                        uri.format(folder=logs.parent))
    assert code == 2 and "would overwrite the input" in _one_line(err)
    assert logs.read_bytes() == before


def test_a_file_uri_into_the_input_folder_is_refused(sample_path, tmp_path):
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "part.parquet").write_bytes(sample_path.read_bytes())
    code, _, err = _cli("fit", folder, "--policy", "softmax", "--iterations", 1, "--out",
                        f"file://{folder}/p.json")
    assert code == 2 and "would overwrite the input" in _one_line(err)
    assert sorted(p.name for p in folder.iterdir()) == ["part.parquet"]


def test_act_refuses_a_policy_whose_scores_overflow(fitted, sample_path, tmp_path):
    spec = json.loads(fitted.read_text())
    signs = np.sign(np.random.default_rng(0).normal(size=np.shape(spec["theta"])))
    spec["theta"] = (1e308 * signs).tolist()
    huge = tmp_path / "huge.json"
    huge.write_text(json.dumps(spec))
    contexts = tmp_path / "contexts.parquet"
    pd.read_parquet(sample_path)[["x_0", "x_1", "x_2", "x_3"]].to_parquet(contexts)
    # numpy's own computation of the first row's scores: they overflow, so no propensity
    X = pd.read_parquet(contexts).to_numpy()
    with np.errstate(all="ignore"):
        scores = np.append(X[0], 1.0) @ np.asarray(spec["theta"]).T
        first = np.exp(scores - scores.max())
    assert not np.isfinite(first / first.sum()).all()
    code, _, err = _cli("act", huge, contexts, "--out", tmp_path / "d.parquet",
                        "--probabilities")
    assert code == 2 and "scores overflow at context row 0" in _one_line(err)
    assert not (tmp_path / "d.parquet").exists()


def test_act_probabilities_of_a_gaussian_policy_are_refused(tmp_path):
    policy = tmp_path / "g.json"
    policy.write_text(json.dumps({"family": "gaussian", "theta": [0.5, 0.0], "features": ["x_0"],
                                  "intercept": True, "sigma": 1.0}))
    pd.DataFrame({"x_0": [0.0, 1.0]}).to_parquet(tmp_path / "c.parquet")
    code, _, err = _cli("act", policy, tmp_path / "c.parquet", "--out", tmp_path / "d.parquet",
                        "--probabilities")
    assert code == 2 and "a gaussian policy has a density" in _one_line(err)
    assert not (tmp_path / "d.parquet").exists()


@pytest.mark.parametrize("value, words", [(-1.0, "must be a finite number >= 0"),
                                          ("2", "must be a number >= 0, not str"),
                                          (float("nan"), "must be a finite number >= 0"),
                                          (True, "not bool")])
def test_the_variance_penalty_is_checked_on_the_objective(value, words):
    with pytest.raises(ParameterError, match=words):
        VariancePenalised(value)


@pytest.mark.parametrize("argv, words", [
    (["act", "{policy}", "{logs}", "--out", "{tmp}/d.parquet", "--batch-rows",
      "9223372036854775808"], "--batch-rows: 9223372036854775808: from 1 to 2,147,483,647 rows"),
    (["fit", "{logs}", "--policy", "softmax", "--batch-rows", "0"],
     "--batch-rows: 0: from 1 to 2,147,483,647 rows"),
    (["cartpole", "log", "--theta", "1,1,1,1", "--rollouts", "2", "--horizon", "5", "--seed",
      "-1", "--out", "{tmp}/c.parquet"], "argument --seed: '-1': a whole number in [0, 2^64)"),
    (["plot", "{history}", "--out", "{tmp}/fig.txt"], "a figure's format is its suffix"),
])
def test_arguments_that_gave_tracebacks_are_one_line(argv, words, fitted, sample_path,
                                                     tmp_path):
    names = dict(policy=fitted, logs=sample_path, tmp=tmp_path,
                 history=fitted.with_name("p.history.csv"))
    code, _, err = _cli(*[a.format(**names) for a in argv])
    assert code == 2 and words in _one_line(err), err
    assert not [p for p in tmp_path.iterdir()]


def test_evaluate_takes_a_dataframe_as_it_takes_the_file(fitted, sample_path):
    policy = load_policy(fitted)
    from_file, part = evaluate(policy, sample_path)
    from_frame, _ = evaluate(policy, pd.read_parquet(sample_path))
    assert part == "all" and from_frame == from_file
    with pytest.raises(ParameterError, match="not ndarray"):
        evaluate(policy, np.zeros((3, 3)))


def test_one_categorical_column_may_be_named_alone():
    alone = IPower(policy="softmax", iterations=1, categorical="segment").fit(SEGMENTS)
    listed = IPower(policy="softmax", iterations=1, categorical=["segment"]).fit(SEGMENTS)
    assert alone.policy_.to_dict() == listed.policy_.to_dict()
    assert any(name.startswith("segment=") for name in alone.policy_.features)
    with pytest.raises(ParameterError, match="a column name or a list of column names"):
        IPower(policy="softmax", categorical=[3]).fit(SEGMENTS)


def test_features_may_name_the_categorical_columns(tmp_path):
    """As scikit-learn and LightGBM take them: the categorical columns a subset of the
    features. The same fit as naming the numeric features alone."""
    code, _, err = _cli("fit", SEGMENTS, "--policy", "softmax", "--iterations", 1,
                        "--features", "x_0,x_1,segment", "--categorical", "segment",
                        "--out", tmp_path / "a.json")
    assert code == 0, err
    code, _, err = _cli("fit", SEGMENTS, "--policy", "softmax", "--iterations", 1,
                        "--features", "x_0,x_1", "--categorical", "segment",
                        "--out", tmp_path / "b.json")
    assert code == 0, err
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a == b and a["features"][:2] == ["x_0", "x_1"] and len(a["features"]) == 10


def test_a_link_to_standard_output_is_refused_before_the_fit(sample_path, tmp_path):
    link = tmp_path / "so.json"
    link.symlink_to("/dev/stdout")
    done = subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                           "--policy", "softmax", "--out", str(link)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert "a device or a process's stream" in _one_line(done.stderr)  # no table: no fit ran
    assert done.stdout == ""


def test_too_little_memory_for_anything_is_one_line(sample_path):
    done = _run("fit", sample_path, "--policy", "softmax", env={"IPOWER_CVX_MEMORY": "1K"})
    assert done.returncode == 2
    assert "needs about" in _one_line(done.stderr)  # the streaming notice is not said first


def test_a_file_size_limit_names_the_output_not_its_temporary(sample_path, tmp_path):
    done = _run("fit", sample_path, "--policy", "softmax", "--iterations", 1, "--out",
                tmp_path / "p.json", limit_bytes=0)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].endswith(f"{tmp_path / 'p.json'}: cannot be written: File "
                                           "too large")
    assert list(tmp_path.iterdir()) == []


def test_a_cache_that_cannot_be_written_is_one_line(sample_path, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    done = _run("fit", sample_path, "--policy", "softmax", "--iterations", 1, "--stream",
                "--cache-dir", cache, limit_bytes=8 * 1024)
    assert done.returncode == 1, done.stderr
    assert f"cache_dir {cache}: cannot write the cache file" in done.stderr.strip().splitlines()[-1]
    assert "Traceback" not in done.stderr
    assert list(cache.iterdir()) == []


def test_a_policy_file_a_fit_may_write_is_one_evaluate_reads(tmp_path):
    """No documented setting writes a policy file evaluate cannot read. 2^23 buckets make a
    file of at least 2^23 x 42 bytes (a parameter and a column name each): hash_bits stops at
    22, refused beyond before the log is read. hash_bits = 22 over a softmax of 5 actions
    (5 x (2^22 + 5) parameters, 640 MiB) is refused on the starting policy, before the loop.
    Nothing written. (In processes of their own: the refused start takes a GiB, which a forked
    child's peak RSS would inherit.)"""
    from ipower_cvx.policies import MAX_POLICY_BYTES

    assert 42 * (1 << 23) > MAX_POLICY_BYTES  # the reason for the range's end
    done = _run("fit", SEGMENTS, "--policy", "logistic", "--categorical", "segment",
                "--hash-bits", 23, "--out", tmp_path / "p.json")
    line = _one_line(done.stderr)
    assert done.returncode == 2 and "hash_bits = 23: must be an integer in [1, 22]" in line
    done = _run("fit", SEGMENTS, "--policy", "softmax", "--categorical", "segment",
                "--hash-bits", 22, "--out", tmp_path / "p.json")
    assert done.returncode == 2 and "more than a policy file may hold" in _one_line(done.stderr)
    assert f"{5 * ((1 << 22) + 5):,} parameters" in done.stderr  # (2^22 + 4 + 1) x 5
    assert not (tmp_path / "p.json").exists()


def test_a_report_without_matplotlib_is_refused_before_the_fit(sample_path, tmp_path):
    code = ("import sys; sys.modules['matplotlib'] = None; from ipower_cvx.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", code, "fit", str(sample_path), "--policy",
                           "softmax", "--out", str(tmp_path / "p.json"), "--report",
                           str(tmp_path / "r.html")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2
    line = _one_line(done.stderr)  # no table: refused first
    assert "--report needs matplotlib" in line and "pip install '.[plot]'" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("where", [[], ["--stream", "--batch-rows", "500"]],
                         ids=["memory", "streamed"])
def test_max_levels_counts_the_whole_log(where):
    levels = pd.read_parquet(SEGMENTS)["segment"].nunique()
    code, _, err = _cli("fit", SEGMENTS, "--policy", "softmax", "--categorical", "segment",
                        "--max-levels", levels - 3, *where)
    assert code == 2 and f"{levels} levels, more than max_levels = {levels - 3}" in _one_line(err)


def test_version_and_help_match_the_table():
    from ipower_cvx import __version__

    code, out, _ = _cli_version()
    assert code == 0 and out.strip() == f"ipower-cvx {__version__}"
    help_text = subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", "--help"],
                               capture_output=True, text=True, timeout=120).stdout
    policy = help_text[help_text.index("  --policy"):].split("\n  --")[0]
    assert "(required)" in policy and "default" not in policy


def _cli_version() -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        try:
            cli.main(["--version"])
        except SystemExit as exc:  # argparse's version action exits
            return int(exc.code or 0), out.getvalue(), err.getvalue()
    return 0, out.getvalue(), err.getvalue()


def test_numbers_stored_as_strings_are_counted_alike_in_every_back_end(tmp_path):
    """Found by benchmarks/fuzz.py: a string column read in Hive pieces, one of which holds only
    '0' (it parses), was counted by what parsed in memory and as every row of that piece
    streamed. The rows named are those that hold no number, in every back end; a column all
    of whose strings parse is refused by its type, no row named."""
    frame = pd.DataFrame({"x_0": np.zeros(8), "action": np.zeros(8, dtype=int),
                          "propensity": pd.array(["", "0", "", "", "", "", "", ""],
                                                 dtype="string"),
                          "reward": np.zeros(8), "rollout": [0.0, -0.0, 0, 0, 0, 0, 0, 0]})
    frame.to_parquet(tmp_path / "logs", partition_cols=["rollout"])
    lines = set()
    for extra in ([], ["--stream"]):
        code, _, err = _cli("fit", tmp_path / "logs", "--policy", "logistic", "--iterations", 1,
                            *extra)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        lines.add(err.strip())
    assert len(lines) == 1 and "7 rows break it" in lines.pop()  # the 7 empty strings
    numbers = frame.assign(propensity=pd.array(["0.5"] * 8, dtype="string"))
    numbers.to_parquet(tmp_path / "numbers.parquet")
    code, _, err = _cli("fit", tmp_path / "numbers.parquet", "--policy", "logistic")
    assert code == 2 and err.strip() == ("ipower-cvx: column 'propensity': must be numeric, "
                                         "found dtype string")


@pytest.mark.parametrize("kwargs, words", [
    (dict(cap=""), "cap = '': must be a number"), (dict(cap=0), "cap = 0: must be > 0"),
    (dict(holdout=""), "holdout = '': must be a number"),
    (dict(holdout=1.5), "holdout = 1.5: must be in (0, 1)")])
def test_evaluate_checks_its_arguments_as_fit_does(kwargs, words, fitted, sample_path):
    """Found by benchmarks/fuzz.py (the Python API): a cap or a holdout of the wrong type
    reached numpy as a TypeError."""
    with pytest.raises(ParameterError) as caught:
        evaluate(load_policy(fitted), str(sample_path), **kwargs)
    assert str(caught.value) == words
