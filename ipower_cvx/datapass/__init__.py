"""One pass over the logged steps, with three back ends: in memory, streamed Parquet, Dask.

Every quantity the bound needs is a sum over steps, either per rollout (log-likelihoods,
gradients of the exp-affine rollouts) or over all steps (the log terms' value, gradient and
Hessian). A back end maps a *chunk function* over pieces of the data and adds the results:

* per-rollout sums come back as ``(global rollout index, partial sums)`` and are added into a
  dense vector, so a rollout split across two batches or partitions gives the same answer as a
  whole one;
* totals come back as arrays and are added.

What stays on the driver is a few floats per *rollout* (returns, logging log-likelihoods, costs,
multiplicities, the coefficients of the current bound), never the steps. The back ends:

* :class:`InMemory` holds a :class:`~ipower_cvx.logs.LoggedData` and runs over slices of whole
  rollouts (at most ``batch_rows`` steps each, so temporaries stay bounded too);
* :class:`ParquetStream` reads a Parquet file or directory batch by batch with pyarrow: memory
  is bounded by the batch size, not by the file;
* :class:`DaskSource` maps the same chunk functions over the Parquet row groups on a Dask
  cluster (``"local"`` starts a LocalCluster) and reduces the sums on the driver.

Each piece is validated by :meth:`LoggedData.from_frame` as it is read, with row numbers of the
whole input in its errors. A ``(rollout, step)`` pair repeated across two pieces is found from
each piece's first and last step per rollout (see ``_ParquetSource._refuse_repeats_across``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from ..logs import LoggedData
from ..pooling import Pool, pooled
from .base import (BATCH_ROWS, CONNECT_SECONDS, WAIT_WORKERS, Chunk, DataSource, RolloutTotals,
                   add_terms, design_of, total)
from .dask import DaskSource
from .memory import InMemory, compress
from .parquet import ParquetStream, PieceCache


def open_source(logs: Any, *, features: Sequence[str] | None = None,
                cost_column: str | Sequence[str] | None = "cost", stream: bool = False,
                scheduler: str | None = None, workers: int = 2,
                batch_rows: int = BATCH_ROWS, progress: bool = False,
                wait_workers: float = WAIT_WORKERS, holdout_column: str | None = None,
                cache_dir: str | os.PathLike | None = None, pool: Pool | None = None
                ) -> DataSource:
    """A :class:`DataSource` for ``logs``: a DataSource (returned as is), a LoggedData, or a
    Parquet path (read into memory, streamed with ``stream=True``, or on Dask with
    ``scheduler``); ``cache_dir`` is :class:`ParquetStream`'s; with a ``pool`` (its column
    read, its counts taken from the whole log), every row is weighed against the loggers'
    mixture (see :mod:`ipower_cvx.pooling`)."""
    if isinstance(logs, DataSource):
        return logs
    if isinstance(logs, LoggedData):
        return InMemory(logs, batch_rows=batch_rows)
    if scheduler is not None:
        return DaskSource(logs, features, cost_column, scheduler, workers, batch_rows, progress,
                          wait_workers, holdout_column, pool)
    if stream:
        return ParquetStream(logs, features, cost_column, batch_rows, progress, holdout_column,
                             cache_dir, pool)
    data = LoggedData.from_parquet(logs, features=features, cost_column=cost_column,
                                   holdout_column=holdout_column,
                                   logger_column=None if pool is None else pool.column)
    return InMemory(data if pool is None else pooled(data, pool.loggers, pool.column, pool.names),
                    batch_rows=batch_rows)


__all__ = ["BATCH_ROWS", "CONNECT_SECONDS", "WAIT_WORKERS", "Chunk", "DaskSource", "DataSource",
           "InMemory", "ParquetStream", "PieceCache", "RolloutTotals", "add_terms", "compress",
           "design_of", "open_source", "total"]
