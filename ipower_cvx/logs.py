"""Logged decisions: the schema, its validation, Parquet in and out, and rollout offsets.

One row per step. A rollout is a group of steps sharing ``rollout``; without that column every
row is its own rollout (a contextual bandit). The table is validated once, on the way in, into a
frozen :class:`LoggedData`; nothing downstream checks it again.

This module never imports CVXPY: it is about data, not about optimisation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from collections.abc import Mapping
from typing import Any
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

from . import _memory, _threads
from ._atomic import atomic_path
from .errors import LogValidationError, MemoryLimitError
from .features import (Encoding, Features, element, expand_lists, is_sparse, levels_in,
                       note_unseen, present, raw_columns, stored_columns)
from .storage import parquet_parts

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


def _numeric_column(frame: Mapping[str, Any], column: str,
                    limit: float = np.inf) -> np.ndarray:
    """The column as float64: a clear error names the first row that is not a finite number,
    or (``limit``) whose magnitude exceeds it. A column read from Arrow as plain numbers comes
    as a numpy array and is taken as it is; pandas' types (nullable, objects) are handled."""
    series = frame.floats(column) if isinstance(frame, _ArrowColumns) else frame[column]
    rows = None  # the frame's rows, in order
    if isinstance(series, np.ndarray) and series.dtype.kind in "iuf":
        values = series.astype(np.float64, copy=False)
    elif pd.api.types.is_bool_dtype(series) or not pd.api.types.is_numeric_dtype(series):
        # the rows named are those that hold no number (a column of numbers written as text
        # because of one word: that word's row); where every value would parse, the type
        # alone breaks the rule and no row is named, so that pieces add up as the whole does
        bad = pd.to_numeric(series, errors="coerce").isna().to_numpy() | series.map(
            lambda v: isinstance(v, bool)).to_numpy(dtype=bool)
        n_bad, first = _first_bad(bad, rows) if bad.any() else (0, None)
        raise LogValidationError(column, f"must be numeric, found dtype {series.dtype}",
                                 n_bad, first)
    elif isinstance(series.dtype, np.dtype):  # plain numpy storage: NaN is NaN, no copy needed
        values = series.to_numpy(dtype=np.float64, copy=False)
    else:  # pandas' nullable types hold missing values apart
        values = series.to_numpy(dtype=np.float64, na_value=np.nan)
    if not _within(values, limit):  # the offending rows are looked for only then
        _require(~np.isfinite(values), rows, column, "must be finite (no NaN, no inf)")
        _require(np.abs(values) > limit, rows, column, f"magnitude above {limit:g}: its square "
                 "overflows float64 (rescale it)")
    return values


def _within(values: np.ndarray, limit: float = np.inf) -> bool:
    """Whether every value is finite and at most ``limit`` in magnitude: two reductions decide
    (NaN propagates through min and max)."""
    if not values.size:
        return True
    low, high = float(values.min()), float(values.max())
    return bool(-limit <= low and high <= limit and np.isfinite(low) and np.isfinite(high))


#: the largest magnitude of a feature, action, reward or cost: the bound's curvature and the
#: estimates' variances square these values, and float64 overflows past 1.8e308
MAX_MAGNITUDE = 1e150


def _bounded_column(frame: Mapping[str, Any], column: str) -> np.ndarray:
    """A numeric column whose squares float64 can hold."""
    return _numeric_column(frame, column, MAX_MAGNITUDE)


def _integer_column(frame: Mapping[str, Any], column: str) -> np.ndarray:
    """The column as exact int64: integer storage is taken as it is (never through float64,
    which holds integers exactly only up to 2^53); whole floats are accepted up to 2^53."""
    series = frame[column]
    rows = None  # the frame's rows, in order
    if isinstance(series, np.ndarray) and series.dtype.kind in "iu":  # read from Arrow
        if series.dtype.kind == "u" and series.size and series.max() > np.iinfo(np.int64).max:
            _require(series > np.iinfo(np.int64).max, rows, column,
                     f"must be at most {np.iinfo(np.int64).max} (int64)")
        return series.astype(np.int64, copy=False)
    if (not isinstance(series, np.ndarray) and pd.api.types.is_integer_dtype(series)
            and not pd.api.types.is_bool_dtype(series)):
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


def _rounds(frame: Mapping[str, Any], column: str, order: np.ndarray, starts: np.ndarray
            ) -> np.ndarray:
    """The logger column per rollout: the round (0, 1, ...) that logged it, the same on every
    step of a rollout."""
    values = _integer_column(frame, column)
    _require(values < 0, None, column, "must be a round number >= 0")
    in_order = values[order]
    first = np.repeat(in_order[starts], np.diff(np.append(starts, len(order))))
    _require(in_order != first, order, column, "must be the same on every step of a rollout")
    return in_order[starts]


class _ArrowColumns(Mapping):
    """An Arrow table's columns for validation: plain integers and floats without missing
    values as numpy arrays (converted when asked for, so in the thread that checks them; a
    single chunk without a copy), every other column as the pandas Series that
    ``table.to_pandas()`` gives (its types, missing values and objects then judged by the
    same rules as a frame's)."""

    def __init__(self, table: Any, raw: Sequence[str] = ()):
        import pyarrow as pa

        def plain(column) -> bool:
            kind = column.type
            return column.null_count == 0 and (pa.types.is_integer(kind)
                                               or pa.types.is_floating(kind))

        self._table = table
        # categorical columns (``raw``) stay in Arrow: their encoding reads them there
        others = [name for name in table.column_names
                  if name not in raw and not plain(table.column(name))]
        self._series = dict(table.select(others).to_pandas().items()) if others else {}

    def raw(self, name: str) -> Any:
        """The column as Arrow holds it."""
        return self._table.column(name)

    def __getitem__(self, name: str) -> Any:
        if name in self._series:
            return self._series[name]
        return self._table.column(name).to_numpy()

    def floats(self, name: str) -> Any:
        """A column of plain numbers as one new float64 array, its chunks cast and copied
        straight into it; any other column as its Series."""
        pieces = self.pieces(name)
        return self._series[name] if pieces is None else np.concatenate(pieces, dtype=np.float64)

    def pieces(self, name: str) -> list[np.ndarray] | None:
        """A column of plain numbers as its chunks, each without a copy (None: not plain)."""
        if name in self._series:
            return None
        column = self._table.column(name)  # a table's is chunked, a record batch's is not
        return [chunk.to_numpy() for chunk in getattr(column, "chunks", [column])]

    def __iter__(self):
        return iter(self._table.column_names)

    def __len__(self) -> int:
        return self._table.num_columns


#: rows sampled to tell a column that may hold no repeat (a continuous feature) from one that
#: surely does (a category, an action)
_SAMPLE_ROWS = 4096


def _no_repeated_value(columns: Iterable[np.ndarray]) -> bool | None:
    """True when one of the (one-dimensional) ``columns`` holds no value twice. It sorts the
    first column whose sample of rows has no repeat: False when that one repeats after all,
    None when no column's sample is free of repeats."""
    for values in columns:
        sample = values[::max(1, values.size // _SAMPLE_ROWS)]
        if np.unique(sample).size < sample.size:
            continue
        ordered = np.sort(values)
        return bool((ordered[1:] != ordered[:-1]).all())
    return None


def _feature_into(frame: Mapping[str, Any], name: str, out: np.ndarray) -> None:
    """Check a feature column like :func:`_bounded_column` and write it into ``out`` (a
    column of the design matrix), from the pieces Arrow holds it in: no other copy."""
    pieces = frame.pieces(name) if isinstance(frame, _ArrowColumns) else None
    if pieces is None or not all(_within(piece, MAX_MAGNITUDE) for piece in pieces):
        pieces = [_bounded_column(frame, name)]  # a broken rule is found, and named, here
    np.concatenate(pieces, out=out)


#: the columns a feature may never be: what the logging policy did and what came of it, or
#: which rollout and step a row is (docs/errors.md)
OUTCOME_COLUMNS = ("action", "reward", "propensity", "log_propensity", "rollout", "step")


@dataclass(frozen=True)
class _SchemaNames:
    """The columns a table gives the schema: the features, the cost columns present, and
    whether propensities and log propensities are logged (one of them at least)."""

    features: tuple[str, ...]
    costs: tuple[str, ...]
    has_p: bool
    has_logp: bool


def schema_names(columns: list, n_rows: int, features: Sequence[str] | Features | None,
                  cost_column: str | Sequence[str] | None, holdout_column: str | None,
                  logger_column: str | None = None) -> _SchemaNames:
    """The table's names checked against the schema, before any value is read (``features``
    a :class:`~ipower_cvx.features.Features`: its raw columns are checked, its names kept)."""
    if n_rows == 0:
        raise LogValidationError("*", "the logs are empty: at least one row is needed")
    for required in ("action", "reward"):
        if required not in columns:
            raise LogValidationError(required, "required column is missing")
    has_p, has_logp = "propensity" in columns, "log_propensity" in columns
    if not (has_p or has_logp):
        raise LogValidationError("propensity", "required column is missing (or give log_propensity)")
    design_names = features if isinstance(features, Features) else None
    if features is None:
        features = [c for c in columns if isinstance(c, str) and c.startswith("x_")]
        if not features:
            raise LogValidationError("x_*", "no feature columns: name them x_0, x_1, ... "
                                     "or pass features=[...] (--features on the command line)")
    else:
        features = list(raw_columns(features))
        if not features and design_names is None:
            raise LogValidationError("features", "at least one feature column is needed")
        for name in features:
            if not present(name, columns):
                raise LogValidationError(name, "feature column named in features is missing")
        if len(set(features)) != len(features):
            raise LogValidationError("features", "a feature column is named twice")
    costs = present_costs(cost_column, columns)
    if holdout_column is not None and holdout_column not in columns:
        raise LogValidationError(holdout_column, "holdout column is missing")
    if logger_column is not None and logger_column not in columns:
        raise LogValidationError(logger_column, "logger column is missing")
    outcome = set(OUTCOME_COLUMNS) | set(costs) | {c for c in (holdout_column, logger_column) if c}
    for name in features:
        if name in outcome:
            raise LogValidationError(name, "names an outcome of the decision, not its context: "
                                     "a policy cannot take it as a feature (it would leak "
                                     "the outcome into the estimate)")
    if design_names is not None:
        return _SchemaNames(design_names, costs, has_p, has_logp)
    return _SchemaNames(tuple(features), costs, has_p, has_logp)


def _read_columns(frame: Mapping[str, Any], n_rows: int, names: _SchemaNames,
                  tell_repeats: bool) -> tuple:
    """Each column converted and checked on its own, side by side: (design, actions, rewards,
    log propensities, costs or None, whether no step repeats or None when not told, the rows
    with a categorical level the encoding has not seen)."""

    def log_propensities() -> np.ndarray:
        if names.has_logp:
            logp = _numeric_column(frame, "log_propensity")
            if names.has_p:  # both, as ``act`` writes them: the logarithm is read, and checked
                p = _numeric_column(frame, "propensity")
                with np.errstate(over="ignore"):
                    off = ~np.isclose(p, np.exp(logp), rtol=1e-6, atol=0.0)
                if off.any():
                    _require(off, None, "propensity", "must equal exp(log_propensity) where both "
                             "are given (within 1e-6, relative)")
            return logp
        p = _numeric_column(frame, "propensity")
        if not p.min() > 0:
            _require(p <= 0, None, "propensity", "must be > 0 (an action the logging "
                     "policy could not take cannot be reweighted)")
        # read from Arrow, p is a new array of ours: its logarithm is taken in place (a
        # frame's values are the caller's, never written)
        ours = isinstance(frame, _ArrowColumns) and p.flags.writeable
        return np.log(p, out=p if ours else None)

    # the features are written straight into the design matrix of a policy with an intercept
    # (features, then ones), column-major so that each is one contiguous copy, and every pass
    # then reads it without a copy. Results are read in the schema's order below, so the
    # first broken rule in it is the one reported.
    encoded = names.features if isinstance(names.features, Features) else None
    numeric = names.features if encoded is None else encoded.numeric
    raw = [] if encoded is None else [_raw(frame, name) for name in encoded.categorical]
    sparse: Any = None  # (CSR matrix, its numeric columns' view, unseen) or the broken rule
    if encoded is not None and encoded.sparse:
        # the CSR matrix first: the numeric columns are written straight into its values
        try:
            sparse = encoded.sparse_design(raw)
        except LogValidationError as exc:  # raised after the numeric columns' own rules
            sparse = exc
    design = (np.empty((n_rows, len(names.features) + 1), order="F") if sparse is None
              else np.empty((n_rows, len(numeric))) if isinstance(sparse, Exception)
              else sparse[1])
    with _threads.Tasks(n_rows) as tasks:
        # the longest path first: the log propensities and the actions feed the sort that
        # tells whether steps repeat (for compress), which runs while the features are
        # written (its columns in LoggedData.distinct_steps' order)
        logp_task = tasks.submit(log_propensities)
        action_task = tasks.submit(_bounded_column, frame, "action")
        later = [tasks.submit(_bounded_column, frame, "reward")]
        later += [tasks.submit(_bounded_column, frame, name) for name in names.costs]
        distinct = tasks.submit(lambda: _no_repeated_value(
            task.result() for task in [logp_task, action_task] + later)
        ) if tell_repeats else None
        feature_tasks = [tasks.submit(_feature_into, frame, name, design[:, j])
                         for j, name in enumerate(numeric)]
        encode_task = None if encoded is None or sparse is not None else tasks.submit(
            encoded.encode, raw, design[:, len(numeric):len(encoded)])  # after the numeric part
        if sparse is None:
            design[:, -1] = 1.0
        column_tasks = [action_task, later[0], logp_task] + later[1:]
        for feature in feature_tasks:
            feature.result()
        unseen = 0 if encode_task is None else encode_task.result()
        if isinstance(sparse, Exception):
            raise sparse
        if sparse is not None:
            design, unseen = sparse[0], sparse[2]
        for task in column_tasks:
            task.result()
        actions, rewards, logp = (task.result() for task in column_tasks[:3])
        costs = (np.column_stack([task.result() for task in column_tasks[3:]])
                 if names.costs else None)
        found = distinct.result() if distinct is not None else None
    return design, actions, rewards, logp, costs, found, unseen


def _raw(frame: Mapping[str, Any], name: str) -> Any:
    """A column as its source holds it: Arrow's, or the frame's Series."""
    return frame.raw(name) if isinstance(frame, _ArrowColumns) else frame[name]


def _resolved(encoding: Encoding, frame: Mapping[str, Any], columns: list) -> Features:
    """The features an encoding asks for, its levels learned from the whole table."""
    for name in encoding.categorical:
        if name not in columns:
            raise LogValidationError(name, "categorical column is missing")
    levels = None
    if encoding.needs_levels:
        levels = levels_in(encoding, {name: _raw(frame, name) for name in encoding.categorical})
    return encoding.resolved(columns, levels)


def _check_design_memory(n_rows: int, features: Sequence[str]) -> None:
    """A dense design of this many columns fits in memory (a one-hot encoding's may not)."""
    if not isinstance(features, Features):
        return
    available = _memory.available_bytes()
    if features.sparse:  # 12 bytes a non-zero, and the columns' codes while it is built
        needed = 24 * n_rows * (len(features.numeric) + len(features.categorical) + 1)
        what = f"a sparse design of {n_rows:,} rows"
    else:
        needed = 8 * n_rows * (len(features) + 1)
        what = f"a dense design of {n_rows:,} rows x {len(features):,} columns"
    if needed > available:
        raise MemoryLimitError(what, needed, available, "hash the categorical columns into "
                               "fewer buckets (--hash-bits), or stream the log with fewer "
                               "--batch-rows")


def _sharing(kind: Any, shape: tuple[int, int], data: np.ndarray, indices: np.ndarray,
             indptr: np.ndarray) -> Any:
    """A compressed sparse matrix over these arrays, no copy: scipy's constructor copies an
    array that is a view of a much larger one, so they are set on an empty matrix."""
    matrix = kind(shape, dtype=data.dtype)
    matrix.indptr, matrix.indices, matrix.data = indptr, indices, data
    return matrix


def _row_view(matrix: Any, rows: slice) -> Any:
    """Rows ``rows`` (a slice of step 1) of a CSR matrix, sharing its values and column
    indices (scipy's own row slice copies them), and so does its transpose."""
    start, stop, _ = rows.indices(matrix.shape[0])
    stop = max(stop, start)
    begin, end = matrix.indptr[start], matrix.indptr[stop]
    return _sharing(_row_view_class(), (stop - start, matrix.shape[1]), matrix.data[begin:end],
                    matrix.indices[begin:end], matrix.indptr[start:stop + 1] - begin)


@lru_cache(maxsize=1)
def _row_view_class() -> Any:
    from scipy import sparse  # (on first use: act never needs it)

    class RowView(sparse.csr_array):
        """CSR rows over a larger matrix's arrays, whose transpose (each ``phi.T @ v`` of a
        pass) shares them too."""

        def transpose(self, axes=None, copy=False):
            if axes is not None or copy:
                return super().transpose(axes=axes, copy=copy)
            return _sharing(sparse.csc_array, self.shape[::-1], self.data, self.indices,
                            self.indptr)

    return RowView


def _rollout_order(frame: Mapping[str, Any], columns: list, rows: np.ndarray,
                   refuse: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the input rows in (rollout, step) order, each rollout's first position, its id);
    without a rollout column every row is its own rollout, in order (one read-only vector
    serves all three)."""
    if "rollout" not in columns:
        return rows, rows, rows
    rollout = _integer_column(frame, "rollout")
    step = _integer_column(frame, "step") if "step" in columns else rows
    order = np.lexsort((step, rollout))
    r_sorted = rollout[order]
    if refuse:
        _refuse_repeats(r_sorted, step[order], order)
    starts = np.flatnonzero(np.r_[True, r_sorted[1:] != r_sorted[:-1]])
    return order, starts, r_sorted[starts]


def integer_storage(column: Any) -> bool:
    """Whether a column (a numpy array from Arrow, a pandas Series, or an Arrow type) stores
    integers."""
    if isinstance(column, np.ndarray):
        return column.dtype.kind in "iu"
    if isinstance(column, pd.Series):
        return pd.api.types.is_integer_dtype(column) and not pd.api.types.is_bool_dtype(column)
    import pyarrow as pa

    return pa.types.is_integer(column)


def _refuse_repeats(rollouts: np.ndarray, steps: np.ndarray, rows: np.ndarray) -> None:
    """Refuse a (rollout, step) pair given twice, in pairs sorted by (rollout, step) with the
    input row of each: the repeats counted, the first of their rows named."""
    same = (rollouts[1:] == rollouts[:-1]) & (steps[1:] == steps[:-1])
    if same.any():
        first = min(rows[1:][same].min(), rows[:-1][same].min())
        raise LogValidationError("step", "each (rollout, step) pair must appear once",
                                 int(same.sum()), int(first))


def refuse_repeated_pairs(rollouts: np.ndarray, steps: np.ndarray, rows: np.ndarray) -> None:
    """The in-memory rule on repeated (rollout, step) pairs, for pairs gathered from several
    pieces of a log (each piece's own were checked as it was read)."""
    order = np.lexsort((steps, rollouts))
    _refuse_repeats(rollouts[order], steps[order], rows[order])


def arrow_steps(table: Any, source_rows: np.ndarray) -> np.ndarray | None:
    """The ``step`` values of a validated Arrow table's rows ``source_rows`` (None without a
    step column: steps are then the rows' order, which never repeats)."""
    if "step" not in table.column_names:
        return None
    return _integer_column(_ArrowColumns(table.select(["step"])), "step")[source_rows]


@dataclass(frozen=True, eq=False)
class LoggedData:
    """Validated logged decisions, sorted by (rollout, step).

    Build it with :meth:`from_parquet`, :meth:`from_frame` or :meth:`from_obp`, which validate;
    the constructor itself trusts its arguments.

    Attributes
    ----------
    features : ndarray of shape (n_steps, n_features), or None
        State or context features, one row per step; None for a sparse design (categorical
        columns held as CSR, see :mod:`ipower_cvx.features`), whose features are
        ``design(False)``.
    feature_names : tuple of str
        The names of the feature columns, in order.
    actions : ndarray of shape (n_steps,)
        The action taken at each step (float64; whole numbers for discrete actions).
    log_propensities : ndarray of shape (n_steps,)
        log p0(a | x) of the logging policy at each step.
    rewards : ndarray of shape (n_steps,)
    costs : ndarray of shape (n_steps, n_costs) or None
        The cost columns named in ``cost_columns``, in that order.
    rollout_ids : ndarray of shape (n_rollouts,)
        The ``rollout`` value of each rollout (0..N-1 when the column is absent).
    starts : ndarray of shape (n_rollouts,)
        Offset of each rollout's first step; rollout i spans ``starts[i]:starts[i+1]``.
    source_rows : ndarray of shape (n_steps,)
        The row each step came from in the input, for messages.
    marked : ndarray of shape (n_rollouts,) or None
        Whether each rollout is marked held out, when a holdout column was read.
    integer_actions : bool
        Whether the input stored the actions as integers: a log of discrete actions, whose
        propensities are probabilities (a Gaussian policy's densities cannot be weighed
        against them).
    design_with_intercept : ndarray or CSR matrix of shape (n_steps, n_features + 1), or None
        The features, then a column of ones: the design matrix of a policy with an intercept.
        The readers write the features straight into it (``features`` is a view of it), so
        that no pass copies them again; None: :meth:`design` makes it on first use.
    """

    features: np.ndarray | None
    feature_names: tuple[str, ...]
    actions: np.ndarray
    log_propensities: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray | None
    rollout_ids: np.ndarray
    starts: np.ndarray
    source_rows: np.ndarray
    #: per rollout, the value of the holdout column, when one was read (see split.Split)
    marked: np.ndarray | None = None
    #: the names of the cost columns (``costs``' columns), empty without costs
    cost_columns: tuple[str, ...] = ()
    design_with_intercept: Any = field(default=None, repr=False)  # ndarray, CSR or None
    integer_actions: bool = False
    #: per rollout, the round that logged it, when a logger column was read (see pooling)
    rounds: np.ndarray | None = None
    #: per rollout, log q_i of the loggers' mixture, when rounds of a rollout log are pooled
    #: (a trajectory's mixture is not a sum of per-step terms); None: the steps' sum
    pooled_loglik: np.ndarray | None = None
    #: the rows that hold a categorical level the encoding did not know (their columns of
    #: that variable are zero; see :mod:`ipower_cvx.features`)
    unseen_levels: int = 0

    def __post_init__(self) -> None:
        for name in ("features", "actions", "log_propensities", "rewards", "costs",
                     "rollout_ids", "starts", "source_rows", "design_with_intercept"):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):  # (a sparse design is the readers' own)
                value.setflags(write=False)

    @cached_property
    def lengths(self) -> np.ndarray:
        """The number of steps of each rollout, shape (n_rollouts,)."""
        return np.diff(self.starts, append=self.n_steps).astype(np.int64)

    @cached_property
    def distinct_steps(self) -> bool:
        """True when no two steps can be alike: the log propensities, actions, rewards, costs
        or a feature hold no value twice (one sort of one column; a large one-step log is
        told while it is read). False: steps may repeat (see ``datapass.compress``)."""
        extra = [] if self.costs is None else list(self.costs.T)
        features = [] if self.features is None else list(self.features.T)
        return bool(_no_repeated_value([self.log_propensities, self.actions, self.rewards]
                                       + extra + features))

    @property
    def sparse(self) -> bool:
        """Whether the design is a sparse (CSR) matrix."""
        return self.features is None

    def design(self, intercept: bool) -> Any:
        """phi, the design matrix of these steps: the features, then (``intercept``) a column
        of ones; a CSR matrix when the design is sparse (:attr:`sparse`)."""
        if self.sparse:
            if intercept:
                return self.design_with_intercept
            if "_features" not in self.__dict__:  # a copy: CSR columns are not a view
                self.__dict__["_features"] = self.design_with_intercept[:, :-1]
            return self.__dict__["_features"]
        features = self.features
        assert features is not None  # (dense)
        if not intercept:
            return features
        design = self.design_with_intercept
        if design is None:
            design = np.hstack([features, np.ones((self.n_steps, 1))])
            design.setflags(write=False)
            object.__setattr__(self, "design_with_intercept", design)
        return design

    def steps(self, index: slice | np.ndarray, **rollout_fields: Any) -> LoggedData:
        """The steps at ``index`` (a slice, a boolean mask or positions), with the per-rollout
        fields (``rollout_ids``, ``starts``, ``marked``) given for them; the design matrix
        follows the features, which stay a view of it."""
        def take(v):  # a slice is a view (the design keeps its layout), an index a copy
            return None if v is None else v[index]

        design = take(self.design_with_intercept)
        features = None
        if self.sparse:
            if isinstance(index, slice):  # a view of the rows, as a dense design's slice
                design = _row_view(self.design_with_intercept, index)
        else:
            features = take(self.features) if design is None else design[:, :-1]
        return LoggedData(features=features,
                          feature_names=self.feature_names, actions=take(self.actions),
                          log_propensities=take(self.log_propensities),
                          rewards=take(self.rewards), costs=take(self.costs),
                          source_rows=take(self.source_rows), design_with_intercept=design,
                          cost_columns=self.cost_columns, integer_actions=self.integer_actions,
                          **rollout_fields)

    # ---------------------------------------------------------------- sizes and sums
    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_rollouts(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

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
        """S_i = sum_t s_it, shape (n_rollouts, n_costs), or None without a cost column."""
        return None if self.costs is None else self.rollout_sum(self.costs)

    @property
    def logging_loglik(self) -> np.ndarray:
        """l_0i = sum_t log p0_it, shape (n_rollouts,); pooled, the mixture's log q_i."""
        if self.pooled_loglik is not None:
            return self.pooled_loglik
        return self.rollout_sum(self.log_propensities)

    def select(self, rollouts: np.ndarray) -> LoggedData:
        """The rollouts where the boolean mask ``rollouts`` (shape (n_rollouts,)) is True."""
        rollouts = np.asarray(rollouts, dtype=bool)
        if rollouts.all():
            return self
        lengths = self.lengths[rollouts]
        return self.steps(np.repeat(rollouts, self.lengths),
                          rollout_ids=self.rollout_ids[rollouts],
                          starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
                          marked=None if self.marked is None else self.marked[rollouts],
                          rounds=None if self.rounds is None else self.rounds[rollouts],
                          pooled_loglik=None if self.pooled_loglik is None
                          else self.pooled_loglik[rollouts])

    # ---------------------------------------------------------------- family checks
    def discrete_actions(self, n_actions: int | None = None) -> int:
        """Check that actions are discrete (0..K-1, propensities <= 1) and return K.

        ``n_actions`` None infers K = max action + 1 (at least 2).
        """
        a, rows = self.actions, self.source_rows
        # reductions decide; the offending rows are looked for only when a rule is broken
        whole = a == np.round(a)
        if not whole.all():
            _require(~whole, rows, "action", "must be a whole number for a discrete policy")
        low, high = a.min(), a.max()
        if not low >= 0:
            _require(a < 0, rows, "action", "must be >= 0 for a discrete policy")
        k = max(int(high) + 1, 2) if n_actions is None else int(n_actions)
        if not high < k:
            _require(a >= k, rows, "action", f"must be < n_actions = {k}")
        if not self.log_propensities.max() <= 1e-12:
            _require(self.log_propensities > 1e-12, rows, "propensity",
                     "must be <= 1 for discrete actions (it is a probability)")
        return k

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_frame(cls, frame: pd.DataFrame, features: Sequence[str] | None = None,
                   cost_column: str | Sequence[str] | None = "cost",
                   holdout_column: str | None = None, *,
                   logger_column: str | None = None) -> LoggedData:
        """Validate a table in the schema (see :data:`SCHEMA`) into :class:`LoggedData`.

        Parameters
        ----------
        frame : DataFrame, one row per step
        features : list of str, optional
            Feature columns; by default every column whose name starts with ``x_``.
        cost_column : str, list of str, or None
            The cost column (or columns, for several budgets), used when present; a named
            column other than ``cost`` must exist.
        holdout_column : str or None
            A boolean or 0/1 column marking held-out rollouts, constant within a rollout
            (kept as :attr:`marked`).
        logger_column : str or None
            The round (0, 1, ...) that logged each rollout, constant within it (kept as
            :attr:`rounds`; see :mod:`ipower_cvx.pooling`).
        """
        names = list(frame.columns)
        if len(set(names)) != len(names):
            twice = next(n for i, n in enumerate(names) if n in names[:i])
            raise LogValidationError(str(twice), "appears twice: every column needs a name of "
                                     "its own")
        columns = {name: frame[name] for name in names}
        lists = [n for n in raw_columns(features) or () if element(n) and n not in columns
                 and element(n)[0] in columns]  # type: ignore[index]
        if lists:  # a list column's elements (a softmax's offset logits), as Arrow gives them
            import pyarrow as pa

            bases = stored_columns(lists)
            table = expand_lists(pa.table({c: pa.array(frame[c]) for c in bases}), lists)
            columns.update({n: table.column(n).to_numpy() for n in lists})
            names = [n for n in names if n not in bases] + lists
            for base in bases:
                del columns[base]
        # the Series taken out here, once: the checks then read them side by side
        return cls._from_columns(columns, names, len(frame),
                                 features, cost_column, holdout_column,
                                 logger_column=logger_column)

    @classmethod
    def from_arrow(cls, table: Any, features: Sequence[str] | None = None,
                   cost_column: str | Sequence[str] | None = "cost",
                   holdout_column: str | None = None, *,
                   find_repeats: bool = False, piece: bool = False,
                   logger_column: str | None = None) -> LoggedData:
        """Validate an Arrow table in the schema, as :meth:`from_frame` does a frame (the same
        rules and messages): columns of plain numbers without missing values go straight to
        numpy, any other column through pandas. ``find_repeats`` also tells
        :attr:`distinct_steps` while the cores are not all busy (a log to be merged). A
        ``piece`` of a larger log leaves repeated (rollout, step) pairs to its reader, which
        counts them over every piece (``datapass.parquet``)."""
        raw = features.categorical if isinstance(features, (Features, Encoding)) else ()
        table = expand_lists(table, features)  # a softmax's offset logits, one per action
        return cls._from_columns(_ArrowColumns(table, raw), table.column_names, table.num_rows,
                                 features, cost_column, holdout_column, find_repeats, piece,
                                 logger_column)

    @classmethod
    def _from_columns(cls, frame: Mapping[str, Any], columns: list, n_rows: int,
                      features: Sequence[str] | None,
                      cost_column: str | Sequence[str] | None,
                      holdout_column: str | None, find_repeats: bool = False,
                      piece: bool = False, logger_column: str | None = None) -> LoggedData:
        """The validation itself: ``frame[name]`` gives a column (a pandas Series, or a numpy
        array of plain numbers), ``columns`` the names in order. An :class:`Encoding` learns
        its levels from the table; a whole table (not a ``piece``) says how many rows hold a
        level its :class:`Features` did not know."""
        if isinstance(features, Encoding):
            features = _resolved(features, frame, columns)
        names = schema_names(columns, n_rows, features, cost_column, holdout_column,
                             logger_column)
        _check_design_memory(n_rows, names.features)
        tell_repeats = find_repeats and "rollout" not in columns and n_rows >= _threads.MIN_ROWS
        design, actions, rewards, logp, costs, found, unseen = _read_columns(
            frame, n_rows, names, tell_repeats)
        if unseen and not piece:
            note_unseen(unseen, n_rows)
        rows = np.arange(n_rows)
        order, starts, rollout_ids = _rollout_order(frame, columns, rows, refuse=not piece)
        identity = order is rows or bool((order[1:] > order[:-1]).all())  # in order: no copies

        def take(v: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(v if identity else v[order])

        marked = None
        if holdout_column is not None:
            marked = _marks(frame, holdout_column, order, starts)
        rounds = None if logger_column is None else _rounds(frame, logger_column, order, starts)
        design = design if identity else design[order]  # (its layout kept in order)
        data = cls(features=None if is_sparse(design) else design[:, :-1],
                   feature_names=names.features,
                   actions=take(actions), log_propensities=take(logp), rewards=take(rewards),
                   costs=None if costs is None else take(costs), rollout_ids=rollout_ids,
                   starts=starts.astype(np.int64, copy=False),
                   source_rows=order.astype(np.int64, copy=False), marked=marked,
                   cost_columns=names.costs, design_with_intercept=design,
                   integer_actions=integer_storage(frame["action"]), rounds=rounds,
                   unseen_levels=unseen)
        if found is not None:  # the cached property, settled above by a column other than
            data.__dict__["distinct_steps"] = found  # the features (tried on first use)
        return data

    @classmethod
    def from_parquet(cls, path: str | os.PathLike, features: Sequence[str] | None = None,
                     cost_column: str | Sequence[str] | None = "cost",
                     holdout_column: str | None = None, *,
                     logger_column: str | None = None) -> LoggedData:
        """Read and validate a Parquet file (or directory of Parquet files), on disk or at a
        URI (see :mod:`ipower_cvx.storage`), in the schema."""
        parts = parquet_parts(path)
        rows, columns = parts.rows, schema_columns(parts.schema.names, features, cost_column,
                                                   holdout_column, logger_column)
        needed = rows * len(columns) * 8 * IN_MEMORY_FACTOR
        available = _memory.available_bytes()
        if needed > available:
            raise MemoryLimitError(
                f"{path}: {rows:,} rows x {len(columns)} columns held in memory for a fit",
                needed, available, "stream it (--stream on the command line, "
                "ParquetStream(path) in Python): memory then follows the batch size")
        data = cls.from_arrow(parts.read(columns), features=features, cost_column=cost_column,
                              holdout_column=holdout_column, find_repeats=True,
                              logger_column=logger_column)
        import pyarrow as pa

        pa.default_memory_pool().release_unused()  # the table's memory, back to the system
        return data

    @classmethod
    def from_obp(cls, bandit_feedback: Mapping[str, Any]) -> LoggedData:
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
        frame = (pd.DataFrame.sparse.from_spmatrix(self.design(False),
                                                   columns=list(self.feature_names))
                 if self.sparse else pd.DataFrame(self.features, columns=list(self.feature_names)))
        frame.insert(0, "rollout", self.per_step(self.rollout_ids))
        frame.insert(1, "step", np.arange(self.n_steps) - self.per_step(self.starts))
        frame["action"] = self.actions
        frame["log_propensity"] = self.log_propensities
        frame["reward"] = self.rewards
        if self.costs is not None:
            for j, name in enumerate(self.cost_columns):
                frame[name] = self.costs[:, j]
        return frame

    def to_parquet(self, path: str | os.PathLike) -> None:
        """Write the data in the schema, atomically."""
        write_parquet(self.to_frame(), path)


#: peak bytes of an in-memory fit per 8-byte value of the log's schema columns: the Arrow
#: table, the validated arrays with the design matrix, and the fit's temporaries (measured:
#: benchmarks/scale.py, 4,043 MiB at 10^7 rows of 7 columns, 7.2 per value, in a process that
#: also holds scikit-learn's copy of the rows)
IN_MEMORY_FACTOR = 8


def cost_names(cost_column: str | Sequence[str] | None) -> tuple[str, ...]:
    """The cost columns asked for: none, one name, or several."""
    if cost_column is None:
        return ()
    return (cost_column,) if isinstance(cost_column, str) else tuple(cost_column)


def present_costs(cost_column: str | Sequence[str] | None, columns: Sequence[str]
                  ) -> tuple[str, ...]:
    """The cost columns a table with these ``columns`` gives: ``cost`` when present, any other
    named column, which must be there."""
    names = cost_names(cost_column)
    for name in names:
        if name != "cost" and name not in columns:
            raise LogValidationError(name, "cost column is missing")
    if len(set(names)) != len(names):
        raise LogValidationError("cost_column", "a cost column is named twice")
    return tuple(name for name in names if name in columns)


def schema_columns(names: Sequence[str], features: Sequence[str] | None,
                   cost_column: str | Sequence[str] | None,
                   holdout_column: str | None = None,
                   logger_column: str | None = None) -> list[str]:
    """The columns of a table with these ``names`` that the schema reads, in table order: the
    features (the x_* columns by default), the cost and holdout columns and the schema's own."""
    wanted = {"rollout", "step", "action", "propensity", "log_propensity", "reward"}
    wanted |= set(cost_names(cost_column)) | {c for c in (holdout_column, logger_column) if c}
    if isinstance(features, (Features, Encoding)):
        wanted |= set(features.categorical)
    features = raw_columns(features)
    if features is None:
        wanted |= {c for c in names if c.startswith("x_")}
    else:
        wanted |= set(stored_columns(features))
    return [c for c in names if c in wanted]


def write_parquet(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``frame`` to ``path`` atomically: never half-written."""
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)
