"""Hostile inputs kept to the promise: one line on stderr, exit 2 (143 on SIGTERM), nothing
written, an existing output left byte-identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from ipower_cvx import Policy, PolicyFileError


def run(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "ipower_cvx", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line(proc, code, *words):
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for word in words:
        assert word in lines[0], lines[0]


FIT = ("fit", "--policy", "softmax", "--iterations", 1)


@pytest.mark.parametrize("case", ["missing folder", "folder", "read-only folder", "input",
                                  "same file"])
def test_bad_output_paths_are_refused_before_any_work(case, sample_path, tmp_path, monkeypatch,
                                                     capsys):
    existing = tmp_path / "existing.json"
    existing.write_text("keep me\n")
    sample_copy = tmp_path / "logs.parquet"
    sample_copy.write_bytes(sample_path.read_bytes())
    args, words = {
        "missing folder": (("--out", tmp_path / "nope" / "p.json"), ("--out", "does not exist")),
        "folder": (("--out", tmp_path), ("--out", "is a folder")),
        "read-only folder": (("--out", tmp_path / "ro" / "p.json"), ("not writable",)),
        "input": (("--out", sample_copy), ("would overwrite the input",)),
        "same file": (("--out", existing, "--history", existing), ("--history", "same file")),
    }[case]
    if case == "read-only folder":
        (tmp_path / "ro").mkdir(mode=0o500)
    before = sorted(p.name for p in tmp_path.iterdir())
    if case == "read-only folder" and os.geteuid() == 0:
        # root writes into read-only folders: ask the CLI in-process, with access refused
        from ipower_cvx import cli

        monkeypatch.setattr(cli.os, "access", lambda path, mode: False)
        code = cli.main([FIT[0], str(sample_copy), *map(str, FIT[1:]), *map(str, args)])
        err = capsys.readouterr().err
        proc = subprocess.CompletedProcess([], code, "", err)
    else:
        proc = run(FIT[0], sample_copy, *FIT[1:], *args)
    _one_line(proc, 2, *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
    assert existing.read_text() == "keep me\n"
    assert sample_copy.read_bytes() == sample_path.read_bytes()


def test_sigterm_is_an_interrupt_with_its_own_status(sample_path, tmp_path):
    out = tmp_path / "p.json"
    proc = subprocess.Popen([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                             "--policy", "softmax", "--iterations", "200", "--tol", "0",
                             "--out", str(out)], stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:  # wait until the loop runs
        if line.split()[:2] == ["1", "optimal"]:
            break
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 143
    messages = [l for l in rest.splitlines() if l.startswith("ipower-cvx:")]
    assert messages == ["ipower-cvx: terminated (SIGTERM); no partial output written"]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("spec, match", [
    ({"format": "something.else"}, "'format'"),
    ({"version": 2}, "'version' is 2"),
    ({"version": True}, "'version'"),
])
def test_policy_format_and_version_are_checked(spec, match):
    good = {"family": "logistic", "theta": [0.0, 0.0], "features": ["a"], "intercept": True}
    assert Policy.from_dict(good).family == "logistic"  # both may be left out
    with pytest.raises(PolicyFileError, match=match):
        Policy.from_dict({**good, **spec})


def test_deeply_nested_and_oversized_policy_files(tmp_path, monkeypatch):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(PolicyFileError, match="nested too deeply"):
        Policy.load(deep)
    import ipower_cvx.policies as policies

    monkeypatch.setattr(policies, "MAX_POLICY_BYTES", 10)
    small = tmp_path / "p.json"
    small.write_text(json.dumps({"family": "logistic"}))
    with pytest.raises(PolicyFileError, match="more than a policy file holds"):
        Policy.load(small)
    with pytest.raises(PolicyFileError, match="is a folder"):
        Policy.load(tmp_path)


def test_rows_breaking_a_rule_are_counted_as_logged_before_merging(sample_path):
    """The bundled sample has 5 actions: fitting a logistic policy breaks 'action < 2' on
    every row whose action is 2 or more, counted in the file, not among merged rows."""
    import pandas as pd

    frame = pd.read_parquet(sample_path)
    bad = frame["action"] >= 2
    proc = run("fit", sample_path, "--policy", "logistic")
    _one_line(proc, 2, f"{int(bad.sum())} rows break it", f"the first is row {int(bad.idxmax())}")


@pytest.mark.parametrize("column", ["x_0", "reward", "action"])
def test_values_whose_squares_overflow_are_refused_with_column_and_row(column, tmp_path):
    import numpy as np
    import pandas as pd

    frame = pd.DataFrame({"x_0": np.linspace(0, 1, 6), "action": np.zeros(6),
                          "propensity": np.full(6, 0.5), "reward": np.ones(6)})
    frame.loc[4, column] = 1e308
    path = tmp_path / "huge.parquet"
    frame.to_parquet(path, index=False)
    for extra in ((), ("--stream",)):
        proc = run("fit", path, "--policy", "gaussian", "--sigma", 1, *extra)
        _one_line(proc, 2, f"column '{column}'", "overflows float64", "the first is row 4")


@pytest.mark.parametrize("args, words", [
    (("--iterations", "99999999999999999999"), ("iterations", "at most 100000")),
    (("--sigma", "1e-300"), ("sigma = 1e-300", "between")),
])
def test_argument_ranges(args, words, sample_path):
    _one_line(run("fit", sample_path, "--policy", "gaussian", *args), 2, *words)


def _corrupt_logs(tmp_path, sample_path):
    """Two broken files: bytes that are no Parquet at all, and a Parquet file whose footer is
    intact but whose data pages were overwritten (it opens, then fails mid-read)."""
    garbage = tmp_path / "garbage.parquet"
    garbage.write_bytes(b"PAR1" + os.urandom(4096))
    data = bytearray(sample_path.read_bytes())
    for i in range(64, len(data) // 2):
        data[i] = (data[i] * 7 + 13) % 256
    pages = tmp_path / "pages.parquet"
    pages.write_bytes(bytes(data))
    return garbage, pages


@pytest.mark.parametrize("back_end", [(), ("--stream",), ("--scheduler", "local", "--workers", 1)],
                         ids=["memory", "stream", "dask"])
def test_corrupt_parquet_is_one_line_naming_the_file(back_end, tmp_path, sample_path):
    for path in _corrupt_logs(tmp_path, sample_path):
        proc = run("fit", path, "--policy", "softmax", "--iterations", 1, *back_end)
        _one_line(proc, 2, str(path), "not a readable Parquet file")
