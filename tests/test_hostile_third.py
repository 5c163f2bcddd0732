"""Hostile inputs, third round (first part): features that leak the outcome, seeds, the memory
variable, outputs that are not regular files, failures to write (a file-size limit, a full
disk, a closed pipe, an encoding), a greedy starting policy, and fit's front door."""

from __future__ import annotations

import io
import json
import os
import resource
import stat
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ipower_cvx import (IPower, LoggedData, LogReadError, LogValidationError, OutputError,
                        ParameterError, cli, load_policy, policy_from_dict)
from ipower_cvx.datapass import ParquetStream
from reference import run


def _cli(*argv: str, env: dict | None = None) -> tuple[int, str]:
    err = io.StringIO()
    old = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})
    try:
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            code = cli.main(list(map(str, argv)))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return code, err.getvalue()


def _one_line(code: int, err: str, expected: int, *words: str) -> None:
    lines = err.strip().splitlines()
    assert code == expected and len(lines) == 1, err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("column", ["action", "reward", "propensity", "cost", "rollout"])
@pytest.mark.parametrize("stream", [False, True], ids=["memory", "streamed"])
def test_a_feature_that_leaks_the_outcome_is_refused(column, stream, tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "action": rng.integers(0, 2, n),
                          "propensity": np.full(n, 0.5), "reward": rng.random(n),
                          "cost": rng.random(n), "rollout": np.arange(n)})
    path = tmp_path / "logs.parquet"
    frame.to_parquet(path, index=False)
    code, err = _cli("fit", path, "--policy", "logistic", "--features", f"x_0,{column}",
                     "--iterations", 1, *(["--stream"] if stream else []))
    _one_line(code, err, 2, f"column '{column}'", "cannot take it as a feature")
    with pytest.raises(LogValidationError, match="leak the outcome"):
        LoggedData.from_frame(frame, features=["x_0", column])


def test_a_leaking_feature_is_refused_on_dask(sample_path, dask_scheduler):
    pytest.importorskip("distributed")
    from ipower_cvx.datapass import DaskSource

    with pytest.raises(LogValidationError, match="column 'reward'.*leak the outcome"):
        DaskSource(sample_path, features=["x_0", "reward"], scheduler=dask_scheduler)


def _two_pieces(folder: Path, second_steps: list[int]) -> pd.DataFrame:
    """A rollout log in two files: rollouts 0-49 with steps 0, 2, 4 in the first, rollouts
    40-59 with ``second_steps`` in the second (so rollouts 40-49 span both); the whole log."""
    rng = np.random.default_rng(3)
    folder.mkdir()

    def part(rollouts: np.ndarray, steps: list[int]) -> pd.DataFrame:
        n = rollouts.size * len(steps)
        return pd.DataFrame({"rollout": np.repeat(rollouts, len(steps)),
                             "step": np.tile(steps, rollouts.size), "x_0": rng.normal(size=n),
                             "action": rng.integers(0, 2, n), "propensity": 0.5,
                             "reward": rng.random(n)})

    pieces = [part(np.arange(50), [0, 2, 4]), part(np.arange(40, 60), second_steps)]
    for name, piece in zip("ab", pieces):
        piece.to_parquet(folder / f"{name}.parquet", index=False)
    return pd.concat(pieces, ignore_index=True)


def test_a_pair_repeated_across_pieces_is_refused_as_in_memory(tmp_path):
    whole = _two_pieces(tmp_path / "logs", [1, 3, 4])  # step 4 of rollouts 40-49, twice
    with pytest.raises(LogValidationError) as in_memory:
        LoggedData.from_frame(whole)
    assert (in_memory.value.n_bad, in_memory.value.first_row) == (10, 122)  # rollout 40's
    with pytest.raises(LogValidationError) as streamed:
        ParquetStream(tmp_path / "logs", batch_rows=64)  # pieces split inside files too
    assert str(streamed.value) == str(in_memory.value)
    code, err = _cli("fit", tmp_path / "logs", "--policy", "logistic", "--stream")
    _one_line(code, err, 2, str(in_memory.value))


def test_repeats_inside_and_across_pieces_are_counted_as_in_memory(tmp_path):
    """Found by the fuzz: two files, each holding (0, 0) twice: three repeats in all, where
    the pieces alone see one each."""
    folder = tmp_path / "logs"
    folder.mkdir()
    piece = pd.DataFrame({"x_0": [0.0, 0.0], "rollout": [0, 0], "step": [0, 0],
                          "action": [0, 0], "propensity": [0.5, 0.5], "reward": [0.0, 0.0]})
    for name in "ab":
        piece.to_parquet(folder / f"{name}.parquet", index=False)
    with pytest.raises(LogValidationError) as in_memory:
        LoggedData.from_frame(pd.concat([piece, piece], ignore_index=True))
    assert (in_memory.value.n_bad, in_memory.value.first_row) == (3, 0)
    with pytest.raises(LogValidationError) as streamed:
        ParquetStream(folder)
    assert str(streamed.value) == str(in_memory.value)


def test_a_pair_repeated_across_pieces_is_refused_on_dask(tmp_path, dask_scheduler):
    pytest.importorskip("distributed")
    from ipower_cvx.datapass import DaskSource

    whole = _two_pieces(tmp_path / "logs", [1, 3, 4])
    with pytest.raises(LogValidationError) as in_memory:
        LoggedData.from_frame(whole)
    with pytest.raises(LogValidationError) as on_dask:
        DaskSource(tmp_path / "logs", scheduler=dask_scheduler)
    assert str(on_dask.value) == str(in_memory.value)


def test_interleaved_steps_across_pieces_are_no_repeat(tmp_path):
    """Rollouts 40-49 hold steps 0, 2, 4 in one file and 1, 3, 5 in the other: their ranges
    overlap, the exact check runs and finds no repeat, and the fit is the in-memory one."""
    whole = _two_pieces(tmp_path / "logs", [1, 3, 5])
    streamed = ParquetStream(tmp_path / "logs", batch_rows=64)
    reference = LoggedData.from_frame(whole)
    assert streamed.n_rollouts == reference.n_rollouts == 60
    np.testing.assert_allclose(streamed.totals.returns, reference.returns, rtol=1e-12)
    fits = [IPower(policy="logistic", iterations=2).fit(source).policy_.theta
            for source in (streamed, reference)]
    np.testing.assert_allclose(fits[0], fits[1], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("stream", [False, True], ids=["memory", "streamed"])
def test_a_gaussian_policy_meets_a_discrete_log_in_one_line(stream, sample_path, tmp_path):
    """The bundled bandit log stores its actions as int64: probabilities, not densities."""
    rule = "is stored as integers, the actions of a discrete log"
    flags = ["--stream"] if stream else []
    code, err = _cli("fit", sample_path, "--policy", "gaussian", "--iterations", 1,
                     "--out", tmp_path / "g.json", *flags)
    _one_line(code, err, 2, "column 'action'", rule)
    assert not (tmp_path / "g.json").exists()
    frame = pd.read_parquet(sample_path)
    real = tmp_path / "real.parquet"  # the same log with its actions stored as floats
    frame.astype({"action": float}).to_parquet(real, index=False)
    code, err = _cli("fit", real, "--policy", "gaussian", "--iterations", 1,
                     "--out", tmp_path / "g.json", *flags)
    assert code == 0, err
    code, err = _cli("evaluate", tmp_path / "g.json", sample_path)
    _one_line(code, err, 2, "column 'action'", rule)
    with pytest.raises(LogValidationError, match=rule):
        IPower(policy="gaussian", iterations=1).fit(
            ParquetStream(sample_path) if stream else LoggedData.from_frame(frame))


def test_an_unreadable_folder_is_not_an_empty_one(tmp_path, monkeypatch):
    """As root no permission bit refuses a listing, so the refusal is the operating system's
    error raised where it would be."""
    _two_pieces(tmp_path / "logs", [1, 3, 5])
    (tmp_path / "logs" / "day=3").mkdir()
    listing = os.scandir

    def refused(path="."):
        if Path(path).name == "day=3":
            raise PermissionError(13, "Permission denied", str(path))
        return listing(path)

    monkeypatch.setattr(os, "scandir", refused)
    with pytest.raises(LogReadError, match=r"day=3: cannot list this folder \(Permission denied"):
        LoggedData.from_parquet(tmp_path / "logs")


@pytest.mark.parametrize("seed", ["-1", str(2 ** 64), "1.5"])
def test_seeds_are_whole_numbers_in_0_to_2_to_the_64(seed, sample_path, tmp_path):
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--holdout", 0.3, "--seed", seed)
    if seed == "1.5":  # argparse's type check
        _one_line(code, err, 2, "--seed")
        return
    _one_line(code, err, 2, f"seed = {seed}", "[0, 2^64)")
    policy = tmp_path / "p.json"
    IPower(iterations=1).fit(LoggedData.from_parquet(sample_path)).policy_.save(policy)
    code, err = _cli("evaluate", policy, sample_path, "--holdout", 0.3, "--seed", seed)
    _one_line(code, err, 2, f"seed = {seed}")
    with pytest.raises(ParameterError, match="seed"):
        IPower(seed=int(seed), holdout=0.3).fit(LoggedData.from_parquet(sample_path))


def test_the_largest_seed_is_taken(sample_path):
    from ipower_cvx.split import TRAIN, Split

    data = LoggedData.from_parquet(sample_path)
    seed = 2 ** 64 - 1
    opt = IPower(iterations=1, holdout=0.3, seed=seed).fit(data)
    held = int((Split(holdout=0.3, seed=seed).parts(data.rollout_ids) != TRAIN).sum())
    assert opt.holdout_estimate_.n_rollouts == held


@pytest.mark.parametrize("value", ["inf", "-5G", "-1", "0", "nan", "12X"])
def test_a_bad_memory_variable_is_one_line(value, sample_path):
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 1,
                     env={"IPOWER_CVX_MEMORY": value})
    _one_line(code, err, 2, "IPOWER_CVX_MEMORY", "positive, finite number of bytes")


def _special_files(folder: Path) -> dict[str, Path]:
    fifo = folder / "fifo"
    os.mkfifo(fifo)
    files = {"fifo": fifo}
    device = folder / "null"
    try:
        os.mknod(device, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a /dev/null of our own
        files["character device"] = device
    except PermissionError:  # not root: the FIFO and the links stand for the devices
        pass
    link = folder / "to-fifo"
    link.symlink_to(fifo)
    files["symlink to a fifo"] = link
    return files


def test_outputs_only_ever_replace_regular_files(sample_path, tmp_path):
    for kind, special in _special_files(tmp_path).items():
        for flag in ("--out", "--history"):
            code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 1,
                             flag, special)
            _one_line(code, err, 2, flag, "only a regular file is replaced")
            assert not special.resolve().is_file(), kind  # left as it was
        with pytest.raises(OutputError, match="only a regular file"):
            policy_from_dict({"family": "logistic", "theta": [0.0], "features": [],
                              "intercept": True}).save(special)
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_symlink_to_a_regular_file_is_written_through(sample_path, tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 1, "--out", link)
    assert code == 0, err
    assert link.is_symlink() and load_policy(target).family == "softmax"


def test_save_names_the_missing_folder(tmp_path):
    policy = policy_from_dict({"family": "logistic", "theta": [0.0], "features": [],
                               "intercept": True})
    with pytest.raises(OutputError, match=f"folder {tmp_path / 'missing' / 'dir'} does not exist"):
        policy.save(tmp_path / "missing" / "dir" / "p.json")
    with pytest.raises(OutputError, match="empty"):
        policy.save("")


def _limited(limit_bytes: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))


@pytest.mark.parametrize("limit", [0, 1])
def test_a_file_size_limit_is_one_line_and_leaves_nothing(limit, sample_path, tmp_path):
    out = tmp_path / "p.json"
    proc = subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", str(sample_path),
                           "--policy", "softmax", "--iterations", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300,
                          preexec_fn=_limited(limit))
    errors = [line for line in proc.stderr.splitlines() if line.startswith("ipower-cvx")]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert len(errors) == 1 and errors[0].startswith("ipower-cvx: output:"), proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # neither file, no temporary


def test_a_closed_stdout_stops_quietly_and_a_full_one_is_one_line(sample_path, tmp_path):
    policy = tmp_path / "p.json"
    IPower(iterations=1).fit(LoggedData.from_parquet(sample_path)).policy_.save(policy)
    argv = [sys.executable, "-m", "ipower_cvx", "evaluate", str(policy), str(sample_path),
            "--json"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # | head: the reader is gone before the answer
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 141 and err == b"", err
    if Path("/dev/full").exists():
        with open("/dev/full", "w") as full:
            proc = subprocess.run(argv, stdout=full, stderr=subprocess.PIPE, text=True,
                                  timeout=300)
        _one_line(proc.returncode, proc.stderr, 1, "cannot write to standard output",
                  "No space left")


def test_an_output_encoding_failure_is_not_bad_input(sample_path, tmp_path):
    folder = tmp_path / "données"
    folder.mkdir()
    logs = folder / "logs.parquet"
    logs.write_bytes(sample_path.read_bytes())
    policy = tmp_path / "p.json"
    IPower(iterations=1).fit(LoggedData.from_parquet(logs)).policy_.save(policy)
    proc = subprocess.run([sys.executable, "-m", "ipower_cvx", "evaluate", str(policy),
                           str(logs)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONIOENCODING": "ascii"})
    _one_line(proc.returncode, proc.stderr, 1, "encoding", "PYTHONIOENCODING=utf-8")


def test_a_greedy_init_starts_from_its_stochastic_base(sample_path, tmp_path):
    data = LoggedData.from_parquet(sample_path)
    base = IPower(iterations=1).fit(data).policy_
    greedy = tmp_path / "greedy.json"
    policy_from_dict({**base.to_dict(), "deploy": "greedy"}).save(greedy)
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 1,
                     "--init", greedy, "--out", tmp_path / "p.json")
    assert code == 0, err
    assert "starting from its stochastic base" in err
    from_base = IPower(iterations=1, init=base).fit(data)
    np.testing.assert_array_equal(load_policy(tmp_path / "p.json").params,
                                  from_base.policy_.params)


def test_fit_takes_a_frame_a_table_or_a_path(sample_path):
    expected = IPower(iterations=2).fit(LoggedData.from_parquet(sample_path)).path_
    for data in (pd.read_parquet(sample_path), pq.read_table(sample_path), str(sample_path),
                 sample_path):
        np.testing.assert_array_equal(IPower(iterations=2).fit(data).path_, expected)
    streamed = IPower(iterations=2).fit(ParquetStream(sample_path)).path_
    np.testing.assert_allclose(streamed, expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(LogReadError, match="no such file"):
        IPower().fit(sample_path.parent / "missing.parquet")
    for wrong in (np.zeros((3, 3)), [1, 2], None):
        with pytest.raises(ParameterError, match="fit takes a LoggedData, a DataSource, a "
                                                 "pandas DataFrame"):
            IPower().fit(wrong)


def test_a_path_that_would_not_fit_is_streamed(sample_path, monkeypatch):
    expected = IPower(iterations=2).fit(ParquetStream(sample_path)).path_
    monkeypatch.setenv("IPOWER_CVX_MEMORY", "1M")
    np.testing.assert_allclose(IPower(iterations=2).fit(sample_path).path_, expected,
                               rtol=1e-12, atol=1e-14)


def test_json_flags_still_print_one_object(sample_path):
    proc = run("fit", sample_path, "--policy", "softmax", "--iterations", 1, "--json")
    assert proc.returncode == 0
    assert len(proc.stdout.strip().splitlines()) == 1  # one object, one line, nothing else
    payload = json.loads(proc.stdout)
    # its numbers are the printed policy's: the IPS of its theta, capped at 20, from numpy
    frame = pd.read_parquet(sample_path)
    spec = payload["policy"]
    X = np.column_stack([frame[spec["features"]].to_numpy(), np.ones(len(frame))])
    z = X @ np.array(spec["theta"]).T
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    w = np.minimum(p[np.arange(len(frame)), frame["action"]] / frame["propensity"], 20.0)
    assert payload["estimates"]["new"]["ips"] == pytest.approx(
        float(np.mean(frame["reward"] * w)), rel=1e-9)
    assert payload["estimates"]["logging"]["ips"] == pytest.approx(frame["reward"].mean())


def _history(tmp_path: Path, sample_path: Path) -> Path:
    out = tmp_path / "p.json"
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 2,
                     "--out", out)
    assert code == 0, err
    return tmp_path / "p.history.csv"


def test_plot_checks_its_history_in_one_line(sample_path, tmp_path):
    pytest.importorskip("matplotlib")
    history = _history(tmp_path, sample_path)
    frame = pd.read_csv(history)
    cases = {"other.csv": (pd.DataFrame({"a": [1, 2]}), "column 'iteration': missing"),
             "header.csv": (frame.iloc[:0], "holds no row"),
             "text.csv": (frame.assign(ips=["x"] + list(frame["ips"][1:])),
                          "column 'ips': must be numeric: 1 row breaks it, the first is row 0"),
             "selected.csv": (frame.assign(selected=["no"] * len(frame)),
                              "column 'selected': must be True or False")}
    for name, (bad, words) in cases.items():
        bad.to_csv(tmp_path / name, index=False)
        code, err = _cli("plot", tmp_path / name, "--out", tmp_path / f"{name}.png")
        _one_line(code, err, 2, words)
        assert not (tmp_path / f"{name}.png").exists()
    (tmp_path / "binary.csv").write_bytes(b"\x00\xff\xfe" * 100)
    code, err = _cli("plot", tmp_path / "binary.csv", "--out", tmp_path / "b.png")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    from ipower_cvx.plot import read_history

    assert read_history(history)["selected"].dtype == bool


def test_plot_under_a_file_size_limit_is_one_line(sample_path, tmp_path):
    pytest.importorskip("matplotlib")
    history = _history(tmp_path, sample_path)
    figure = tmp_path / "fig.png"
    proc = subprocess.run([sys.executable, "-m", "ipower_cvx", "plot", str(history), "--out",
                           str(figure)], capture_output=True, text=True, timeout=300,
                          preexec_fn=_limited(1))
    _one_line(proc.returncode, proc.stderr, 1, "ipower-cvx: output:")
    assert not figure.exists() and not list(tmp_path.glob(".*.tmp"))


def test_parameters_must_be_json_numbers(tmp_path):
    from ipower_cvx import PolicyFileError

    for theta in (["1.0", 0.0], [True, 0.0], [[0.0], ["x"]]):
        with pytest.raises(PolicyFileError, match="JSON numbers"):
            policy_from_dict({"family": "logistic", "theta": theta, "features": ["x_0"],
                              "intercept": False})
    assert policy_from_dict({"family": "logistic", "theta": [1, 0.5], "features": ["x_0"],
                             "intercept": True}).params.tolist() == [1.0, 0.5]


def test_cartpole_runs_a_greedy_logistic_policy_and_names_what_it_refuses(tmp_path):
    pytest.importorskip("gymnasium")
    from ipower_cvx.adapters.cartpole import STATE_FEATURES, check_policy, roll_out
    from ipower_cvx import PolicyFileError

    base = {"family": "logistic", "theta": [0.1, 0.2, 0.9, 0.5],
            "features": list(STATE_FEATURES), "intercept": False}
    greedy = policy_from_dict({**base, "deploy": "greedy"})
    logged = roll_out(check_policy(greedy), 3, 20, seed=1)
    assert (logged.steps["propensity"] == 1.0).all()  # every action taken surely
    softmax = policy_from_dict({"family": "softmax", "theta": [[0.0] * 4] * 2,
                                "features": list(STATE_FEATURES), "intercept": False,
                                "n_actions": 2})
    with pytest.raises(PolicyFileError, match="logistic policy \\(or its greedy form\\), not a "
                                              "softmax policy"):
        check_policy(softmax)


def test_any_column_can_be_named_in_features(tmp_path):
    rng = np.random.default_rng(1)
    n = 50
    frame = pd.DataFrame({" padded": rng.normal(size=n), "a,b": rng.normal(size=n),
                          "action": rng.integers(0, 2, n), "propensity": np.full(n, 0.5),
                          "reward": rng.random(n)})
    path = tmp_path / "logs.parquet"
    frame.to_parquet(path, index=False)
    out = tmp_path / "p.json"
    code, err = _cli("fit", path, "--policy", "logistic", "--iterations", 1,
                     "--features", '[" padded", "a,b"]', "--out", out)
    assert code == 0, err
    assert load_policy(out).features == (" padded", "a,b")
    code, err = _cli("fit", path, "--policy", "logistic", "--features", '[" padded"')
    _one_line(code, err, 2, "not a JSON list")
    code, err = _cli("fit", path, "--policy", "logistic", "--features", " padded")
    _one_line(code, err, 2, "column 'padded'")  # without JSON, names are stripped


def test_an_empty_out_is_named_as_empty(sample_path):
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--out", "")
    _one_line(code, err, 2, "--out '': an empty path")


def test_the_piece_cache_inside_the_log_folder_is_skipped_by_the_reader(sample_path, tmp_path):
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "part-0.parquet").write_bytes(sample_path.read_bytes())
    source = ParquetStream(folder, cache_dir=folder)
    IPower(iterations=1).fit(source)  # the cache file is written during the fit
    cached = [p.name for p in folder.iterdir() if p.suffix == ".f64"]
    assert cached and all(name.startswith(".") for name in cached)
    # a reader of the folder meanwhile (or after a SIGKILL left the file) skips it
    assert LoggedData.from_parquet(folder).n_steps == LoggedData.from_parquet(sample_path).n_steps
    source.close()


@pytest.mark.parametrize("rows, action, reward", [(1, 32, 1.0), (2, 38, 1.0), (2, 39, 0.0)])
def test_a_degenerate_log_fails_as_a_solver_failure_not_a_bug(rows, action, reward, tmp_path):
    """A row or two, a learned sigma: the surrogate's curvature is not finite near a zero
    precision (one row); the weights underflow to subnormals and CVXPY refuses the scaled
    data; or they underflow to 0, where b* = 0 / 0 (now the mean return). Found by the fuzz
    once every error that is not ours became a traceback: numpy's and CVXPY's ValueErrors
    used to pass for bad input."""
    path = tmp_path / "logs.parquet"
    pd.DataFrame({"x_0": [0.0] * rows, "action": [float(action)] * rows, "propensity": [1.0] * rows,
                  "reward": [reward] * rows, "x_1": [0.0] * rows}).to_parquet(path, index=False)
    code, err = _cli("fit", path, "--policy", "gaussian", "--iterations", 1,
                     "--out", tmp_path / "p.json")
    assert code in (0, 1) and "Traceback" not in err, err
    if code == 1:
        assert err.strip().splitlines()[-1].startswith("ipower-cvx: solver:"), err
        assert not (tmp_path / "p.json").exists()
    else:  # what was written is a usable policy: finite, with a positive sigma
        policy = load_policy(tmp_path / "p.json")
        assert np.isfinite(policy.params).all() and 0 < policy.sigma < np.inf


def test_an_action_id_column_is_refused_before_the_parameters_are_allocated(tmp_path):
    """Found by the fuzz: one action of 1.5e9 made K = 1.5e9, and theta's allocation a
    traceback (or, at 4.8e8, a fit that ran out of memory only sometimes)."""
    path = tmp_path / "logs.parquet"
    pd.DataFrame({"x_0": [0.0] * 8, "action": [0] * 7 + [1_551_506_936],
                  "propensity": [1.0] * 8, "reward": [0.0] * 8}).to_parquet(path, index=False)
    for flags in ([], ["--stream"]):
        code, err = _cli("fit", path, "--policy", "softmax", *flags,
                         env={"IPOWER_CVX_MEMORY": "8G"})
        _one_line(code, err, 2, "a softmax policy over 1,551,506,937 actions",
                  "number the actions 0..K-1")
