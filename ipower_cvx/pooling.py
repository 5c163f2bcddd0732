"""Pooling rounds logged by different policies: the balance heuristic.

The deployment loop logs round j with the policy pi_j it deployed: n_j rows, N in all. Each
row's own propensity pi_j(a | x) gives an unbiased estimate, but a row that the new policy
likes far more than its own logger did gets a huge weight. The balance heuristic (multiple
importance sampling, Veach and Guibas 1995) weighs every row against the mixture of all the
loggers instead:

    q(a | x) = sum_j (n_j / N) pi_j(a | x),     w = pi(a | x) / q(a | x),

with every logger evaluated on every row. Since q >= (n_j / N) pi_j for each j, a weight is at
most min_j (N / n_j) pi(a | x) / pi_j(a | x): never more than N / n_j times the weight against
any single round. Why it stays unbiased is in docs/design.md ("Pooling rounds").

One-step logs (each row a rollout), in every back end: the mixture replaces each row's log
propensity (in memory once; streamed and on Dask in every piece, after a pass that counts the
rounds), so the estimates, the bound, the held-out part and the gate all weigh against it. A
rollout log, in every back end: a rollout is logged whole by one round, and its log-likelihood
becomes log sum_j (n_j / N) prod_t pi_j(a_t | x_t) (streamed and on Dask, the pieces' sums
of log pi_j are added per rollout on the driver, then mixed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .errors import LogValidationError, ParameterError
from .logs import LoggedData
from .policies import Policy, load_policy
from .scoring import Scorer


def load_loggers(specs: Sequence[str]) -> tuple[Scorer, ...]:
    """The deployed policies of rounds 0, 1, ...: ``FILE`` as ``act`` deploys it by default,
    ``FILE@epsilon=E`` as ``act --epsilon E``, ``FILE@greedy`` as ``act --greedy`` (both may
    be given)."""
    loggers = []
    for spec in specs:
        path, *modes = str(spec).split("@")
        epsilon, greedy = 0.0, False
        for mode in modes:
            if mode == "greedy":
                greedy = True
            elif mode.startswith("epsilon="):
                try:
                    epsilon = float(mode[len("epsilon="):])
                except ValueError:
                    raise ParameterError(f"logger {spec}: epsilon= takes a number") from None
            else:
                raise ParameterError(f"logger {spec}: FILE, FILE@epsilon=E or FILE@greedy")
        loggers.append(Scorer(load_policy(path), epsilon, greedy))
    return tuple(loggers)


@dataclass(frozen=True)
class Pool:
    """The policies the rounds deployed (``loggers[j]`` logged the rows whose ``column`` is j)
    and each round's rows over the whole log (``counts``, set by :meth:`counted`): the mixture
    q every row is weighed against. ``names`` name the loggers in messages (their files).
    With no loggers, only the rounds are read (each row keeps its own propensity)."""

    column: str
    loggers: tuple[Scorer, ...]
    names: tuple[str, ...]
    counts: np.ndarray | None = None

    @property
    def mixes(self) -> bool:
        """Whether the rows are weighed against a mixture (False: the rounds are read, for
        :func:`round_table`, and each row keeps its own propensity)."""
        return bool(self.loggers)

    def check_features(self, features: Sequence[str]) -> None:
        """Every logger takes the features the fit reads (its design is theirs)."""
        for name, logger in zip(self.names, self.loggers):
            if logger.features != tuple(features):
                raise ParameterError(f"{name} takes the features {list(logger.features)}, the "
                                     f"log was read with {list(features)}: every logger's "
                                     "policy must take the features the fit reads")

    def counted(self, counts: np.ndarray) -> Pool:
        """The same pool, with n_j (the rows of each round in the whole log; a round with a
        logger but no rows counts 0, and has no share of the mixture)."""
        counts = np.asarray(counts, dtype=np.float64)
        return replace(self, counts=np.pad(counts, (0, max(0, len(self.loggers) - counts.size))))

    def log_q(self, features: np.ndarray, actions: np.ndarray, rounds: np.ndarray,
              rows: np.ndarray, logged: np.ndarray | None = None) -> np.ndarray:
        """log q(a | x) of one-step rows from the whole log's ``rows`` (for messages); with
        the ``logged`` log propensities, each row's own logger is checked to give its own."""
        self._check_rounds(rounds, rows)
        log_pi = np.column_stack([_log_prob(logger, features, actions, rows)
                                  for logger in self.loggers])
        return self._mixture(log_pi, rounds, rows, logged)

    def log_q_rollouts(self, data: LoggedData, rounds: np.ndarray) -> np.ndarray:
        """log q_i = log sum_j (n_j / N) prod_t pi_j(a_it | x_it) of each rollout of
        ``data`` (n_j counts rollouts), its own logger checked against its logged l_0i."""
        return self.log_q_trajectories(self.trajectory_logliks(data), rounds,
                                       data.source_rows[data.starts], data.logging_loglik)

    def trajectory_logliks(self, data: LoggedData) -> np.ndarray:
        """sum_t log pi_j(a_it | x_it) of each rollout of ``data`` under each logger j, shape
        (n_rollouts, J): the steps of a rollout split across pieces add up."""
        log_pi = np.empty((data.n_rollouts, len(self.loggers)))
        for j, logger in enumerate(self.loggers):
            log_pi[:, j] = data.rollout_sum(_log_prob(logger, data.design(False), data.actions,
                                                      data.source_rows))
        return log_pi

    def log_q_trajectories(self, log_pi: np.ndarray, rounds: np.ndarray, rows: np.ndarray,
                           logged: np.ndarray) -> np.ndarray:
        """log q_i from whole rollouts' :meth:`trajectory_logliks` ``log_pi``, their rounds,
        the input rows of their first steps and their logged log-likelihoods."""
        self._check_rounds(rounds, rows)
        return self._mixture(log_pi, rounds, rows, logged)

    def _check_rounds(self, rounds: np.ndarray, rows: np.ndarray) -> None:
        j_max = len(self.loggers)
        if rounds.size and rounds.max() >= j_max:
            bad = rounds >= j_max
            raise LogValidationError(self.column, f"round {int(rounds[bad][0])} has no logger "
                                     f"policy ({j_max} given, for rounds 0 to {j_max - 1})",
                                     int(bad.sum()), int(rows[np.flatnonzero(bad)[0]]))

    def _mixture(self, log_pi: np.ndarray, rounds: np.ndarray, rows: np.ndarray,
                 logged: np.ndarray | None) -> np.ndarray:
        """logsumexp_j (log(n_j / N) + log_pi[:, j]), after the check of each own logger."""
        assert self.counts is not None, "count the rounds first"
        if logged is not None:
            self._check_own(log_pi, rounds, rows, logged)
        with np.errstate(divide="ignore"):  # a round with no rows has no share of the mixture
            log_share = np.log(self.counts[:len(self.loggers)] / self.counts.sum())
        return np.logaddexp.reduce(log_pi + log_share, axis=1)

    def _check_own(self, log_pi: np.ndarray, rounds: np.ndarray, rows: np.ndarray,
                   logged: np.ndarray) -> None:
        """Each row's own round's logger gives the propensity it logged (to 1e-6, relative):
        otherwise q would not be the logging process."""
        off = ~np.isclose(log_pi[np.arange(len(rounds)), rounds], logged, rtol=1e-6, atol=1e-9)
        if off.any():
            first = int(np.flatnonzero(off)[0])
            j = int(rounds[first])
            raise LogValidationError(
                "propensity", f"round {j} did not log the propensities of {self.names[j]}: give "
                "each round's own policy, in round order", int((off & (rounds == j)).sum()),
                int(rows[first]))


def _log_prob(logger: Scorer, features: np.ndarray, actions: np.ndarray, rows: np.ndarray
              ) -> np.ndarray:
    """log of the logged action's probability (or density) as ``logger`` deployed it."""
    if logger.n_actions is None:
        policy = logger.policy
        return policy.log_prob(policy.design(features), actions)
    a = actions.astype(np.int64)
    bad = (a < 0) | (a >= logger.n_actions)
    if bad.any():
        raise LogValidationError("action", f"must be < n_actions = {logger.n_actions} of every "
                                 "logger", int(bad.sum()), int(rows[np.flatnonzero(bad)[0]]))
    return logger.log_probabilities(features)[np.arange(a.size), a]


def _rounds_of(data: LoggedData, column: str) -> np.ndarray:
    if data.rounds is None:
        raise ParameterError(f"read the log with logger_column={column!r} to pool its rounds")
    return data.rounds


def pooled(data: LoggedData, loggers: Sequence[Scorer], column: str = "round",
           names: Sequence[str] | None = None) -> LoggedData:
    """``data`` (read with ``logger_column=column``) weighed against the mixture of
    ``loggers`` (see :class:`Pool`; ``names`` name them in messages): in a one-step log each
    row's log propensity becomes log q(a | x); in a rollout log each rollout's log-likelihood
    becomes log q_i, the mixture of the loggers' trajectory probabilities. No loggers: ``data``
    as it is."""
    rounds = _rounds_of(data, column)
    if not loggers:
        return data
    pool = Pool(column, tuple(loggers), tuple(names) if names is not None
                else tuple(f"logger {j}" for j in range(len(loggers))))
    pool.check_features(data.feature_names)
    pool = pool.counted(np.bincount(rounds))
    if data.n_rollouts != data.n_steps:
        return replace(data, pooled_loglik=pool.log_q_rollouts(data, rounds))
    return replace(data, log_propensities=pool.log_q(data.design(False), data.actions, rounds,
                                                     data.source_rows, data.log_propensities))


# ------------------------------------------------------------------ each round's weights
def round_sums(rounds: np.ndarray, log_w: np.ndarray) -> np.ndarray:
    """Per round j (rows 0..max round): the rollouts n_j, log sum w and log sum w^2 of the
    log weights ``log_w``, shape (J, 3): pieces' sums add up with :func:`add_round_sums`."""
    n = int(rounds.max()) + 1 if rounds.size else 0
    sums = np.full((n, 3), -np.inf)
    sums[:, 0] = np.bincount(rounds, minlength=n)
    np.logaddexp.at(sums[:, 1], rounds, log_w)
    np.logaddexp.at(sums[:, 2], rounds, 2.0 * log_w)
    return sums


def add_round_sums(parts: Sequence[np.ndarray]) -> np.ndarray:
    """The :func:`round_sums` of the union of disjoint sets of rollouts."""
    total = np.full((max((len(p) for p in parts), default=0), 3), -np.inf)
    total[:, 0] = 0.0
    for p in parts:
        total[:len(p), 0] += p[:, 0]
        total[:len(p), 1:] = np.logaddexp(total[:len(p), 1:], p[:, 1:])
    return total


def ess_table(sums: np.ndarray) -> list[dict]:
    """Per round: its rollouts (rows, in a one-step log) and the effective sample size
    (sum w)^2 / sum w^2 of the weights on them (0 for a round with no rows or no weight)."""
    with np.errstate(invalid="ignore"):
        ess = np.exp(2.0 * sums[:, 1] - sums[:, 2])
    return [{"round": j, "rows": int(n), "ess": float(e) if np.isfinite(e) else 0.0}
            for j, (n, e) in enumerate(zip(sums[:, 0], ess))]


def round_table(data: LoggedData, policy: Policy, column: str = "round") -> list[dict]:
    """Per round: its rollouts and the effective sample size of ``policy``'s weights on them
    (against the propensities ``data`` holds: the pooled ones after :func:`pooled`)."""
    rounds = _rounds_of(data, column)
    loglik = data.rollout_sum(policy.log_prob(policy.design(data.design(False)), data.actions))
    return ess_table(round_sums(rounds, loglik - data.logging_loglik))
