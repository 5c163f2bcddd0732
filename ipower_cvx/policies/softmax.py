"""The softmax family: K actions, one weight row per action."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import _memory
from ..errors import MemoryLimitError, ParameterError, PolicyFileError
from ..features import is_sparse
from .base import (_CACHE_ENTRIES, _SLICE_ENTRIES, BLOCK_MAX, DiscretePolicy, _dense,
                   _softmax, _squares, _weighted_grams)


#: the copies of theta a fit holds at once (iterates, gradients, the trust region's steps)
ITERATE_COPIES = 16
#: the most rows of a piece the block preconditioner is summed over (see SoftmaxPolicy._grams)
PRECONDITIONER_ROWS = 1 << 15


class Contexts:
    """A design's rows by distinct context: ``unique`` (u, d) and each row's index in it,
    ``inverse`` (n,)."""

    def __init__(self, unique: np.ndarray, inverse: np.ndarray):
        self.unique, self.inverse = unique, inverse

    @classmethod
    def of(cls, phi) -> Contexts | None:
        """The distinct rows of a dense design, or None when fewer than half its rows repeat
        one (the grouping would cost more than it saves)."""
        if is_sparse(phi) or phi.shape[0] < 2:
            return None
        if 2 * np.unique(phi[:, 0]).size > phi.shape[0]:  # one column settles it, cheaply:
            return None  # there are at least as many distinct rows as values in a column
        unique, inverse = np.unique(phi, axis=0, return_inverse=True)
        return cls(unique, inverse.ravel()) if 2 * unique.shape[0] <= phi.shape[0] else None

    def total(self, weights: np.ndarray) -> np.ndarray:
        """sum of ``weights`` over each context's rows, (u,)."""
        return np.bincount(self.inverse, weights, minlength=self.unique.shape[0])

    def sums(self, actions: np.ndarray, weights: np.ndarray, k: int
             ) -> tuple[np.ndarray, np.ndarray]:
        """Y (u, K): ``weights`` summed over each context's rows by their action, and its
        row sums (u,)."""
        u = self.unique.shape[0]
        labels = np.bincount(self.inverse * k + actions, weights, minlength=u * k).reshape(u, k)
        return labels, labels.sum(axis=1)

    def rows(self) -> np.ndarray:
        """The design itself, row by row."""
        return self.unique[self.inverse]


def _rows(phi):
    return phi.rows() if isinstance(phi, Contexts) else phi


class SoftmaxPolicy(DiscretePolicy):
    """K actions: z_k = theta_k . x, pi(a | x) = exp(z_a) / sum_k exp(z_k).

    ``theta`` has one row per action, shape (K, d); ``params`` is it flattened row-major.
    CVXPY: ``z_a - cp.log_sum_exp(Z, axis=1)``.
    """

    family = "softmax"

    def __init__(self, theta: np.ndarray | None = None, *, features: Sequence[str],
                 intercept: bool = True, n_actions: int | None = None):
        super().__init__(features, intercept)
        if theta is None:
            if n_actions is None or int(n_actions) < 2:
                raise ParameterError(f"n_actions = {n_actions}: a softmax policy needs n_actions >= 2")
            theta = np.zeros((int(n_actions), self.n_inputs))
        theta = np.asarray(theta, dtype=np.float64)
        k = int(n_actions) if n_actions is not None else (theta.shape[0] if theta.ndim == 2 else 0)
        if k < 2:
            raise PolicyFileError(f"a softmax policy needs n_actions >= 2, got {k}")
        self.theta = self._check_theta_shape(theta, (k, self.n_inputs))
        self.n_actions = k

    hyperparameters = (dict(name="n_actions", default=None, help="Softmax only: the number "
                            "of actions; inferred from the data by default.", kind="integer",
                            low=2, optional=True),)

    @classmethod
    def starting(cls, features, intercept, logged, train, n_actions=None,
                 **hyperparameters):
        """theta = 0 over K actions: ``n_actions``, or read off the logged actions (every
        part's: an action seen only in held-out rows is one of them)."""
        k = logged.discrete_actions(n_actions)
        # before theta is allocated: an action column of ids (not 0..K-1) reads as billions of
        # actions; a fit holds some ITERATE_COPIES of theta, besides its passes' temporaries
        needed = 8 * ITERATE_COPIES * k * (len(features) + bool(intercept))
        available = _memory.available_bytes()
        if needed > available:
            raise MemoryLimitError(f"a softmax policy over {k:,} actions (the largest logged "
                                   "action + 1, or n_actions)", needed, available,
                                   "number the actions 0..K-1 (K = --n-actions)")
        return cls(features=features, intercept=intercept, n_actions=k)

    def argmax(self, phi):
        return np.argmax(phi @ self.theta.T, axis=1)

    def virtual_terms(self, phi, weights, probabilities):
        """Every action of a context from its one design row (:class:`SoftLabelTerms`)."""
        from ..terms import SoftLabelTerms

        return SoftLabelTerms(self, phi, weights, self.log_probabilities(phi))

    @property
    def n_logits(self) -> int:  # type: ignore[override]  # K, fixed per instance
        return self.n_actions

    @property
    def params(self) -> np.ndarray:
        return self.theta.ravel().copy()

    def with_params(self, params: np.ndarray) -> SoftmaxPolicy:
        return SoftmaxPolicy(np.reshape(params, self.theta.shape), features=self.features,
                             intercept=self.intercept, n_actions=self.n_actions)

    def _onehot(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions).astype(np.int64)
        onehot = np.zeros((a.shape[0], self.n_actions))
        onehot[np.arange(a.shape[0]), a] = 1.0
        return onehot

    def log_prob(self, phi, actions):
        uniform = self._uniform_log_prob(actions)
        if uniform is not None:
            return uniform
        z = phi @ self.theta.T
        a = np.asarray(actions).astype(np.int64)
        z -= z.max(axis=1, keepdims=True)  # in place, as in _softmax
        chosen = z[np.arange(z.shape[0]), a]
        np.exp(z, out=z)
        return chosen - np.log(z.sum(axis=1))

    def grad_log_prob(self, phi, actions):
        resid = self._onehot(actions) - _softmax(phi @ self.theta.T)
        return (resid[:, :, None] * _dense(phi)[:, None, :]).reshape(phi.shape[0], -1)

    @property
    def param_blocks(self) -> np.ndarray:
        index = np.arange(self.n_params)
        return index[:, None] if self.theta.shape[1] > BLOCK_MAX else index.reshape(
            self.theta.shape)

    def weighted_hessian(self, phi, actions, weights):
        return self._hessian(phi, _softmax(phi @ self.theta.T), weights)

    def weighted_hessian_blocks(self, phi, actions, weights):
        """The K diagonal blocks; beyond PRECONDITIONER_ROWS rows, a strided sample's (see
        :meth:`_grams`: they serve as a preconditioner only)."""
        return self._hessian_blocks(phi, _softmax(phi @ self.theta.T), weights)

    def weighted_hessian_diagonal(self, phi, actions, weights):
        p = _softmax(phi @ self.theta.T)
        return self._hessian_blocks(phi, p, weights, diagonal=True)[:, 0, 0]

    def _hessian_blocks(self, phi, p, weights, diagonal=None):
        """-sum_t w_t p_tk (1 - p_tk) phi_t phi_t^T for each action k: shape (K, d, d); or
        (``diagonal``, by default beyond BLOCK_MAX columns) its diagonals, (K d, 1, 1). At
        the uniform policy (theta = 0, every p_tk = 1 / K, where a fit starts) the K blocks are
        one Gram: formed once (at K = 100, d = 50 it took a quarter of the first step)."""
        if not self.theta.any():
            k = self.n_actions
            return -np.tile(self._grams(phi, weights[:, None] * ((k - 1) / k**2), diagonal),
                            (k, 1, 1))
        return -self._grams(phi, weights[:, None] * p * (1.0 - p), diagonal)

    def _grams(self, phi, weights, diagonal=None):
        """sum_t weights_tk phi_t phi_t^T per action k (K, d, d), or their diagonals in
        :attr:`params` order as (K d, 1, 1) blocks. The blocks serve only as the model
        strategy's preconditioner (the trust region's norm and the Krylov speed, never the
        answer): beyond :data:`PRECONDITIONER_ROWS` rows of a piece they are summed over a
        strided sample of them, reweighted (at 10^5 rows, K = 100, d = 50 the full sum took
        40% of the step)."""
        if diagonal if diagonal is not None else self.diagonal_blocks:
            return _squares(phi, weights).T.reshape(-1, 1, 1)
        stride = -(-phi.shape[0] // PRECONDITIONER_ROWS)
        if stride > 1:
            phi, weights = phi[::stride], weights[::stride] * stride
        return _weighted_grams(phi, weights)

    def _hessian(self, phi, p, weights):
        """-sum_t w_t (diag(p_t) - p_t p_t^T) (x) phi_t phi_t^T, shape (K d, K d): K blocks of
        d x d on the diagonal (from p_tk phi_t phi_t^T) less one low-rank product M^T M with
        rows m_t = sqrt(w_t) p_t (x) phi_t, formed over slices of rows so that no temporary
        exceeds ``_SLICE_ENTRIES`` floats; no per-row (K d)^2 block is ever formed."""
        k, d = self.theta.shape
        hess = np.zeros((k * d, k * d))
        for j, block in enumerate(_weighted_grams(phi, weights[:, None] * p)):
            hess[j * d:(j + 1) * d, j * d:(j + 1) * d] = block
        # with nonnegative weights M^T M with M = sqrt(w) p (x) phi, which numpy hands to syrk
        nonnegative = bool((weights >= 0).all())
        root = np.sqrt(weights) if nonnegative else weights
        step = max(1, _SLICE_ENTRIES // (k * d))
        for s in range(0, phi.shape[0], step):
            rows = slice(s, s + step)
            dense = _dense(phi[rows])
            kron = lambda v: (v[:, :, None] * dense[:, None, :]).reshape(-1, k * d)  # noqa: E731
            left = kron(root[rows, None] * p[rows])
            hess -= left.T @ (left if nonnegative else kron(p[rows]))
        return -hess

    def hvp_state(self, phi, actions, weights):
        # the products need nothing else of the point than p_t (kept by this point's pass of
        # value and gradient, when it read the same design) and the weights
        return self._held_probabilities(phi), weights

    def weighted_hvp(self, phi, actions, weights, vectors, state=None):
        # the row bound's product with log terms alone
        p = self._held_probabilities(phi) if state is None else state[0]
        return self.row_hvp(phi, actions, (p, weights, None, None, None), vectors)

    # ------------------------------------------------ the one-step bound's rows, by context
    # A log's contexts often repeat (categorical features: the Open Bandit sample's 5,050
    # merged training rows hold 532 distinct ones). Given a design as :class:`Contexts`, the
    # row terms below work per distinct context: each row adds its coefficient to its
    # context's entry for its action (Y, u x K), and the Hessian of log pi does not depend on
    # the action, so every sum over rows becomes one over contexts.
    groups_contexts = True

    def row_bound_terms(self, phi, actions, coef, anchor, anchor_log_prob, order=2,
                        blocks=False):
        if not isinstance(phi, Contexts) or order == 2 and not blocks:
            return super().row_bound_terms(_rows(phi), actions, coef, anchor, anchor_log_prob,
                                           order, blocks)
        k = self.n_actions
        x, a = phi.unique, np.asarray(actions).astype(np.int64)
        log_p = self.log_probabilities(x)
        p = np.exp(log_p)
        labels, total = phi.sums(a, np.maximum(coef, 0.0), k)
        value = float((labels * log_p).sum())
        resid = labels - total[:, None] * p
        weights = total[:, None] * p * (1.0 - p)  # -(the log terms' Hessian blocks)
        if (coef < 0).any():
            e = anchor.exp_affine_values(phi, a, coef, self.params - anchor.params)
            q = anchor._held_probabilities(x)
            value += float(e.sum())
            exp_labels, exp_total = phi.sums(a, e, k)
            resid += exp_labels - exp_total[:, None] * q
            # sum_t e_t (1[a_t = k] - q_k)^2 per context: E_k (1 - 2 q_k) + S q_k^2
            weights -= exp_labels * (1.0 - 2.0 * q) + exp_total[:, None] * q * q
        grad = (resid.T @ x).ravel() if order >= 1 else None
        hess = -self._grams(x, weights) if order >= 2 else None
        return value, grad, hess

    def exp_affine_values(self, phi, actions, coef, delta):
        if not isinstance(phi, Contexts):
            return super().exp_affine_values(phi, actions, coef, delta)
        # g_t . delta = z_{t a_t} - q_t . z_t, z = x delta^T per context
        z = phi.unique @ np.reshape(delta, self.theta.shape).T
        mean = (self._held_probabilities(phi.unique) * z).sum(axis=1)
        along = z[phi.inverse, np.asarray(actions).astype(np.int64)] - mean[phi.inverse]
        with np.errstate(over="ignore"):
            return np.where(coef < 0, coef * np.exp(along), 0.0)

    def row_hvp_state(self, phi, actions, positive, exp_values, anchor):
        grouped = isinstance(phi, Contexts)
        x, total = (phi.unique, phi.total(positive)) if grouped else (phi, positive)
        q = None if exp_values is None else anchor._held_probabilities(x)
        # (per context: the totals are the weights)
        return (self._held_probabilities(x), total, q, exp_values,
                np.asarray(actions).astype(np.int64))

    def row_hvp(self, phi, actions, state, vectors):
        # -H v = sum_t c_t (diag(p_t) - p_t p_t^T) (x) phi_t phi_t^T v for the log terms: with
        # u_tk = phi_t . v_k (one product for both kinds of term), row t adds
        # -c_t p_tk (u_tk - p_t . u_t) phi_t to block k; an exp-affine one adds
        # e_t s_t (1[a_t = k] - q_tk) phi_t, with q_t = pi_nu(. | x_t) and s_t = g_t . v
        # = u_{t a_t} - q_t . u_t
        if isinstance(phi, Contexts):
            return self._context_hvp(phi, state, vectors)
        k, d = self.theta.shape
        p, w, q, e, a = state
        m = vectors.shape[1]
        flat = vectors.T.reshape(m * k, d).T  # (d, m K)
        out = np.zeros((m * k, d))
        step = max(1, _CACHE_ENTRIES // (m * k))
        for s in range(0, phi.shape[0], step):
            rows = slice(s, s + step)
            part = phi[rows]
            u = (part @ flat).reshape(-1, m, k)
            r = u - np.einsum("tk,tmk->tm", p[rows], u)[:, :, None]
            r *= p[rows, None, :]  # (w_t p_t formed here, in cache, not kept: as fast)
            r *= -w[rows, None, None]
            if e is not None:
                taken = (np.arange(u.shape[0]), slice(None), a[rows])
                along = u[taken] - np.einsum("tk,tmk->tm", q[rows], u)
                along *= e[rows, None]
                r -= along[:, :, None] * q[rows, None, :]
                r[taken] += along
            out += r.reshape(-1, m * k).T @ part
        return out.reshape(m, k * d).T

    def _context_hvp(self, contexts, state, vectors):
        """:meth:`row_hvp` over the distinct contexts: the rows' exp-affine products s_t
        summed into their context's entries."""
        k, d = self.theta.shape
        p, w, q, e, a = state
        m = vectors.shape[1]
        x, at = contexts.unique, contexts.inverse
        u = (x @ vectors.T.reshape(m * k, d).T).reshape(-1, m, k)
        r = u - np.einsum("ck,cmk->cm", p, u)[:, :, None]
        r *= -(w[:, None] * p)[:, None, :]
        if e is not None:
            along = u[at, :, a] - np.einsum("ck,cmk->cm", q, u)[at]  # (n, m)
            along *= e[:, None]
            for j in range(m):
                labels, total = contexts.sums(a, along[:, j], k)
                r[:, j, :] += labels - total[:, None] * q
        return (r.reshape(-1, m * k).T @ x).reshape(m, k * d).T

    def grad_dot(self, phi, actions, vectors):
        # g_t . v = u_{t a_t} - p_t . u_t with u_tk = phi_t . v_k (v as K rows of d)
        k, d = self.theta.shape
        m = vectors.shape[1]
        a = np.asarray(actions).astype(np.int64)
        p = self._held_probabilities(phi)
        u = (phi @ vectors.T.reshape(m * k, d).T).reshape(-1, m, k)
        return u[np.arange(len(a)), :, a] - np.einsum("nk,njk->nj", p, u)

    def _held_probabilities(self, phi):
        """pi(. | x_t) on these rows (read-only), kept for the last design they were asked
        for (or a pass of value and gradient read, see :meth:`weighted_terms`): the anchor's
        are read by each pass of its bound (its gradients g_t), an inner iterate's by each
        Hessian-vector product there."""
        held = self.__dict__.get("_held")
        if held is None or held[0] is not phi:
            p = _softmax(phi @ self.theta.T)
            p.setflags(write=False)
            held = self.__dict__["_held"] = (phi, p)
        return held[1]

    def weighted_outer(self, phi, actions, weights, blocks=False):
        if not blocks:
            return super().weighted_outer(phi, actions, weights)
        # block k: sum_t w_t (1[a_t = k] - p_tk)^2 phi_t phi_t^T
        resid = -self._held_probabilities(phi)
        resid[np.arange(phi.shape[0]), np.asarray(actions).astype(np.int64)] += 1.0
        return self._grams(phi, weights[:, None] * resid ** 2)

    def weighted_terms(self, phi, actions, weights, order=2, blocks=False):
        k = self.theta.shape[0]
        step = max(256, 4 * _CACHE_ENTRIES // k)
        if order == 2 or phi.shape[0] <= step:
            return self._terms(phi, actions, weights, order, blocks)
        # value and gradient (a Hessian-free step's trial points) over slices whose n x K
        # temporaries stay in cache: at K = 100, d = 50, 10^5 rows 1.1-1.3x faster than over
        # all rows at once. With the gradient, the probabilities are kept: once the trial
        # point is accepted, its Hessian-vector products read them (a fifth of a step's time)
        held = np.empty((phi.shape[0], k)) if order == 1 else None
        value, grad = 0.0, None
        for s in range(0, phi.shape[0], step):
            rows = slice(s, s + step)
            part = self._terms(phi[rows], actions[rows], weights[rows], order,
                               probabilities=None if held is None else held[rows])
            value += part[0]
            grad = part[1] if grad is None else grad + part[1]
        if held is not None:
            held.flags.writeable = False
            self.__dict__["_held"] = (phi, held)
        return value, grad, None

    def _terms(self, phi, actions, weights, order, blocks=False, probabilities=None):
        """:meth:`weighted_terms` over all these rows at once; at order 1 the probabilities
        are also written to ``probabilities`` (n, K) when given."""
        # in place: the logits become exp(z - max), then the probabilities
        z = phi @ self.theta.T
        a = np.asarray(actions).astype(np.int64)
        rows = np.arange(z.shape[0])
        z -= z.max(axis=1, keepdims=True)
        chosen = z[rows, a]
        np.exp(z, out=z)
        total = z.sum(axis=1)
        value = float(weights @ (chosen - np.log(total)))
        if order == 0:
            return value, None, None
        p = z  # from here on, the probabilities
        p /= total[:, None]
        if probabilities is not None:
            probabilities[...] = p
        resid = p * -weights[:, None]
        resid[rows, a] += weights
        grad = (resid.T @ phi).ravel()
        if order == 1:
            return value, grad, None
        hess = self._hessian_blocks(phi, p, weights) if blocks else self._hessian(phi, p, weights)
        return value, grad, hess

    def _logits_expr(self, params, phi):
        import cvxpy as cp

        return phi @ cp.reshape(params, self.theta.shape, order="C").T

    def log_prob_expr(self, params, phi, actions):
        import cvxpy as cp

        z = self._logits_expr(params, phi)
        return cp.sum(cp.multiply(z, self._onehot(actions)), axis=1) - cp.log_sum_exp(z, axis=1)

    def weighted_log_prob_expr(self, params, phi, actions, weights):
        import cvxpy as cp

        # the chosen-logit part is linear in theta: sum_k theta_k . (sum_{t: a_t = k} w_t x_t)
        chosen = (self._onehot(actions) * weights[:, None]).T @ phi
        theta = cp.reshape(params, self.theta.shape, order="C")
        z = phi @ theta.T
        return cp.sum(cp.multiply(theta, chosen)) - weights @ cp.log_sum_exp(z, axis=1)

    def probabilities(self, phi):
        return _softmax(phi @ self.theta.T)

    def log_probabilities(self, phi: np.ndarray) -> np.ndarray:
        """log pi(a | x) for every action, (n, K), without underflow to -inf."""
        z = phi @ self.theta.T
        z -= z.max(axis=1, keepdims=True)  # in place, as in _softmax
        z -= np.log(np.exp(z).sum(axis=1, keepdims=True))
        return z

    def deployed(self, phi, epsilon=0.0):
        """One exponential per action (its logarithm only for the chosen ones, exact where
        the probability underflows)."""
        rows = np.arange(phi.shape[0])
        z = phi @ self.theta.T
        z -= z.max(axis=1, keepdims=True)
        p = np.exp(z)
        total = p.sum(axis=1)
        p /= total[:, None]
        if epsilon == 0.0:
            return p, lambda a: z[rows, a] - np.log(total)
        p *= 1.0 - epsilon
        p += epsilon / self.n_actions  # at least eps / K: its logarithm is exact
        return p, lambda a: np.log(p[rows, a])

    def sample(self, X, rng):
        phi = self.design(X)
        p = _softmax(phi @ self.theta.T)
        actions = (rng.random(phi.shape[0])[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
        actions = np.minimum(actions, self.n_actions - 1).astype(np.float64)
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist(), "n_actions": self.n_actions}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        n_actions = spec.get("n_actions")
        if not isinstance(n_actions, int) or isinstance(n_actions, bool):
            raise PolicyFileError("a softmax policy needs an integer 'n_actions'")
        return cls(theta, features=features, intercept=intercept, n_actions=n_actions)
