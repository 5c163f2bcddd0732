"""The streamed back end: a Parquet file or folder read batch by batch with pyarrow (memory
follows the batch size), validated once by an opening pass, with an optional cache of
the decoded pieces on local disk."""

from __future__ import annotations

import copy
import os
from collections.abc import Iterator, Sequence
from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LogValidationError, OutputError, ParameterError
from ..logs import (LoggedData, arrow_steps, integer_storage,
                    refuse_repeated_pairs, schema_columns, schema_names)
from ..storage import ParquetParts, is_uri, parquet_parts, unreadable
from ..pooling import Pool
from ..split import Part
from ..features import (Encoding, Features, added_levels, expand_lists, is_sparse, levels_in,
                        note_unseen)
from .base import (BATCH_ROWS, _apply, Chunk, DataSource, RolloutTotals, _chunk_pairs,
                   _chunk_summary, _chunk_totals, _whole_input)


def _trusted_chunk(table, offset: int, features, cost_columns: tuple[str, ...],
                   part: Part | None = None, pool: Pool | None = None) -> Chunk | None:
    """A piece of a one-step log already validated by an earlier pass, straight from Arrow:
    validation happens once, at the boundary (the opening pass), not on every pass. With a
    ``part``, only its rows (None when it has none here); with a ``pool``, each row's log
    propensity is the loggers' mixture."""
    table = expand_lists(table, features)  # a softmax's offset logits, one per action
    names = table.schema.names
    rows = np.arange(offset, offset + table.num_rows, dtype=np.int64)
    if part is not None:
        held = part.split.column
        marked = None if held is None else np.asarray(table.column(held).to_numpy(), bool)
        keep = part.keep(rows, marked)
        if not keep.any():
            return None
        if not keep.all():
            import pyarrow as pa

            table, rows = table.filter(pa.array(keep)), rows[keep]

    def column(name: str) -> np.ndarray:
        return np.asarray(table.column(name).to_numpy(), dtype=np.float64)

    if not isinstance(features, Features):
        features = tuple(features) if features is not None else tuple(
            c for c in names if c.startswith("x_"))
    numeric = features.numeric if isinstance(features, Features) else features
    n = table.num_rows
    logp = (column("log_propensity") if "log_propensity" in names
            else np.log(column("propensity")))
    # the features are written straight into the design matrix with its intercept column, so
    # that neither a stack of the columns nor the intercept's copy is made again
    sparse = isinstance(features, Features) and features.sparse
    design = np.empty((n, len(numeric) if sparse else len(features) + 1))
    for j, name in enumerate(numeric):
        design[:, j] = column(name)
    if isinstance(features, Features):
        raw = [table.column(c) for c in features.categorical]
        if sparse:
            design = features.design(design, raw)[0]
        else:
            features.encode(raw, design[:, len(numeric):len(features)])
    if not sparse:
        design[:, -1] = 1.0
    actions = column("action")
    rounds = None
    if pool is not None:
        rounds = np.asarray(table.column(pool.column).to_numpy()).astype(np.int64)
        if pool.mixes:
            logp = pool.log_q(design[:, :-1], actions, rounds, rows)
    return _one_step_chunk(design, features, actions, logp, column("reward"),
                           np.column_stack([column(c) for c in cost_columns])
                           if cost_columns else None, rows, cost_columns, rounds)


def _one_step_chunk(design: np.ndarray, features: tuple[str, ...], actions: np.ndarray,
                    log_propensities: np.ndarray, rewards: np.ndarray,
                    costs: np.ndarray | None, rows: np.ndarray,
                    cost_columns: tuple[str, ...] = (), rounds: np.ndarray | None = None
                    ) -> Chunk:
    """A piece of a one-step log from its columns, the design matrix (features, then the
    intercept's 1) given: both designs a policy may ask for are views of it."""
    data = LoggedData(features=None if is_sparse(design) else design[:, :-1],
                      feature_names=features, actions=actions,
                      log_propensities=log_propensities, rewards=rewards, costs=costs,
                      cost_columns=cost_columns,
                      rollout_ids=rows, starts=np.arange(rows.size, dtype=np.int64),
                      source_rows=rows, design_with_intercept=design, rounds=rounds)
    return Chunk(data, rows)


class PieceCache:
    """A one-step log's pieces as the passes use them (the design matrix, then actions, log
    propensities, rewards, costs and row numbers), written to one local file by the first
    trusted pass and read back by the later ones: a read of raw float64 from disk (or the
    page cache) in place of Parquet decoding. Memory still follows the batch size. The file
    is removed when the source is closed or collected."""

    def __init__(self, folder: str | os.PathLike, needed_bytes: int):
        import shutil
        import tempfile
        import weakref

        self.folder = folder = Path(folder)
        free = shutil.disk_usage(folder).free
        if needed_bytes > free:
            raise ParameterError(f"cache_dir {folder}: the decoded log needs about "
                             f"{needed_bytes / 2**30:.1f} GiB, {free / 2**30:.1f} GiB free "
                             "(choose another folder, or stream without a cache)")
        handle, self.path = tempfile.mkstemp(prefix=".ipower-cvx-", suffix=".f64", dir=folder)
        self._file: Any = os.fdopen(handle, "wb")
        self._remove = weakref.finalize(self, _remove_file, self.path)
        # (byte offset, rows, width, columns, whether the rounds follow the row numbers, the
        # non-zeros of a sparse design or None)
        self.pieces: list[tuple[int, int, int, int, bool, int | None]] = []
        self.complete = False

    def add(self, chunk: Chunk) -> None:
        try:
            self._write(chunk)
        except OSError as exc:  # the machine's: no space left, a file-size limit
            raise OutputError(f"cache_dir {self.folder}: cannot write the cache file: "
                              f"{exc.strerror or exc} (choose another folder, or stream "
                              "without --cache-dir)") from None

    def _write(self, chunk: Chunk) -> None:
        d = chunk.data
        design = d.design(True)
        columns = [d.actions, d.log_propensities, d.rewards] + ([] if d.costs is None
                                                                else list(d.costs.T))
        self.pieces.append((self._file.tell(), d.n_steps, design.shape[1], len(columns),
                            d.rounds is not None, design.nnz if d.sparse else None))
        if d.sparse:  # CSR: values, column indices, row offsets
            design.data.tofile(self._file)
            design.indices.astype(np.int64, copy=False).tofile(self._file)
            design.indptr.astype(np.int64, copy=False).tofile(self._file)
        else:
            design.tofile(self._file)
        np.stack(columns).tofile(self._file)
        chunk.rollout_positions.astype(np.int64, copy=False).tofile(self._file)
        if d.rounds is not None:
            d.rounds.astype(np.int64, copy=False).tofile(self._file)

    def finish(self) -> None:
        try:
            self._file.close()  # flushes the last block
        except OSError as exc:
            raise OutputError(f"cache_dir {self.folder}: cannot write the cache file: "
                              f"{exc.strerror or exc} (choose another folder, or stream "
                              "without --cache-dir)") from None
        self.complete = True

    def chunks(self, features: tuple[str, ...], cost_columns: tuple[str, ...]
               ) -> Iterator[Chunk]:
        with open(self.path, "rb") as file:
            for offset, n, width, k, has_rounds, nnz in self.pieces:
                file.seek(offset)
                if nnz is None:
                    design = np.fromfile(file, np.float64, n * width).reshape(n, width)
                else:
                    from scipy import sparse

                    design = sparse.csr_array((np.fromfile(file, np.float64, nnz),
                                               np.fromfile(file, np.int64, nnz),
                                               np.fromfile(file, np.int64, n + 1)),
                                              shape=(n, width))
                columns = np.fromfile(file, np.float64, k * n).reshape(k, n)
                rows = np.fromfile(file, np.int64, n)
                rounds = np.fromfile(file, np.int64, n) if has_rounds else None
                yield _one_step_chunk(design, features, columns[0], columns[1], columns[2],
                                      columns[3:].T if k > 3 else None, rows, cost_columns,
                                      rounds)

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
        self._remove()


def _remove_file(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def _read_chunk(table, offset: int, features, cost_column,
                ids: np.ndarray | None, part: Part | None = None,
                pool: Pool | None = None) -> Chunk | None:
    """Validate a piece that starts at row ``offset`` of the input (every row, whatever its
    part, so that every back end and part sees the same errors); with a counted ``pool``, weigh
    it against the loggers' mixture; keep the rollouts of ``part`` (None when it has none
    here); index them."""
    column = None if part is None else part.split.column
    try:
        data = LoggedData.from_arrow(table, features=features, cost_column=cost_column,
                                     holdout_column=column, piece=True,
                                     logger_column=None if pool is None else pool.column)
    except LogValidationError as exc:
        if exc.first_row is None or exc.n_bad == 0:
            raise
        raise LogValidationError(exc.column, exc.rule, exc.n_bad, exc.first_row + offset) from None
    data = replace(data, source_rows=data.source_rows + offset)
    bandit = "rollout" not in table.column_names
    if bandit and pool is not None and pool.counts is not None:  # a rollout log's mixture is
        assert data.rounds is not None                            # over whole trajectories
        data = replace(data, log_propensities=pool.log_q(data.design(False), data.actions, data.rounds,
                                                         data.source_rows, data.log_propensities))
    if bandit:  # rollout = row of the input
        data = replace(data, rollout_ids=data.rollout_ids + offset)
    if part is not None:
        keep = part.keep(data.rollout_ids, data.marked)
        if not keep.any():
            return None
        data = data.select(keep)
    if bandit:
        return Chunk(data, data.rollout_ids)
    if ids is None:  # the opening pass: the steps, to find repeated pairs over every piece
        return Chunk(data, None, steps=arrow_steps(table, data.source_rows - offset))
    return Chunk(data, np.searchsorted(ids, data.rollout_ids))


def _piece_levels(table, offset: int, encoding: Encoding) -> list[set] | LogValidationError:
    """:func:`~ipower_cvx.features.levels_in` of a piece that starts at row ``offset``; a
    broken rule returned, with its row in the whole input."""
    try:
        return levels_in(encoding, table, check=False)  # counted whole by added_levels
    except LogValidationError as exc:
        if exc.first_row is None:
            return exc
        return LogValidationError(exc.column, exc.rule, exc.n_bad, exc.first_row + offset)


def _validated_chunk(table, offset: int, features, cost_column, ids: np.ndarray | None,
                     part: Part | None = None, pool: Pool | None = None
                     ) -> Chunk | LogValidationError | None:
    """:func:`_read_chunk` of an Arrow table, with a broken rule returned (see :func:`_apply`)."""
    try:
        return _read_chunk(table, offset, features, cost_column, ids, part, pool)
    except LogValidationError as exc:
        return exc


def _bar(items, progress: bool, total: int | None):
    """A progress bar over one pass (on stderr, only when it is a terminal)."""
    if not progress:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, total=total, desc="data pass", unit="piece", leave=False, disable=None)


def _chunk_rounds(chunk: Chunk) -> np.ndarray:
    """The rows of each round in a piece (the counting pass of a pooled log)."""
    assert chunk.data.rounds is not None
    return np.bincount(chunk.data.rounds)


def _added(counts: list[np.ndarray]) -> np.ndarray:
    total = np.zeros(max(len(c) for c in counts))
    for c in counts:
        total[:len(c)] += c
    return total


class _ParquetSource(DataSource):
    """Shared by the streamed and the Dask back ends: the opening pass builds the totals.

    ``progress`` shows a bar over the pieces of every pass (when stderr is a terminal).
    """

    #: False for a copy restricted to a part (:meth:`restricted`): it closes nothing it shares
    _owner = True

    def __init__(self, path: str | os.PathLike, features: Sequence[str] | None = None,
                 cost_column: str | Sequence[str] | None = "cost", batch_rows: int = BATCH_ROWS,
                 progress: bool = False, holdout_column: str | None = None,
                 part: Part | None = None, pool: Pool | None = None):
        self.path = path if is_uri(path) else Path(path)
        self._parts = parquet_parts(self.path)
        names = self._parts.schema.names
        self.batch_rows, self.progress = batch_rows, progress
        if isinstance(features, Encoding):
            features = self._resolved(features, names)
        logger = None if pool is None else pool.column
        # the rules on names, in the order the in-memory reader applies them: one set of rules
        self.cost_columns = schema_names(names, self._parts.rows, features, cost_column,
                                         holdout_column, logger).costs
        self.columns = schema_columns(names, features, cost_column, holdout_column, logger)
        self.pool = pool
        if pool is not None:
            pool.check_features(self._feature_names(features))
        self.integer_actions = integer_storage(self._parts.schema.field("action").type)
        # the pieces are read with the cost columns the schema has
        self.features, self.cost_column, self.batch_rows = features, self.cost_columns, batch_rows
        self.progress = progress
        self._start(part)

    def _resolved(self, encoding: Encoding, names: list[str]) -> Features:
        """The features an encoding asks for, one-hot levels gathered in a pass over the
        categorical columns alone (rules broken in some pieces counted over every piece)."""
        for name in encoding.categorical:
            if name not in names:
                raise LogValidationError(name, "categorical column is missing")
        if not encoding.needs_levels:
            return encoding.resolved(names)
        found = self._levels(encoding)
        errors = [f for f in found if isinstance(f, LogValidationError)]
        if errors:
            raise _whole_input(errors)
        return encoding.resolved(names, added_levels(encoding, found))

    def _levels(self, encoding: Encoding) -> list:
        """:func:`_piece_levels` of every piece (the back end's own pass)."""
        raise NotImplementedError

    def _start(self, part: Part | None) -> None:
        """The opening pass: every piece validated, the totals of ``part``'s rollouts built."""
        self.part, self.passes = part, 0
        self.__dict__.pop("totals", None)
        self._ids_future: Any = None
        self._n_batches: int | None = None
        self._ids: np.ndarray | None = None
        self._validated = False  # every piece is validated until the opening pass is done
        if (self.pool is not None and self.pool.mixes and self.pool.counts is None
                and "rollout" not in self.columns):  # a rollout log counts in its totals
            self.pool = self.pool.counted(_added(self.run_pass(_chunk_rounds)))
        self._open()
        self._validated = True
        self.piece_rows = self._piece_rows()

    def restricted(self, part: Part) -> _ParquetSource:
        """The same log restricted to ``part``'s rollouts (the same client, on Dask)."""
        if part.split.column is not None and part.split.column not in self.columns:
            raise ParameterError(f"the split follows the column {part.split.column!r}: open the log "
                             "with holdout_column set to it")
        other = copy.copy(self)
        other._owner = False
        other._start(part)
        return other

    def _piece_rows(self) -> int:
        return min(self.batch_rows, self.n_steps)

    def _open(self) -> None:
        # without a rollout column every row is its own rollout: one pass of scalars, and the
        # per-rollout totals only if someone asks for them (RowwiseEstimator never does)
        self.one_step = "rollout" not in self.columns
        self.feature_names = self._feature_names(self.features)
        if self.one_step:
            parts = self.run_pass(_chunk_summary)
            if not parts:
                raise LogValidationError("*", "the logs are empty: at least one row is needed")
            self._n_batches = len(parts)
            self._rows = int(sum(p[0] for p in parts))
            self.return_range = (float(min(p[1] for p in parts)), float(max(p[2] for p in parts)))
            self._note_unseen(sum(p[4] for p in parts))
            return
        self.totals = self._rollout_totals()
        self.return_range = (float(self.totals.returns.min()), float(self.totals.returns.max()))

    def _rollout_totals(self) -> RolloutTotals:
        parts = self.run_pass(_chunk_totals, self.pool)
        if not parts:
            raise LogValidationError("*", "the logs are empty: at least one row is needed")
        ids = np.concatenate([p[0] for p in parts])
        unique, inverse = np.unique(ids, return_inverse=True)
        n = unique.size
        self._n_batches = len(parts)

        def total(values: np.ndarray) -> np.ndarray:
            return np.bincount(inverse, weights=values, minlength=n)

        def column(k: int) -> np.ndarray:
            return np.concatenate([p[k] for p in parts])

        if parts[0][5] is not None:
            self._refuse_repeats(unique, inverse, column(5), column(6))
        costs = None
        if parts[0][3] is not None:  # (n_rollouts, n_costs), summed column by column
            costs = np.column_stack([total(c) for c in column(3).T])
        if not self.one_step:
            self._ids = unique
        logging_loglik = total(column(2))
        self._note_unseen(sum(p[8] for p in parts))
        if self.pool is not None and not self.one_step:
            rounds = [np.concatenate([p[7][k] for p in parts]) for k in range(5)]
            first = column(5)[:, 0] if parts[0][5] is not None else rounds[2]
            logging_loglik = self._pooled(inverse, n, first, rounds, logging_loglik)
        return RolloutTotals(ids=unique, returns=total(column(1)),
                             logging_loglik=logging_loglik, costs=costs,
                             counts=np.ones(n), n_steps=int(sum(p[4] for p in parts)))

    def _pooled(self, inverse: np.ndarray, n: int, first: np.ndarray,
                pieces: list[np.ndarray], logged: np.ndarray) -> np.ndarray:
        """A pooled rollout log's rounds per rollout (:attr:`rounds`), from the pieces'
        :func:`_chunk_rounds_of_rollouts` (``first``: the key of each piece's first step), and
        its log-likelihoods: the mixture of the loggers' trajectories (the pool counted over
        the whole log by the first opening pass; none: the logged ones)."""
        rounds, lengths, first_rows, min_rows, log_pi = pieces
        pool = self.pool
        assert pool is not None
        order = np.lexsort((first, inverse))  # each rollout's pieces, its first step first
        head = order[np.r_[True, inverse[order][1:] != inverse[order][:-1]]]
        own = rounds[head]  # the round of each rollout's first step, as in memory
        off = rounds != own[inverse]
        if off.any():
            raise LogValidationError(pool.column, "must be the same on every step of a "
                                     "rollout", int(lengths[off].sum()), int(min_rows[off].min()))
        self.rounds = own
        if pool.counts is None:
            self.pool = pool = pool.counted(np.bincount(own))
        if not pool.mixes:
            return logged
        totals = np.column_stack([np.bincount(inverse, weights=c, minlength=n) for c in log_pi.T])
        return pool.log_q_trajectories(totals, own, first_rows[head], logged)

    def _note_unseen(self, unseen: int) -> None:
        if unseen and self.part is None:  # once, for the whole log
            note_unseen(unseen, self._parts.rows)

    def _refuse_repeats(self, ids: np.ndarray, inverse: np.ndarray, spans: np.ndarray,
                        repeated: np.ndarray) -> None:
        """Refuse repeated (rollout, step) pairs, counted over the whole log as in memory. A
        pair can only repeat in a rollout that one piece holds twice (``repeated``: their ids,
        told by each piece) or that several pieces hold with overlapping step ranges
        (``spans``: the first and last step of each piece's rollout, 16 bytes each). Only if
        there is such a rollout, a second pass gathers their steps and checks them exactly."""
        order = np.lexsort((spans[:, 0], inverse))
        rollout, first, last = inverse[order], spans[order, 0], spans[order, 1]
        # sorted by first step, a rollout's ranges overlap somewhere iff two neighbours do
        overlap = (rollout[1:] == rollout[:-1]) & (first[1:] <= last[:-1])
        if not (overlap.any() or repeated.size):
            return
        suspects = np.union1d(ids[rollout[1:][overlap]], repeated)
        pairs = self.run_pass(_chunk_pairs, suspects)
        refuse_repeated_pairs(*(np.concatenate([p[k] for p in pairs]) for k in range(3)))

    @cached_property
    def totals(self) -> RolloutTotals:  # type: ignore[override]  # built on first use
        """The per-rollout totals; a one-step log builds them on first use (one pass)."""
        return self._rollout_totals()

    @property
    def n_rollouts(self) -> int:
        return self._rows if self.one_step else self.totals.n_rollouts

    @property
    def n_steps(self) -> int:
        return self._rows if self.one_step else self.totals.n_steps

    def _feature_names(self, features: Sequence[str] | None) -> tuple[str, ...]:
        if isinstance(features, Features):
            return features
        if features is not None:
            return tuple(features)
        return tuple(c for c in self.columns if c.startswith("x_"))


def _batches(parts: ParquetParts, path: str, batch_rows: int, columns: list[str]):
    """The record batches of one file; pyarrow's failures (a corrupt or truncated file) become
    one :class:`LogReadError` naming it."""
    import pyarrow as pa

    try:
        # no pre-buffering: it would read a whole row group's byte ranges at once, and with
        # it peak memory follows the row-group size instead of the batch size
        yield from parts.iter_batches(path, batch_rows, columns, pre_buffer=False,
                                      buffer_size=1 << 22)
    except (pa.ArrowException, OSError) as exc:
        raise unreadable(parts.name(path), exc) from None


class ParquetStream(_ParquetSource):
    """A Parquet file or directory read batch by batch (``batch_rows`` rows) on every pass.

    Peak memory is a few batches plus a few floats per rollout, whatever the size of the file.
    With ``cache_dir`` a one-step log's decoded pieces are kept in a file there after the
    first passes (:class:`PieceCache`, 8 bytes per value) and read back instead of decoding
    the Parquet file again.
    """

    def __init__(self, path: str | os.PathLike, features: Sequence[str] | None = None,
                 cost_column: str | Sequence[str] | None = "cost", batch_rows: int = BATCH_ROWS,
                 progress: bool = False, holdout_column: str | None = None,
                 cache_dir: str | os.PathLike | None = None, pool: Pool | None = None):
        if cache_dir is not None and not Path(cache_dir).is_dir():
            raise ParameterError(f"cache_dir {cache_dir}: no such folder")
        self.cache_dir = cache_dir
        super().__init__(path, features, cost_column, batch_rows, progress, holdout_column,
                         pool=pool)

    def _start(self, part: Part | None) -> None:
        self._cache: PieceCache | None = None  # a restricted copy writes its own
        super()._start(part)

    def _levels(self, encoding: Encoding) -> list:
        parts, found, offset = self._parts, [], 0
        columns = parts.file_columns(encoding.categorical)
        for i, path in enumerate(parts.files):
            for batch in _batches(parts, path, self.batch_rows, columns):
                if parts.keys:
                    batch = parts.with_keys(i, batch, encoding.categorical)
                found.append(_piece_levels(batch, offset, encoding))
                offset += batch.num_rows
        return found

    def _chunks(self) -> Iterator[Chunk | LogValidationError | None]:
        if self._cache is not None and self._cache.complete:
            yield from self._cache.chunks(self.feature_names, self.cost_columns)
            return
        writer = None
        if self._validated and self.one_step and self.cache_dir is not None:
            # design with its 1, four columns, row ids (and rounds); a sparse design 16 bytes
            # a non-zero (one per numeric and categorical column, and the 1) and its row offset
            names = self.feature_names
            design = (2 * (len(names.numeric) + len(names.categorical) + 1) + 1
                      if isinstance(names, Features) and names.sparse else len(names) + 1)
            width = design + 5 + (self.pool is not None)
            writer = self._cache = PieceCache(self.cache_dir, 8 * width * self.n_steps)
        offset = 0
        parts = self._parts
        for i, path in enumerate(parts.files):
            for batch in _batches(parts, path, self.batch_rows, parts.file_columns(self.columns)):
                if batch.num_rows == 0:
                    continue
                if parts.keys:
                    batch = parts.with_keys(i, batch, self.columns)
                if self._validated and self.one_step:
                    chunk = _trusted_chunk(batch, offset, self.features, self.cost_column,
                                           self.part, self.pool)
                    if writer is not None and chunk is not None:
                        writer.add(chunk)
                    yield chunk
                else:
                    yield _validated_chunk(batch, offset, self.features, self.cost_column,
                                           self._ids, self.part, self.pool)
                offset += batch.num_rows
        if writer is not None:
            writer.finish()

    def close(self) -> None:
        if self._cache is not None:
            self._cache.close()

    def _map(self, fn, *args):
        return [_apply(fn, chunk, *args)
                for chunk in _bar(self._chunks(), self.progress, self._n_batches)]
