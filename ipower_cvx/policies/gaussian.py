"""The Gaussian family: real actions, sigma fixed or learned (natural parameters)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..errors import LogValidationError, PolicyFileError
from .base import (_LOG_SQRT_2PI, SIGMA_RANGE, Policy, _gram, _scaled_rows, _squares)


class GaussianPolicy(Policy):
    """Real actions: a ~ Normal(theta . x, sigma^2).

    With ``learn_sigma=False`` the parameters are theta and
    log pi = -(a - theta . x)^2 / (2 sigma^2) - log sigma - log sqrt(2 pi), concave in theta.

    With ``learn_sigma=True`` the optimiser works on the natural parameters
    ``params = (v, tau) = (theta / sigma^2, 1 / sigma^2)``, in which, with m = v . x,

        log pi = a m - tau a^2 / 2 - m^2 / (2 tau) + log(tau) / 2 - log sqrt(2 pi),

    jointly concave (``-cp.quad_over_lin(m, tau) / 2`` is the only nonlinear coupling).
    """

    family, discrete = "gaussian", False

    def __init__(self, theta: np.ndarray | None = None, *, features: Sequence[str],
                 intercept: bool = True, sigma: float = 1.0, learn_sigma: bool = False):
        super().__init__(features, intercept)
        self.theta = (np.zeros(self.n_inputs) if theta is None
                      else self._check_theta_shape(theta, (self.n_inputs,)))
        sigma = float(sigma)
        if not (np.isfinite(sigma) and sigma > 0):
            raise PolicyFileError(f"sigma = {sigma}: must be a positive number")
        self.sigma, self.learn_sigma = sigma, bool(learn_sigma)

    hyperparameters = (dict(name="sigma", default=None, help="gaussian and lognormal only: "
                            "a fixed standard deviation (of log a, lognormal); omitted, sigma "
                            "is learned.", low=SIGMA_RANGE[0],
                            high=SIGMA_RANGE[1], optional=True,
                            rule=f"between {SIGMA_RANGE[0]:g} and {SIGMA_RANGE[1]:g} (its square "
                            "must be a float64 number)"),)

    @classmethod
    def starting(cls, features, intercept, logged, train, sigma=None,
                 **hyperparameters):
        """Mean 0 and the fixed ``sigma``, or (sigma learned) the training actions' standard
        deviation: a zero precision is not a policy."""
        if sigma is not None:
            policy = cls(features=features, intercept=intercept, sigma=sigma)
        else:
            spread = train.action_moments()[1]
            policy = cls(features=features, intercept=intercept,
                         sigma=spread if spread > 0 else 1.0, learn_sigma=True)
        policy.check_actions(logged)
        return policy

    def check_actions(self, source) -> None:
        """Integer actions are a discrete log's: their propensities are probabilities, which a
        density cannot be weighed against."""
        if source.integer_actions:
            raise LogValidationError(
                "action", f"is stored as integers, the actions of a discrete log: a {self.family} "
                "policy takes real actions (store them as floats if they are real numbers)")

    @property
    def params(self) -> np.ndarray:
        if not self.learn_sigma:
            return self.theta.copy()
        tau = 1.0 / self.sigma**2
        return np.append(self.theta * tau, tau)

    @property
    def param_inputs(self) -> np.ndarray:
        inputs = np.arange(self.n_inputs)
        return np.append(inputs, -1) if self.learn_sigma else inputs

    def with_params(self, params: np.ndarray) -> GaussianPolicy:
        params = np.asarray(params, dtype=np.float64)
        if not self.learn_sigma:
            return type(self)(params, features=self.features, intercept=self.intercept,
                              sigma=self.sigma)
        tau = float(params[-1])
        if not tau > 0:
            raise ValueError(f"precision 1/sigma^2 = {tau} must be > 0")
        return type(self)(params[:-1] / tau, features=self.features, intercept=self.intercept,
                          sigma=tau**-0.5, learn_sigma=True)

    def log_prob(self, phi, actions):
        resid = np.asarray(actions, dtype=np.float64) - phi @ self.theta
        return -0.5 * (resid / self.sigma) ** 2 - math.log(self.sigma) - _LOG_SQRT_2PI

    def _slopes(self, phi, actions):
        """d log pi / d (theta . x) per step, and (sigma learned) d log pi / d tau: the
        gradient is slope_t phi_t, then (learned) the tau entry."""
        a = np.asarray(actions, dtype=np.float64)
        if not self.learn_sigma:
            return (a - phi @ self.theta) / self.sigma**2, None
        mean = phi @ self.theta  # m / tau
        return a - mean, -0.5 * a**2 + 0.5 * mean**2 + 0.5 * self.sigma**2

    def grad_log_prob(self, phi, actions):
        slope, tau_slope = self._slopes(phi, actions)
        grad = _scaled_rows(phi, slope)
        return grad if tau_slope is None else np.column_stack([grad, tau_slope])

    def grad_dot(self, phi, actions, vectors):
        slope, tau_slope = self._slopes(phi, actions)
        d = phi.shape[1]
        out = slope[:, None] * (phi @ vectors[:d])
        return out if tau_slope is None else out + tau_slope[:, None] * vectors[d]

    def weighted_outer(self, phi, actions, weights, blocks=False):
        if not (blocks and self.diagonal_blocks):
            return super().weighted_outer(phi, actions, weights, blocks)
        slope, tau_slope = self._slopes(phi, actions)
        diagonal = _squares(phi, weights * slope**2)
        if tau_slope is not None:
            diagonal = np.append(diagonal, weights @ tau_slope**2)
        return diagonal[:, None, None]

    def _tau_terms(self, phi, weights):
        """(sigma learned) m = v . x, the Hessian's v-tau column phi^T (w m) / tau^2 and its
        tau-tau entry."""
        v, tau = self.params[:-1], 1.0 / self.sigma**2
        m = phi @ v
        column = phi.T @ (weights * m) / tau**2
        corner = -np.sum(weights * m**2) / tau**3 - 0.5 * np.sum(weights) / tau**2
        return column, corner

    def weighted_hessian(self, phi, actions, weights):
        if not self.learn_sigma:
            return -_gram(phi, weights) / self.sigma**2
        d = phi.shape[1]
        hess = np.empty((d + 1, d + 1))
        hess[:d, :d] = -_gram(phi, weights) * self.sigma**2
        hess[:d, d], hess[d, d] = self._tau_terms(phi, weights)
        hess[d, :d] = hess[:d, d]
        return hess

    def weighted_hessian_diagonal(self, phi, actions, weights):
        if not self.learn_sigma:
            return -_squares(phi, weights) / self.sigma**2
        return np.append(-_squares(phi, weights) * self.sigma**2, self._tau_terms(phi, weights)[1])

    def hvp_state(self, phi, actions, weights):
        return None if not self.learn_sigma else self._tau_terms(phi, weights)

    def weighted_hvp(self, phi, actions, weights, vectors, state=None):
        # the v-v block is -phi^T W phi / tau (sigma^2 fixed: / sigma^2): two products with
        # the design; learned, the tau row and column are one vector and one number
        if not self.learn_sigma:
            return -(phi.T @ (weights[:, None] * (phi @ vectors))) / self.sigma**2
        column, corner = self.hvp_state(phi, actions, weights) if state is None else state
        d = phi.shape[1]
        top = -(phi.T @ (weights[:, None] * (phi @ vectors[:d]))) * self.sigma**2
        top += column[:, None] * vectors[d]
        return np.vstack([top, column @ vectors[:d] + corner * vectors[d]])

    def log_prob_expr(self, params, phi, actions):
        import cvxpy as cp

        a = np.asarray(actions, dtype=np.float64)
        if not self.learn_sigma:
            return (-cp.square(a - phi @ params) / (2 * self.sigma**2)
                    - math.log(self.sigma) - _LOG_SQRT_2PI)
        m, tau = phi @ params[:-1], params[-1]
        quad = cp.hstack([cp.quad_over_lin(m[i], tau) for i in range(phi.shape[0])])
        return (cp.multiply(a, m) - tau * a**2 / 2 - quad / 2 + cp.log(tau) / 2 - _LOG_SQRT_2PI)

    def weighted_log_prob_expr(self, params, phi, actions, weights):
        import cvxpy as cp

        a = np.asarray(actions, dtype=np.float64)
        root = np.sqrt(weights)
        total = float(np.sum(weights))
        if not self.learn_sigma:
            return (-cp.sum_squares(cp.multiply(root, a - phi @ params)) / (2 * self.sigma**2)
                    - total * (math.log(self.sigma) + _LOG_SQRT_2PI))
        m, tau = phi @ params[:-1], params[-1]
        return ((weights * a) @ m - tau * float(weights @ a**2) / 2
                - cp.quad_over_lin(cp.multiply(root, m), tau) / 2
                + total * cp.log(tau) / 2 - total * _LOG_SQRT_2PI)

    def predict_mean(self, X: np.ndarray) -> np.ndarray:
        """The mean action theta . x, shape (n,)."""
        return self.design(X) @ self.theta

    def draws(self, phi: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Actions from standard normal ``noise`` (n, M), M per design row: mean + sigma z
        (the doubly robust bound's draws for the direct term)."""
        return (phi @ self.theta)[:, None] + self.sigma * noise

    def sample(self, X, rng):
        return self.draw(self.design(X), rng)

    def draw(self, phi, rng):
        actions = phi @ self.theta + self.sigma * rng.standard_normal(phi.shape[0])
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist(), "sigma": self.sigma, "learn_sigma": self.learn_sigma}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        sigma = spec.get("sigma")
        if not isinstance(sigma, (int, float)) or isinstance(sigma, bool):
            raise PolicyFileError(f"a {cls.family} policy needs a numeric 'sigma'")
        return cls(theta, features=features, intercept=intercept, sigma=sigma,
                   learn_sigma=bool(spec.get("learn_sigma", False)))
