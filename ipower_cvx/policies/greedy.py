"""The greedy (argmax) form of a discrete policy: deployed and evaluated, never optimised."""

from __future__ import annotations


import numpy as np

from ..errors import ParameterError, PolicyFileError
from .base import (DiscretePolicy,
                   Policy)


class GreedyPolicy(DiscretePolicy):
    """The deterministic form of a discrete policy: a = argmax_k pi(k | x) (ties to the
    smaller action), so pi(a | x) is 1 for that action and 0 for the others. It is deployed
    and evaluated (its importance weights are 1{a = argmax} / p0), never optimised: the bound's
    log terms need a log-concave pi > 0.

    Saved as its base policy's JSON with ``"deploy": "greedy"``.
    """

    greedy = True

    def __init__(self, base: Policy):
        if not isinstance(base, DiscretePolicy) or isinstance(base, GreedyPolicy):
            raise PolicyFileError(f"only a stochastic discrete policy has a greedy form, not "
                                  f"{base.family}{' (greedy)' if isinstance(base, GreedyPolicy) else ''}")
        super().__init__(base.features, base.intercept)
        self.base: DiscretePolicy = base
        self.n_actions = base.n_actions

    @property
    def family(self) -> str:  # type: ignore[override]  # its base's
        return self.base.family

    @property
    def offset(self) -> str | None:  # type: ignore[override]  # its base's
        return self.base.offset

    @property
    def stochastic(self) -> DiscretePolicy:
        return self.base

    @property
    def params(self) -> np.ndarray:
        return self.base.params

    def with_params(self, params: np.ndarray) -> GreedyPolicy:
        return GreedyPolicy(self.base.with_params(params))

    def _choice(self, phi: np.ndarray) -> np.ndarray:
        return self.base.argmax(phi)

    def argmax(self, phi):
        return self.base.argmax(phi)

    @property
    def uniform_log_prob(self) -> float | None:
        return None  # deterministic: probabilities 0 and 1

    def log_prob(self, phi, actions):
        hit = self._choice(phi) == np.asarray(actions).astype(np.int64)
        return np.where(hit, 0.0, -np.inf)

    def probabilities(self, phi):
        return np.eye(self.n_actions)[self._choice(phi)]

    def sample(self, X, rng):
        actions = self._choice(self.design(X)).astype(np.float64)
        return actions, np.zeros(actions.shape[0])

    def _not_optimised(self, *args, **kwargs):
        raise ParameterError("a greedy policy is deployed and evaluated, not optimised: fit its "
                        "stochastic base")

    grad_log_prob = weighted_hessian = log_prob_expr = _not_optimised

    def to_dict(self) -> dict:
        return {**self.base.to_dict(), "deploy": "greedy"}

    def file_bytes_bound(self) -> int:
        return self.base.file_bytes_bound()

    def _json_fields(self):
        return {**self.base._json_fields(), "deploy": "greedy"}
