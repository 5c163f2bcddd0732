r"""Importance weights, the control variate, and the concave lower bound (paper, Sections 4-5).

Notation (DESIGN.md): rollout i has log-likelihood :math:`l_i(\theta) = \sum_t \log\pi_\theta(a_{it}|x_{it})`
under the policy and :math:`l_{0i}` under the logging policy; its return is :math:`R_i`.

.. math::

    w_i(\nu) = \min(e^{l_i(\nu) - l_{0i}}, \mathrm{cap}), \qquad
    c_i = (R_i - b)\, w_i(\nu) / N, \qquad g_i = \nabla l_i(\nu)

    L_\nu(\theta) = b + \sum_{c_i \ge 0} c_i (1 + l_i(\theta) - l_i(\nu))
                      + \sum_{c_i < 0} c_i \exp(g_i^\top(\theta - \nu)) - \ell_2 \|\theta\|^2

Without a cap, :math:`L_\nu(\theta) \le \hat J(\theta) - \ell_2\|\theta\|^2` for every theta, with
equality and equal gradients at :math:`\theta = \nu` (Lemmas 1-4). With a cap the capped weights
enter the coefficients as in the paper: a variance-reducing *heuristic*, under which the bound is
no longer guaranteed to lie below the uncapped estimator.

Everything here is numpy; :mod:`ipower_cvx.program` turns a :class:`Surrogate` into CVXPY.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import LogValidationError
from .logs import LoggedData
from .policies import Policy

# exp() overflows float64 above this; weights that large mean the estimator is meaningless anyway
_MAX_LOG_WEIGHT = 700.0


def importance_weights(log_weights: np.ndarray, cap: float | None) -> np.ndarray:
    """w_i = min(exp(log_weights_i), cap), computed without overflow when capped.

    Raises a :class:`LogValidationError` when an uncapped weight would overflow float64.
    """
    if cap is not None:
        return np.exp(np.minimum(log_weights, np.log(cap)))
    too_big = log_weights > _MAX_LOG_WEIGHT
    if too_big.any():
        i = int(np.argmax(too_big))
        raise LogValidationError(
            "propensity", f"an importance weight exceeds exp({_MAX_LOG_WEIGHT:.0f}) "
            f"(log weight {log_weights[i]:.1f} at rollout {i}): set a cap", int(too_big.sum()), i)
    return np.exp(log_weights)


def optimal_baseline(returns: np.ndarray, weights: np.ndarray) -> float:
    """b* = sum_i R_i w_i^2 / sum_i w_i^2, the minimiser of the second moment of (R - b) w.

    It is the mean return when every weight is 1.
    """
    w2 = (weights / weights.max()) ** 2  # scale-free, so no overflow
    return float(returns @ w2 / w2.sum())


@dataclass(frozen=True, eq=False)
class Surrogate:
    """The concave lower bound L_nu of the estimator, anchored at ``anchor`` (numpy form).

    Attributes
    ----------
    objective : OffPolicyObjective
        The data and policy family the bound is built on.
    anchor : ndarray (n_params,)
        nu.
    baseline : float
        b, the control variate.
    coef : ndarray (n_rollouts,)
        c_i = (R_i - b) w_i(nu) / N.
    anchor_loglik : ndarray (n_rollouts,)
        l_i(nu).
    exp_grad : ndarray (n_exp, n_params)
        g_i = grad l_i(nu) for the rollouts with c_i < 0 (the exp-affine terms), in order.
    l2 : float
    """

    objective: "OffPolicyObjective"
    anchor: np.ndarray
    baseline: float
    coef: np.ndarray
    anchor_loglik: np.ndarray
    exp_grad: np.ndarray
    l2: float

    @property
    def log_mask(self) -> np.ndarray:
        """Rollouts entering through log terms (c_i >= 0), shape (n_rollouts,)."""
        return self.coef >= 0

    @property
    def exp_coef(self) -> np.ndarray:
        """c_i of the exp-affine terms (all < 0), shape (n_exp,)."""
        return self.coef[~self.log_mask]

    @cached_property
    def step_weights(self) -> np.ndarray:
        """max(c_i, 0) spread over the steps of rollout i: the weights of the log terms."""
        return self.objective.data.per_step(np.maximum(self.coef, 0.0))

    @property
    def constant(self) -> float:
        """The part of L_nu that does not depend on theta: b + sum_{c>=0} c_i (1 - l_i(nu))."""
        m = self.log_mask
        return float(self.baseline + self.coef[m] @ (1.0 - self.anchor_loglik[m]))

    @property
    def anchor_value(self) -> float:
        """L_nu(nu) = b + sum_i c_i - l2 ||nu||^2 (every log term is c_i, every exp term c_i)."""
        return float(self.baseline + self.coef.sum() - self.l2 * self.anchor @ self.anchor)

    def _exp_terms(self, params: np.ndarray) -> np.ndarray:
        return np.exp(self.exp_grad @ (params - self.anchor))

    def value(self, params: np.ndarray) -> float:
        """L_nu(theta)."""
        m = self.log_mask
        loglik = self.objective.loglik(params)
        return float(self.constant + self.coef[m] @ loglik[m]
                     + self.exp_coef @ self._exp_terms(params) - self.l2 * params @ params)

    def gradient(self, params: np.ndarray) -> np.ndarray:
        """grad L_nu(theta), shape (n_params,)."""
        obj = self.objective
        policy = obj.policy.with_params(params)
        grad = self.step_weights @ policy.grad_log_prob(obj.phi, obj.actions)
        grad += (self.exp_coef * self._exp_terms(params)) @ self.exp_grad
        return grad - 2.0 * self.l2 * params

    def hessian(self, params: np.ndarray) -> np.ndarray:
        """Hessian of L_nu at theta, shape (n_params, n_params); negative semidefinite."""
        obj = self.objective
        policy = obj.policy.with_params(params)
        hess = policy.weighted_hessian(obj.phi, obj.actions, self.step_weights)
        scaled = self.exp_grad * (self.exp_coef * self._exp_terms(params))[:, None]
        hess += scaled.T @ self.exp_grad
        return hess - 2.0 * self.l2 * np.eye(params.size)


class OffPolicyObjective:
    """The importance-sampled estimator of one logged data set, as a function of ``params``.

    Parameters
    ----------
    data : LoggedData
    policy : Policy
        Fixes the family, the features and the intercept; its own parameters are not used.
    """

    def __init__(self, data: LoggedData, policy: Policy):
        self.data, self.policy = data, policy
        self.phi = policy.design(data.features)
        self.actions = data.actions
        self.returns = data.returns
        self.logging_loglik = data.logging_loglik

    @property
    def n_rollouts(self) -> int:
        return self.data.n_rollouts

    def loglik(self, params: np.ndarray) -> np.ndarray:
        """l_i(theta), shape (n_rollouts,)."""
        step = self.policy.with_params(params).log_prob(self.phi, self.actions)
        return self.data.rollout_sum(step)

    def loglik_grad(self, params: np.ndarray) -> np.ndarray:
        """grad l_i(theta), shape (n_rollouts, n_params)."""
        step = self.policy.with_params(params).grad_log_prob(self.phi, self.actions)
        return self.data.rollout_sum(step)

    def log_weights(self, params: np.ndarray) -> np.ndarray:
        """log of the uncapped importance weights l_i(theta) - l_0i, shape (n_rollouts,)."""
        return self.loglik(params) - self.logging_loglik

    def surrogate(self, anchor: np.ndarray, *, cap: float | None, cv: float = 0.0,
                  baseline: float | None = None, l2: float = 0.0,
                  anchor_log_weights: np.ndarray | None = None) -> Surrogate:
        """The lower bound L_nu anchored at ``anchor``.

        The control variate is ``baseline`` when given, else ``cv * b*`` with b* from the
        (capped) weights at the anchor. ``anchor_log_weights`` (``log_weights(anchor)``), when the
        caller has them already, saves a pass over the data.
        """
        anchor = np.asarray(anchor, dtype=np.float64)
        loglik = (self.loglik(anchor) if anchor_log_weights is None
                  else anchor_log_weights + self.logging_loglik)
        w = importance_weights(loglik - self.logging_loglik, cap)
        b = float(baseline) if baseline is not None else cv * optimal_baseline(self.returns, w)
        coef = (self.returns - b) * w / self.n_rollouts
        exp_rollouts = coef < 0
        exp_grad = (self.loglik_grad(anchor)[exp_rollouts] if exp_rollouts.any()
                    else np.zeros((0, anchor.size)))
        return Surrogate(objective=self, anchor=anchor, baseline=b, coef=coef,
                         anchor_loglik=loglik, exp_grad=exp_grad, l2=float(l2))
