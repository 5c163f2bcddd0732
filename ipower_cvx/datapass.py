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
whole input in its errors. Only the schema's per-row rules can be checked piecewise: a repeated
``(rollout, step)`` pair is caught inside a piece but not across two.
"""

from __future__ import annotations

import copy
import logging
import os
from concurrent.futures import CancelledError
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from .errors import (ClusterError, IPowerError, LogValidationError, MissingExtraError,
                     ParameterError, first_line)
from .logs import LoggedData, parquet_parts, present_costs, schema_columns, unreadable
from .policies import Policy
from .trust import Part

#: steps per piece for the in-memory and streamed back ends
BATCH_ROWS = 1 << 18
#: seconds to reach a running Dask scheduler, and to wait for its first worker
CONNECT_SECONDS = 30
WAIT_WORKERS = 180

_log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Chunk:
    """A piece of the log: its steps, and the global index of each of its (local) rollouts."""

    data: LoggedData
    #: the global index of each local rollout: positions, or a slice (in memory, where a chunk
    #: is a range of whole rollouts); None: not needed (a one-step summary)
    index: np.ndarray | slice | None
    #: the same chunk serves every pass (in memory): it keeps what one pass selected for the
    #: next (see :func:`_weighted_rows`)
    persistent: bool = False

    @property
    def rollouts(self) -> np.ndarray | slice:
        """The global index of each local rollout (known once the opening pass has run), to
        index per-rollout vectors with."""
        if self.index is None:
            raise RuntimeError("the opening pass has not numbered the rollouts yet")
        return self.index

    @property
    def rollout_positions(self) -> np.ndarray:
        """:attr:`rollouts` as an array of positions."""
        index = self.rollouts
        return np.arange(index.start, index.stop) if isinstance(index, slice) else index

    def design(self, policy: Policy) -> np.ndarray:
        """The policy's design matrix of these steps (features, then 1 with an intercept),
        as the log holds it: no copy."""
        return design_of(policy, self.data)


def design_of(policy: Policy, data: LoggedData) -> np.ndarray:
    """``policy.design(data.features)``, taken from the log's own design matrix."""
    if len(policy.features) != data.n_features:
        return policy.design(data.features)  # raises: it names both feature lists
    return data.design(policy.intercept)


@dataclass(frozen=True, eq=False)
class RolloutTotals:
    """What the driver holds: one entry per rollout, in global rollout order.

    ``counts`` is the multiplicity of each rollout (1 unless identical rows were merged by
    :func:`compress`); every estimator counts rollout i ``counts[i]`` times.
    """

    ids: np.ndarray
    returns: np.ndarray
    logging_loglik: np.ndarray
    costs: np.ndarray | None
    counts: np.ndarray
    n_steps: int
    #: whether some rollouts stand for several identical ones (counts not all 1)
    merged: bool = False

    @property
    def n_rollouts(self) -> int:
        return int(self.ids.shape[0])

    @property
    def n_logged(self) -> int:
        """N, the number of logged rollouts before any merging: sum of counts."""
        return int(self.counts.sum()) if self.merged else self.n_rollouts


# ------------------------------------------------------------------ chunk functions (picklable)
def _chunk_totals(chunk: Chunk, _policy: Policy | None = None) -> tuple:
    d = chunk.data
    costs = d.total_costs
    return (d.rollout_ids, d.returns, d.logging_loglik, costs, d.n_steps)


def _chunk_summary(chunk: Chunk, _policy: Policy | None = None) -> tuple:
    """(rows, smallest and largest reward, whether there are costs) of a one-step piece."""
    d = chunk.data
    return d.n_steps, float(d.rewards.min()), float(d.rewards.max()), d.costs is not None


def _chunk_feature_scale(chunk: Chunk) -> np.ndarray:
    return np.abs(chunk.data.features).max(axis=0)


def _chunk_loglik(chunk: Chunk, policy: Policy) -> tuple[np.ndarray | slice, np.ndarray]:
    d = chunk.data
    return chunk.rollouts, d.rollout_sum(policy.log_prob(chunk.design(policy), d.actions))


def _chunk_loglik_grad(chunk: Chunk, policy: Policy, selected: np.ndarray) -> tuple:
    """grad l_i for the rollouts with ``selected[i]`` (a boolean vector over all rollouts)."""
    d = chunk.data
    keep = selected[chunk.rollouts]
    if not keep.any():
        return chunk.rollout_positions[:0], np.zeros((0, policy.n_params))
    steps = d.per_step(keep)
    grads = policy.grad_log_prob(chunk.design(policy)[steps], d.actions[steps])
    starts = np.concatenate([[0], np.cumsum(d.lengths[keep])[:-1]]).astype(np.int64)
    return chunk.rollout_positions[keep], np.add.reduceat(grads, starts, axis=0)


def _weighted_rows(chunk: Chunk, policy: Policy, rollout_weights: np.ndarray):
    """The chunk's design rows, actions and step weights u_t (the weight of the step's
    rollout), zero-weight steps left out; None when every weight is zero.

    An inner solve passes over the data many times with one weight vector: in memory, the
    chunk keeps the selection for the latest vector (the same object) instead of copying it
    out again on every pass."""
    cached = chunk.__dict__.get("_rows") if chunk.persistent else None
    if cached is not None and cached[0] is rollout_weights and cached[1] == policy.features:
        return cached[2]
    d = chunk.data
    u = d.per_step(rollout_weights[chunk.rollouts])
    rows = u != 0
    selected = None
    if rows.any():
        phi, actions = chunk.design(policy), d.actions
        if not rows.all():
            phi, actions, u = phi[rows], actions[rows], u[rows]
        selected = phi, actions, u
    if chunk.persistent:
        chunk.__dict__["_rows"] = (rollout_weights, policy.features, selected)
    return selected


def add_terms(parts: list, policy: Policy, order: int, blocks: bool) -> tuple:
    """Add the pieces' (value, gradient, Hessian); a piece without terms gives scalar zeros,
    so that no p x p array is made for it (nor at all, below order 2)."""
    value = float(sum(part[0] for part in parts))
    grad, hess = sum(part[1] for part in parts), sum(part[2] for part in parts)
    if np.ndim(grad) == 0:
        grad = np.zeros(policy.n_params)
    if order < 2:
        return value, grad, None
    if np.ndim(hess) == 0:
        n_blocks, size = policy.param_blocks.shape
        hess = np.zeros((n_blocks, size, size) if blocks else (n_blocks * size,) * 2)
    return value, grad, hess


def _chunk_weighted(chunk: Chunk, policy: Policy, rollout_weights: np.ndarray,
                    order: int, blocks: bool = False) -> tuple:
    """sum_t u_t log pi(a_t|x_t), its gradient (order >= 1) and Hessian (order 2; with
    ``blocks`` its diagonal blocks, see :meth:`Policy.weighted_hessian_blocks`)."""
    rows = _weighted_rows(chunk, policy, rollout_weights)
    if rows is None:  # no weighted step here: zeros, added as scalars (no p x p array)
        return 0.0, 0.0, 0.0
    phi, actions, weights = rows
    value, grad, hess = policy.weighted_terms(phi, actions, weights, order, blocks)
    return value, 0.0 if grad is None else grad, 0.0 if hess is None else hess


def _chunk_hvp(chunk: Chunk, policy: Policy, rollout_weights: np.ndarray,
               vectors: np.ndarray) -> np.ndarray:
    """sum_t u_t Hessian_t @ vectors, shape (n_params, m).

    A Krylov subspace takes many products at one point with one set of weights: in memory,
    the chunk keeps its weighted rows and the family's :meth:`~Policy.hvp_state` for the
    latest (weights, point), so each further product is two matrix products and no more."""
    rows = _weighted_rows(chunk, policy, rollout_weights)
    if rows is None:
        return np.zeros_like(vectors)
    point = policy.params.tobytes()
    cached = chunk.__dict__.get("_hvp") if chunk.persistent else None
    if cached is None or cached[0] is not rows or cached[1] != point:
        cached = (rows, point, policy.hvp_state(*rows))
        if chunk.persistent:
            chunk.__dict__["_hvp"] = cached
    phi, actions, weights = rows
    return policy.weighted_hvp(phi, actions, weights, vectors, cached[2])


def _chunk_action_moments(chunk: Chunk, counts: np.ndarray | None) -> np.ndarray:
    """(sum m, sum m a, sum m a^2, max a) over the steps, m the rollout's multiplicity."""
    d = chunk.data
    m = np.ones(d.n_steps) if counts is None else d.per_step(counts[chunk.rollouts])
    return np.array([m.sum(), m @ d.actions, m @ d.actions ** 2, d.actions.max()])


def _chunk_discrete(chunk: Chunk, n_actions: int | None) -> int:
    return chunk.data.discrete_actions(n_actions)


def _apply(fn: Callable, chunk: Chunk | LogValidationError | None, *args):
    """``fn(chunk, *args)``, with a broken rule returned rather than raised, so that the pass
    goes on and counts it in every piece; a piece that failed to validate passes through."""
    if chunk is None or isinstance(chunk, LogValidationError):
        return chunk  # None: a piece with none of the part's rollouts
    try:
        return fn(chunk, *args)
    except LogValidationError as exc:
        return exc


def _whole_input(errors: Sequence[LogValidationError]) -> LogValidationError:
    """One error for the pieces' errors (in input order): the first piece's rule, with the rows
    that break it counted over every piece and the first of them in the whole input."""
    first = errors[0]
    same = [e for e in errors if (e.column, e.rule) == (first.column, first.rule) and e.n_bad]
    if not same:
        return first
    rows = [e.first_row for e in same if e.first_row is not None]
    return LogValidationError(first.column, first.rule, sum(e.n_bad for e in same),
                              min(rows) if rows else None)


# ------------------------------------------------------------------ the interface
class DataSource(ABC):
    """A log as the optimiser sees it: per-rollout totals, and passes over the steps."""

    feature_names: tuple[str, ...]
    totals: RolloutTotals
    #: whether the steps are held in memory (the exact strategy needs them)
    in_memory: bool = False

    #: passes over the data so far (each reads every step once)
    passes: int = 0
    #: whether every rollout is a single step (a bandit log)
    one_step: bool = False
    #: (smallest, largest) return of a rollout
    return_range: tuple[float, float]
    #: the most steps one piece of a pass holds (its temporaries follow it)
    piece_rows: int
    #: the cost columns it holds, in the order of ``totals.costs``' columns
    cost_columns: tuple[str, ...] = ()

    @property
    def has_costs(self) -> bool:
        return bool(self.cost_columns)

    @property
    def data(self) -> LoggedData:
        """The steps, for back ends that hold them (``in_memory``)."""
        raise TypeError("the steps of a streamed or distributed log are not in memory")

    @abstractmethod
    def _map(self, fn: Callable, *args) -> list:
        """``[fn(chunk, *args) for chunk in the data]``, in any order."""

    def run_pass(self, fn: Callable, *args) -> list:
        """One counted pass: :meth:`_map`. A rule broken in some pieces is reported once the
        pass is over, counted over every piece (see :func:`_whole_input`)."""
        self.passes += 1
        results = [r for r in self._map(fn, *args) if r is not None]
        errors = [r for r in results if isinstance(r, LogValidationError)]
        if errors:
            raise _whole_input(errors)
        return results

    @property
    def n_rollouts(self) -> int:
        return self.totals.n_rollouts

    @property
    def n_steps(self) -> int:
        return self.totals.n_steps

    def _per_rollout(self, results: list, *width: int) -> np.ndarray:
        out = np.zeros((self.n_rollouts, *width))
        for index, values in results:
            # add, never assign: rollouts may span pieces (inside one piece each is once)
            out[index] += values
        return out

    def loglik(self, policy: Policy) -> np.ndarray:
        """l_i under ``policy``, shape (n_rollouts,)."""
        if self.one_step and policy.uniform_log_prob is not None:  # alike at every step:
            return np.broadcast_to(policy.uniform_log_prob, (self.n_rollouts,))  # no pass
        return self._per_rollout(self.run_pass(_chunk_loglik, policy))

    def loglik_grad(self, policy: Policy, selected: np.ndarray) -> np.ndarray:
        """grad l_i for the selected rollouts, in order, shape (n_selected, n_params): only
        those rows are ever allocated."""
        selected = np.asarray(selected, dtype=bool)
        position = np.cumsum(selected) - 1  # global rollout index -> row among the selected
        out = np.zeros((int(selected.sum()), policy.n_params))
        for index, values in self.run_pass(_chunk_loglik_grad, policy, selected):
            out[position[index]] += values  # add, never assign: rollouts may span pieces
        return out

    def weighted_loglik(self, policy: Policy, rollout_weights: np.ndarray, order: int = 2,
                        blocks: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
        """sum_i u_i l_i(theta) with its gradient and Hessian (``order`` 0: value only, 1:
        gradient only, 2: all three; with ``blocks`` the Hessian's diagonal blocks along
        :attr:`Policy.param_blocks`, shape (n_blocks, size, size)), in one pass."""
        results = self.run_pass(_chunk_weighted, policy, np.asarray(rollout_weights, float), order,
                            blocks)
        return add_terms(results, policy, order, blocks)

    def weighted_hvp(self, policy: Policy, rollout_weights: np.ndarray,
                     vectors: np.ndarray) -> np.ndarray:
        """The Hessian of sum_i u_i l_i(theta) times ``vectors`` (n_params, m), in one pass,
        without forming the Hessian (for families that override :meth:`Policy.weighted_hvp`)."""
        vectors = np.asarray(vectors, dtype=np.float64).reshape(policy.n_params, -1)
        return sum(self.run_pass(_chunk_hvp, policy, np.asarray(rollout_weights, dtype=np.float64),
                             vectors))

    def action_moments(self) -> tuple[float, float, float]:
        """(mean, standard deviation, max) of the logged actions, in one pass."""
        totals = self.__dict__.get("totals")  # a streamed one-step log keeps none: counts 1
        parts = np.array(self.run_pass(_chunk_action_moments,
                                       None if totals is None else totals.counts))
        n, s1, s2 = parts[:, :3].sum(axis=0)
        top = parts[:, 3].max()
        mean = s1 / n
        return float(mean), float(np.sqrt(max(s2 / n - mean ** 2, 0.0))), float(top)

    def feature_scale(self) -> np.ndarray:
        """The largest magnitude of each feature, in one pass."""
        return np.max(self.run_pass(_chunk_feature_scale), axis=0)

    def discrete_actions(self, n_actions: int | None = None) -> int:
        """Check that the actions are 0..K-1 with probabilities <= 1 and return K (see
        :meth:`LoggedData.discrete_actions`); K = max action + 1 by default (at least 2)."""
        # one pass: a piece that infers its own K checks nothing that the largest K would not
        found = self.run_pass(_chunk_discrete, None if n_actions is None else int(n_actions))
        return int(n_actions) if n_actions is not None else max(found)

    def restricted(self, part: Part) -> DataSource:
        """The same log restricted to the rollouts of ``part`` (see :mod:`ipower_cvx.trust`)."""
        raise ParameterError(f"{type(self).__name__} cannot be split: pass a LoggedData or a "
                             "Parquet path")

    def close(self) -> None:  # noqa: B027 (nothing to release by default)
        """Release what the back end holds (a Dask client)."""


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
                      starts=counting[:r1 - r0] if one_step else data.starts[r0:r1] - s0)


class InMemory(DataSource):
    """The whole log in memory (a :class:`LoggedData`), passed over in slices of whole rollouts.

    ``counts`` gives each rollout's multiplicity (see :func:`compress`).
    """

    in_memory = True

    def __init__(self, data: LoggedData, counts: np.ndarray | None = None,
                 batch_rows: int = BATCH_ROWS):
        self._data, self.batch_rows = data, batch_rows
        self.feature_names = data.feature_names
        counting = np.arange(min(batch_rows, data.n_rollouts))
        self.chunks = [Chunk(_sub(data, r0, r1, counting), slice(r0, r1), persistent=True)
                       for r0, r1 in _slices(data, batch_rows)]
        self.piece_rows = max(chunk.data.n_steps for chunk in self.chunks)
        merged = counts is not None
        # all 1 unless merged: a read-only view of one number, not a vector
        counts = (np.broadcast_to(1.0, (data.n_rollouts,)) if counts is None
                  else np.asarray(counts, float))
        self.one_step = data.n_rollouts == data.n_steps
        self.return_range = (float(data.returns.min()), float(data.returns.max()))
        self.cost_columns = data.cost_columns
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
    if data.n_rollouts != data.n_steps or data.distinct_steps:
        return None
    columns = [data.features, data.actions, data.log_propensities, data.rewards]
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


# ------------------------------------------------------------------ Parquet back ends
def _trusted_chunk(table, offset: int, features, cost_columns: tuple[str, ...],
                   part: Part | None = None) -> Chunk | None:
    """A piece of a one-step log already validated by an earlier pass, straight from Arrow:
    validation happens once, at the boundary (the opening pass), not on every pass. With a
    ``part``, only its rows (None when it has none here)."""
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

    features = tuple(features) if features is not None else tuple(
        c for c in names if c.startswith("x_"))
    n = table.num_rows
    logp = (column("log_propensity") if "log_propensity" in names
            else np.log(column("propensity")))
    # the features are written straight into the design matrix with its intercept column, so
    # that neither a stack of the columns nor the intercept's copy is made again
    design = np.empty((n, len(features) + 1))
    design[:, -1] = 1.0
    for j, name in enumerate(features):
        design[:, j] = column(name)
    return _one_step_chunk(design, features, column("action"), logp, column("reward"),
                           np.column_stack([column(c) for c in cost_columns])
                           if cost_columns else None, rows, cost_columns)


def _one_step_chunk(design: np.ndarray, features: tuple[str, ...], actions: np.ndarray,
                    log_propensities: np.ndarray, rewards: np.ndarray,
                    costs: np.ndarray | None, rows: np.ndarray,
                    cost_columns: tuple[str, ...] = ()) -> Chunk:
    """A piece of a one-step log from its columns, the design matrix (features, then the
    intercept's 1) given: both designs a policy may ask for are views of it."""
    data = LoggedData(features=design[:, :-1], feature_names=features, actions=actions,
                      log_propensities=log_propensities, rewards=rewards, costs=costs,
                      cost_columns=cost_columns,
                      rollout_ids=rows, starts=np.arange(rows.size, dtype=np.int64),
                      source_rows=rows, design_with_intercept=design)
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

        folder = Path(folder)
        free = shutil.disk_usage(folder).free
        if needed_bytes > free:
            raise ParameterError(f"cache_dir {folder}: the decoded log needs about "
                             f"{needed_bytes / 2**30:.1f} GiB, {free / 2**30:.1f} GiB free "
                             "(choose another folder, or stream without a cache)")
        handle, self.path = tempfile.mkstemp(prefix="ipower-cvx-", suffix=".f64", dir=folder)
        self._file: Any = os.fdopen(handle, "wb")
        self._remove = weakref.finalize(self, _remove_file, self.path)
        self.pieces: list[tuple[int, int, int, int]] = []  # (byte offset, rows, width, columns)
        self.complete = False

    def add(self, chunk: Chunk) -> None:
        d = chunk.data
        design = d.design(True)
        columns = [d.actions, d.log_propensities, d.rewards] + ([] if d.costs is None
                                                                else list(d.costs.T))
        self.pieces.append((self._file.tell(), d.n_steps, design.shape[1], len(columns)))
        design.tofile(self._file)
        np.stack(columns).tofile(self._file)
        chunk.rollout_positions.astype(np.int64, copy=False).tofile(self._file)

    def finish(self) -> None:
        self._file.close()
        self.complete = True

    def chunks(self, features: tuple[str, ...], cost_columns: tuple[str, ...]
               ) -> Iterator[Chunk]:
        with open(self.path, "rb") as file:
            for offset, n, width, k in self.pieces:
                file.seek(offset)
                design = np.fromfile(file, np.float64, n * width).reshape(n, width)
                columns = np.fromfile(file, np.float64, k * n).reshape(k, n)
                rows = np.fromfile(file, np.int64, n)
                yield _one_step_chunk(design, features, columns[0], columns[1], columns[2],
                                      columns[3:].T if k > 3 else None, rows, cost_columns)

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
                ids: np.ndarray | None, part: Part | None = None) -> Chunk | None:
    """Validate a piece that starts at row ``offset`` of the input (every row, whatever its
    part, so that every back end and part sees the same errors); keep the rollouts of ``part``
    (None when it has none here); index them."""
    column = None if part is None else part.split.column
    try:
        data = LoggedData.from_arrow(table, features=features, cost_column=cost_column,
                                     holdout_column=column)
    except LogValidationError as exc:
        if exc.first_row is None or exc.n_bad == 0:
            raise
        raise LogValidationError(exc.column, exc.rule, exc.n_bad, exc.first_row + offset) from None
    data = replace(data, source_rows=data.source_rows + offset)
    bandit = "rollout" not in table.column_names
    if bandit:  # rollout = row of the input
        data = replace(data, rollout_ids=data.rollout_ids + offset)
    if part is not None:
        keep = part.keep(data.rollout_ids, data.marked)
        if not keep.any():
            return None
        data = data.select(keep)
    if bandit:
        return Chunk(data, data.rollout_ids)
    index = None if ids is None else np.searchsorted(ids, data.rollout_ids)
    return Chunk(data, index)


def _validated_chunk(table, offset: int, features, cost_column, ids: np.ndarray | None,
                     part: Part | None = None) -> Chunk | LogValidationError | None:
    """:func:`_read_chunk` of an Arrow table, with a broken rule returned (see :func:`_apply`)."""
    try:
        return _read_chunk(table, offset, features, cost_column, ids, part)
    except LogValidationError as exc:
        return exc


def _bar(items, progress: bool, total: int | None):
    """A progress bar over one pass (on stderr, only when it is a terminal)."""
    if not progress:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, total=total, desc="data pass", unit="piece", leave=False, disable=None)


class _ParquetSource(DataSource):
    """Shared by the streamed and the Dask back ends: the opening pass builds the totals.

    ``progress`` shows a bar over the pieces of every pass (when stderr is a terminal).
    """

    #: False for a copy restricted to a part (:meth:`restricted`): it closes nothing it shares
    _owner = True

    def __init__(self, path: str | os.PathLike, features: Sequence[str] | None = None,
                 cost_column: str | Sequence[str] | None = "cost", batch_rows: int = BATCH_ROWS,
                 progress: bool = False, holdout_column: str | None = None,
                 part: Part | None = None):
        self.path = Path(path)
        self._parts = parquet_parts(self.path)
        names = self._parts.schema.names
        self.cost_columns = present_costs(cost_column, names)
        if holdout_column is not None and holdout_column not in names:
            raise LogValidationError(holdout_column, "holdout column is missing")
        self.columns = schema_columns(names, features, cost_column, holdout_column)
        # the pieces are read with the cost columns the schema has
        self.features, self.cost_column, self.batch_rows = features, self.cost_columns, batch_rows
        self.progress = progress
        self._start(part)

    def _start(self, part: Part | None) -> None:
        """The opening pass: every piece validated, the totals of ``part``'s rollouts built."""
        self.part, self.passes = part, 0
        self.__dict__.pop("totals", None)
        self._ids_future: Any = None
        self._n_batches: int | None = None
        self._ids: np.ndarray | None = None
        self._validated = False  # every piece is validated until the opening pass is done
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
        self.feature_names = self._feature_names()
        if self.one_step:
            parts = self.run_pass(_chunk_summary)
            if not parts:
                raise LogValidationError("*", "the logs are empty: at least one row is needed")
            self._n_batches = len(parts)
            self._rows = int(sum(p[0] for p in parts))
            self.return_range = (float(min(p[1] for p in parts)), float(max(p[2] for p in parts)))
            return
        self.totals = self._rollout_totals()
        self.return_range = (float(self.totals.returns.min()), float(self.totals.returns.max()))

    def _rollout_totals(self) -> RolloutTotals:
        parts = self.run_pass(_chunk_totals)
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

        costs = None
        if parts[0][3] is not None:  # (n_rollouts, n_costs), summed column by column
            costs = np.column_stack([total(c) for c in column(3).T])
        if not self.one_step:
            self._ids = unique
        return RolloutTotals(ids=unique, returns=total(column(1)),
                             logging_loglik=total(column(2)), costs=costs,
                             counts=np.ones(n), n_steps=int(sum(p[4] for p in parts)))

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

    def _feature_names(self) -> tuple[str, ...]:
        if self.features is not None:
            return tuple(self.features)
        return tuple(c for c in self.columns if c.startswith("x_"))


def _batches(path: str, batch_rows: int, columns: list[str]):
    """The record batches of one file; pyarrow's failures (a corrupt or truncated file) become
    one :class:`LogReadError` naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        # no pre-buffering: it would read a whole row group's byte ranges at once, and with
        # it peak memory follows the row-group size instead of the batch size
        file = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 22)
        yield from file.iter_batches(batch_size=batch_rows, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise unreadable(path, exc) from None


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
                 cache_dir: str | os.PathLike | None = None):
        if cache_dir is not None and not Path(cache_dir).is_dir():
            raise ParameterError(f"cache_dir {cache_dir}: no such folder")
        self.cache_dir = cache_dir
        super().__init__(path, features, cost_column, batch_rows, progress, holdout_column)

    def _start(self, part: Part | None) -> None:
        self._cache: PieceCache | None = None  # a restricted copy writes its own
        super()._start(part)

    def _chunks(self) -> Iterator[Chunk | LogValidationError | None]:
        if self._cache is not None and self._cache.complete:
            yield from self._cache.chunks(self.feature_names, self.cost_columns)
            return
        writer = None
        if self._validated and self.one_step and self.cache_dir is not None:
            width = len(self.feature_names) + 6  # design with its 1, four columns, row ids
            writer = self._cache = PieceCache(self.cache_dir, 8 * width * self.n_steps)
        offset = 0
        for path in self._parts.files:
            for batch in _batches(path, self.batch_rows, self.columns):
                if batch.num_rows == 0:
                    continue
                if self._validated and self.one_step:
                    chunk = _trusted_chunk(batch, offset, self.features, self.cost_column,
                                           self.part)
                    if writer is not None and chunk is not None:
                        writer.add(chunk)
                    yield chunk
                else:
                    yield _validated_chunk(batch, offset, self.features, self.cost_column,
                                           self._ids, self.part)
                offset += batch.num_rows
        if writer is not None:
            writer.finish()

    def close(self) -> None:
        if self._cache is not None:
            self._cache.close()

    def _map(self, fn, *args):
        return [_apply(fn, chunk, *args)
                for chunk in _bar(self._chunks(), self.progress, self._n_batches)]


def _dask_piece(piece: tuple[str, int, int], columns, features, cost_column, ids, trusted,
                part, fn, args):
    """On a worker: read one row group, validate it (unless a one-step log already validated),
    run ``fn`` on it."""
    import pyarrow.parquet as pq

    import pyarrow as pa

    path, row_group, offset = piece
    try:
        table = pq.ParquetFile(path).read_row_group(row_group, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise unreadable(f"{path} (row group {row_group})", exc) from None
    chunk = (_trusted_chunk(table, offset, features, cost_column, part) if trusted
             else _validated_chunk(table, offset, features, cost_column, ids, part))
    return _apply(fn, chunk, *args)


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
                 wait_workers: float = WAIT_WORKERS, holdout_column: str | None = None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise MissingExtraError("the Dask back end needs the 'dask' extra: "
                              "pip install 'ipower-cvx[dask]'") from None
        self.scheduler = scheduler
        if scheduler == "local":
            # the workers' own logs (a failed task's traceback among them) stay off the
            # terminal: the error reaches the caller as one typed exception
            self._cluster: LocalCluster | None = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.CRITICAL)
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
            super().__init__(path, features, cost_column, batch_rows, progress, holdout_column)
        except BaseException:
            self.close()
            raise

    def _piece_rows(self) -> int:  # a piece is a row group
        offsets = [offset for _, _, offset in self._pieces()] + [self._parts.rows]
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

    def _pieces(self) -> list[tuple[str, int, int]]:
        if not hasattr(self, "_piece_list"):
            import pyarrow as pa
            import pyarrow.parquet as pq

            pieces, offset = [], 0
            for path in self._parts.files:
                try:
                    meta = pq.ParquetFile(path).metadata
                except (pa.ArrowException, OSError) as exc:
                    raise unreadable(path, exc) from None
                for g in range(meta.num_row_groups):
                    pieces.append((str(Path(path).resolve()), g, offset))
                    offset += meta.row_group(g).num_rows
            self._piece_list = pieces
        return self._piece_list

    def _map(self, fn, *args):
        shipped = [self.client.scatter(a, broadcast=True, hash=False) if isinstance(a, np.ndarray) else a
                   for a in args]
        if self._ids is not None and self._ids_future is None:
            self._ids_future = self.client.scatter(self._ids, broadcast=True, hash=False)
        ids = self._ids_future
        trusted = self._validated and self.one_step
        futures = [self.client.submit(_dask_piece, piece, self.columns, self.features,
                                      self.cost_column, ids, trusted, self.part, fn,
                                      tuple(shipped),
                                      pure=False)
                   for piece in self._pieces()]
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


def open_source(logs: Any, *, features: Sequence[str] | None = None,
                cost_column: str | Sequence[str] | None = "cost", stream: bool = False,
                scheduler: str | None = None, workers: int = 2,
                batch_rows: int = BATCH_ROWS, progress: bool = False,
                wait_workers: float = WAIT_WORKERS, holdout_column: str | None = None,
                cache_dir: str | os.PathLike | None = None) -> DataSource:
    """A :class:`DataSource` for ``logs``: a DataSource (returned as is), a LoggedData, or a
    Parquet path (read into memory, streamed with ``stream=True``, or on Dask with
    ``scheduler``); ``cache_dir`` is :class:`ParquetStream`'s."""
    if isinstance(logs, DataSource):
        return logs
    if isinstance(logs, LoggedData):
        return InMemory(logs, batch_rows=batch_rows)
    if scheduler is not None:
        return DaskSource(logs, features, cost_column, scheduler, workers, batch_rows, progress,
                          wait_workers, holdout_column)
    if stream:
        return ParquetStream(logs, features, cost_column, batch_rows, progress, holdout_column,
                             cache_dir)
    return InMemory(LoggedData.from_parquet(logs, features=features, cost_column=cost_column,
                                            holdout_column=holdout_column),
                    batch_rows=batch_rows)
