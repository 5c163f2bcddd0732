"""The in-memory back end: a :class:`~ipower_cvx.logs.LoggedData` passed over in slices of
whole rollouts, and the merging of identical bandit rows (:func:`compress`)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import pandas as pd

from ..errors import LogValidationError
from ..logs import LoggedData
from ..split import Part
from .base import BATCH_ROWS, Chunk, DataSource, RolloutTotals, _apply


def _slices(data: LoggedData, batch_rows: int) -> Iterator[tuple[int, int]]:
    """Ranges of whole rollouts [r0, r1) holding at most ``batch_rows`` steps (or one rollout)."""
    if data.n_rollouts == data.n_steps:  # one step each: rollouts are steps
        for r0 in range(0, data.n_rollouts, batch_rows):
            yield r0, min(r0 + batch_rows, data.n_rollouts)
        return
    ends = np.append(data.starts[1:], data.n_steps)
    r0 = 0
    while r0 < data.n_rollouts:
        r1 = int(np.searchsorted(ends, data.starts[r0] + batch_rows, side="right"))
        r1 = max(r1, r0 + 1)
        yield r0, r1
        r0 = r1


def _sub(data: LoggedData, r0: int, r1: int, counting: np.ndarray) -> LoggedData:
    """Rollouts [r0, r1) of ``data``; ``counting`` is 0, 1, 2, ... (the starts of one-step
    rollouts, shared by every piece)."""
    s0 = int(data.starts[r0])
    s1 = int(data.starts[r1]) if r1 < data.n_rollouts else data.n_steps
    one_step = data.n_rollouts == data.n_steps
    return data.steps(slice(s0, s1), rollout_ids=data.rollout_ids[r0:r1],
                      starts=counting[:r1 - r0] if one_step else data.starts[r0:r1] - s0,
                      rounds=None if data.rounds is None else data.rounds[r0:r1])


class InMemory(DataSource):
    """The whole log in memory (a :class:`LoggedData`), passed over in slices of whole rollouts.

    ``counts`` gives each rollout's multiplicity (see :func:`compress`).
    """

    in_memory = True

    def __init__(self, data: LoggedData, counts: np.ndarray | None = None,
                 batch_rows: int = BATCH_ROWS):
        self._data, self.batch_rows = data, batch_rows
        self.feature_names = data.feature_names
        merged = counts is not None
        # all 1 unless merged: a read-only view of one number, not a vector
        counts = (np.broadcast_to(1.0, (data.n_rollouts,)) if counts is None
                  else np.asarray(counts, float))
        counting = np.arange(min(batch_rows, data.n_rollouts))
        self.chunks = [Chunk(_sub(data, r0, r1, counting), slice(r0, r1), persistent=True,
                             counts=counts[r0:r1] if merged else None)
                       for r0, r1 in _slices(data, batch_rows)]
        self.piece_rows = max(chunk.data.n_steps for chunk in self.chunks)
        self.one_step = data.n_rollouts == data.n_steps
        self.rounds = None if self.one_step else data.rounds
        self.return_range = (float(data.returns.min()), float(data.returns.max()))
        self.cost_columns, self.integer_actions = data.cost_columns, data.integer_actions
        self.totals = RolloutTotals(ids=data.rollout_ids, returns=data.returns,
                                    logging_loglik=data.logging_loglik, costs=data.total_costs,
                                    counts=counts, n_steps=data.n_steps, merged=merged)

    @property
    def data(self) -> LoggedData:
        return self._data

    def _map(self, fn, *args):
        return [_apply(fn, chunk, *args) for chunk in self.chunks]

    def restricted(self, part: Part) -> InMemory:
        keep = part.keep(self.data.rollout_ids, self.data.marked)
        if not keep.any():
            raise LogValidationError("*", "the logs are empty: at least one row is needed")
        counts = self.totals.counts[keep] if self.totals.merged else None
        return InMemory(self.data.select(keep), counts, self.batch_rows)


def _row_hashes(columns: Sequence[np.ndarray]) -> np.ndarray:
    """A 64-bit hash of each row of float64 ``columns`` (each of shape (n,) or (n, k)), from
    their bytes: a multiply-xorshift mix per column, one vectorised pass each."""
    h = np.zeros(columns[0].shape[0], dtype=np.uint64)
    shifted = np.empty_like(h)
    prime = np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        for column in columns:
            for bits in column.reshape(h.size, -1).view(np.uint64).T:
                h ^= bits
                h *= prime
                # low input bits reach the high ones before the next column
                h ^= np.right_shift(h, np.uint64(29), out=shifted)
    return h


def compress(data: LoggedData) -> tuple[LoggedData, np.ndarray] | None:
    """Merge identical one-step rollouts exactly; None when nothing would merge.

    Rows with the same features, action, logged propensity, reward and cost contribute identical
    terms to the estimators and to the bound, so each group is kept once with its count. The
    reward and the cost are part of the key: summing different rewards would not be exact, since
    a row enters the bound through a log term or an exp-affine term according to the sign of
    R_i - b, which changes with the control variate b at every anchor.
    Only logs whose rollouts are single steps (bandits) are merged.

    A log with a continuous column costs one sort of it: when no value repeats, no row does.
    Otherwise rows are grouped by a hash of their bytes (a pass over the columns and a sort of
    one integer per row); rows that share a hash are compared in full, so a collision never
    merges different rows.
    """
    if data.n_rollouts != data.n_steps or data.sparse or data.distinct_steps:
        return None  # (rows of a sparse design are not compared: one-hot rows rarely repeat)
    columns = [data.design(False), data.actions, data.log_propensities, data.rewards]
    if data.costs is not None:
        columns.extend(data.costs.T)
    hashes = _row_hashes(columns)
    ordered = np.sort(hashes)
    if (ordered[1:] != ordered[:-1]).all():  # no two rows alike: nothing to merge
        return None
    codes, groups = pd.factorize(hashes)  # groups in order of first appearance
    first = np.empty(groups.size, dtype=np.int64)
    first[codes[::-1]] = np.arange(data.n_steps - 1, -1, -1)  # the earliest row of each group
    same = np.ones(data.n_steps, dtype=bool)
    for column in columns:
        column = column.reshape(data.n_steps, -1)
        same &= (column == column[first[codes]]).all(axis=1)
    if not same.all():  # a hash collision: those rows become groups of their own
        codes = codes.copy()
        codes[~same] = groups.size + np.arange(int((~same).sum()))
        codes = pd.factorize(codes)[0]
        first = np.empty(int(codes.max()) + 1, dtype=np.int64)
        first[codes[::-1]] = np.arange(data.n_steps - 1, -1, -1)
    counts = np.bincount(codes)
    merged = data.steps(first, rollout_ids=data.rollout_ids[first], starts=np.arange(first.size))
    return merged, counts.astype(np.float64)
