r"""The control variate's coefficients and the concave lower bound (paper, Sections 4-5), in its
two forms; the importance weights are :mod:`ipower_cvx.estimates`', and the estimators that
build these bounds at each anchor :mod:`ipower_cvx.estimators`'.

Notation (docs/design.md): rollout i has log-likelihood :math:`l_i(\theta) = \sum_t \log\pi_\theta(a_{it}|x_{it})`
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

Two forms hold the same bound: :class:`Surrogate` keeps the per-rollout coefficients (any log);
:class:`RowwiseSurrogate` recomputes each row's coefficient in every pass, for one-step logs
streamed or on Dask, so that nothing of the log's length stays on the driver.

Everything here is numpy; :mod:`ipower_cvx.program` turns a :class:`Surrogate` into CVXPY.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from .datapass import add_terms, total
from .estimates import importance_weights
from .policies import Policy
from .policies.softmax import Contexts
from .terms import ExpAffineTerms, LoggedLogTerms, Term

if TYPE_CHECKING:  # annotations only: the estimators build these bounds
    from .estimators import OffPolicyEstimator, RowwiseEstimator

class _Bound:
    """What every form of the bound L_nu derives from its data terms (:meth:`model`), its
    ``constant``, ``l2``, ``scale`` and ``_term_size``: the values the solvers compare."""

    if TYPE_CHECKING:  # what each form defines (as fields or properties)
        l2: float

        @property
        def constant(self) -> float: ...

        @property
        def scale(self) -> float: ...

        @property
        def _term_size(self) -> float: ...

        def model(self, params: np.ndarray, order: int = 2, blocks: bool = False
                  ) -> tuple[float, Any, Any]: ...

    def rounding(self, params: np.ndarray) -> float:
        """How far float rounding can move a computed :meth:`varying` value at theta: it sums
        terms c_i l_i(theta) of the size of c_i |l_i(nu)| (hundreds, for a long rollout) and the
        penalty l2 ||theta||^2, so its error follows their size, not the size of their sum."""
        return 1e-13 * max(self._term_size + self.l2 * float(params @ params), self.scale)

    def varying(self, params: np.ndarray) -> float:
        """L_nu(theta) - constant: what the solvers compare. Leaving out the constant (of the
        size of b and of c_i l_i(nu)) keeps differences between nearby thetas accurate."""
        return self.model(params, order=0)[0] - self.l2 * float(params @ params)

    def value(self, params: np.ndarray) -> float:
        """L_nu(theta)."""
        return self.constant + self.varying(params)

    def gradient(self, params: np.ndarray) -> np.ndarray:
        """grad L_nu(theta), shape (n_params,)."""
        return self.model(params, order=1)[1] - 2.0 * self.l2 * params

    def hessian(self, params: np.ndarray) -> np.ndarray:
        """Hessian of L_nu at theta, shape (n_params, n_params); negative semidefinite."""
        return self.derivatives(params)[1]

    def derivatives(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gradient, Hessian) of L_nu at theta, from one pass."""
        _, grad, hess = self.model(params)
        return grad - 2.0 * self.l2 * params, hess - 2.0 * self.l2 * np.eye(params.size)


@dataclass(frozen=True, eq=False)
class Surrogate(_Bound):
    """The concave lower bound L_nu of the estimator, anchored at ``anchor`` (numpy form).

    Attributes
    ----------
    estimator : OffPolicyEstimator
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
    extra : tuple of Term
        Terms beyond the logged rollouts' own (:mod:`ipower_cvx.terms`): the doubly robust
        bound's virtual rows, the variance penalty's squared ratios.
    offset : float
        A constant beyond b (the variance penalty's).
    """

    estimator: OffPolicyEstimator
    anchor: np.ndarray
    baseline: float
    coef: np.ndarray
    anchor_loglik: np.ndarray
    exp_grad: np.ndarray
    l2: float
    extra: tuple[Term, ...] = ()
    offset: float = 0.0

    @property
    def log_mask(self) -> np.ndarray:
        """Rollouts entering through log terms (c_i >= 0), shape (n_rollouts,)."""
        return self.coef >= 0

    @property
    def exp_coef(self) -> np.ndarray:
        """c_i of the exp-affine terms (all < 0), shape (n_exp,)."""
        return self.coef[~self.log_mask]

    @cached_property
    def log_term_weights(self) -> np.ndarray:
        """max(c_i, 0) per rollout: the weights of the log terms, shape (n_rollouts,)."""
        return np.maximum(self.coef, 0.0)

    @property
    def constant(self) -> float:
        """The part of L_nu that does not depend on theta: b + sum_{c>=0} c_i (1 - l_i(nu)),
        plus the further terms' and the offset."""
        return float(self.baseline + self.offset + sum(term.constant for term in self.terms))

    @property
    def anchor_value(self) -> float:
        """L_nu(nu) = b + sum_i c_i - l2 ||nu||^2 (every log term is c_i, every exp term c_i),
        plus the extra terms' values at nu."""
        return float(self.baseline + self.offset + sum(term.anchor_value for term in self.terms)
                     - self.l2 * self.anchor @ self.anchor)

    @property
    def scale(self) -> float:
        """sum_i |c_i| (and the extra terms' coefficients): the size of the bound, by which the
        programs divide it."""
        total = float(sum(term.size for term in self.terms))
        return total if total > 0 else max(self.l2, 1.0)

    @cached_property
    def _term_size(self) -> float:
        return float(sum(term.term_size for term in self.terms))

    @cached_property
    def terms(self) -> tuple[Term, ...]:
        """Every term of the bound: the logged rollouts' log terms (c_i >= 0) and exp-affine
        terms (c_i < 0, when there are any), then the ``extra`` ones."""
        own: tuple[Term, ...] = (LoggedLogTerms(self.estimator, self.log_term_weights,
                                                self.log_mask, self.anchor_loglik),)
        if self.exp_coef.size:
            own += (ExpAffineTerms(self.exp_coef, self.exp_grad, self.anchor),)
        return own + self.extra

    def model(self, params: np.ndarray, order: int = 2, blocks: bool = False
              ) -> tuple[float, np.ndarray, np.ndarray]:
        """The data terms of L_nu at theta that depend on theta -- everything but the constant
        and the l2 penalty -- with their gradient and Hessian (``order`` 0, 1 or 2 of them
        meaningful; with ``blocks`` only the Hessian's diagonal blocks along the family's
        :attr:`~ipower_cvx.policies.Policy.param_blocks`), in one pass over the data.

        Raises ValueError when theta is outside the family's domain (a learned precision <= 0).
        """
        index = self.estimator.policy.param_blocks if blocks else None
        first, *others = self.terms
        value, grad, hess = first.model(params, order, index)
        for term in others:
            v, g, h = term.model(params, order, index)
            value += v
            if order >= 1:
                grad = grad + g
            if order >= 2:
                hess = hess + h
        return float(value), grad, hess

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """The Hessian of :meth:`model`'s data terms at theta times ``vectors`` (n_params, m),
        in one pass, without forming the Hessian."""
        first, *others = self.terms
        out = first.hvp(params, vectors)
        for term in others:
            out = out + term.hvp(params, vectors)
        return out


# ------------------------------------------------------------------ one-step logs, row by row
@dataclass(frozen=True)
class RowBound:
    """What a pass needs to recompute each row's coefficient c_i = (R_i - b) w_i(nu) / N of a
    one-step log from the row itself: the anchor policy, b, the cap and N."""

    anchor: Policy
    baseline: float
    cap: float | None
    n_logged: float


def _row_coefficients(chunk, bound: RowBound):
    """(design rows, actions, c_i, l_i(nu)) of a one-step piece; in memory, kept for the
    latest bound (an inner solve's every pass shares them)."""
    cached = chunk.__dict__.get("_coefficients") if chunk.persistent else None
    if cached is not None and cached[0] is bound:
        return cached[1]
    if not chunk.persistent:
        return _coefficients_of(chunk, bound)
    # a row whose return is the baseline has c = 0 at every anchor: left out before its weight
    # is computed (at cv = 0, every row without a reward)
    rows = np.flatnonzero(chunk.data.rewards != bound.baseline)
    found = _coefficients_of(chunk, bound, rows if rows.size < chunk.data.n_steps else None)
    nonzero = found[2] != 0  # (a weight of 0 too): rows of c = 0 add nothing to any term
    if not nonzero.all():
        found = tuple(part[nonzero] for part in found)
    # every pass of the bound then works per distinct context, where they repeat
    contexts = Contexts.of(found[0]) if bound.anchor.groups_contexts else None
    if contexts is not None:
        found = (contexts, *found[1:])
    chunk.__dict__["_coefficients"] = (bound, found)
    return found


def _log_prob(chunk, policy: Policy) -> np.ndarray:
    """log pi(a_i | x_i) over a one-step piece; in memory, kept for the latest policy object
    (an iterate's estimates and then the bound anchored there read the same, see
    :meth:`~ipower_cvx.terms.PolicyAt.policy_at`). Read-only: it is shared."""
    cached = chunk.__dict__.get("_log_prob") if chunk.persistent else None
    if cached is not None and cached[0] is policy:  # the cache holds policy: its id stays its own
        return cached[1]
    found = policy.log_prob(chunk.design(policy), chunk.data.actions)
    if chunk.persistent:
        if found.flags.owndata:  # (an array a family keeps of its own stays as it is)
            found.flags.writeable = False
        chunk.__dict__["_log_prob"] = (policy, found)
    return found


def _coefficients_of(chunk, bound: RowBound, rows: np.ndarray | None = None):
    """(design rows, actions, c_i, l_i(nu)) of a one-step piece, or of its ``rows``."""
    d = chunk.data
    parts = [chunk.design(bound.anchor), d.actions, _log_prob(chunk, bound.anchor),
             d.log_propensities, d.rewards, chunk.counts]
    if rows is not None:
        parts = [None if part is None else part[rows] for part in parts]
    phi, actions, anchor_loglik, log_propensities, rewards, counts = parts
    w = importance_weights(anchor_loglik - log_propensities, bound.cap)
    if counts is not None:  # merged rows (in memory): each counts its multiplicity
        w = w * counts
    return phi, actions, (rewards - bound.baseline) * w / bound.n_logged, anchor_loglik


def _anchor_sums(c: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    """The bound's sums at the anchor over some rows: sum |c|, sum c, sum_{c>=0} c (1 - l(nu)),
    sum_{c>=0} c |l(nu)| + sum_{c<0} |c|, and the number of exp-affine rows."""
    pos = c >= 0
    return np.array([np.abs(c).sum(), c.sum(), c[pos] @ (1.0 - loglik[pos]),
                     c[pos] @ np.abs(loglik[pos]) + np.abs(c[~pos]).sum(), float((~pos).sum())])


def _chunk_row_anchor(chunk, bound: RowBound) -> np.ndarray:
    """:func:`_anchor_sums` of a one-step piece."""
    return _anchor_sums(*_row_coefficients(chunk, bound)[2:])


def _chunk_row_anchor_terms(chunk, bound: RowBound, order: int, blocks: bool):
    """The data terms at theta = nu and the anchor's sums, from one reading of the piece."""
    phi, actions, c, loglik = _row_coefficients(chunk, bound)
    value, grad, hess = bound.anchor.row_bound_terms(phi, actions, c, bound.anchor, loglik,
                                                     order, blocks)
    sums = _anchor_sums(c, loglik)
    return value, 0.0 if grad is None else grad, 0.0 if hess is None else hess, sums


def _chunk_row_terms(chunk, bound: RowBound, policy: Policy, order: int, blocks: bool):
    """The data terms of L_nu at theta on a one-step piece (see :meth:`Surrogate.model`):
    sum_{c>=0} c log pi_theta + sum_{c<0} c exp(g . (theta - nu)), g_i recomputed."""
    phi, actions, c, anchor_loglik = _row_coefficients(chunk, bound)
    value, grad, hess = policy.row_bound_terms(phi, actions, c, bound.anchor, anchor_loglik,
                                               order, blocks)
    return value, 0.0 if grad is None else grad, 0.0 if hess is None else hess


def _chunk_row_hvp(chunk, bound: RowBound, policy: Policy, vectors: np.ndarray) -> np.ndarray:
    phi, actions, c, _ = _row_coefficients(chunk, bound)
    # a Krylov subspace takes many products at one point: in memory, what they share (the
    # family's hvp_state, the exp-affine values) is kept for the latest point
    point = policy.params.tobytes()
    cached = chunk.__dict__.get("_row_hvp") if chunk.persistent else None
    if cached is None or cached[0] is not bound or cached[1] != point:
        e = (bound.anchor.exp_affine_values(phi, actions, c, policy.params - bound.anchor.params)
             if (c < 0).any() else None)
        cached = (bound, point, policy.row_hvp_state(phi, actions, np.maximum(c, 0.0), e,
                                                     bound.anchor))
        if chunk.persistent:
            chunk.__dict__["_row_hvp"] = cached
    return policy.row_hvp(phi, actions, cached[2], vectors)


@dataclass(frozen=True, eq=False)
class RowwiseSurrogate(_Bound):
    """L_nu on a one-step log whose rows are never held (streamed or on Dask): every pass
    recomputes each row's coefficient and, for the exp-affine rows, g_i = grad log pi_nu(a_i |
    x_i), so the driver holds the anchor and a few sums, not one float per row. Same interface
    and same values as :class:`Surrogate` on the same log."""

    estimator: RowwiseEstimator
    bound: RowBound
    l2: float

    @property
    def anchor(self) -> np.ndarray:
        return self.bound.anchor.params

    @property
    def baseline(self) -> float:
        return self.bound.baseline

    @cached_property
    def _sums(self) -> np.ndarray:
        """The anchor's sums (:func:`_anchor_sums`): a pass of their own, unless the first
        pass at the anchor (:meth:`model`) brought them."""
        return total(self.estimator.source.run_pass(_chunk_row_anchor, self.bound))

    @property
    def scale(self) -> float:
        total_abs = float(self._sums[0])
        return total_abs if total_abs > 0 else max(self.l2, 1.0)

    @property
    def constant(self) -> float:
        return float(self.baseline + self._sums[2])

    @property
    def anchor_value(self) -> float:
        return float(self.baseline + self._sums[1] - self.l2 * self.anchor @ self.anchor)

    @property
    def _term_size(self) -> float:
        return float(self._sums[3])

    @property
    def n_exp(self) -> int:
        return int(self._sums[4])

    def model(self, params: np.ndarray, order: int = 2, blocks: bool = False):
        policy = self.estimator.policy_at(params)
        source = self.estimator.source
        if "_sums" not in self.__dict__ and np.array_equal(params, self.anchor):
            # the first pass of a step is at the anchor: its sums come with it
            parts = source.run_pass(_chunk_row_anchor_terms, self.bound, order, blocks)
            self.__dict__["_sums"] = sum(part[3] for part in parts)
        else:
            parts = source.run_pass(_chunk_row_terms, self.bound, policy, order, blocks)
        return add_terms(parts, policy, order, blocks)

    def hvp(self, params: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        policy = self.estimator.policy_at(params)
        vectors = np.asarray(vectors, dtype=np.float64).reshape(policy.n_params, -1)
        return total(self.estimator.source.run_pass(_chunk_row_hvp, self.bound, policy,
                                                    vectors))
