"""The ``act`` job: a saved policy applied to every row of a Parquet file or folder of contexts,
batch by batch (memory follows the batch size), written to one Parquet file atomically.

Each output row is its input row (every column passed through, so ids survive), then the
sampled ``action``, its ``propensity`` and ``log_propensity`` under the deployed distribution
and, with ``probabilities``, ``probability_k`` for every action k: the logged-data schema
without the reward, so that joining the rewards makes the next round's log.

pyarrow and numpy only (through :mod:`ipower_cvx.scoring` and :mod:`ipower_cvx.storage`):
the command starts without pandas, SciPy or CVXPY.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import numpy as np

from ._atomic import atomic_path
from .errors import LogValidationError, ParameterError, PolicyFileError
from .features import Features, element, expand_lists, note_unseen, present
from .scoring import BLOCK_ROWS, Decisions, Scorer
from .storage import parquet_parts, unreadable

#: rows scored at once by default
BATCH_ROWS = 1 << 16
#: the columns ``act`` adds (and so refuses to find among the contexts)
DECISION_COLUMNS = ("action", "propensity", "log_propensity")


def _output_names(scorer: Scorer, probabilities: bool) -> list[str]:
    k = scorer.n_actions
    return list(DECISION_COLUMNS) + ([f"probability_{a}" for a in range(k)]
                                     if probabilities and k is not None else [])


def check_contexts(scorer: Scorer, schema: Any, probabilities: bool = False) -> None:
    """Before any work: the policy's features are numeric columns of the contexts, and no
    column of the contexts would be overwritten by a decision column."""
    import pyarrow as pa

    if probabilities and scorer.n_actions is None:
        raise ParameterError(f"probabilities: a {scorer.policy.family} policy has a density "
                             "over real actions, not a probability per action (the propensity "
                             "column is its density)")
    features = scorer.features
    numeric = features.numeric if isinstance(features, Features) else features
    for name in features.columns if isinstance(features, Features) else features:
        if not present(name, schema.names):
            raise LogValidationError(name, "the policy's feature is missing from the contexts")
    for name in numeric:
        if name not in schema.names and element(name):
            continue  # a list column's element: its values are checked as it is expanded
        kind = schema.field(name).type
        if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
            raise LogValidationError(name, f"must be numeric, found {kind}")
    for name in _output_names(scorer, probabilities):
        if name in schema.names:
            raise LogValidationError(name, "is a column act writes: the contexts must not hold "
                                     "it (drop or rename it)")


def _features(scorer: Scorer, batch: Any, offset: int) -> tuple[np.ndarray, int]:
    """The batch's feature matrix, each value finite (the first bad row named, counted in the
    whole input), and the rows with a categorical level the policy never saw."""
    import pyarrow as pa

    features = scorer.features
    encoded = features if isinstance(features, Features) else None
    numeric = features if encoded is None else encoded.numeric
    sparse = encoded is not None and encoded.sparse
    batch = _in_input(offset, expand_lists, batch, numeric)  # a list column's elements
    X = np.empty((batch.num_rows, len(numeric) if sparse else len(features)))
    unseen = 0
    raw = [] if encoded is None else [batch.column(c) for c in encoded.categorical]
    if encoded is not None and not sparse:
        unseen = _in_input(offset, encoded.encode, raw, X[:, len(numeric):])
    for j, name in enumerate(numeric):
        column = batch.column(name)
        if isinstance(column, pa.ChunkedArray):
            column = column.combine_chunks()
        if column.null_count:  # only here is pandas imported (by pyarrow's to_numpy)
            bad = np.asarray(column.is_null().to_numpy(zero_copy_only=False))
        else:  # a view of the Arrow buffer (pyarrow.compute and to_numpy load slowly)
            kind = column.type
            code = "f" if pa.types.is_floating(kind) else "i" if pa.types.is_signed_integer(
                kind) else "u"
            dtype = np.dtype(f"{code}{kind.bit_width // 8}")
            values = np.frombuffer(column.buffers()[1], dtype, len(column),
                                   dtype.itemsize * column.offset)
            bad = ~np.isfinite(values)
        if bad.any():
            raise LogValidationError(name, "must be finite (no NaN, no inf, no missing)",
                                     int(bad.sum()), offset + int(np.flatnonzero(bad)[0]))
        X[:, j] = values
    if encoded is not None and sparse:
        X, unseen = _in_input(offset, encoded.design, X, raw, False)
    return X, unseen


def _in_input(offset: int, encode: Any, *args: Any) -> Any:
    """``encode(*args)`` on a batch that starts at row ``offset``: a broken rule names its row
    in the whole input."""
    try:
        return encode(*args)
    except LogValidationError as exc:
        if exc.first_row is None:
            raise
        raise LogValidationError(exc.column, exc.rule, exc.n_bad,
                                 offset + exc.first_row) from None


def decide_batch(scorer: Scorer, batch: Any, rng: np.random.Generator, offset: int = 0,
                 probabilities: bool = False) -> tuple[Any, int]:
    """One batch of contexts (an Arrow table or record batch) with the decision columns
    appended, and its rows with a categorical level the policy never saw; ``offset`` is its
    first row's number in the whole input (for messages)."""
    import pyarrow as pa

    X, unseen = _features(scorer, batch, offset)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused just below
        decisions: Decisions = scorer.decide(X, rng, probabilities)
    _check_finite(decisions, offset)
    columns = [decisions.actions, decisions.propensities, decisions.log_propensities]
    if decisions.probabilities is not None:  # kept only when asked for
        columns += list(decisions.probabilities.T)
    table = pa.Table.from_batches([batch]) if isinstance(batch, pa.RecordBatch) else batch
    for name, values in zip(_output_names(scorer, probabilities), columns):
        table = table.append_column(name, _arrow(values))
    return table, unseen


def _check_finite(decisions: Decisions, offset: int) -> None:
    """Every action, propensity and probability a number: a policy whose parameters are so
    large that its scores overflow on these contexts is refused (never written as NaN)."""
    bad = ~(np.isfinite(decisions.actions) & np.isfinite(decisions.log_propensities))
    if decisions.probabilities is not None:
        bad |= ~np.isfinite(decisions.probabilities).all(axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise PolicyFileError(f"the policy's scores overflow at context row {offset + first}: "
                              "its parameters are too large for these contexts (refit, or "
                              "rescale the features)")


def _arrow(values: np.ndarray) -> Any:
    """A numpy vector (int64 or float64) as an Arrow array over the same memory (pa.array
    would import pandas to look for its types)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values)
    kind = pa.int64() if values.dtype == np.int64 else pa.float64()
    return pa.Array.from_buffers(kind, len(values), [None, pa.py_buffer(values)])


def decide(policy: Any, contexts: Any, *, seed: int = 0, epsilon: float = 0.0,
           greedy: bool = False, probabilities: bool = False) -> Any:
    """The decisions of ``policy`` for ``contexts`` (a pandas DataFrame or a pyarrow Table,
    of the same type back): its columns, then the sampled ``action``, its ``propensity`` and
    ``log_propensity`` (with ``probabilities``, every action's too); ``epsilon`` and
    ``greedy`` as in :class:`~ipower_cvx.scoring.Scorer`. What ``ipower-cvx act`` writes,
    draw for draw, for the same ``seed``."""
    return act_on(Scorer(policy, epsilon, greedy), contexts, seed, probabilities)


def act_on(scorer: Scorer, contexts: Any, seed: int = 0, probabilities: bool = False) -> Any:
    """:func:`decide_batch` of a whole pandas DataFrame or pyarrow Table, of the same type
    back (the frame's index is not kept)."""
    import pyarrow as pa

    if isinstance(contexts, pa.Table):
        table = contexts
    elif type(contexts).__name__ == "DataFrame" and hasattr(contexts, "to_parquet"):
        table = pa.Table.from_pandas(contexts, preserve_index=False)
    else:
        raise ParameterError(f"act takes a pandas DataFrame or a pyarrow Table of contexts, "
                             f"not {type(contexts).__name__}")
    check_contexts(scorer, table.schema, probabilities)
    decided, unseen = decide_batch(scorer, table, _rng(seed), 0, probabilities)
    if unseen:
        note_unseen(unseen, table.num_rows)
    return decided if table is contexts else decided.to_pandas()


def _rng(seed: int) -> np.random.Generator:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) \
            or not 0 <= seed < 2 ** 64:
        raise ParameterError(f"seed = {seed!r}: must be a whole number in [0, 2^64)")
    return np.random.default_rng(int(seed))


def _batches(contexts: str | os.PathLike, batch_rows: int) -> tuple[Any, Iterator[Any]]:
    """(the contexts' schema, their record batches in order)."""
    import pyarrow as pa

    parts = parquet_parts(contexts)

    def read() -> Iterator[Any]:
        for i, path in enumerate(parts.files):
            try:
                for batch in parts.iter_batches(path, batch_rows):
                    yield parts.with_keys(i, batch, parts.key_names) if parts.keys else batch
            except (pa.ArrowException, OSError) as exc:
                raise unreadable(parts.name(path), exc) from None

    return parts.schema, read()


def _aligned(batches: Iterator[Any], schema: Any) -> Iterator[Any]:
    """The contexts as tables that each start at a multiple of BLOCK_ROWS (see
    :data:`ipower_cvx.scoring.BLOCK_ROWS`), whatever the batches read; at least one table,
    perhaps empty. The schema's metadata (pandas') is dropped, so that every file's batches
    write as one."""
    import pyarrow as pa

    pending = pa.Table.from_batches([], schema.remove_metadata())
    given = 0
    for batch in batches:
        pending = pa.concat_tables([pending, pa.Table.from_batches(
            [batch.replace_schema_metadata(None)])])
        ready = pending.num_rows - pending.num_rows % BLOCK_ROWS
        if ready:
            yield pending.slice(0, ready)
            pending, given = pending.slice(ready), given + ready
    if pending.num_rows or not given:
        yield pending


def _dictionary_columns(schema: Any) -> list[str]:
    """The columns worth a dictionary encoding: text and categories. Tried on numbers (random
    in the features, distinct in ids), it is abandoned page by page and triples the write."""
    import pyarrow as pa

    return [field.name for field in schema
            if pa.types.is_string(field.type) or pa.types.is_large_string(field.type)
            or pa.types.is_binary(field.type) or pa.types.is_dictionary(field.type)]


def act(scorer: Scorer, contexts: str | os.PathLike, out: str | os.PathLike, *, seed: int = 0,
        probabilities: bool = False, batch_rows: int = BATCH_ROWS) -> int:
    """Write the decisions for every context to ``out`` (atomically); returns the row count.
    The same seed gives the same file, whatever ``batch_rows``."""
    import pyarrow.parquet as pq

    schema, batches = _batches(contexts, batch_rows)
    check_contexts(scorer, schema, probabilities)
    rng = _rng(seed)
    rows = unseen = 0
    with atomic_path(out) as tmp:
        writer = None
        try:
            for table in _aligned(batches, schema):
                table, more = decide_batch(scorer, table, rng, rows, probabilities)
                unseen += more
                if writer is None:
                    writer = pq.ParquetWriter(tmp, table.schema,
                                              use_dictionary=_dictionary_columns(table.schema))
                writer.write_table(table)
                rows += table.num_rows
        finally:
            if writer is not None:
                writer.close()
    if unseen:
        note_unseen(unseen, rows)
    return rows
