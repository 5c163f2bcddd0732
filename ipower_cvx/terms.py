r"""The bound's terms as objects: each gives its value, gradient and Hessian (or Hessian-vector
products) at theta for the model strategy, its CVXPY expression for the exact one, and its
share of the bound's constant, value at the anchor and scale. A bound is a constant plus a list
of them (:class:`~ipower_cvx.bounds.Surrogate`), so a new objective is a new list, not a new
program. (The ridge -l2 ||theta||^2 stays apart: both strategies treat it in closed form.)

Both kinds rest on the two inequalities of the paper (Lemmas 1-4), for a ratio
r(theta) = pi_theta / pi_nu of a row (or a rollout) and l = log pi:

* r >= 1 + log r, so v r >= v (1 + l(theta) - l(nu)) for v >= 0 (:class:`LoggedLogTerms` over
  the logged rollouts, through a data pass; :class:`RowLogTerms` over rows held in memory);
* l concave, so r <= exp(g . (theta - nu)) with g = grad l(nu), and c r >= c exp(g . (theta -
  nu)) for c < 0; the same for r^2 with slope 2 g (:class:`ExpAffineTerms`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # annotations only: the families import these terms
    from .policies import Policy


class PolicyAt:
    """:meth:`policy_at`, for what holds a family ``policy`` (an estimator, terms held in
    memory)."""

    policy: Policy

    def policy_at(self, params: np.ndarray) -> Policy:
        """The family's policy at ``params``: the same object as last time for the same
        params, so that in memory what a family keeps of a pass at one point serves the next
        pass there (each piece's log-probabilities, for an iterate's estimates and then the
        bound anchored there; a softmax's probabilities, for a trial point's value and
        gradient and then, once accepted, its Hessian-vector products, or for each product of
        a Krylov space over held rows)."""
        latest = self.__dict__.get("_latest")
        if latest is None or not np.array_equal(latest.params, params):
            latest = self.policy.with_params(np.array(params, dtype=np.float64))
            self.__dict__["_latest"] = latest
        return latest


@dataclass(frozen=True, eq=False)
class LoggedLogTerms:
    r"""sum_i v_i (1 + l_i(theta) - l_i(nu)) over the logged rollouts with v_i >= 0 (``mask``),
    l_i the rollout's log-likelihood: evaluated by one pass over the log in any back end
    (in memory, streamed, Dask); its expression holds every weighted step (in memory)."""

    estimator: Any  # an OffPolicyEstimator: the data and the family
    weights: np.ndarray  # (n_rollouts,) v_i, 0 outside the mask
    mask: np.ndarray  # (n_rollouts,) the rollouts that enter through log terms
    anchor_loglik: np.ndarray  # (n_rollouts,) l_i(nu)

    def model(self, params: np.ndarray, order: int, param_blocks: np.ndarray | None = None):
        policy = self.estimator.policy_at(params)
        return self.estimator.source.weighted_loglik(policy, self.weights, order,
                                                     param_blocks is not None)

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        policy = self.estimator.policy_at(params)
        return self.estimator.source.weighted_hvp(policy, self.weights, vectors)

    def expr(self, theta, scale: float = 1.0):
        import cvxpy as cp

        obj = self.estimator
        steps = obj.data.per_step(self.weights)
        rows = steps > 0  # steps of zero weight are left out of the program
        if not rows.any():
            return cp.Constant(0.0)
        return obj.policy.weighted_log_prob_expr(theta, obj.phi[rows], obj.actions[rows],
                                                 steps[rows] / scale)

    @property
    def constant(self) -> float:
        m = self.mask
        return float(self.weights[m] @ (1.0 - self.anchor_loglik[m]))

    @property
    def anchor_value(self) -> float:
        return float(self.weights[self.mask].sum())

    size = anchor_value  # every coefficient >= 0: their sum is also their size

    @property
    def term_size(self) -> float:
        m = self.mask
        return float(self.weights[m] @ np.abs(self.anchor_loglik[m]))


@dataclass(frozen=True, eq=False)
class ExpAffineTerms:
    r"""sum_j coef_j exp(slopes_j . (theta - nu)) with every coef_j < 0: the concave minorant of
    a negative coefficient times a ratio pi_theta / pi_nu along the rows' log-likelihoods
    (slope g_j = grad l_j(nu), by the concavity of l_j), or times its square (slope 2 g_j).
    Exact, with its gradient, at theta = nu."""

    coef: np.ndarray  # (m,)
    slopes: np.ndarray  # (m, n_params)
    anchor: np.ndarray

    def values(self, params: np.ndarray) -> np.ndarray:
        """Each term at theta, shape (m,)."""
        with np.errstate(over="ignore"):  # far steps overflow: -inf there, the step refused
            return self.coef * np.exp(self.slopes @ (params - self.anchor))

    def model(self, params: np.ndarray, order: int, param_blocks: np.ndarray | None = None):
        """(value, gradient, Hessian) at theta; ``param_blocks``: the Hessian's diagonal blocks
        along them instead of the whole matrix."""
        e = self.values(params)
        # past an overflow (e = -inf: the step is refused) inf * 0 makes NaNs, not a warning
        with np.errstate(invalid="ignore"):
            grad = e @ self.slopes if order >= 1 else None
            hess = None
            if order >= 2 and param_blocks is not None:
                g = self.slopes[:, param_blocks].transpose(1, 2, 0)  # (n_blocks, size, m)
                hess = (g * e) @ g.transpose(0, 2, 1)
            elif order >= 2:
                hess = (self.slopes * e[:, None]).T @ self.slopes
        return float(e.sum()), grad, hess

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        return self.slopes.T @ (self.values(params)[:, None] * (self.slopes @ vectors))

    def expr(self, theta, scale: float = 1.0):
        """The concave CVXPY expression (coef < 0 times a convex exp) at the variable theta,
        divided by ``scale``."""
        import cvxpy as cp

        return (self.coef / scale) @ cp.exp(self.slopes @ theta - self.slopes @ self.anchor)

    @property
    def constant(self) -> float:
        return 0.0

    @property
    def anchor_value(self) -> float:
        return float(self.coef.sum())

    @property
    def size(self) -> float:
        """sum_j |coef_j|, the terms' share of the bound's scale (and of its rounding)."""
        return float(np.abs(self.coef).sum())

    term_size = size


class _HeldLogTerms(PolicyAt):
    """The constant, anchor value and sizes of log terms v (1 + l(theta) - l(nu)) held in
    memory: from their coefficients v >= 0 and l(nu), arrays of one shape (``_coefficients``)."""

    anchor_logprob: np.ndarray

    @property
    def _coefficients(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def constant(self) -> float:
        return float(np.sum(self._coefficients * (1.0 - self.anchor_logprob)))

    @property
    def anchor_value(self) -> float:
        return float(self._coefficients.sum())

    size = anchor_value  # every coefficient >= 0: their sum is also their size

    @property
    def term_size(self) -> float:
        return float(np.sum(self._coefficients * np.abs(self.anchor_logprob)))


@dataclass(frozen=True, eq=False)
class RowLogTerms(_HeldLogTerms):
    r"""sum_j v_j (1 + log pi_theta(a_j | x_j) - log pi_nu(a_j | x_j)) with every v_j >= 0, over
    rows held in memory (not logged steps: the doubly robust bound's virtual rows (x_i, a)):
    the minorant r >= 1 + log r of v_j times the ratio pi_theta / pi_nu of row j."""

    policy: Policy  # the family; its own parameters are not used
    phi: np.ndarray  # (m, n_inputs)
    actions: np.ndarray  # (m,)
    weights: np.ndarray  # (m,) v_j >= 0
    anchor_logprob: np.ndarray  # (m,) log pi_nu(a_j | x_j)

    def model(self, params: np.ndarray, order: int, param_blocks: np.ndarray | None = None):
        """sum_j v_j log pi_theta(a_j | x_j) with its gradient and Hessian (the part that
        varies; the rest is :attr:`constant`)."""
        return self.policy_at(params).weighted_terms(
            self.phi, self.actions, self.weights, order, param_blocks is not None)

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        return self.policy_at(params).weighted_hvp(self.phi, self.actions, self.weights,
                                                   vectors)

    def expr(self, theta, scale: float = 1.0):
        return self.policy.weighted_log_prob_expr(theta, self.phi, self.actions,
                                                  self.weights / scale)

    @property
    def _coefficients(self) -> np.ndarray:
        return self.weights


@dataclass(frozen=True, eq=False)
class SoftLabelTerms(_HeldLogTerms):
    r"""sum_i sum_a v_ia (1 + log pi_theta(a | x_i) - log pi_nu(a | x_i)), v >= 0, for a softmax
    policy: the log terms of every action of each context at once (DR's virtual rows), from
    one design row per context. With z_i = theta x_i and V_i = sum_a v_ia,
    sum_a v_ia log pi(a | x_i) = v_i . z_i - V_i logsumexp(z_i): the gradient is
    (v_i - V_i pi_i) x_i^T and the Hessian the family's own, weighted by V_i (it does not
    depend on the action), so nothing of size contexts x actions x features is formed."""

    policy: Any  # a SoftmaxPolicy: the family; its own parameters are not used
    phi: np.ndarray  # (n, d) one design row per context
    labels: np.ndarray  # (n, K) v_ia >= 0
    anchor_logprob: np.ndarray  # (n, K) log pi_nu(a | x_i)

    @property
    def _totals(self) -> np.ndarray:
        return self.labels.sum(axis=1)

    def model(self, params: np.ndarray, order: int, param_blocks: np.ndarray | None = None):
        policy: Any = self.policy_at(params)  # a SoftmaxPolicy
        log_p = policy.log_probabilities(self.phi)
        totals = self._totals
        value = float(np.sum(self.labels * log_p))
        grad = hess = None
        if order >= 1:
            p = np.exp(log_p)
            grad = ((self.labels - totals[:, None] * p).T @ self.phi).ravel()
        if order >= 2:
            rows = np.zeros(self.phi.shape[0])  # the softmax curvature ignores the action
            hess = (policy.weighted_hessian_blocks(self.phi, rows, totals)
                    if param_blocks is not None
                    else policy.weighted_hessian(self.phi, rows, totals))
        return value, grad, hess

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        policy = self.policy_at(params)
        return policy.weighted_hvp(self.phi, np.zeros(self.phi.shape[0]), self._totals, vectors)

    def expr(self, theta, scale: float = 1.0):
        import cvxpy as cp

        z = self.policy._logits_expr(theta, self.phi)
        return (cp.sum(cp.multiply(self.labels / scale, z))
                - (self._totals / scale) @ cp.log_sum_exp(z, axis=1))

    @property
    def _coefficients(self) -> np.ndarray:
        return self.labels


#: a term of the bound (see :attr:`~ipower_cvx.bounds.Surrogate.terms`)
Term = LoggedLogTerms | ExpAffineTerms | RowLogTerms | SoftLabelTerms
