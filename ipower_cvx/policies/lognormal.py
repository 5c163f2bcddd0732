"""The lognormal family: positive actions (bids, prices), log a ~ Normal(theta . x, sigma^2).

Its density in the action's own units, the one a log of bids holds as its propensity, is

    pi(a | x) = N(log a; theta . x, sigma^2) / a,

and the Jacobian 1/a is a constant of theta: it enters log pi (so the importance weights
against a logged density in a's units are right) and no gradient, Hessian or bound. Everything
else is the Gaussian family's on log a, sigma fixed or learned.
"""

from __future__ import annotations

import numpy as np

from ..errors import LogValidationError
from .gaussian import GaussianPolicy


def _log(actions) -> np.ndarray:
    return np.log(np.asarray(actions, dtype=np.float64))


class LognormalPolicy(GaussianPolicy):
    """Positive actions: a = exp(theta . x + sigma z), z ~ Normal(0, 1)."""

    family = "lognormal"

    @classmethod
    def starting(cls, features, intercept, logged, train, sigma=None, **hyperparameters):
        """Mean 0 on log a and the fixed ``sigma``, or (learned) the training log actions'
        standard deviation, once every logged action is seen to be positive."""
        probe = cls(features=features, intercept=intercept)
        probe.check_actions(logged)
        if sigma is not None:
            return cls(features=features, intercept=intercept, sigma=sigma)
        spread = train.action_moments(np.log)[1]
        return cls(features=features, intercept=intercept, sigma=spread if spread > 0 else 1.0,
                   learn_sigma=True)

    def check_actions(self, source) -> None:
        super().check_actions(source)
        if not source.action_moments()[3] > 0:
            raise LogValidationError("action", "must be > 0 for a lognormal policy (a "
                                     "positive action, such as a bid or a price)")

    def log_prob(self, phi, actions):
        log_a = _log(actions)
        return super().log_prob(phi, log_a) - log_a

    def _slopes(self, phi, actions):
        return super()._slopes(phi, _log(actions))

    def log_prob_expr(self, params, phi, actions):
        log_a = _log(actions)
        return super().log_prob_expr(params, phi, log_a) - log_a

    def weighted_log_prob_expr(self, params, phi, actions, weights):
        log_a = _log(actions)
        return (super().weighted_log_prob_expr(params, phi, log_a, weights)
                - float(np.asarray(weights, dtype=np.float64) @ log_a))

    def predict_mean(self, X: np.ndarray) -> np.ndarray:
        """The mean action exp(theta . x + sigma^2 / 2), shape (n,)."""
        return np.exp(self.design(X) @ self.theta + self.sigma ** 2 / 2)

    def draws(self, phi: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Actions from standard normal ``noise`` (n, M): exp(mean + sigma z)."""
        return np.exp(super().draws(phi, noise))

    def draw(self, phi, rng):
        actions = np.exp(phi @ self.theta + self.sigma * rng.standard_normal(phi.shape[0]))
        return actions, self.log_prob(phi, actions)
