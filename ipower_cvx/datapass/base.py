"""The pass contract: :class:`DataSource`, the pieces it maps a chunk function over
(:class:`Chunk`), the per-rollout totals the driver keeps, and the chunk functions every
back end runs (module-level, so that Dask can send them to its workers)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import LogValidationError, ParameterError
from ..logs import LoggedData
from ..policies import Policy
from ..pooling import Pool, add_round_sums, ess_table, round_sums
from ..split import Part

#: steps per piece for the in-memory and streamed back ends
BATCH_ROWS = 1 << 18
#: seconds to reach a running Dask scheduler, and to wait for its first worker
CONNECT_SECONDS = 30
WAIT_WORKERS = 180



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
    #: the step values, in the order of ``data``'s steps, of a validated piece of a log with a
    #: step column (for the check of repeated pairs across pieces); None otherwise
    steps: np.ndarray | None = None
    #: the multiplicity of each of its rollouts, when identical rows were merged (in memory,
    #: see :func:`~ipower_cvx.datapass.compress`); None: each counts once
    counts: np.ndarray | None = None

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
        return policy.design(data.design(False))  # raises: it names both feature lists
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
def _chunk_totals(chunk: Chunk, pool: Pool | None = None) -> tuple:
    """(rollout ids, returns, logging log-likelihoods, costs, steps; when the log has a step
    column, the first and last step of each rollout and the ids of the rollouts that hold a
    step twice; with a ``pool``, :func:`_chunk_rounds_of_rollouts`; the rows with an unseen
    categorical level) of a piece."""
    d = chunk.data
    spans = repeated = None
    if chunk.steps is not None:
        last = np.append(d.starts[1:], d.n_steps) - 1
        spans = np.column_stack([chunk.steps[d.starts], chunk.steps[last]])
        ids = d.per_step(d.rollout_ids)
        twice = (chunk.steps[1:] == chunk.steps[:-1]) & (ids[1:] == ids[:-1])
        repeated = np.unique(ids[1:][twice])
    return (d.rollout_ids, d.returns, d.logging_loglik, d.total_costs, d.n_steps, spans,
            repeated, None if pool is None else _chunk_rounds_of_rollouts(chunk, pool),
            d.unseen_levels)


def _chunk_rounds_of_rollouts(chunk: Chunk, pool: Pool) -> tuple:
    """Per rollout of a piece of a rollout log read with a logger column: its round, its
    steps here, the input row of its first step here and the smallest (for messages), and
    sum_t log pi_j(a_t | x_t) of its steps here under every logger j (none without loggers)."""
    d = chunk.data
    assert d.rounds is not None  # read with the pool's column
    return (d.rounds, d.lengths, d.source_rows[d.starts],
            np.minimum.reduceat(d.source_rows, d.starts), pool.trajectory_logliks(d))


def _chunk_round_sums(chunk: Chunk, policy: Policy) -> np.ndarray:
    """:func:`~ipower_cvx.pooling.round_sums` of a one-step piece's weights under ``policy``."""
    d = chunk.data
    if d.rounds is None:
        raise ParameterError("read the log with a logger column to tell its rounds")
    return round_sums(d.rounds, policy.log_prob(chunk.design(policy), d.actions)
                      - d.log_propensities)


def _chunk_pairs(chunk: Chunk, rollouts: np.ndarray) -> tuple:
    """(rollout id, step, input row) of each of the piece's steps in ``rollouts`` (sorted)."""
    d, steps = chunk.data, chunk.steps
    assert steps is not None  # a validated piece of a log with a step column
    ids = d.per_step(d.rollout_ids)
    keep = np.isin(ids, rollouts)
    return ids[keep], steps[keep], d.source_rows[keep]


def _chunk_summary(chunk: Chunk, _policy: Policy | None = None) -> tuple:
    """(rows, smallest and largest reward, whether there are costs, rows with an unseen
    categorical level) of a one-step piece."""
    d = chunk.data
    return (d.n_steps, float(d.rewards.min()), float(d.rewards.max()), d.costs is not None,
            d.unseen_levels)


def _chunk_feature_scale(chunk: Chunk) -> np.ndarray:
    d = chunk.data
    if d.sparse:  # the design as held, less its intercept column (no copy of the rest)
        return abs(d.design(True)).max(axis=0).toarray()[:-1]
    return np.abs(d.design(False)).max(axis=0)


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
    if d.n_rollouts == d.n_steps:  # one step each: the rows are the rollouts' gradients
        return chunk.rollout_positions[keep], grads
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


def total(parts: Sequence[np.ndarray]) -> np.ndarray:
    """The sum of a pass's per-piece arrays (``sum`` typed as an array: a pass has a piece)."""
    return sum(parts, start=np.zeros(()))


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


def _chunk_action_moments(chunk: Chunk, counts: np.ndarray | None,
                          transform: Any = None) -> np.ndarray:
    """(sum m, sum m a, sum m a^2, max a, min of the actions as logged) over the steps, m the
    rollout's multiplicity, a the actions or ``transform`` of them (a numpy function)."""
    d = chunk.data
    m = np.ones(d.n_steps) if counts is None else d.per_step(counts[chunk.rollouts])
    a = d.actions if transform is None else transform(d.actions)
    return np.array([m.sum(), m @ a, m @ a ** 2, a.max(), d.actions.min()])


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
    #: whether the input stores the actions as integers (see LoggedData.integer_actions)
    integer_actions: bool = False
    #: the round of each rollout of a rollout log read with a logger column (a one-step
    #: log's rounds stay in its pieces)
    rounds: np.ndarray | None = None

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
        return total(self.run_pass(_chunk_hvp, policy,
                                   np.asarray(rollout_weights, dtype=np.float64), vectors))

    def action_moments(self, transform: Any = None) -> tuple[float, float, float, float]:
        """(mean, standard deviation, max) of the logged actions (or of ``transform`` of them,
        a numpy function such as ``np.log``), and the smallest action as logged, in one pass."""
        totals = self.__dict__.get("totals")  # a streamed one-step log keeps none: counts 1
        parts = np.array(self.run_pass(_chunk_action_moments,
                                       None if totals is None else totals.counts, transform))
        n, s1, s2 = parts[:, :3].sum(axis=0)
        top, bottom = parts[:, 3].max(), parts[:, 4].min()
        mean = s1 / n
        return (float(mean), float(np.sqrt(max(s2 / n - mean ** 2, 0.0))), float(top),
                float(bottom))

    def feature_scale(self) -> np.ndarray:
        """The largest magnitude of each feature, in one pass."""
        return np.max(self.run_pass(_chunk_feature_scale), axis=0)

    def discrete_actions(self, n_actions: int | None = None) -> int:
        """Check that the actions are 0..K-1 with probabilities <= 1 and return K (see
        :meth:`LoggedData.discrete_actions`); K = max action + 1 by default (at least 2)."""
        # one pass: a piece that infers its own K checks nothing that the largest K would not
        found = self.run_pass(_chunk_discrete, None if n_actions is None else int(n_actions))
        return int(n_actions) if n_actions is not None else max(found)

    def round_table(self, policy: Policy) -> list[dict]:
        """Per round of a log read with a logger column: its rollouts and the effective
        sample size of ``policy``'s weights on them (see :func:`~ipower_cvx.pooling.ess_table`),
        in one pass."""
        if self.one_step:
            return ess_table(add_round_sums(self.run_pass(_chunk_round_sums, policy)))
        if self.rounds is None:
            raise ParameterError("read the log with a logger column to tell its rounds")
        return ess_table(round_sums(self.rounds, self.loglik(policy) - self.totals.logging_loglik))

    def restricted(self, part: Part) -> DataSource:
        """The same log restricted to the rollouts of ``part`` (see :mod:`ipower_cvx.trust`)."""
        raise ParameterError(f"{type(self).__name__} cannot be split: pass a LoggedData or a "
                             "Parquet path")

    def close(self) -> None:  # noqa: B027 (nothing to release by default)
        """Release what the back end holds (a Dask client)."""
