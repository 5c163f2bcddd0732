"""Logged decisions: the schema, its validation, Parquet in and out, and rollout offsets.

One row per step. A rollout is a group of steps sharing ``rollout``; without that column every
row is its own rollout (a contextual bandit). The table is validated once, on the way in, into a
frozen :class:`LoggedData`; nothing downstream checks it again.

This module never imports CVXPY: it is about data, not about optimisation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from . import _memory
from ._atomic import atomic_path
from .errors import LogReadError, LogValidationError, MemoryLimitError, first_line

#: (column, type, required, meaning): the schema, as ``ipower-cvx schema`` prints it.
SCHEMA: tuple[tuple[str, str, str, str], ...] = (
    ("rollout", "integer", "no", "groups steps into rollouts; absent: every row is its own rollout"),
    ("step", "integer", "no", "order inside a rollout (file order when absent)"),
    ("x_*", "float", "yes", "state / context features (or the columns named with --features)"),
    ("action", "integer or float", "yes", "the action taken"),
    ("propensity", "float", "yes*", "probability (density for continuous actions) of the action "
     "under the logging policy"),
    ("log_propensity", "float", "yes*", "its logarithm; give exactly one of the two"),
    ("reward", "float", "yes", "reward of the step; a rollout's return is the sum"),
    ("cost", "float", "no", "cost of the step, for budget constraints"),
)


def _first_bad(mask: np.ndarray, rows: np.ndarray | None = None) -> tuple[int, int]:
    """Number of True entries of ``mask`` and the smallest original row number among them
    (``rows``: each entry's row; None: the entries are the rows, in order)."""
    bad = np.flatnonzero(mask)
    if not bad.size:
        return 0, -1
    return int(bad.size), int(bad[0] if rows is None else rows[bad].min())


def _require(mask: np.ndarray, rows: np.ndarray | None, column: str, rule: str) -> None:
    """Raise a :class:`LogValidationError` if any entry of ``mask`` (True = offending) is set."""
    n_bad, first = _first_bad(mask, rows)
    if n_bad:
        raise LogValidationError(column, rule, n_bad, first)


def _numeric_column(frame: pd.DataFrame, column: str) -> np.ndarray:
    """The column as float64; a clear error names the first row that is not a finite number."""
    series = frame[column]
    rows = None  # the frame's rows, in order
    if pd.api.types.is_bool_dtype(series) or not pd.api.types.is_numeric_dtype(series):
        bad = pd.to_numeric(series, errors="coerce").isna().to_numpy() | series.map(
            lambda v: isinstance(v, bool)).to_numpy(dtype=bool)
        n_bad, first = _first_bad(bad, rows)
        raise LogValidationError(column, f"must be numeric, found dtype {series.dtype}",
                                 n_bad or len(series), first if n_bad else 0)
    if isinstance(series.dtype, np.dtype):  # plain numpy storage: NaN is NaN, no copy needed
        values = series.to_numpy(dtype=np.float64, copy=False)
    else:  # pandas' nullable types hold missing values apart
        values = series.to_numpy(dtype=np.float64, na_value=np.nan)
    _require(~np.isfinite(values), rows, column, "must be finite (no NaN, no inf)")
    return values


#: the largest magnitude of a feature, action, reward or cost: the bound's curvature and the
#: estimates' variances square these values, and float64 overflows past 1.8e308
MAX_MAGNITUDE = 1e150


def _bounded_column(frame: pd.DataFrame, column: str) -> np.ndarray:
    """A numeric column whose squares float64 can hold."""
    values = _numeric_column(frame, column)
    _require(np.abs(values) > MAX_MAGNITUDE, None, column,
             f"magnitude above {MAX_MAGNITUDE:g}: its square overflows float64 (rescale it)")
    return values


def _integer_column(frame: pd.DataFrame, column: str) -> np.ndarray:
    """The column as exact int64: integer storage is taken as it is (never through float64,
    which holds integers exactly only up to 2^53); whole floats are accepted up to 2^53."""
    series = frame[column]
    rows = None  # the frame's rows, in order
    if pd.api.types.is_integer_dtype(series) and not pd.api.types.is_bool_dtype(series):
        if series.isna().any():
            _require(series.isna().to_numpy(), rows, column, "must be a whole number (no missing)")
        if pd.api.types.is_unsigned_integer_dtype(series):
            values = series.to_numpy(dtype=np.uint64)
            _require(values > np.iinfo(np.int64).max, rows, column,
                     f"must be at most {np.iinfo(np.int64).max} (int64)")
        return series.to_numpy(dtype=np.int64)
    values = _numeric_column(frame, column)
    _require(values != np.round(values), rows, column, "must hold whole numbers")
    _require(np.abs(values) > 2.0**53, rows, column, "a float id above 2^53 cannot be held "
             "exactly: store the column as integers")
    return values.astype(np.int64)


def _marks(frame: pd.DataFrame, column: str, order: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The holdout column per rollout: booleans or 0/1, the same on every step of a rollout."""
    series = frame[column]
    rows = None  # the frame's rows, in order
    if pd.api.types.is_bool_dtype(series) and not series.isna().any():
        values = series.to_numpy(dtype=bool)
    else:
        numbers = _numeric_column(frame, column)
        _require((numbers != 0) & (numbers != 1), rows, column, "must be a boolean or 0/1")
        values = numbers == 1
    in_order = values[order]
    first = np.repeat(in_order[starts], np.diff(np.append(starts, len(order))))
    _require(in_order != first, order, column, "must be the same on every step of a rollout")
    return in_order[starts]


@dataclass(frozen=True, eq=False)
class LoggedData:
    """Validated logged decisions, sorted by (rollout, step).

    Build it with :meth:`from_parquet`, :meth:`from_frame` or :meth:`from_obp`, which validate;
    the constructor itself trusts its arguments.

    Attributes
    ----------
    features : ndarray of shape (n_steps, n_features)
        State or context features, one row per step.
    feature_names : tuple of str
        The names of the feature columns, in order.
    actions : ndarray of shape (n_steps,)
        The action taken at each step (float64; whole numbers for discrete actions).
    log_propensities : ndarray of shape (n_steps,)
        log p0(a | x) of the logging policy at each step.
    rewards : ndarray of shape (n_steps,)
    costs : ndarray of shape (n_steps,) or None
    rollout_ids : ndarray of shape (n_rollouts,)
        The ``rollout`` value of each rollout (0..N-1 when the column is absent).
    starts : ndarray of shape (n_rollouts,)
        Offset of each rollout's first step; rollout i spans ``starts[i]:starts[i+1]``.
    source_rows : ndarray of shape (n_steps,)
        The row each step came from in the input, for messages.
    marked : ndarray of shape (n_rollouts,) or None
        Whether each rollout is marked held out, when a holdout column was read.
    """

    features: np.ndarray
    feature_names: tuple[str, ...]
    actions: np.ndarray
    log_propensities: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray | None
    rollout_ids: np.ndarray
    starts: np.ndarray
    source_rows: np.ndarray
    #: per rollout, the value of the holdout column, when one was read (see trust.Split)
    marked: np.ndarray | None = None
    lengths: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        ends = np.append(self.starts[1:], self.n_steps)
        object.__setattr__(self, "lengths", (ends - self.starts).astype(np.int64))
        for name in ("features", "actions", "log_propensities", "rewards", "costs", "starts"):
            value = getattr(self, name)
            if value is not None:
                value.setflags(write=False)

    # ---------------------------------------------------------------- sizes and sums
    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_rollouts(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.features.shape[1])

    def rollout_sum(self, values: np.ndarray) -> np.ndarray:
        """Sum per-step values (shape (n_steps, ...)) over each rollout: shape (n_rollouts, ...)."""
        if self.n_rollouts == self.n_steps:  # a bandit log: each sum is its one step
            return values
        return np.add.reduceat(values, self.starts, axis=0)

    def per_step(self, values: np.ndarray) -> np.ndarray:
        """Broadcast per-rollout values (shape (n_rollouts,)) to the steps: shape (n_steps,)."""
        if self.n_rollouts == self.n_steps:  # a bandit log: one step per rollout
            return values
        return np.repeat(values, self.lengths)

    @property
    def returns(self) -> np.ndarray:
        """R_i = sum_t r_it, shape (n_rollouts,)."""
        return self.rollout_sum(self.rewards)

    @property
    def total_costs(self) -> np.ndarray | None:
        """S_i = sum_t s_it, shape (n_rollouts,), or None without a cost column."""
        return None if self.costs is None else self.rollout_sum(self.costs)

    @property
    def logging_loglik(self) -> np.ndarray:
        """l_0i = sum_t log p0_it, shape (n_rollouts,)."""
        return self.rollout_sum(self.log_propensities)

    def select(self, rollouts: np.ndarray) -> "LoggedData":
        """The rollouts where the boolean mask ``rollouts`` (shape (n_rollouts,)) is True."""
        rollouts = np.asarray(rollouts, dtype=bool)
        if rollouts.all():
            return self
        steps = np.repeat(rollouts, self.lengths)

        def take(v):
            return None if v is None else np.ascontiguousarray(v[steps])

        lengths = self.lengths[rollouts]
        return LoggedData(features=take(self.features), feature_names=self.feature_names,
                          actions=take(self.actions), log_propensities=take(self.log_propensities),
                          rewards=take(self.rewards), costs=take(self.costs),
                          rollout_ids=self.rollout_ids[rollouts],
                          starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
                          source_rows=self.source_rows[steps],
                          marked=None if self.marked is None else self.marked[rollouts])

    # ---------------------------------------------------------------- family checks
    def discrete_actions(self, n_actions: int | None = None) -> int:
        """Check that actions are discrete (0..K-1, propensities <= 1) and return K.

        ``n_actions`` None infers K = max action + 1 (at least 2).
        """
        a, rows = self.actions, self.source_rows
        _require(a != np.round(a), rows, "action", "must be a whole number for a discrete policy")
        _require(a < 0, rows, "action", "must be >= 0 for a discrete policy")
        k = max(int(a.max()) + 1, 2) if n_actions is None else int(n_actions)
        _require(a >= k, rows, "action", f"must be < n_actions = {k}")
        _require(self.log_propensities > 1e-12, rows, "propensity",
                 "must be <= 1 for discrete actions (it is a probability)")
        return k

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_frame(cls, frame: pd.DataFrame, features: Sequence[str] | None = None,
                   cost_column: str | None = "cost",
                   holdout_column: str | None = None) -> "LoggedData":
        """Validate a table in the schema (see :data:`SCHEMA`) into :class:`LoggedData`.

        Parameters
        ----------
        frame : DataFrame, one row per step
        features : list of str, optional
            Feature columns; by default every column whose name starts with ``x_``.
        cost_column : str or None
            The cost column, used when present; a named column other than ``cost`` must exist.
        holdout_column : str or None
            A boolean or 0/1 column marking held-out rollouts, constant within a rollout
            (kept as :attr:`marked`).
        """
        if len(frame) == 0:
            raise LogValidationError("*", "the logs are empty: at least one row is needed")
        columns = list(frame.columns)
        for required in ("action", "reward"):
            if required not in columns:
                raise LogValidationError(required, "required column is missing")
        has_p, has_logp = "propensity" in columns, "log_propensity" in columns
        if not (has_p or has_logp):
            raise LogValidationError("propensity", "required column is missing (or give log_propensity)")
        if has_p and has_logp:
            raise LogValidationError("propensity", "give propensity or log_propensity, not both")
        if features is None:
            features = [c for c in columns if isinstance(c, str) and c.startswith("x_")]
            if not features:
                raise LogValidationError("x_*", "no feature columns: name them x_0, x_1, ... "
                                         "or pass features=[...] (--features on the command line)")
        else:
            features = list(features)
            if not features:
                raise LogValidationError("features", "at least one feature column is needed")
            for name in features:
                if name not in columns:
                    raise LogValidationError(name, "feature column named in features is missing")
            if len(set(features)) != len(features):
                raise LogValidationError("features", "a feature column is named twice")
        if cost_column is not None and cost_column != "cost" and cost_column not in columns:
            raise LogValidationError(cost_column, "cost column is missing")
        if holdout_column is not None and holdout_column not in columns:
            raise LogValidationError(holdout_column, "holdout column is missing")

        rows = np.arange(len(frame))
        x = np.column_stack([_bounded_column(frame, name) for name in features])
        actions = _bounded_column(frame, "action")
        rewards = _bounded_column(frame, "reward")
        if has_p:
            p = _numeric_column(frame, "propensity")
            _require(p <= 0, rows, "propensity", "must be > 0 (an action the logging policy "
                     "could not take cannot be reweighted)")
            logp = np.log(p)
        else:
            logp = _numeric_column(frame, "log_propensity")
        costs = (_bounded_column(frame, cost_column)
                 if cost_column is not None and cost_column in columns else None)

        if "rollout" in columns:
            rollout = _integer_column(frame, "rollout")
            step = _integer_column(frame, "step") if "step" in columns else rows
            order = np.lexsort((step, rollout))
            r_sorted, s_sorted = rollout[order], step[order]
            same = (r_sorted[1:] == r_sorted[:-1]) & (s_sorted[1:] == s_sorted[:-1])
            if same.any():
                dup_rows = np.sort(np.concatenate([order[1:][same], order[:-1][same]]))
                raise LogValidationError("step", "each (rollout, step) pair must appear once",
                                         int(same.sum()), int(dup_rows[0]))
            starts = np.flatnonzero(np.r_[True, r_sorted[1:] != r_sorted[:-1]])
            rollout_ids = r_sorted[starts]
        else:
            order = rows
            starts = rows.copy()
            rollout_ids = rows.copy()

        identity = bool((order[1:] > order[:-1]).all())  # already in order: no copies

        def take(v: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(v if identity else v[order])

        marked = None
        if holdout_column is not None:
            marked = _marks(frame, holdout_column, order, starts)
        return cls(features=take(x), feature_names=tuple(features),
                   actions=take(actions), log_propensities=take(logp), rewards=take(rewards),
                   costs=None if costs is None else take(costs), rollout_ids=rollout_ids, starts=starts.astype(np.int64),
                   source_rows=order.astype(np.int64), marked=marked)

    @classmethod
    def from_parquet(cls, path: str | os.PathLike, features: Sequence[str] | None = None,
                     cost_column: str | None = "cost",
                     holdout_column: str | None = None) -> "LoggedData":
        """Read and validate a Parquet file (or directory of Parquet files) in the schema."""
        path = Path(path)
        parts = parquet_parts(path)
        rows, columns = parts.rows, schema_columns(parts.schema.names, features, cost_column,
                                                   holdout_column)
        needed = rows * len(columns) * 8 * IN_MEMORY_FACTOR
        available = _memory.available_bytes()
        if needed > available:
            raise MemoryLimitError(
                f"{path}: {rows:,} rows x {len(columns)} columns held in memory for a fit",
                needed, available, "stream it (--stream on the command line, "
                "ParquetStream(path) in Python): memory then follows the batch size")
        table = parts.read(columns)
        # arrow's buffers are released column by column as pandas takes them over
        frame = table.to_pandas(split_blocks=True, self_destruct=True)
        del table
        return cls.from_frame(frame, features=features, cost_column=cost_column,
                              holdout_column=holdout_column)

    @classmethod
    def from_obp(cls, bandit_feedback: Mapping[str, Any]) -> "LoggedData":
        """Read Open Bandit Pipeline's ``bandit_feedback`` dict (one row per round).

        Uses ``context`` as features, ``action``, ``pscore`` as the propensity and ``reward``.
        Only ``len_list = 1`` is supported: a ``position`` with several values is an error.
        """
        for key in ("context", "action", "reward", "pscore"):
            if key not in bandit_feedback or bandit_feedback[key] is None:
                raise LogValidationError(key, "bandit_feedback has no such entry")
        position = bandit_feedback.get("position")
        if position is not None and np.unique(np.asarray(position)).size > 1:
            raise LogValidationError("position", "several slate positions: only len_list = 1 is supported")
        context = np.asarray(bandit_feedback["context"], dtype=np.float64)
        if context.ndim == 1:
            context = context[:, None]
        frame = pd.DataFrame(context, columns=[f"x_{j}" for j in range(context.shape[1])])
        frame["action"] = np.asarray(bandit_feedback["action"])
        frame["propensity"] = np.asarray(bandit_feedback["pscore"], dtype=np.float64)
        frame["reward"] = np.asarray(bandit_feedback["reward"], dtype=np.float64)
        return cls.from_frame(frame)

    # ---------------------------------------------------------------- output
    def to_frame(self) -> pd.DataFrame:
        """The data as a table in the schema (propensities as ``log_propensity``)."""
        frame = pd.DataFrame(self.features, columns=list(self.feature_names))
        frame.insert(0, "rollout", self.per_step(self.rollout_ids))
        frame.insert(1, "step", np.arange(self.n_steps) - self.per_step(self.starts))
        frame["action"] = self.actions
        frame["log_propensity"] = self.log_propensities
        frame["reward"] = self.rewards
        if self.costs is not None:
            frame["cost"] = self.costs
        return frame

    def to_parquet(self, path: str | os.PathLike) -> None:
        """Write the data in the schema, atomically."""
        write_parquet(self.to_frame(), path)


#: peak bytes of an in-memory fit per 8-byte value of the log's schema columns: the Arrow
#: table, its pandas frame, the validated arrays, the design matrix kept between passes and a
#: pass's temporaries (measured: benchmarks/scale.py, peak RSS of the fit from the file)
IN_MEMORY_FACTOR = 8


def schema_columns(names: Sequence[str], features: Sequence[str] | None,
                   cost_column: str | None, holdout_column: str | None = None) -> list[str]:
    """The columns of a table with these ``names`` that the schema reads, in table order: the
    features (the x_* columns by default), the cost and holdout columns and the schema's own."""
    wanted = {"rollout", "step", "action", "propensity", "log_propensity", "reward"}
    wanted |= {c for c in (cost_column, holdout_column) if c is not None}
    if features is None:
        wanted |= {c for c in names if c.startswith("x_")}
    else:
        wanted |= set(features)
    return [c for c in names if c in wanted]


@dataclass(frozen=True)
class ParquetParts:
    """The files of a Parquet log (one file, or a folder of parts), checked to agree."""

    files: tuple[str, ...]
    #: the schema every part shares (names and types)
    schema: Any
    rows: int

    def read(self, columns: Sequence[str]):
        """The whole log's ``columns`` as one Arrow table."""
        import pyarrow as pa
        import pyarrow.dataset as ds

        try:
            return ds.dataset(list(self.files), schema=self.schema,
                              format="parquet").to_table(columns=list(columns))
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(self.files[0] if len(self.files) == 1 else Path(self.files[0]).parent,
                             exc) from None


def _part_files(path: Path) -> list[Path]:
    """A file, or a folder's files in name order (like pyarrow, names starting with '.' or
    '_' are skipped: Spark's _SUCCESS, hidden files)."""
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.is_file() and not any(
        part.startswith((".", "_")) for part in p.relative_to(path).parts))


def parquet_parts(path: str | os.PathLike) -> ParquetParts:
    """Open a Parquet file or folder from its footers alone: every part must be readable, name
    each column once, and agree with the first part in names and types (the same rules in
    memory, streamed and on Dask); an error names the file(s) and the column."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise LogReadError(f"{path}: no such file")
    files = _part_files(path)
    if not files:
        raise LogReadError(f"{path}: a folder with no Parquet file in it")
    first_schema, first_file, rows = None, None, 0
    for file in files:
        try:
            meta = pq.read_metadata(file)
            schema = meta.schema.to_arrow_schema()
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(file, exc) from None
        names = schema.names
        if len(set(names)) != len(names):
            twice = next(n for i, n in enumerate(names) if n in names[:i])
            raise LogValidationError(twice, f"appears twice in {file}: every column needs a "
                                     "name of its own")
        rows += meta.num_rows
        if first_schema is None:
            first_schema, first_file = schema, file
            continue
        for name in dict.fromkeys(first_schema.names + names):
            if name not in names or name not in first_schema.names:
                has, lacks = (first_file, file) if name not in names else (file, first_file)
                raise LogValidationError(name, f"in {has} but not in {lacks}: the parts of a "
                                         "folder must have the same columns")
            a, b = first_schema.field(name).type, schema.field(name).type
            if a != b:
                raise LogValidationError(name, f"{file} stores it as {b}, {first_file} as {a}: "
                                         "the parts of a folder must agree in types")
    return ParquetParts(files=tuple(str(f) for f in files), schema=first_schema, rows=rows)


def unreadable(path: str | os.PathLike, exc: BaseException) -> LogReadError:
    """The one-line error for a file pyarrow cannot read: the file, and the first line of
    pyarrow's reason (its messages run over several lines, and may hold a whole schema)."""
    reason = first_line(exc)
    if len(reason) > 200:
        reason = reason[:200] + "..."
    return LogReadError(f"{path}: not a readable Parquet file ({reason})")


def write_parquet(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``frame`` to ``path`` atomically: never half-written."""
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)
