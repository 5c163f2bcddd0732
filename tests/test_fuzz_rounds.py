"""Fuzzing the categories of the third and fourth hostile rounds with hypothesis: categorical
columns, pooled rounds, the report and the plot, policy files, the memory variable, the Python
API, and logs and outputs in object storage (a real moto server on 127.0.0.1). The promise is
test_fuzz.py's: a success, or one typed line, nothing written, no input replaced.

Each category also checks that enough of its runs get past the checks to a fit (or a written
report): a fuzz whose every run is refused at the door would test the door alone.
``python benchmarks/fuzz.py --examples 2000`` runs them with a larger budget.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import assume, given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ipower_cvx import IPower, IPowerError, LoggedData, Policy, evaluate, policy_from_dict  # noqa: E402
from test_fuzz import (FUZZ, _assert_typed, _cli, _reached, _run_and_check_share,  # noqa: E402
                       _write, frames)

def _clean_log(rows: int, seed: int, actions: int = 3) -> pd.DataFrame:
    """A log any family fits: x_0, x_1, actions 0..actions-1 logged uniformly, rewards 0/1."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(rows, 2))
    action = rng.integers(0, actions, rows)
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "action": action,
                         "propensity": np.full(rows, 1.0 / actions),
                         "reward": (rng.random(rows) < 0.3 + 0.2 * (action == 1)).astype(float),
                         "cost": rng.random(rows)})


# ------------------------------------------------------------------ categorical columns
LEVELS = st.one_of(
    st.lists(st.sampled_from(["a", "b", "c", "", " a", "é", "None"]), min_size=1),
    st.lists(st.integers(-3, 3), min_size=1),
    st.lists(st.booleans(), min_size=1),
    st.lists(st.one_of(st.none(), st.sampled_from(["a", "b"])), min_size=1),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1))
CATEGORICAL_FLAGS = st.lists(st.sampled_from((
    ("--categorical", "segment"), ("--categorical", "segment"), ("--categorical", "segment,x_0"),
    ("--categorical", "missing"), ("--features", "x_0,segment"), ("--features", "segment"),
    ("--hash-bits", "4"), ("--hash-bits", "0"), ("--hash-bits", "40"), ("--hash-bits", "-1"),
    ("--max-levels", "1"), ("--max-levels", "0"), ("--max-levels", "2"), ("--stream",),
    ("--holdout", "0.5"))), max_size=3, unique=True)


def categorical_case():
    @FUZZ
    @given(st.integers(6, 40), LEVELS, CATEGORICAL_FLAGS,
           st.sampled_from(("softmax", "logistic", "gaussian")), st.integers(0, 2**16))
    def case(rows, levels, flags, family, seed):
        log = _clean_log(rows, seed, 2 if family == "logistic" else 3)
        log["segment"] = pd.array((levels * rows)[:rows], dtype=object)
        with tempfile.TemporaryDirectory() as folder:
            folder = Path(folder)
            logs, out = folder / "logs.parquet", folder / "p.json"
            assume(_write(log, logs))
            argv = ["fit", str(logs), "--policy", family, "--iterations", "1", "--out", str(out),
                    *[a for flag in flags for a in flag]]
            if "--categorical" not in argv:
                argv += ["--categorical", "segment"]
            code, err = _cli(argv)
            _assert_typed(code, err, argv)
            _reached("categorical", "fit" if code == 0 else "refused")
            if code:
                assert not out.exists()
                return
            # acting on contexts with a level the fit never saw: decisions, or one line
            contexts = log[["x_0", "x_1", "segment"]].copy()
            contexts.loc[0, "segment"] = "a level never logged"
            assume(_write(contexts, folder / "contexts.parquet"))
            argv = ["act", str(out), str(folder / "contexts.parquet"), "--out",
                    str(folder / "d.parquet")]
            code, err = _cli(argv)
            _assert_typed(code, err, argv)
            if code == 0:
                assert len(pd.read_parquet(folder / "d.parquet")) == rows

    case()


def test_categorical_columns_fit_or_fail_in_one_line():
    _run_and_check_share(categorical_case, "categorical")


# ------------------------------------------------------------------ pooled rounds
LOGGERS = st.lists(st.sampled_from(("p0.json", "p1.json", "p0.json@greedy",
                                    "p1.json@epsilon=0.2", "p0.json@epsilon=x", "p0.json@bad",
                                    "missing.json", "other.json", "garbage.json",
                                    "p1.json@greedy@epsilon=0.5")), max_size=3)


def pooling_case():
    @FUZZ
    @given(st.integers(4, 40), st.one_of(st.lists(st.integers(-1, 3), min_size=1),
                                         st.lists(st.sampled_from([0, 1]), min_size=1)),
           st.sampled_from(("int64", "float64", "string", "clean")), LOGGERS,
           st.booleans(), st.integers(0, 2**16))
    def case(rows, rounds, dtype, loggers, json_out, seed):
        log = _clean_log(rows, seed)
        values = np.array((rounds * rows)[:rows])
        log["round"] = (values if dtype == "clean" else pd.array(values.astype(str))
                        if dtype == "string" else values.astype(dtype))
        with tempfile.TemporaryDirectory() as folder:
            folder = Path(folder)
            logs, out = folder / "logs.parquet", folder / "p.json"
            assume(_write(log, logs))
            softmax = {"family": "softmax", "features": ["x_0"], "intercept": True,
                       "n_actions": 3, "theta": [[0.3, 0.1], [0.0, -0.2], [0.1, 0.0]]}
            policy_from_dict(softmax).save(folder / "p0.json")
            policy_from_dict({**softmax, "theta": [[0.0, 0.0]] * 3}).save(folder / "p1.json")
            policy_from_dict({"family": "logistic", "features": ["x_9"], "intercept": True,
                              "theta": [0.1, 0.2]}).save(folder / "other.json")
            (folder / "garbage.json").write_text("{not json")
            argv = ["fit", str(logs), "--policy", "softmax", "--iterations", "1", "--out",
                    str(out), "--logger-column", "round"]
            if loggers:
                argv += ["--logger-policies", ",".join(str(folder / s) for s in loggers)]
            argv += ["--json"] if json_out else []
            code, err = _cli(argv)
            _assert_typed(code, err, argv)
            _reached("pooling", "fit" if code == 0 else "refused")
            if code:
                assert not out.exists()

    case()


def test_pooled_rounds_fit_or_fail_in_one_line():
    _run_and_check_share(pooling_case, "pooling")


# ------------------------------------------------------------------ the report and the plot
HISTORIES = st.one_of(
    st.just("fitted"), st.just("fitted"), st.just("fitted"), st.just(""), st.just("iteration,ips\n"), st.just("a,b\n1,2\n"),
    st.just("iteration,ips,ess,selected\n0,0.5,10,maybe\n"),
    st.just("iteration,ips,ess,selected_form\n0,0.5,10,sideways\n"),
    st.text(max_size=40))
REPORT_FLAGS = st.lists(st.sampled_from((
    ("--holdout", "0.5"), ("--holdout", "0"), ("--holdout", "1.5"), ("--holdout", "nan"),
    ("--seed", "3"), ("--seed", "-1"), ("--cap", "5"), ("--cap", "none"), ("--cap", "0"),
    ("--holdout-column", "x_0"), ("--holdout-column", "missing"), ("--holdout-column", "held"))),
    max_size=3, unique=True)


@pytest.fixture(scope="module")
def fitted_folder(tmp_path_factory):
    """A policy and its history, fitted once on a clean log."""
    folder = tmp_path_factory.mktemp("fitted")
    _clean_log(300, 0).to_parquet(folder / "train.parquet")
    code, err = _cli(["fit", str(folder / "train.parquet"), "--policy", "softmax",
                      "--iterations", "2", "--out", str(folder / "p.json")])
    assert code == 0, err
    return folder


def report_case(fitted: Path):
    pytest.importorskip("matplotlib")

    clean = st.integers(2, 60).map(lambda n: ("clean", n))

    @FUZZ
    @given(st.one_of(clean, clean, frames().map(lambda f: ("drawn", f))), REPORT_FLAGS, HISTORIES, st.booleans(), st.integers(0, 2**16))
    def case(log, flags, history, plot, seed):
        with tempfile.TemporaryDirectory() as folder:
            folder = Path(folder)
            kind, value = log
            frame = _clean_log(value, seed) if kind == "clean" else value
            if kind == "clean":
                frame["held"] = np.arange(value) % 2 == 0
            logs, out = folder / "logs.parquet", folder / "r.html"
            assume(_write(frame, logs))
            csv = fitted / "p.history.csv"
            if history != "fitted":
                csv = folder / "h.csv"
                csv.write_text(history)
            if plot:
                argv = ["plot", str(csv), "--out", str(folder / "h.png")]
                written = folder / "h.png"
            else:
                argv = ["report", str(fitted / "p.json"), str(logs), "--out", str(out),
                        *[a for flag in flags for a in flag]]
                argv += ["--history", str(csv)] if history != "" else []
                written = out
            code, err = _cli(argv)
            _assert_typed(code, err, argv)
            _reached("report", "written" if code == 0 else "refused")
            assert written.exists() == (code == 0), (argv, err)
            if code == 0 and not plot:
                page = out.read_text()
                assert page.index("<h2>Decision") < page.index("<h2>Estimates")

    case()


def test_the_report_and_plot_write_or_fail_in_one_line(fitted_folder):
    _run_and_check_share(lambda: report_case(fitted_folder), "report", "written")


# ------------------------------------------------------------------ policy files
def _hostile_number():
    return st.one_of(st.floats(-3, 3), st.sampled_from([1e308, -1e308, 1e-320, 0.0]),
                     st.just("1.0"), st.none(), st.booleans(), st.just([1.0]))


#: valid policy files over x_0, x_1, each of which the fuzz breaks in up to two fields
VALID_SPECS = (
    {"family": "softmax", "features": ["x_0", "x_1"], "intercept": True, "n_actions": 3,
     "theta": [[0.3, 0.1, 0.0], [0.0, -0.2, 0.1], [0.1, 0.0, 0.0]]},
    {"family": "logistic", "features": ["x_0", "x_1"], "intercept": True,
     "theta": [0.2, -0.1, 0.0]},
    {"family": "gaussian", "features": ["x_0", "x_1"], "intercept": False, "theta": [0.2, 0.1],
     "sigma": 0.5})
BROKEN_FIELDS = {
    "family": st.sampled_from(("softmax", "logistic", "gaussian", "poisson", 3, None)),
    "features": st.one_of(st.just(["x_0"]), st.just([]), st.just(["x_0", "x_0"]),
                          st.just("x_0"), st.just(["missing", "x_1"])),
    "intercept": st.one_of(st.booleans(), st.just("yes")),
    "theta": st.one_of(st.lists(_hostile_number(), max_size=3),
                       st.lists(st.lists(_hostile_number(), min_size=3, max_size=3),
                                max_size=3), _hostile_number()),
    "n_actions": st.one_of(st.integers(-1, 4), st.just(2.5)),
    "sigma": st.one_of(st.floats(-1, 2), st.just(float("inf"))),
    "deploy": st.sampled_from(("greedy", "stochastic", "sideways")),
    "format": st.sampled_from(("ipower_cvx.policy", "other")),
    "version": st.sampled_from((1, 2, "1")),
}


@st.composite
def policy_specs(draw):
    spec = dict(draw(st.sampled_from(VALID_SPECS)))
    for name in draw(st.lists(st.sampled_from(sorted(BROKEN_FIELDS)), max_size=2, unique=True)):
        if draw(st.integers(0, 4)):
            spec[name] = draw(BROKEN_FIELDS[name])
        else:
            spec.pop(name, None)
    return spec


FAMILIES = ("softmax", "logistic", "gaussian")


def policy_file_case():
    @FUZZ
    @given(policy_specs(), st.sampled_from(("evaluate", "act", "init")), st.integers(0, 2**16))
    def case(spec, command, seed):
        with tempfile.TemporaryDirectory() as folder:
            folder = Path(folder)
            family = spec.get("family") if spec.get("family") in FAMILIES else "softmax"
            log = _clean_log(20, seed, 2 if family == "logistic" else 3)
            if family == "gaussian":  # continuous actions, logged by N(0, 1)
                log["action"] = np.random.default_rng(seed).normal(size=20)
                log["propensity"] = np.exp(-log["action"] ** 2 / 2) / np.sqrt(2 * np.pi)
            if command == "act":  # contexts: without the columns act writes
                log = log.drop(columns=["action", "propensity"])
            log.to_parquet(folder / "logs.parquet")
            policy = folder / "p.json"
            policy.write_text(json.dumps(spec, allow_nan=True))
            out = folder / "out.parquet"
            argv = {"evaluate": ["evaluate", str(policy), str(folder / "logs.parquet")],
                    "act": ["act", str(policy), str(folder / "logs.parquet"), "--out", str(out)],
                    "init": ["fit", str(folder / "logs.parquet"), "--policy", family,
                             "--init", str(policy), "--iterations", "1"]}[command]
            code, err = _cli(argv)
            _assert_typed(code, err, argv)
            _reached("policy files", "fit" if code == 0 else "refused")
            if code:
                assert not out.exists()

    case()


def test_hostile_policy_files_are_read_or_refused_in_one_line():
    # most drawn files are refused; those that pass must be used without a traceback
    _run_and_check_share(policy_file_case, "policy files")


# ------------------------------------------------------------------ the memory variable
def memory_case(sample: Path):
    # valid amounts from a large space: hypothesis draws no example twice
    enough = st.one_of(st.integers(300_000_000, 10 ** 11).map(str),
                       st.floats(0.3, 64.0).map(lambda g: f"{g:.3f}G"),
                       st.integers(300, 90_000).map(lambda m: f"{m}M"))

    @FUZZ
    @given(st.one_of(enough, enough,
                     st.sampled_from(["1K", "0", "-5M", "nan", "inf", "10 M", "1e3", "", "1T",
                                      "3Q"]), st.text(max_size=6)),
           st.booleans())
    def case(value, stream):
        assume("\x00" not in value)
        old = os.environ.get("IPOWER_CVX_MEMORY")
        os.environ["IPOWER_CVX_MEMORY"] = value
        try:
            argv = ["fit", str(sample), "--policy", "softmax", "--iterations", "1",
                    *(["--stream"] if stream else [])]
            code, err = _cli(argv)
        finally:
            if old is None:
                os.environ.pop("IPOWER_CVX_MEMORY")
            else:
                os.environ["IPOWER_CVX_MEMORY"] = old
        _assert_typed(code, err, argv)
        _reached("memory", "fit" if code == 0 else "refused")

    case()


def test_the_memory_variable_is_taken_or_refused_in_one_line(sample_path):
    _run_and_check_share(lambda: memory_case(sample_path), "memory")


# ------------------------------------------------------------------ the Python API
HOSTILE_VALUES = st.one_of(st.integers(-3, 5), st.floats(allow_nan=True, allow_infinity=True),
                           st.sampled_from(["", "auto", "none", "2", "exact", "holdout", "last",
                                            "stochastic", "t", "ips"]),
                           st.none(), st.booleans(), st.just([1, 2]), st.just({"a": 1}))
#: the parameters and a value each may legitimately take, to mix with the hostile ones
PARAMETERS = {"iterations": 1, "cap": 5.0, "cv": 0.5, "l2": 1e-3, "tol": 1e-6, "sigma": 0.5,
              "n_actions": 3, "intercept": True, "strategy": "exact", "compress": False,
              "holdout": 0.5, "seed": 3, "select": "holdout", "deploy": "auto",
              "objective": "ips", "variance_penalty": 1.0, "min_ess": 2.0, "baseline": 0.1,
              "categorical": (), "max_levels": 10, "n_threads": 1, "safety": None,
              "stop_on_holdout": None, "hash_bits": None}


def python_api_case(data: LoggedData, policy: Policy):
    @FUZZ
    @given(st.sampled_from(("softmax", "logistic", "gaussian", "poisson", "")),
           st.dictionaries(st.sampled_from(sorted(PARAMETERS)),
                           st.one_of(st.just("legit"), HOSTILE_VALUES), max_size=4),
           st.sampled_from(("fit", "evaluate")))
    def case(family, drawn, call):
        params = {k: PARAMETERS[k] if v == "legit" else v for k, v in drawn.items()}
        params.setdefault("iterations", 1)
        try:
            if call == "fit":
                opt = IPower(family, **params).fit(data)
                assert np.isfinite(opt.policy_.params).all()
            else:
                cap = params.get("cap")
                est, _ = evaluate(policy, data, cap, params.get("holdout"),
                                  params.get("seed", 0))
                assert math.isfinite(est.ips) or est.n_rollouts == 0
        except IPowerError as exc:  # a typed refusal, in one line
            assert "\n" not in str(exc).strip(), exc
            _reached("python", "refused")
            return
        _reached("python", "fit")

    case()


def api_inputs() -> tuple[LoggedData, Policy]:
    """A clean log in memory and a policy fitted on it."""
    data = LoggedData.from_frame(_clean_log(60, 1))
    return data, IPower("softmax", iterations=1).fit(data).policy_


def test_the_python_api_fits_or_raises_a_typed_error():
    _run_and_check_share(lambda: python_api_case(*api_inputs()), "python")


# ------------------------------------------------------------------ object storage
KEYS = st.one_of(st.just("logs/bandit"), st.just("logs/bandit"), st.sampled_from([
                                  "logs/bandit", "logs/bandit/", "LOGS/bandit", "logs/12345",
                                  "logs/with space", "logs/é", "logs/a%20b", "missing/bandit",
                                  "logs/bandit/part-0.parquet", "logs//bandit", "logs/.hidden"]),
                 st.text(alphabet="abc019 %/._", min_size=1, max_size=8).map(
                     lambda t: "logs/" + t))
OUTS = st.sampled_from(["s3://logs/out/p.json", "s3://logs/out/", "S3://logs/bandit/p.json",
                        "s3://logs/bandit", "s3://missing/p.json", "s3://logs/out/p.json",
                        "s3://logs/12345.json", "local"])
STORE_OPTIONS = st.lists(st.sampled_from((
    ("--storage-option", "access_key=12345"), ("--storage-option", "secret_key=12345"),
    ("--storage-option", "region=us-east-1"), ("--storage-option", "connect_timeout=5"),
    ("--storage-option", "connect_timeout=soon"), ("--storage-option", "no_such_option=1"),
    ("--storage-option", "region"), ("--stream",), ("--holdout", "0.5"))),
    max_size=3, unique=True)


@pytest.fixture(scope="module")
def moto(tmp_path_factory):
    pytest.importorskip("moto")
    from stores import moto_server

    process, url = moto_server()
    yield url
    process.terminate()
    process.wait(timeout=30)


def store_case(url: str, sample: Path):
    import pyarrow.parquet as pq
    from pyarrow import fs

    from stores import store_environment

    s3 = fs.S3FileSystem(endpoint_override=url.split("://")[1], scheme="http",
                         allow_bucket_creation=True, access_key="testing",
                         secret_key="testing", region="us-east-1")
    s3.create_dir("logs")
    table = pq.read_table(sample).slice(0, 400)
    pq.write_table(table, "logs/bandit/part-0.parquet", filesystem=s3)
    pq.write_table(table, "logs/12345", filesystem=s3)

    def objects() -> dict:
        return {i.path: i.size for i in s3.get_file_info(fs.FileSelector("logs", recursive=True))
                if i.type == fs.FileType.File}

    before = objects()

    @FUZZ
    @given(KEYS, OUTS, st.one_of(st.just([]), st.just([]), STORE_OPTIONS),
           st.sampled_from(("fit", "evaluate", "act")))
    def case(key, out, options, command):
        with tempfile.TemporaryDirectory() as folder:
            local = Path(folder) / "p.json"
            target = str(local) if out == "local" else out
            flags = [a for flag in options for a in flag]
            if command == "fit":
                argv = ["fit", f"s3://{key}", "--policy", "softmax", "--iterations", "1",
                        "--out", target, *flags]
            else:
                policy_from_dict({"family": "softmax", "features": ["x_0", "x_1", "x_2", "x_3"],
                                  "intercept": True, "n_actions": 5,
                                  "theta": [[0.0] * 5] * 5}).save(local)
                argv = ([command, str(local), f"s3://{key}"] +
                        (["--out", target if out != "local" else str(local) + ".parquet"]
                         if command == "act" else []) +
                        [a for a in flags if a not in ("--stream", "--holdout", "0.5")])
            code, err = _cli(argv)
            _assert_typed_store(code, err, argv)
            _reached("store", "fit" if code == 0 else "refused")
            # no input was replaced or shadowed: the objects the log is made of are intact
            now = objects()
            assert {p: now.get(p) for p in before} == before, (argv, err)
            for extra in set(now) - set(before):  # what a run wrote goes before the next
                s3.delete_file(extra)

    old = {k: os.environ.get(k) for k in store_environment(url)}
    os.environ.update(store_environment(url), IPOWER_CVX_STORE_TIMEOUT="20")
    try:
        case()
    finally:
        for k, v in old.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        os.environ.pop("IPOWER_CVX_STORE_TIMEOUT", None)


def _assert_typed_store(code: int, err: str, argv: list[str]) -> None:
    """As test_fuzz's promise, with exit 1 for the store's own failures ("store:")."""
    lines = err.strip().splitlines()
    assert code in (0, 1, 2), (code, argv, err)
    if code == 0:
        return
    assert "Traceback" not in err, (argv, err)
    errors = [line for line in lines if line.startswith("ipower-cvx")]
    assert len(errors) == 1, (argv, err)
    if code == 1:
        assert errors[0].startswith(("ipower-cvx: store:", "ipower-cvx: solver:")), (argv, err)


def test_logs_and_outputs_in_a_store_succeed_or_fail_in_one_line(moto, sample_path):
    _run_and_check_share(lambda: store_case(moto, sample_path), "store")

