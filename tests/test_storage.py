"""Logs and outputs at a URI, against a real S3-compatible server (moto's) started here on
127.0.0.1 at a free port: no other address is ever contacted (the AWS SDK's instance-metadata
lookup is turned off, and the credentials are the environment's)."""

from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ipower_cvx import cli
from stores import free_port, moto_server, store_environment

pytest.importorskip("moto")


@pytest.fixture(scope="module")
def server():
    process, url = moto_server()
    yield url
    process.terminate()
    process.wait(timeout=30)


@pytest.fixture
def store(server, monkeypatch, sample_path):
    """The environment pointed at the server; a bucket ``logs`` holding the bundled bandit log
    as a folder of two parts under ``bandit/``; the S3 filesystem to look into it."""
    from pyarrow import fs

    for key, value in store_environment(server).items():
        monkeypatch.setenv(key, value)
    s3 = fs.S3FileSystem(endpoint_override=server.split("://")[1], scheme="http",
                         allow_bucket_creation=True)
    s3.create_dir("logs")
    table = pq.read_table(sample_path)
    half = table.num_rows // 2
    pq.write_table(table.slice(0, half), "logs/bandit/part-0.parquet", filesystem=s3)
    pq.write_table(table.slice(half), "logs/bandit/part-1.parquet", filesystem=s3)
    yield s3
    for info in s3.get_file_info(fs.FileSelector("logs", recursive=True)):
        if info.type == fs.FileType.File:
            s3.delete_file(info.path)


def _cli(*argv) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main([str(a) for a in argv])
    return code, err.getvalue()


def _local_copy(sample_path: Path, folder: Path) -> Path:
    """The same two parts on the local disk."""
    table = pq.read_table(sample_path)
    half = table.num_rows // 2
    folder.mkdir()
    pq.write_table(table.slice(0, half), folder / "part-0.parquet")
    pq.write_table(table.slice(half), folder / "part-1.parquet")
    return folder


@pytest.mark.parametrize("where", [[], ["--stream"], ["--scheduler", "local", "--workers", "1"]],
                         ids=["memory", "streamed", "dask"])
def test_a_fit_from_the_store_is_the_local_fit_to_the_last_bit(store, sample_path, tmp_path,
                                                                where):
    if where and where[0] == "--scheduler":
        pytest.importorskip("distributed")
    local = _local_copy(sample_path, tmp_path / "bandit")
    flags = ["--policy", "softmax", "--iterations", 2, *where]
    code, err = _cli("fit", "s3://logs/bandit/", *flags, "--out", "s3://logs/out/p.json")
    assert code == 0, err
    code, err = _cli("fit", local, *flags, "--out", tmp_path / "p.json")
    assert code == 0, err
    with store.open_input_stream("logs/out/p.json") as remote:
        from_store = json.loads(remote.read())
    assert from_store == json.loads((tmp_path / "p.json").read_text())  # every digit
    with store.open_input_stream("logs/out/p.history.csv") as remote:
        history = pd.read_csv(io.BytesIO(remote.read()))
    assert len(history) == len(pd.read_csv(tmp_path / "p.history.csv"))
    from pyarrow import fs

    keys = [i.path for i in store.get_file_info(fs.FileSelector("logs/out", recursive=True))]
    assert sorted(keys) == ["logs/out/p.history.csv", "logs/out/p.json"]  # no temporary key


def test_act_reads_contexts_from_the_store_and_writes_there(store, sample_path, tmp_path):
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps({"family": "softmax", "n_actions": 3, "intercept": True,
                                  "features": ["x_0", "x_1", "x_2", "x_3"],
                                  "theta": np.linspace(-1, 1, 15).reshape(3, 5).tolist()}))
    contexts = pq.read_table(sample_path).select(["x_0", "x_1", "x_2", "x_3"])
    pq.write_table(contexts, "logs/contexts.parquet", filesystem=store)
    pq.write_table(contexts, tmp_path / "contexts.parquet")
    code, err = _cli("act", policy, "s3://logs/contexts.parquet", "--out", "s3://logs/d.parquet",
                     "--seed", 3)
    assert code == 0, err
    code, err = _cli("act", policy, tmp_path / "contexts.parquet", "--out", tmp_path / "d.parquet",
                     "--seed", 3)
    assert code == 0, err
    assert pq.read_table("logs/d.parquet", filesystem=store).equals(
        pq.read_table(tmp_path / "d.parquet"))


def test_a_hive_partitioned_folder_in_the_store_gives_its_keys(store, sample_path, tmp_path):
    from ipower_cvx import LoggedData

    table = pq.read_table(sample_path)
    half = table.num_rows // 2
    for key, part in ((0, table.slice(0, half)), (1, table.slice(half))):
        pq.write_table(part, f"logs/hive/round={key}/part.parquet", filesystem=store)
        (tmp_path / f"round={key}").mkdir()
        pq.write_table(part, tmp_path / f"round={key}" / "part.parquet")
    remote = LoggedData.from_parquet("s3://logs/hive", logger_column="round")
    local = LoggedData.from_parquet(tmp_path, logger_column="round")
    np.testing.assert_array_equal(remote.rounds, local.rounds)
    assert remote.rounds.sum() == table.num_rows - half


def test_the_python_api_reads_a_uri(store, sample_path):
    from ipower_cvx import LoggedData

    remote = LoggedData.from_parquet("s3://logs/bandit/")
    local = LoggedData.from_parquet(sample_path)
    np.testing.assert_array_equal(remote.features, local.features)
    np.testing.assert_array_equal(remote.log_propensities, local.log_propensities)


@pytest.mark.parametrize("argv, words", [
    (["fit", "s3://nobucket/logs/", "--policy", "softmax"], "s3://nobucket/logs/: no such bucket"),
    (["fit", "s3://logs/missing/", "--policy", "softmax"], "s3://logs/missing/: no such file"),
    (["fit", "s3://logs/bandit/", "--policy", "softmax", "--out", "s3://nobucket/p.json"],
     "s3://nobucket/p.json: no such bucket 'nobucket'"),
    (["fit", "nosuch://logs/", "--policy", "softmax"], "unknown scheme nosuch://"),
    (["fit", "s3://logs/bandit/", "--policy", "softmax", "--storage-option", "nokey"],
     "KEY=VALUE"),
    (["fit", "s3://logs/bandit/", "--policy", "softmax", "--storage-option", "no_such=1"],
     "--storage-option no_such=...: not an argument of the s3:// store's pyarrow filesystem"),
])
def test_a_store_that_fails_is_one_line(store, argv, words):
    code, err = _cli(*argv)
    assert code == 2 and len(err.strip().splitlines()) == 1 and words in err, err


def test_an_unreachable_endpoint_is_one_line(store, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")  # nobody there
    code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax")
    assert code == 1 and len(err.strip().splitlines()) == 1, err  # the store failed, not us
    assert "store: s3://logs/bandit/: the store is unreachable" in err, err


def test_denied_credentials_are_one_line(store, monkeypatch):
    """A second server that checks credentials (moto's INITIAL_NO_AUTH_ACTION_COUNT = 0):
    the environment's keys are unknown to it."""
    process, url = moto_server({"INITIAL_NO_AUTH_ACTION_COUNT": "0"})
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", url)
        code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax")
        assert code == 1 and len(err.strip().splitlines()) == 1, err
        assert "s3://logs/bandit/: access denied by the store" in err, err
        # moto's own word for it, passed on: a denial, not a missing file or a network fault
        assert "InvalidAccessKeyId" in err or "ACCESS_DENIED" in err or "403" in err, err
    finally:
        process.terminate()
        process.wait(timeout=30)


def test_storage_options_reach_the_filesystem(store, server, monkeypatch, tmp_path):
    """With the environment's endpoint a dead port on loopback, --storage-option gives the
    server's; the next run, without the option, goes to the dead port again (so the options of
    one run are not kept, and nothing is ever sent beyond loopback)."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps({"family": "softmax", "n_actions": 5, "intercept": True,
                                  "features": ["x_0", "x_1", "x_2", "x_3"],
                                  "theta": np.zeros((5, 5)).tolist()}))
    code, err = _cli("evaluate", policy, "s3://logs/bandit/", "--json", "--storage-option",
                     f"endpoint_override={server.split('://')[1]}", "--storage-option",
                     "scheme=http")
    assert code == 0, err
    code, err = _cli("evaluate", policy, "s3://logs/bandit/")  # the options last one run
    assert code == 1 and "the store is unreachable" in err, err


@pytest.mark.parametrize("out", ["S3://logs/bandit/p.json", "s3://logs/bandit", "s3://logs/bandit/",
                                 "s3://logs/out/", "s3://LOGS/bandit/p.json"])
def test_an_output_uri_never_replaces_or_shadows_an_input(store, out):
    """The scheme's case, a trailing slash, and an object named as the input's folder all point
    into the input; an output that ends with '/' names a folder."""
    from pyarrow import fs

    before = sorted(i.path for i in store.get_file_info(fs.FileSelector("logs", recursive=True)))
    code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax", "--iterations", 1,
                     "--out", out)
    after = sorted(i.path for i in store.get_file_info(fs.FileSelector("logs", recursive=True)))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert after == before  # nothing written, nothing replaced
    if out != "s3://LOGS/bandit/p.json":  # bucket names are lower case: that one is no bucket
        assert ("would overwrite the input" in err or "a folder" in err), err


def test_an_output_object_beside_a_folder_of_its_name_is_refused(store, sample_path):
    code, err = _cli("fit", sample_path, "--policy", "softmax", "--iterations", 1,
                     "--out", "s3://logs/bandit")
    assert code == 2 and "is a folder in the store" in err, err


@pytest.fixture
def silent_endpoint(monkeypatch):
    """A server on 127.0.0.1 that accepts connections and never answers: a store that hangs."""
    import threading

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(64)
    held, stop = [], threading.Event()

    def accept() -> None:
        listener.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(listener.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{listener.getsockname()[1]}"
    monkeypatch.setenv("AWS_ENDPOINT_URL", url)
    yield url
    stop.set()
    thread.join(5)
    for connection in held:
        connection.close()
    listener.close()


def test_a_store_that_never_answers_is_one_line_within_the_limit(store, silent_endpoint,
                                                                 monkeypatch):
    monkeypatch.setenv("IPOWER_CVX_STORE_TIMEOUT", "2")
    start = time.monotonic()
    code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax")
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert "no answer from the store in 2 s" in err, err
    assert time.monotonic() - start < 30  # the limit, not the SDK's retries (minutes)


def test_sigterm_stops_a_command_that_waits_on_a_store(store, silent_endpoint, tmp_path):
    process = subprocess.Popen([sys.executable, "-m", "ipower_cvx", "fit", "s3://logs/bandit/",
                                "--policy", "softmax", "--out", str(tmp_path / "p.json")],
                               stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    time.sleep(4)  # started, and waiting on the store
    assert process.poll() is None
    process.terminate()
    try:
        _, err = process.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError("SIGTERM did not stop the command waiting on the store") from None
    assert process.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("ipower-cvx: terminated (SIGTERM)"), err
    assert not list(tmp_path.iterdir())


def test_storage_option_values_stay_strings(store, server, monkeypatch):
    """Keys made of digits are strings (moto takes any key here); the numeric arguments are
    numbers, and a number that is not is one line."""
    code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax", "--iterations", 1,
                     "--storage-option", "access_key=12345", "--storage-option",
                     "secret_key=67890", "--storage-option", "connect_timeout=3")
    assert code == 0, err
    code, err = _cli("fit", "s3://logs/bandit/", "--policy", "softmax", "--storage-option",
                     "connect_timeout=soon")
    assert code == 2 and "connect_timeout=soon: must be a number" in err, err


def test_a_store_lost_mid_fit_is_named_as_the_stores(sample_path, monkeypatch):
    """A private server, stopped while a streamed fit reads from it: the failure is the store's
    (exit 1), not "not a readable Parquet file"."""
    from pyarrow import fs

    process, url = moto_server()
    env = {**os.environ, **store_environment(url), "IPOWER_CVX_STORE_TIMEOUT": "20"}
    try:
        s3 = fs.S3FileSystem(endpoint_override=url.split("://")[1], scheme="http",
                             allow_bucket_creation=True, access_key="testing",
                             secret_key="testing", region="us-east-1")
        s3.create_dir("lost")
        pq.write_table(pq.read_table(sample_path), "lost/log.parquet", filesystem=s3,
                       row_group_size=100)
        fit = subprocess.Popen([sys.executable, "-m", "ipower_cvx", "fit",
                                "s3://lost/log.parquet", "--policy", "softmax", "--stream",
                                "--batch-rows", "100", "--iterations", "200", "--tol", "0"],
                               stderr=subprocess.PIPE, text=True, env=env)
        assert fit.stderr is not None
        for line in fit.stderr:  # the table's first iterate: the fit is under way
            if line.strip().startswith("1 "):
                break
        process.kill()
        process.wait(timeout=30)
        _, err = fit.communicate(timeout=120)
    finally:
        process.kill()
    assert fit.returncode == 1, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("ipower-cvx: store: s3://lost/log.parquet") and "unreachable" in last, err
