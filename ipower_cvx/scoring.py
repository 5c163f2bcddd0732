"""Acting with a saved policy, in numpy alone: the distribution it deploys (its family's
probabilities, mixed with the uniform policy by ``epsilon``, or its argmax with ``greedy``), and
one sampled action per context with the propensity the next round's log needs.

Nothing here imports CVXPY, pandas or SciPy, so a serving process that loads a policy JSON
loads numpy and the policy classes (numpy too) only.

Sampling takes one uniform draw per context (one normal draw for a Gaussian policy), in row
order, from one ``numpy.random.Generator``: the same seed gives the same actions however the
contexts are split into batches (at multiples of :data:`BLOCK_ROWS`, for the same last bits of
the propensities too).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from .errors import ParameterError
from .features import is_sparse
from .policies import DiscretePolicy, Policy, load_policy
from .policies.base import mix_uniform


#: rows computed at once. A matrix product's last bits depend on its shape (BLAS picks its
#: kernels by it), so contexts split into batches at multiples of this size get the same bits
#: as in one piece: ``act`` feeds its batches so, whatever --batch-rows
BLOCK_ROWS = 1024


@dataclass(frozen=True)
class Decisions:
    """One sampled action per context, with its propensity under the deployed distribution."""

    #: int64 for a discrete policy, float64 for a Gaussian one
    actions: np.ndarray
    propensities: np.ndarray
    log_propensities: np.ndarray
    #: the deployed probability of every action, (n, K); None for a Gaussian policy
    probabilities: np.ndarray | None


class Scorer:
    """A policy as deployed.

    Parameters
    ----------
    policy : Policy
        Any family; a policy saved in its greedy form acts greedily.
    epsilon : float
        With probability ``epsilon`` the action is uniform over the K actions, so that every
        action keeps a propensity of at least ``epsilon / K`` (discrete families).
    greedy : bool
        Deploy the argmax (ties to the smaller action) instead of sampling the policy; with
        ``epsilon``, the argmax mixed with the uniform policy.
    """

    def __init__(self, policy: Policy, epsilon: float = 0.0, greedy: bool = False):
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) \
                or not 0.0 <= epsilon <= 1.0:
            raise ParameterError(f"epsilon = {epsilon!r}: must be a number in [0, 1]")
        if policy.greedy:
            policy, greedy = policy.stochastic, True
        if not policy.discrete and (epsilon > 0 or greedy):
            raise ParameterError(f"a {policy.family} policy has no {'greedy form' if greedy else 'epsilon'}: "
                                 "it samples its own density (drop --greedy and --epsilon)")
        self.policy, self.epsilon, self.greedy = policy, float(epsilon), bool(greedy)

    @classmethod
    def load(cls, path: str | os.PathLike, epsilon: float = 0.0, greedy: bool = False
             ) -> Scorer:
        """The policy saved at ``path`` (JSON), as deployed."""
        return cls(load_policy(path), epsilon, greedy)

    @property
    def features(self) -> tuple[str, ...]:
        """The design's column names (a :class:`~ipower_cvx.features.Features`, with its
        encoding, when the policy reads categorical columns)."""
        return self.policy.features

    @property
    def n_actions(self) -> int | None:
        return self._discrete.n_actions if self.policy.discrete else None

    @property
    def _discrete(self) -> DiscretePolicy:
        return cast(DiscretePolicy, self.policy)  # where policy.discrete says it is one

    def log_probabilities(self, X: np.ndarray) -> np.ndarray:
        """log of the deployed probability of every action, (n, K) (discrete families)."""
        policy = self.policy
        if not policy.discrete:
            raise ParameterError(f"a {policy.family} policy has a density, not action "
                                 "probabilities")
        phi, discrete = policy.design(X), self._discrete
        if self.greedy:
            with np.errstate(divide="ignore"):
                log_p = np.log(np.eye(discrete.n_actions)[discrete.argmax(phi)])
        else:
            log_p = discrete.log_probabilities(phi)
        return mix_uniform(log_p, self.epsilon)

    def probabilities(self, X: np.ndarray) -> np.ndarray:
        """The deployed probability of every action, (n, K) (discrete families)."""
        return np.exp(self.log_probabilities(X))

    def decide(self, X: np.ndarray, rng: np.random.Generator, probabilities: bool = False
               ) -> Decisions:
        """One action per row of ``X`` (the policy's features, in its order), computed in
        blocks of :data:`BLOCK_ROWS` rows from the first; with ``probabilities``, the deployed
        probability of every action too (n x K floats: kept only when asked for)."""
        if not is_sparse(X):  # (a sparse design's rows, from categorical columns, stay so)
            X = np.asarray(X, dtype=np.float64)
        n, k = X.shape[0], self.n_actions
        out = Decisions(np.empty(n, np.float64 if k is None else np.int64), np.empty(n),
                        np.empty(n), np.empty((n, k)) if k is not None and probabilities
                        else None)
        for i in range(0, n, BLOCK_ROWS):
            block = self._decide(X[i:i + BLOCK_ROWS], rng)
            for name in ("actions", "propensities", "log_propensities", "probabilities"):
                if getattr(out, name) is not None:
                    getattr(out, name)[i:i + BLOCK_ROWS] = getattr(block, name)
        return out

    def _decide(self, X: np.ndarray, rng: np.random.Generator) -> Decisions:
        if not self.policy.discrete:  # a density: the family draws its own
            actions, log_p = self.policy.draw(self.policy.design(X), rng)
            return Decisions(actions, np.exp(log_p), log_p, None)
        p, log_of = self._distribution(X)
        # inverse CDF, the draw scaled by the row's total: an action of probability 0 is never
        # drawn, even where the cumulative sum falls short of 1 by a rounding error
        cdf = np.cumsum(p, axis=1)
        u = rng.random(len(p)) * cdf[:, -1]
        actions = np.minimum((cdf <= u[:, None]).sum(axis=1), p.shape[1] - 1).astype(np.int64)
        log_p = log_of(actions)
        return Decisions(actions, np.exp(log_p), log_p, p)

    def _distribution(self, X: np.ndarray) -> tuple[np.ndarray, Callable]:
        """(the deployed probabilities (n, K), the log-probability of given actions): the
        family's own (:meth:`~ipower_cvx.policies.DiscretePolicy.deployed`), or the argmax's."""
        if not self.greedy:
            return self._discrete.deployed(self.policy.design(X), self.epsilon)
        log_p, rows = self.log_probabilities(X), np.arange(X.shape[0])
        return np.exp(log_p), lambda a: log_p[rows, a]
