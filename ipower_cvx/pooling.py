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

One-step logs (each row a rollout), in memory: the mixture replaces each row's log propensity,
so the estimates, the bound, the held-out part and the gate all weigh against it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from .errors import LogValidationError, ParameterError
from .logs import LoggedData
from .policies import Policy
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
        loggers.append(Scorer(Policy.load(path), epsilon, greedy))
    return tuple(loggers)


def _log_prob(logger: Scorer, data: LoggedData) -> np.ndarray:
    """log of the logged action's probability (or density) as ``logger`` deployed it."""
    if logger.n_actions is None:
        policy = logger.policy
        return policy.log_prob(policy.design(data.features), data.actions)
    a = data.actions.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= logger.n_actions):
        raise LogValidationError("action", f"must be < n_actions = {logger.n_actions} of every "
                                 "logger", int(((a < 0) | (a >= logger.n_actions)).sum()),
                                 int(data.source_rows[np.flatnonzero(
                                     (a < 0) | (a >= logger.n_actions))[0]]))
    return logger.log_probabilities(data.features)[np.arange(a.size), a]


def _rounds_of(data: LoggedData, column: str) -> np.ndarray:
    if data.rounds is None:
        raise ParameterError(f"read the log with logger_column={column!r} to pool its rounds")
    return data.rounds


def pooled(data: LoggedData, loggers: Sequence[Scorer], column: str = "round",
           names: Sequence[str] | None = None) -> LoggedData:
    """``data`` with each row's log propensity replaced by log q(a | x), the loggers' mixture.

    ``loggers[j]`` is the policy that logged round j, as deployed (the rows whose ``column`` is j); it must
    reproduce the propensities its round logged (to 1e-6, relative), or the mixture would not
    be the logging process: a mismatch is one error naming the round and its first row.
    ``names`` name the policies in messages (their files)."""
    rounds = _rounds_of(data, column)
    names = list(names) if names is not None else [f"logger {j}" for j in range(len(loggers))]
    if data.n_rollouts != data.n_steps:
        raise ParameterError("pooling rounds takes a one-step log (each row a rollout): a "
                             "rollout's mixture is over whole trajectories, not supported yet")
    for name, logger in zip(names, loggers):
        if logger.features != data.feature_names:
            raise ParameterError(f"{name} takes the features {list(logger.features)}, the log "
                                 f"was read with {list(data.feature_names)}: every logger's "
                                 "policy must take the features the fit reads")
    j_max = len(loggers)
    if rounds.max() >= j_max:
        bad = rounds >= j_max
        raise LogValidationError(column, f"round {int(rounds[bad][0])} has no logger policy "
                                 f"({j_max} given, for rounds 0 to {j_max - 1})",
                                 int(bad.sum()), int(data.source_rows[np.flatnonzero(bad)[0]]))
    log_pi = np.column_stack([_log_prob(logger, data) for logger in loggers])
    _check_own_logger(data, log_pi, rounds, names)
    counts = np.bincount(rounds, minlength=j_max)
    with np.errstate(divide="ignore"):  # a round with no rows has no share of the mixture
        log_share = np.log(counts / counts.sum())
    log_q = np.logaddexp.reduce(log_pi + log_share, axis=1)
    return replace(data, log_propensities=log_q)


def _check_own_logger(data: LoggedData, log_pi: np.ndarray, rounds: np.ndarray,
                      names: Sequence[str]) -> None:
    """Each row's own round's policy gives the propensity it logged."""
    own = log_pi[np.arange(len(rounds)), rounds]
    off = ~np.isclose(own, data.log_propensities, rtol=1e-6, atol=1e-9)
    if off.any():
        first = int(np.flatnonzero(off)[0])
        j = int(rounds[first])
        in_round = off & (rounds == j)
        raise LogValidationError(
            "propensity", f"round {j} did not log the propensities of {names[j]} (log "
            f"{own[first]:.6g} against the logged {data.log_propensities[first]:.6g}): give "
            "each round's own policy, in round order", int(in_round.sum()),
            int(data.source_rows[first]))


def round_table(data: LoggedData, policy: Policy, column: str = "round") -> list[dict]:
    """Per round: its rows and the effective sample size of ``policy``'s weights on them
    (against the propensities ``data`` holds: the pooled ones after :func:`pooled`)."""
    rounds = _rounds_of(data, column)
    log_w = policy.log_prob(policy.design(data.features), data.actions) - data.log_propensities
    w = np.exp(log_w - log_w.max())  # the ESS is scale-free
    table = []
    for j in range(int(rounds.max()) + 1):
        wj = w[rounds == j]
        ess = float(wj.sum() ** 2 / (wj ** 2).sum()) if wj.size and wj.any() else 0.0
        table.append({"round": j, "rows": int(wj.size), "ess": ess})
    return table
