"""Fuzzing the loader and the command line with hypothesis: random schemas, dtypes, values,
folder layouts and flags. Every outcome must be a success or a typed error: exit 0, or exit 2
(bad input) or 1 (a solver's typed failure, documented) with exactly one ``ipower-cvx:`` line on
stderr and nothing written. An uncaught exception anywhere fails the test.

CI runs a small budget; ``python benchmarks/fuzz.py --examples N`` runs a longer one (it sets
``IPOWER_FUZZ_EXAMPLES``).
"""

from __future__ import annotations

import io
import os
import re
import tempfile
from collections import Counter
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ipower_cvx import IPowerError, LoggedData, cli, load_policy, policy_from_dict  # noqa: E402

EXAMPLES = int(os.environ.get("IPOWER_FUZZ_EXAMPLES", "40"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="IPOWER_FUZZ_EXAMPLES" not in
                os.environ, suppress_health_check=list(HealthCheck))

COLUMNS = ("x_0", "x_1", "rollout", "step", "action", "propensity", "log_propensity", "reward",
           "cost", "junk")
DTYPES = ("float64", "float32", "int64", "int32", "uint64", "bool", "string", "mixed")
#: floats a log may hold: ordinary, edge and hostile
FLOATS = st.one_of(st.floats(-3, 3), st.sampled_from(
    [0.0, -0.0, 1.0, 0.5, 1e-300, 1e150, 1e200, -1e308, float("nan"), float("inf")]))


def _floats(values: list[float], dtype: str) -> np.ndarray:
    with np.errstate(over="ignore"):  # 1e200 as float32 is inf: one more hostile value
        return np.array(values, dtype=dtype)


def _values(dtype: str, n: int):
    if dtype in ("float64", "float32"):
        return st.lists(FLOATS, min_size=n, max_size=n).map(lambda v: _floats(v, dtype))
    if dtype in ("int64", "int32"):
        info = np.iinfo(dtype)
        ints = st.one_of(st.integers(-2, 6), st.integers(int(info.min), int(info.max)))
        return st.lists(ints, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=dtype))
    if dtype == "uint64":
        ints = st.one_of(st.integers(0, 6), st.integers(0, 2**64 - 1))
        return st.lists(ints, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=np.uint64))
    if dtype == "bool":
        return st.lists(st.booleans(), min_size=n, max_size=n).map(np.array)
    if dtype == "string":
        return st.lists(st.text(max_size=4), min_size=n, max_size=n).map(
            lambda v: pd.array(v, dtype="string"))
    mixed = st.one_of(st.none(), st.integers(-2, 3), FLOATS, st.text(max_size=3))
    return st.lists(mixed, min_size=n, max_size=n).map(lambda v: pd.array(v, dtype=object))


#: clean values of each schema column, so that many drawn tables make it to the fit itself
CLEAN = {
    "rollout": st.integers(0, 3), "step": st.integers(0, 3), "action": st.integers(0, 2),
    "propensity": st.floats(0.05, 1.0), "log_propensity": st.floats(-3.0, 0.0),
}


@st.composite
def frames(draw, n=None):
    """A table: often one that could pass (the schema's columns, clean values), with hostile
    columns, dtypes and values mixed in."""
    n = draw(st.integers(1, 12)) if n is None else n
    names = draw(st.lists(st.sampled_from(COLUMNS), min_size=1, max_size=7, unique=True))
    if draw(st.integers(0, 3)):  # three times in four: the required columns are there
        names = list(dict.fromkeys(["x_0", "action", "propensity", "reward", *names]))
        if "log_propensity" in names and draw(st.booleans()):
            names.remove("log_propensity")
    columns = {}
    for name in names:
        if draw(st.integers(0, 4)):  # four columns in five are clean
            clean = CLEAN.get(name, st.floats(-3.0, 3.0))
            columns[name] = np.array(draw(st.lists(clean, min_size=n, max_size=n)))
        else:
            columns[name] = draw(_values(draw(st.sampled_from(DTYPES)), n))
    return pd.DataFrame(columns)


@st.composite
def clean_frames(draw):
    """A table that could pass whole: the schema's columns with clean values, actions 0 and 1
    (as integers or as whole floats), the propensity given once; the flags and the layout are
    then what is hostile."""
    n = draw(st.integers(2, 12))
    floats = st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n).map(np.array)
    frame = pd.DataFrame({"x_0": draw(floats), "x_1": draw(floats), "reward": draw(floats),
                          "cost": draw(floats).__abs__(),
                          "action": np.array(draw(st.lists(st.integers(0, 1), min_size=n,
                                                           max_size=n)))})
    if draw(st.booleans()):
        frame["action"] = frame["action"].astype(float)
    frame["propensity"] = draw(st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n))
    return frame


def _write(frame: pd.DataFrame, path: Path, partition: str | None = None) -> bool:
    import pyarrow as pa

    try:
        frame.to_parquet(path, index=False,
                         **({"partition_cols": [partition]} if partition else {}))
        return True
    except (pa.ArrowException, ValueError, TypeError, OverflowError, KeyError):
        return False  # a table Parquet cannot store is not the loader's to judge


@st.composite
def layouts(draw):
    """(how to lay the log out, its frames): one file, a folder of parts (whose second part
    may differ in columns or dtypes), a Hive-partitioned folder (by its rollout or step
    column: the key's values in the folder names), or bytes that are not Parquet."""
    kind = draw(st.sampled_from(("file", "file", "folder", "hive", "garbage")))
    first = draw(st.one_of(clean_frames(), clean_frames(), frames()))
    if kind == "hive":
        key = draw(st.sampled_from(("rollout", "step")))
        assume(key in first.columns and first[key].notna().all())
        return f"hive:{key}", [first]
    if kind != "folder":
        return kind, [first]
    second = first.sample(frac=1.0, random_state=0).reset_index(drop=True)
    if draw(st.booleans()):
        second = draw(frames(n=len(first)))
    return kind, [first, second]


FLAGS = st.fixed_dictionaries({
    "policy": st.sampled_from(("logistic", "softmax", "gaussian")),
    "stream": st.booleans(),
    "iterations": st.integers(1, 2),
    "extra": st.lists(st.sampled_from((
        ("--cap", "none"), ("--cap", "5"), ("--sigma", "0.7"), ("--n-actions", "3"),
        ("--features", "x_0"), ("--features", "x_0,x_1"), ("--features", "missing"),
        ("--no-intercept",), ("--cv", "0"), ("--baseline", "0.5"), ("--strategy", "model"),
        ("--budget-ratio", "0.9"), ("--cost-column", "junk"), ("--batch-rows", "3"),
        ("--l2", "0"), ("--min-ess", "1"), ("--features", "x_0,action"),
        ("--features", "x_0,reward"), ("--seed", "-1"), ("--seed", "18446744073709551616"),
        ("--holdout", "0.5"))), max_size=3, unique=True),
    "out": st.one_of(st.just("file"), st.just("file"),
                     st.sampled_from(("fifo", "link to fifo", "link to file"))),
})


def _cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    return code, err.getvalue()


#: (exit status, error class of the message) of every run, for benchmarks/fuzz.py to print
OUTCOMES: Counter = Counter()


def _assert_typed(code: int, err: str, argv: list[str]) -> None:
    lines = err.strip().splitlines()
    OUTCOMES[code, _kind(lines[-1]) if code and lines else "ok"] += 1
    assert code in (0, 1, 2), (code, argv, err)
    if code == 0:
        return
    assert "Traceback" not in err, (argv, err)
    assert len(lines) >= 1 and lines[-1].startswith("ipower-cvx"), (argv, err)
    if code == 1:  # the table of iterations may precede a solver's failure
        assert lines[-1].startswith("ipower-cvx: solver:"), (argv, err)
    else:
        errors = [l for l in lines if l.startswith("ipower-cvx")]
        assert len(errors) == 1, (argv, err)


#: per category, how its runs ended: "fit" (or "written") when they got through
REACHED: dict[str, Counter] = {}


def _reached(category: str, what: str) -> None:
    REACHED.setdefault(category, Counter())[what] += 1


def _share(category: str, what: str = "fit") -> float:
    counts = REACHED.get(category, Counter())
    return counts[what] / max(1, sum(counts.values()))


#: per category, the share of runs that must get through: well under what is seen (a tenth to
#: two thirds, as hypothesis' draws vary with what ran before in the process), well over none
AT_LEAST = {"fit": 0.05, "categorical": 0.1, "pooling": 0.1, "report": 0.1,
            "policy files": 0.1, "memory": 0.05, "python": 0.1, "store": 0.05}


def _run_and_check_share(case, category: str, what: str = "fit") -> None:
    REACHED.pop(category, None)
    case()
    assert _share(category, what) >= AT_LEAST[category], (category, dict(REACHED[category]))


def _kind(line: str) -> str:
    """The rule a message is about, without its numbers and paths: "column 'x': must be ..."."""
    text = re.sub(r"\S*/\S*", "<file>", line.removeprefix("ipower-cvx: "))
    if text.startswith("column '"):
        return ": ".join(part[:48] for part in text.split(": ")[:2])
    return " ".join(text.split()[:7])


@FUZZ
@given(layouts(), FLAGS)
def fit_case(layout, flags):
    kind, parts = layout
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        logs = folder / ("logs" if kind == "folder" or kind.startswith("hive") else "logs.parquet")
        if kind.startswith("hive"):
            assume(_write(parts[0], logs, partition=kind.split(":")[1]))
        elif kind == "garbage":
            logs.write_bytes(b"PAR1" + os.urandom(64) + b"PAR1")
        elif kind == "folder":
            logs.mkdir()
            for i, part in enumerate(parts):
                assume(_write(part, logs / f"part-{i}.parquet"))
        else:
            assume(_write(parts[0], logs))
        out = folder / "policy.json"
        if flags["out"] != "file":  # an output that is not a regular file must survive
            special = folder / "special"
            if "fifo" in flags["out"]:
                os.mkfifo(special)
            else:
                special.write_text("a regular file, written through its link\n")
            if flags["out"] == "fifo":
                special.rename(out)
            else:
                out.symlink_to(special)
        existing = folder / "keep.csv"
        existing.write_text("untouched\n")
        argv = ["fit", str(logs), "--policy", flags["policy"], "--iterations",
                str(flags["iterations"]), "--out", str(out)]
        argv += ["--stream"] if flags["stream"] else []
        for extra in flags["extra"]:
            argv += list(extra)
        before = sorted(p.name for p in folder.iterdir())
        code, err = _cli(argv)
        _assert_typed(code, err, argv)
        _reached("fit", "fit" if code == 0 else "refused")
        assert existing.read_text() == "untouched\n"
        if code == 2 and not flags["stream"]:  # one set of rules: streamed, the same line
            streamed, streamed_err = _cli([*argv, "--stream"])
            assert (streamed, streamed_err.strip().splitlines()[-1:]) == (
                code, err.strip().splitlines()[-1:]), (argv, err, streamed_err)
        if "fifo" in flags["out"]:
            assert code == 2 and "only a regular file is replaced" in err, (argv, err)
        if code != 0:
            assert sorted(p.name for p in folder.iterdir()) == before, (argv, err)
            return
        policy = load_policy(out)  # what was written is a whole, valid policy
        assert np.isfinite(policy.params).all()
        code, err = _cli(["evaluate", str(out), str(logs)])
        _assert_typed(code, err, ["evaluate"])


def test_fit_succeeds_or_fails_with_one_typed_line():
    # random tables are mostly refused; enough of them must reach the loop to test it
    _run_and_check_share(fit_case, "fit")


@FUZZ
@given(frames())
def test_the_loader_accepts_or_raises_a_typed_error(frame):
    try:
        data = LoggedData.from_frame(frame)
    except IPowerError as exc:
        assert str(exc).startswith("column '"), exc
        return
    # accepted: every row is kept once, finite, sorted by rollout
    assert data.n_steps == len(frame)
    assert sorted(data.source_rows.tolist()) == list(range(len(frame)))
    for values in (data.features, data.actions, data.log_propensities, data.rewards):
        assert np.isfinite(values).all()
    assert (np.diff(data.rollout_ids) > 0).all()


ACT_FLAGS = st.lists(st.sampled_from((
    ("--epsilon", "0.1"), ("--epsilon", "1"), ("--epsilon", "-0.5"), ("--epsilon", "nan"),
    ("--greedy",), ("--probabilities",), ("--batch-rows", "1"), ("--batch-rows", "0"),
    ("--seed", "7"), ("--seed", "-1"))), max_size=3, unique=True)


@FUZZ
@given(frames(), st.sampled_from(("softmax", "logistic", "gaussian")), ACT_FLAGS,
       st.integers(0, 3))
def test_act_succeeds_or_fails_with_one_typed_line(frame, family, flags, as_contexts):
    """Random contexts (the log's hostile columns, dtypes and values) for a policy over x_0:
    success writes one decision per row, a propensity in (0, 1] for the discrete families that
    is exp(log_propensity), every input column kept; anything else is one typed line and no
    output."""
    spec = {"family": family, "features": ["x_0"], "intercept": True,
            **({"theta": [[0.3, -0.2], [0.1, 0.4], [0.0, 0.0]], "n_actions": 3}
               if family == "softmax" else {"theta": [0.5, -0.1]}),
            **({"sigma": 0.7} if family == "gaussian" else {})}
    if as_contexts:  # three times in four: contexts, without the columns act writes
        frame = frame.drop(columns=["action", "propensity", "log_propensity"], errors="ignore")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        contexts, out = folder / "contexts.parquet", folder / "decisions.parquet"
        assume(_write(frame, contexts))
        policy_from_dict(spec).save(folder / "p.json")
        argv = ["act", str(folder / "p.json"), str(contexts), "--out", str(out),
                *[a for flag in flags for a in flag]]
        code, err = _cli(argv)
        _assert_typed(code, err, argv)
        if code != 0:
            assert not out.exists() and not list(folder.glob(".*tmp")), (argv, err)
            return
        decisions = pd.read_parquet(out)
        assert len(decisions) == len(frame) and list(decisions.columns[:frame.shape[1]]) == \
            list(frame.columns)
        logp = decisions["log_propensity"].to_numpy()
        np.testing.assert_allclose(decisions["propensity"], np.exp(logp), rtol=1e-12)
        if family != "gaussian":
            assert (logp <= 1e-12).all() and np.isfinite(logp).all(), (argv, decisions)
