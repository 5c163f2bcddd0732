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
from .errors import LogValidationError
from .scoring import Decisions, Scorer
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

    for name in scorer.features:
        if name not in schema.names:
            raise LogValidationError(name, "the policy's feature is missing from the contexts")
        kind = schema.field(name).type
        if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
            raise LogValidationError(name, f"must be numeric, found {kind}")
    for name in _output_names(scorer, probabilities):
        if name in schema.names:
            raise LogValidationError(name, "is a column act writes: the contexts must not hold "
                                     "it (drop or rename it)")


def _features(scorer: Scorer, batch: Any, offset: int) -> np.ndarray:
    """The batch's feature matrix, each value finite (the first bad row named, counted in the
    whole input)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    X = np.empty((batch.num_rows, len(scorer.features)))
    for j, name in enumerate(scorer.features):
        column = pc.cast(batch.column(name), pa.float64())
        if isinstance(column, pa.ChunkedArray):
            column = column.combine_chunks()
        if column.null_count:  # only here is pandas imported (by pyarrow's to_numpy)
            bad = np.asarray(column.is_null().to_numpy(zero_copy_only=False))
        else:  # a view of the Arrow buffer
            values = np.frombuffer(column.buffers()[1], np.float64, len(column),
                                   8 * column.offset)
            bad = ~np.isfinite(values)
        if bad.any():
            raise LogValidationError(name, "must be finite (no NaN, no inf, no missing)",
                                     int(bad.sum()), offset + int(np.flatnonzero(bad)[0]))
        X[:, j] = values
    return X


def decide_batch(scorer: Scorer, batch: Any, rng: np.random.Generator, offset: int = 0,
                 probabilities: bool = False) -> Any:
    """One batch of contexts (an Arrow table or record batch) with the decision columns
    appended; ``offset`` is its first row's number in the whole input (for messages)."""
    import pyarrow as pa

    decisions: Decisions = scorer.decide(_features(scorer, batch, offset), rng)
    columns = [decisions.actions, decisions.propensities, decisions.log_propensities]
    if probabilities and decisions.probabilities is not None:
        columns += list(decisions.probabilities.T)
    table = pa.Table.from_batches([batch]) if isinstance(batch, pa.RecordBatch) else batch
    for name, values in zip(_output_names(scorer, probabilities), columns):
        table = table.append_column(name, _arrow(values))
    return table


def _arrow(values: np.ndarray) -> Any:
    """A numpy vector (int64 or float64) as an Arrow array over the same memory (pa.array
    would import pandas to look for its types)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values)
    kind = pa.int64() if values.dtype == np.int64 else pa.float64()
    return pa.Array.from_buffers(kind, len(values), [None, pa.py_buffer(values)])


def _batches(contexts: str | os.PathLike, batch_rows: int) -> tuple[Any, Iterator[Any]]:
    """(the contexts' schema, their record batches in order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = parquet_parts(contexts)

    def read() -> Iterator[Any]:
        for i, path in enumerate(parts.files):
            try:
                for batch in pq.ParquetFile(path).iter_batches(batch_size=batch_rows):
                    yield parts.with_keys(i, batch, parts.key_names) if parts.keys else batch
            except (pa.ArrowException, OSError) as exc:
                raise unreadable(path, exc) from None

    return parts.schema, read()


def act(scorer: Scorer, contexts: str | os.PathLike, out: str | os.PathLike, *, seed: int = 0,
        probabilities: bool = False, batch_rows: int = BATCH_ROWS) -> int:
    """Write the decisions for every context to ``out`` (atomically); returns the row count.
    The same seed gives the same file, whatever ``batch_rows``."""
    import pyarrow.parquet as pq

    schema, batches = _batches(contexts, batch_rows)
    check_contexts(scorer, schema, probabilities)
    rng = np.random.default_rng(seed)
    rows = 0
    with atomic_path(out) as tmp:
        writer = None
        try:
            for batch in batches:
                table = decide_batch(scorer, batch, rng, rows, probabilities)
                if writer is None:
                    writer = pq.ParquetWriter(tmp, table.schema)
                writer.write_table(table)
                rows += batch.num_rows
            if writer is None:  # no rows: the schema alone
                import pyarrow as pa

                empty = pa.Table.from_batches([], schema)
                writer = pq.ParquetWriter(tmp, decide_batch(scorer, empty, rng).schema)
        finally:
            if writer is not None:
                writer.close()
    return rows
