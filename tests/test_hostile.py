"""Hostile inputs kept to the promise: one line on stderr, exit 2 (143 on SIGTERM), nothing
written, an existing output left byte-identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from ipower_cvx import PolicyFileError, load_policy, policy_from_dict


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
    assert policy_from_dict(good).family == "logistic"  # both may be left out
    with pytest.raises(PolicyFileError, match=match):
        policy_from_dict({**good, **spec})


def test_deeply_nested_and_oversized_policy_files(tmp_path, monkeypatch):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(PolicyFileError, match="nested too deeply"):
        load_policy(deep)
    from ipower_cvx.policies import files

    monkeypatch.setattr(files, "MAX_POLICY_BYTES", 10)
    small = tmp_path / "p.json"
    small.write_text(json.dumps({"family": "logistic"}))
    with pytest.raises(PolicyFileError, match="more than a policy file holds"):
        load_policy(small)
    with pytest.raises(PolicyFileError, match="is a folder"):
        load_policy(tmp_path)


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


BACK_ENDS = pytest.mark.parametrize(
    "back_end", [(), ("--stream", "--batch-rows", 1000),
                 ("--scheduler", "local", "--workers", 1, "--batch-rows", 1000)],
    ids=["memory", "stream", "dask"])


def _bandit_frame(n=3000, seed=0):
    import numpy as np
    import pandas as pd

    rng = np.random.default_rng(seed)
    return pd.DataFrame({"x_0": rng.normal(size=n), "action": rng.integers(0, 4, n).astype(float),
                         "propensity": np.full(n, 0.25), "reward": rng.normal(size=n)})


@BACK_ENDS
def test_rows_breaking_a_rule_are_counted_in_every_piece(back_end, tmp_path):
    """NaN rewards in the first and the last of three row groups (and batches), and actions a
    logistic policy cannot take everywhere: each count is over the whole file, as numpy
    counts it."""
    import numpy as np

    frame = _bandit_frame()
    frame.loc[[5, 2500], "reward"] = np.nan
    nan_path = tmp_path / "nan.parquet"
    frame.to_parquet(nan_path, index=False, row_group_size=1000)
    proc = run("fit", nan_path, "--policy", "gaussian", *back_end)
    _one_line(proc, 2, "column 'reward'", "2 rows break it", "the first is row 5")

    frame["reward"] = frame["reward"].fillna(0.0)
    bad = frame["action"] >= 2
    act_path = tmp_path / "actions.parquet"
    frame.to_parquet(act_path, index=False, row_group_size=1000)
    proc = run("fit", act_path, "--policy", "logistic", *back_end)
    _one_line(proc, 2, "column 'action'", f"{int(bad.sum())} rows break it",
              f"the first is row {int(np.flatnonzero(bad)[0])}")


def _parts(tmp_path, change):
    """A folder of two parts, the second changed by ``change(frame)``."""
    frame = _bandit_frame(n=200)
    folder = tmp_path / "parts"
    folder.mkdir()
    frame.iloc[:100].to_parquet(folder / "a.parquet", index=False)
    second = frame.iloc[100:].reset_index(drop=True)
    change(second).to_parquet(folder / "b.parquet", index=False)
    return folder


@BACK_ENDS
@pytest.mark.parametrize("case", ["type", "missing", "extra"])
def test_folder_parts_must_agree_in_names_and_types(case, back_end, tmp_path):
    change, words = {
        "type": (lambda f: f.astype({"x_0": "float32"}),
                 ("column 'x_0'", "b.parquet stores it as float", "a.parquet as double")),
        "missing": (lambda f: f.drop(columns="x_0"),
                    ("column 'x_0'", "in ", "a.parquet but not in ", "b.parquet")),
        "extra": (lambda f: f.assign(x_1=1.0),
                  ("column 'x_1'", "b.parquet but not in ", "a.parquet")),
    }[case]
    folder = _parts(tmp_path, change)
    _one_line(run("fit", folder, "--policy", "softmax", "--iterations", 1, *back_end), 2, *words)


def test_a_column_named_twice_is_named(tmp_path):
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = 20
    table = pa.table([np.zeros(n), np.ones(n), np.zeros(n), np.full(n, 0.5), np.ones(n)],
                     names=["x_0", "x_1", "x_0", "propensity", "reward"])
    path = tmp_path / "twice.parquet"
    pq.write_table(table, path)
    for extra in ((), ("--stream",)):
        _one_line(run("fit", path, "--policy", "logistic", *extra), 2, "column 'x_0'",
                  "appears twice", str(path))
    _one_line(run("fit", tmp_path / "empty_folder_missing", "--policy", "logistic"), 2,
              "no such file")
    (tmp_path / "empty").mkdir()
    _one_line(run("fit", tmp_path / "empty", "--policy", "logistic"), 2,
              "a folder with no Parquet file")


def test_start_up_imports_happen_after_the_signal_handlers():
    """Importing the command (all that runs before main's first line) loads neither NumPy nor
    CVXPY: a Ctrl-C or SIGTERM while they load lands inside main and is one line."""
    code = ("import sys, ipower_cvx.cli; "
            "print(sorted(m for m in ('numpy', 'cvxpy', 'pandas') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr


@pytest.mark.parametrize("signal_raised, code, word", [
    ("KeyboardInterrupt", 130, "interrupted"), ("_Terminated", 143, "terminated (SIGTERM)")])
def test_an_interrupt_while_the_libraries_load_is_one_line(signal_raised, code, word,
                                                          monkeypatch, capsys):
    from ipower_cvx import cli

    def loading(command=None):  # the first heavy import main() makes: the parser's choices
        raise KeyboardInterrupt() if signal_raised == "KeyboardInterrupt" else cli._Terminated()

    monkeypatch.setattr(cli, "_parser", loading)
    assert cli.main(["fit", "logs.parquet", "--policy", "softmax"]) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"ipower-cvx: {word}; no partial output written"]


def test_a_failed_solve_on_badly_scaled_features_names_the_column(sample_path, tmp_path,
                                                                 monkeypatch, capsys):
    """Whatever the solver reports, the advice names the feature whose magnitude explains it;
    with well-scaled data the solver's own advice stands."""
    import pandas as pd

    from ipower_cvx import SolverError, cli, optimizer

    def failing(*args, **kwargs):
        raise SolverError("no verified optimum", "solver_error", "Try another solver")

    monkeypatch.setattr(optimizer, "solve_surrogate", failing)
    frame = pd.read_parquet(sample_path)
    frame["x_1"] *= 1e9
    path = tmp_path / "scaled.parquet"
    frame.to_parquet(path, index=False)
    out = tmp_path / "p.json"
    fit = ["fit", "--policy", "softmax", "--strategy", "exact", "--out", str(out)]
    assert cli.main([fit[0], str(path), *fit[1:]]) == 1
    line, = capsys.readouterr().err.strip().splitlines()[-1:]
    assert "Likely cause: feature 'x_1' reaches" in line and "standardise" in line, line
    assert not out.exists()
    assert cli.main([fit[0], str(sample_path), *fit[1:]]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.endswith("Try another solver") and "Likely cause" not in line, line


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def scheduler():
    """A real ``dask scheduler`` process on the loopback interface, stopped afterwards."""
    pytest.importorskip("dask.distributed")
    import time

    address = f"tcp://127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host",
                             "127.0.0.1", "--port", address.rsplit(":", 1)[1], "--no-dashboard"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    from distributed import Client

    deadline = time.monotonic() + 60
    while True:  # until it answers
        try:
            Client(address, timeout=2).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                raise
    yield address, proc
    proc.kill()
    proc.wait()


def test_a_scheduler_without_workers_is_waited_for_then_given_up(scheduler, sample_path,
                                                                tmp_path):
    address, _ = scheduler
    out = tmp_path / "p.json"
    proc = run("fit", sample_path, "--policy", "softmax", "--scheduler", address,
               "--wait-workers", 2, "--out", out)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"ipower-cvx: waiting up to 2 s for a worker to join the Dask scheduler at {address} "
        "(--wait-workers)",
        f"ipower-cvx: dask: no worker joined the Dask scheduler at {address} in 2 s: start one "
        f"(dask worker {address}) or wait longer (--wait-workers)"]
    assert list(tmp_path.iterdir()) == []


def test_a_scheduler_lost_mid_fit_is_one_line_and_writes_nothing(scheduler, sample_path,
                                                                tmp_path):
    address, scheduler_proc = scheduler
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                               "--nthreads", "1", "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = tmp_path / "p.json"
        fit = subprocess.Popen([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                                "--policy", "softmax", "--iterations", "500", "--tol", "0",
                                "--scheduler", address, "--out", str(out)],
                               stderr=subprocess.PIPE, text=True)
        for line in fit.stderr:  # the loop runs: the first iterate is in
            if line.split()[:2] == ["1", "optimal"]:
                break
        scheduler_proc.kill()
        rest = fit.stderr.read()
        assert fit.wait(timeout=120) == 1, rest
        messages = [l for l in rest.splitlines() if not l.lstrip()[:1].isdigit()]
        assert len(messages) == 1, rest
        assert messages[0].startswith(f"ipower-cvx: dask: lost the Dask scheduler at {address} "
                                      "during a pass"), rest
        assert messages[0].endswith("no output written"), rest
        assert list(tmp_path.iterdir()) == []
    finally:
        worker.kill()
        worker.wait()


def test_a_busy_dashboard_port_adds_no_lines(sample_path):
    """Another Dask cluster on the machine holds port 8787: the CLI's own local cluster falls
    back to another port without printing distributed's four-line warning about it."""
    import socket

    busy = socket.socket()
    try:  # every interface: the address distributed's dashboard would take (0.0.0.0:8787),
        busy.bind(("0.0.0.0", 8787))  # which a bind to loopback alone leaves free to it
        busy.listen()
    except OSError:
        pass  # already taken: the condition under test holds anyway
    with socket.socket() as probe:  # the port is busy for anyone who would take it
        with pytest.raises(OSError):
            probe.bind(("0.0.0.0", 8787))
    try:
        proc = run(*FIT, "--scheduler", "local", "--features", "x_9", sample_path)
    finally:
        busy.close()
    _one_line(proc, 2, "x_9")
