"""The Dask back end: the same chunk functions mapped over the Parquet row groups on a
cluster (``"local"`` starts one), the sums reduced on the driver."""

from __future__ import annotations

import logging
from concurrent.futures import CancelledError
from pathlib import Path
from typing import Any

import numpy as np

from .._threads import pool_environment, share
from ..errors import ClusterError, IPowerError, MissingExtraError, first_line, install_hint
from ..storage import Store, add_keys, unreadable
from .base import BATCH_ROWS, CONNECT_SECONDS, WAIT_WORKERS, _apply
from .parquet import _bar, _ParquetSource, _piece_levels, _trusted_chunk, _validated_chunk

_log = logging.getLogger("ipower_cvx.datapass")


def _dask_piece(piece: tuple[str, int, int, dict], store: Store | None, columns, features,
                cost_column, ids, trusted, part, pool, fn, args):
    """On a worker: read one row group (from the store itself, for a log at a URI), validate it
    (unless a one-step log already validated), run ``fn`` on it."""
    table, offset = _read_piece(piece, store, columns), piece[2]
    chunk = (_trusted_chunk(table, offset, features, cost_column, part, pool) if trusted
             else _validated_chunk(table, offset, features, cost_column, ids, part, pool))
    return _apply(fn, chunk, *args)


def _dask_levels(piece: tuple[str, int, int, dict], store: Store | None, encoding):
    """On a worker: the levels of one row group's categorical columns."""
    return _piece_levels(_read_piece(piece, store, encoding.categorical), piece[2], encoding)


def _read_piece(piece: tuple[str, int, int, dict], store: Store | None, columns) -> Any:
    """One row group's ``columns`` (its folders' keys among them), read by the worker."""
    import pyarrow.parquet as pq

    import pyarrow as pa

    path, row_group, offset, keys = piece
    stored = [c for c in columns if c not in keys]
    filesystem = None if store is None else store.filesystem
    try:
        return add_keys(pq.ParquetFile(path, filesystem=filesystem).read_row_group(
            row_group, columns=stored), {name: key for name, key in keys.items() if name in columns})
    except (pa.ArrowException, OSError) as exc:
        name = path if store is None else store.name(path)
        raise unreadable(f"{name} (row group {row_group})", exc) from None


class DaskSource(_ParquetSource):
    """The passes mapped over a Parquet log's row groups on a Dask cluster.

    Parameters
    ----------
    scheduler : str
        ``"local"`` starts a LocalCluster of ``workers`` processes; anything else is the
        address of a running scheduler (``tcp://HOST:PORT``).

    Per pass, the driver sends each task the policy (its parameters) and, for the weighted
    passes, one float per rollout (broadcast once per pass); each task returns its partial sums.
    Every worker must be able to read the log's path.
    """

    def __init__(self, path, features=None, cost_column="cost", scheduler: str = "local",
                 workers: int = 2, batch_rows: int = BATCH_ROWS, progress: bool = False,
                 wait_workers: float = WAIT_WORKERS, holdout_column: str | None = None,
                 pool=None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise MissingExtraError("the Dask back end needs dask: "
                                    f"{install_hint('dask', 'dask[distributed]')}") from None
        self.scheduler = scheduler
        if scheduler == "local":
            # the workers' own logs (a failed task's traceback among them) stay off the
            # terminal: the error reaches the caller as one typed exception
            # each worker process sizes its BLAS pool to its share of the cores, so that the
            # workers side by side never ask for more threads than there are
            self._cluster: LocalCluster | None = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.CRITICAL, env=pool_environment(share(workers)))
            self.client = Client(self._cluster)
        else:
            self._cluster = None
            try:
                self.client = Client(scheduler, timeout=CONNECT_SECONDS)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ClusterError(f"cannot reach the Dask scheduler at {scheduler}: "
                                   f"{first_line(exc)}") from None
        try:
            self._wait_for_workers(wait_workers)
            super().__init__(path, features, cost_column, batch_rows, progress, holdout_column,
                             pool=pool)
        except BaseException:
            self.close()
            raise

    def _piece_rows(self) -> int:  # a piece is a row group
        offsets = [offset for _, _, offset, _ in self._pieces()] + [self._parts.rows]
        return int(np.diff(offsets).max())

    def _wait_for_workers(self, seconds: float) -> None:
        """Return once a worker has joined; say so when waiting, give up after ``seconds``."""
        if self.client.scheduler_info(n_workers=1)["workers"]:
            return
        _log.warning("waiting up to %g s for a worker to join the Dask scheduler at %s "
                     "(--wait-workers)", seconds, self.scheduler)
        try:
            self.client.wait_for_workers(1, timeout=seconds)
        except (TimeoutError, OSError):
            raise ClusterError(f"no worker joined the Dask scheduler at {self.scheduler} in "
                               f"{seconds:g} s: start one (dask worker {self.scheduler}) or "
                               "wait longer (--wait-workers)") from None

    def _pieces(self) -> list[tuple[str, int, int, dict]]:
        if not hasattr(self, "_piece_list"):
            import pyarrow as pa

            pieces, offset = [], 0
            parts = self._parts
            for i, path in enumerate(parts.files):
                # the file's partition keys, with their types, go with each of its pieces
                keys = ({} if not parts.keys else
                        {name: (value, parts.schema.field(name).type)
                         for name, value in parts.keys[i].items()})
                try:
                    meta = parts.open(path).metadata
                except (pa.ArrowException, OSError) as exc:
                    raise unreadable(parts.name(path), exc) from None
                # the workers read local files by absolute path, a store's by its own
                where = path if parts.store is not None else str(Path(path).resolve())
                for g in range(meta.num_row_groups):
                    pieces.append((where, g, offset, keys))
                    offset += meta.row_group(g).num_rows
            self._piece_list = pieces
        return self._piece_list

    def _levels(self, encoding) -> list:
        futures = [self.client.submit(_dask_levels, piece, self._parts.store, encoding,
                                      pure=False) for piece in self._pieces()]
        return self._gathered(futures)

    def _map(self, fn, *args):
        shipped = [self.client.scatter(a, broadcast=True, hash=False) if isinstance(a, np.ndarray) else a
                   for a in args]
        if self._ids is not None and self._ids_future is None:
            self._ids_future = self.client.scatter(self._ids, broadcast=True, hash=False)
        ids = self._ids_future
        trusted = self._validated and self.one_step
        futures = [self.client.submit(_dask_piece, piece, self._parts.store, self.columns,
                                      self.features, self.cost_column, ids, trusted, self.part,
                                      self.pool, fn, tuple(shipped), pure=False)
                   for piece in self._pieces()]
        return self._gathered(futures)

    def _gathered(self, futures: list) -> list:
        """The tasks' results, in order; a cluster's failures as one typed error."""
        from dask.distributed import as_completed
        from distributed.scheduler import KilledWorker

        try:
            for _ in _bar(as_completed(futures), self.progress, len(futures)):
                pass
            return self.client.gather(futures)
        except IPowerError:
            raise  # a task's own typed error (an unreadable file)
        except KilledWorker as exc:
            raise ClusterError(f"Dask workers kept dying while running a pass ({exc.args[0]}): "
                               "see the workers' logs (memory: lower --batch-rows)") from None
        except (CancelledError, OSError, TimeoutError) as exc:
            # the scheduler went away: its connection closed and the pending tasks were cancelled
            raise ClusterError(f"lost the Dask scheduler at {self.scheduler} during a pass "
                               f"({type(exc).__name__}); no output written") from None

    def close(self) -> None:
        if not self._owner:
            return  # a restricted copy: the source it came from closes the client
        client, cluster = getattr(self, "client", None), getattr(self, "_cluster", None)
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
