"""The logistic family: two actions, pi(1 | x) = sigmoid(theta . x)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import PolicyFileError
from .base import (DiscretePolicy,
                   _gram, _log_sigmoid, _scaled_rows, _sigmoid, _squares)


class LogisticPolicy(DiscretePolicy):
    """Two actions: pi(1 | x) = sigmoid(theta . x), pi(0 | x) = sigmoid(-theta . x).

    log pi(a | x) = log sigmoid((2a - 1) theta . x), CVXPY: ``-cp.logistic(-z)``.
    """

    family = "logistic"
    n_actions = 2

    def __init__(self, theta: np.ndarray | None = None, *, features: Sequence[str], intercept: bool = True):
        super().__init__(features, intercept)
        self.theta = (np.zeros(self.n_inputs) if theta is None
                      else self._check_theta_shape(theta, (self.n_inputs,)))

    @property
    def params(self) -> np.ndarray:
        return self.theta.copy()

    def with_params(self, params: np.ndarray) -> LogisticPolicy:
        return LogisticPolicy(params, features=self.features, intercept=self.intercept)

    def argmax(self, phi):
        return (phi @ self.theta > 0).astype(np.int64)

    def _signed_logits(self, phi: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sign = 2.0 * np.asarray(actions, dtype=np.float64)
        sign -= 1.0
        z = phi @ self.theta
        z *= sign
        return sign, z

    def log_prob(self, phi, actions):
        uniform = self._uniform_log_prob(actions)
        if uniform is not None:
            return uniform
        return _log_sigmoid(self._signed_logits(phi, actions)[1])

    def grad_log_prob(self, phi, actions):
        sign, z = self._signed_logits(phi, actions)
        return _scaled_rows(phi, sign * _sigmoid(-z))

    def _curvature(self, phi, weights):
        """w_t pi(1|x_t) pi(0|x_t): minus the Hessian's weight of phi_t phi_t^T; with
        e = exp(-|z|), sigmoid(z) sigmoid(-z) = e / (1 + e)^2 (one exp)."""
        e = np.exp(-np.abs(phi @ self.theta))
        return weights * e / (1.0 + e) ** 2

    def weighted_hessian(self, phi, actions, weights):
        return -_gram(phi, self._curvature(phi, weights))

    def weighted_hessian_diagonal(self, phi, actions, weights):
        return -_squares(phi, self._curvature(phi, weights))

    def hvp_state(self, phi, actions, weights):
        return self._curvature(phi, weights)

    def weighted_hvp(self, phi, actions, weights, vectors, state=None):
        # H v = -phi^T (c * (phi v)): two products with the design, no d x d matrix
        curvature = self.hvp_state(phi, actions, weights) if state is None else state
        return -(phi.T @ (curvature[:, None] * (phi @ vectors)))

    def grad_dot(self, phi, actions, vectors):
        # g_t = sign_t (1 - pi(a_t | x_t)) phi_t
        sign, z = self._signed_logits(phi, actions)
        return (sign * _sigmoid(-z))[:, None] * (phi @ vectors)

    def weighted_outer(self, phi, actions, weights, blocks=False):
        _, z = self._signed_logits(phi, actions)
        return self._in_blocks(phi, weights * _sigmoid(-z) ** 2, blocks)

    def _in_blocks(self, phi, weights, blocks):
        """sum_t w_t phi_t phi_t^T, or its blocks along :attr:`param_blocks`."""
        if blocks and self.diagonal_blocks:
            return _squares(phi, weights)[:, None, None]
        gram = _gram(phi, weights)
        return gram[None] if blocks else gram

    @staticmethod
    def _log_terms(z: np.ndarray, weights: np.ndarray, order: int):
        """sum_t w_t log sigmoid(z_t) at the signed logits z, with (order >= 1) each step's
        derivatives in z_t: w_t (1 - sigmoid(z_t)) and -w_t sigmoid(z_t) (1 - sigmoid(z_t)).
        One exp and one log1p per step serve all three: with e = exp(-|z|),
        log sigmoid(z) = -log1p(e) - max(-z, 0), and 1 - sigmoid(z) = e / (1 + e) or 1 / (1 + e)."""
        e = np.exp(-np.abs(z))
        value = -float(weights @ (np.log1p(e) + np.maximum(-z, 0.0)))
        if order == 0:
            return value, None, None
        miss = np.where(z >= 0, e, 1.0) / (1.0 + e)  # 1 - pi(a|x)
        slope = weights * miss
        return value, slope, -slope * (1.0 - miss)

    def _in_theta(self, phi, sign, slope, curvature, order, blocks):
        """The gradient and Hessian in theta from the derivatives in the logits: one product
        and one Gram over phi."""
        grad = (sign * slope) @ phi
        if order == 1:
            return grad, None
        return grad, self._in_blocks(phi, curvature, blocks)

    def weighted_terms(self, phi, actions, weights, order=2, blocks=False):
        sign, z = self._signed_logits(phi, actions)
        value, slope, curvature = self._log_terms(z, weights, order)
        if order == 0:
            return value, None, None
        return (value, *self._in_theta(phi, sign, slope, curvature, order, blocks))

    def row_bound_terms(self, phi, actions, coef, anchor, anchor_log_prob, order=2,
                        blocks=False):
        # with s_t = sign_t and m_t = 1 - pi_nu(a_t|x_t), g_t = s_t m_t phi_t and
        # g_t . (theta - nu) = m_t s_t phi_t . (theta - nu): the gradients and Hessians of both
        # kinds of term add up to one sum over phi each
        sign, z = self._signed_logits(phi, actions)
        value, slope, curvature = self._log_terms(z, np.maximum(coef, 0.0), order)
        exp_rows = coef < 0
        if exp_rows.any():
            miss_nu = -np.expm1(anchor_log_prob)
            along = miss_nu * sign * (phi @ (self.theta - anchor.params))
            with np.errstate(over="ignore"):  # far steps overflow: L = -inf, the step refused
                exp_values = np.where(exp_rows, coef * np.exp(along), 0.0)
            value += float(exp_values.sum())
            if order >= 1:
                slope += exp_values * miss_nu
                curvature += exp_values * miss_nu**2
        if order == 0:
            return value, None, None
        return (value, *self._in_theta(phi, sign, slope, curvature, order, blocks))

    def log_prob_expr(self, params, phi, actions):
        import cvxpy as cp

        sign = 2.0 * np.asarray(actions, dtype=np.float64) - 1.0
        return -cp.logistic(-cp.multiply(sign, phi @ params))

    def weighted_log_prob_expr(self, params, phi, actions, weights):
        import cvxpy as cp

        sign = 2.0 * np.asarray(actions, dtype=np.float64) - 1.0
        return -(weights @ cp.logistic(-cp.multiply(sign, phi @ params)))

    def probabilities(self, phi):
        """Columns pi(0 | x), pi(1 | x)."""
        p1 = _sigmoid(phi @ self.theta)
        return np.column_stack([1.0 - p1, p1])

    def log_probabilities(self, phi):
        z = phi @ self.theta
        return np.column_stack([_log_sigmoid(-z), _log_sigmoid(z)])

    def sample(self, X, rng):
        phi = self.design(X)
        actions = (rng.random(phi.shape[0]) < _sigmoid(phi @ self.theta)).astype(np.float64)
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist(), "n_actions": 2}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        if spec.get("n_actions", 2) != 2:
            raise PolicyFileError("a logistic policy has n_actions = 2")
        return cls(theta, features=features, intercept=intercept)
