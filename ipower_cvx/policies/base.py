"""What every family shares: :class:`Policy` (shapes, the passes built on a family's
log-probabilities, JSON) and :class:`DiscretePolicy` (probabilities of every action, the
scikit-learn and OBP views, the argmax, the doubly robust direct term's terms), with the
numerical helpers the families use."""

from __future__ import annotations

import json
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from .._atomic import write_text
from ..errors import ParameterError, PolicyFileError
# every pass accepts a sparse design; only the dense Hessian's passes read it a slice of rows
# at a time as dense rows (at most BLOCK_MAX columns)
from ..features import Features, is_sparse

#: a policy file's format and version (:mod:`ipower_cvx.policies.files` reads them)
FORMAT = "ipower_cvx.policy"
VERSION = 1
#: the largest temporary (in floats) a Hessian accumulation forms at once
_SLICE_ENTRIES = 1 << 22
#: the same for the passes repeated many times at one point: temporaries that stay in cache
_CACHE_ENTRIES = 1 << 16
#: the K weighted Grams are one product of the d (d + 1) / 2 pairwise column products of each
#: row when the actions are many for the columns (K >= max(20, d / 2), d <= 200), else K
#: products of d x n by n x d (benchmarks/grams.py: the one product takes 0.4x the K products'
#: time at K = 100, d = 50, 2-4x at K <= 20, d = 10, and 4x at K = 20, d = 150)
_GRAMS_MIN_ACTIONS, _GRAMS_MAX_COLUMNS = 20, 200
#: the widest Hessian block a family forms (8 MiB): beyond, its blocks are single parameters,
#: the Hessian's diagonal (a sparse design's thousands of columns; docs/scaling.md)
BLOCK_MAX = 1024
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


#: a fixed sigma outside this range makes (a - theta . x)^2 / sigma^2 overflow or vanish
SIGMA_RANGE = (1e-150, 1e150)


def _sigmoid(z: np.ndarray) -> np.ndarray:
    # one exp, of -|z| so that it never overflows (twice as fast as exp(-logaddexp(0, -z)))
    e = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0, e) / (1.0 + e)


def _log_sigmoid(z: np.ndarray) -> np.ndarray:
    # min(z, 0) - log(1 + exp(-|z|)) over blocks whose temporaries stay in cache (1.25x faster
    # than whole arrays at 10^6 rows); log of 1 + e rather than log1p(e) (numpy's log is
    # vectorised, log1p is not: 1.5x faster), exact to 1.1e-16 absolute
    z = np.asarray(z, dtype=np.float64)
    out = np.empty_like(z)  # (a 0-d z stays an array: out= works on it)
    flat_z, flat_out = z.reshape(-1), out.reshape(-1)
    e = np.empty(min(flat_z.size, _CACHE_ENTRIES))
    for s in range(0, flat_z.size, _CACHE_ENTRIES):
        block, into = flat_z[s:s + _CACHE_ENTRIES], flat_out[s:s + _CACHE_ENTRIES]
        tmp = e[:block.size]
        np.abs(block, out=tmp)
        np.negative(tmp, out=tmp)
        np.exp(tmp, out=tmp)
        tmp += 1.0
        np.log(tmp, out=tmp)
        np.minimum(block, 0.0, out=into)
        into -= tmp
    return out


def _softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise softmax of the logits z, computed in z's own memory (n x K temporaries would
    cost more than the arithmetic, twice over)."""
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    return z


def _dense(rows: Any) -> np.ndarray:
    return rows.toarray() if is_sparse(rows) else rows


def _scaled_rows(phi: Any, scale: np.ndarray) -> np.ndarray:
    """scale_t phi_t for each row, dense (n, d)."""
    return _dense(phi.multiply(scale[:, None])) if is_sparse(phi) else scale[:, None] * phi


def _squares(phi: Any, weights: np.ndarray) -> np.ndarray:
    """sum_t weights_t phi_t^2 elementwise (the diagonal of :func:`_gram`), shape (d,), or
    (d, K) for weights (n, K)."""
    if is_sparse(phi):
        return phi.multiply(phi).T @ weights
    if weights.ndim == 1:
        return np.einsum("td,td,t->d", phi, phi, weights)
    return np.einsum("td,td,tk->dk", phi, phi, weights)


def _gram(phi: Any, weights: np.ndarray) -> np.ndarray:
    """sum_t weights_t phi_t phi_t^T, shape (d, d), over slices of rows that stay in cache
    (one d x n by n x d product runs at a third of the speed for a small d)."""
    d = phi.shape[1]
    out = np.zeros((d, d))
    step = max(256, (_CACHE_ENTRIES >> 1) // d)
    for s in range(0, phi.shape[0], step):
        rows = _dense(phi[s:s + step])
        out += (rows.T * weights[s:s + step]) @ rows
    return out


def _weighted_grams(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sum_t weights_tk phi_t phi_t^T for each column k of ``weights`` (n, K): shape (K, d, d).

    For many actions, one matrix product weights^T (phi (x) phi) over slices of rows, of the
    products on and above the diagonal only (the blocks are symmetric: half the work): K
    skinny products of d x n by n x d would each run far under the machine's speed."""
    n, d = phi.shape
    k = weights.shape[1]
    if d > _GRAMS_MAX_COLUMNS or k < max(_GRAMS_MIN_ACTIONS, d / 2):
        # too few actions to pay for the d^2 / 2 products of each row: one Gram each
        return np.stack([_gram(phi, weights[:, j]) for j in range(k)])
    upper, lower = np.triu_indices(d)
    sums = np.zeros((k, upper.size))
    # slices that stay in cache, of at least 128 rows (thinner products run far slower)
    step = max(128, _CACHE_ENTRIES // upper.size)
    for s in range(0, n, step):
        rows = _dense(phi[s:s + step])
        sums += weights[s:s + step].T @ (rows[:, upper] * rows[:, lower])
    out = np.empty((k, d, d))
    out[:, upper, lower] = sums
    out[:, lower, upper] = sums
    return out


class Policy(ABC):
    """A stochastic policy pi_theta(a | x), log-concave in its parameters.

    Parameters
    ----------
    features : sequence of str
        Names of the input features, in the column order ``X`` must have.
    intercept : bool
        Whether a constant 1 is appended to the features.
    """

    family: ClassVar[str]
    discrete: ClassVar[bool]
    #: whether this is the argmax form of a discrete policy (:class:`GreedyPolicy`)
    greedy: ClassVar[bool] = False
    #: the family's own settings, declared as :class:`~ipower_cvx.params.Param` fields (name,
    #: default, help, rule): ``IPower``'s arguments, the fit's flags and :meth:`starting`'s
    #: keywords (``sigma`` of the Gaussian, ``n_actions`` of the softmax)
    hyperparameters: ClassVar[tuple[dict[str, Any], ...]] = ()
    #: the logged column added to the linear predictor (:mod:`~ipower_cvx.policies.modified`)
    offset: str | None = None

    def __init__(self, features: Sequence[str], intercept: bool = True):
        # a Features keeps its encoding (categorical columns), through every copy
        self.features = (features if isinstance(features, Features)
                         else tuple(str(f) for f in features))
        self.intercept = bool(intercept)

    # ---------------------------------------------------------------- shapes
    @property
    def n_inputs(self) -> int:
        """Number of columns of the design matrix (features plus intercept)."""
        return len(self.features) + int(self.intercept)

    @property
    def n_params(self) -> int:
        return int(self.params.size)

    @property
    @abstractmethod
    def params(self) -> np.ndarray:
        """The flat parameter vector the optimiser works on, shape (n_params,)."""

    @abstractmethod
    def with_params(self, params: np.ndarray) -> Policy:
        """A policy of the same family and shape at ``params``."""

    @property
    def param_inputs(self) -> np.ndarray:
        """The design column each parameter multiplies, shape (n_params,); -1 for none (a
        learned precision). Every family's weights are ``theta`` (..., n_inputs), row-major."""
        return np.resize(np.arange(self.n_inputs), self.n_params)

    @property
    def fixed_inputs(self) -> np.ndarray:
        """The design columns whose weights the fit holds (an offset's, see
        :mod:`~ipower_cvx.policies.modified`): none for a family alone."""
        return np.zeros(0, dtype=np.int64)

    def restricted(self, inputs: np.ndarray, features: Sequence[str]) -> Policy:
        """This policy on the design columns ``inputs`` alone (ascending, the intercept's last
        when it has one), the inputs named ``features``: its weights on the others dropped."""
        theta: np.ndarray = self.theta  # type: ignore[attr-defined]  # (every family's)
        # (features as given: a Features keeps the design sparse)
        return self._from_spec(theta[..., inputs], features,  # type: ignore[arg-type]
                               self.intercept, self._json_fields())

    def design(self, X: np.ndarray) -> np.ndarray:
        """Features (n, len(features)) -> design matrix (n, n_inputs); a sparse X gives a
        sparse (CSR) design."""
        if is_sparse(X):
            from scipy import sparse

            if X.shape[1] != len(self.features):
                raise ParameterError(f"X has {X.shape[1]} columns, the policy takes "
                                     f"{len(self.features)}")
            ones = sparse.csr_array(np.ones((X.shape[0], 1)))
            return sparse.hstack([X, ones], format="csr") if self.intercept else sparse.csr_array(X)
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[None, :]
        if X.shape[1] != len(self.features):
            raise ParameterError(f"X has {X.shape[1]} columns, the policy takes {len(self.features)} "
                             f"({', '.join(self.features)})")
        return np.hstack([X, np.ones((X.shape[0], 1))]) if self.intercept else X

    # ---------------------------------------------------------------- the math
    @property
    def uniform_log_prob(self) -> float | None:
        """Every step's log-probability when it is one known constant (see
        :attr:`DiscretePolicy.uniform_log_prob`), else None."""
        return None

    @abstractmethod
    def log_prob(self, phi: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """log pi(a_t | x_t) for each step, shape (n,)."""

    @abstractmethod
    def grad_log_prob(self, phi: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Gradient of log pi(a_t | x_t) in ``params`` for each step, shape (n, n_params)."""

    @abstractmethod
    def weighted_hessian(self, phi: np.ndarray, actions: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """sum_t weights_t * Hessian of log pi(a_t | x_t) in ``params``, shape (n_params, n_params)."""

    @property
    def param_blocks(self) -> np.ndarray:
        """A partition of ``params`` into equal blocks, shape (n_blocks, block_size), whose
        diagonal Hessian blocks are cheap to form: the model strategy's preconditioner (softmax:
        one block per action; every other family: one block, the whole Hessian). Blocks wider
        than :data:`BLOCK_MAX` become single parameters: the Hessian's diagonal."""
        index = np.arange(self.n_params)
        return index[:, None] if self.n_params > BLOCK_MAX else index[None, :]

    @property
    def diagonal_blocks(self) -> bool:
        """Whether :attr:`param_blocks` are single parameters (the diagonal)."""
        return self.param_blocks.shape[1] == 1 and self.n_params > 1

    def weighted_hessian_diagonal(self, phi: np.ndarray, actions: np.ndarray,
                                  weights: np.ndarray) -> np.ndarray:
        """The diagonal of :meth:`weighted_hessian`, shape (n_params,), without the matrix."""
        raise NotImplementedError(f"the {self.family} family forms no Hessian diagonal")

    def weighted_hessian_blocks(self, phi: np.ndarray, actions: np.ndarray,
                                weights: np.ndarray) -> np.ndarray:
        """The diagonal blocks of :meth:`weighted_hessian` along :attr:`param_blocks`, shape
        (n_blocks, block_size, block_size)."""
        if self.diagonal_blocks:
            return self.weighted_hessian_diagonal(phi, actions, weights)[:, None, None]
        return self.weighted_hessian(phi, actions, weights)[None, :, :]

    def hvp_state(self, phi: np.ndarray, actions: np.ndarray, weights: np.ndarray) -> Any:
        """What :meth:`weighted_hvp` needs of these steps at these parameters, whatever the
        vectors: computed once and reused by every product at the same point."""
        return self.weighted_hessian(phi, actions, weights)

    def weighted_hvp(self, phi: np.ndarray, actions: np.ndarray, weights: np.ndarray,
                     vectors: np.ndarray, state: Any = None) -> np.ndarray:
        """sum_t w_t Hessian_t @ vectors for vectors of shape (n_params, m): (n_params, m).
        ``state`` is :meth:`hvp_state` of the same arguments (computed when None). Families
        with many parameters override both so that no n_params^2 array is formed."""
        if state is None:
            state = self.hvp_state(phi, actions, weights)
        return state @ vectors

    #: whether the one-step bound's row terms (:meth:`row_bound_terms`, :meth:`row_hvp`,
    #: :meth:`exp_affine_values`) also take the design's rows by distinct context
    #: (:class:`~ipower_cvx.policies.softmax.Contexts`)
    groups_contexts: ClassVar[bool] = False

    def row_hvp_state(self, phi: np.ndarray, actions: np.ndarray, positive: np.ndarray,
                      exp_values: np.ndarray | None, anchor: Policy) -> Any:
        """What :meth:`row_hvp` needs at these parameters theta: the log terms' weights
        ``positive`` (c_t >= 0, else 0) and the exp-affine terms' values e_t at theta
        (:meth:`exp_affine_values`; None without such terms) of the one-step bound anchored at
        ``anchor``."""
        return positive, self.hvp_state(phi, actions, positive), exp_values, anchor

    def row_hvp(self, phi: np.ndarray, actions: np.ndarray, state: Any,
                vectors: np.ndarray) -> np.ndarray:
        """The Hessian of :meth:`row_bound_terms` at theta times vectors (n_params, m):
        sum_{c_t >= 0} c_t Hessian_t + sum_{c_t < 0} e_t g_t g_t^T, g_t = grad log pi_nu(a_t |
        x_t); ``state`` is :meth:`row_hvp_state`'s."""
        positive, own, e, anchor = state
        out = self.weighted_hvp(phi, actions, positive, vectors, own)
        if e is not None:
            along = anchor.grad_dot(phi, actions, vectors)  # g_t . v_j
            for j in range(vectors.shape[1]):  # sum_t e_t g_t (g_t . v_j)
                out[:, j] += anchor.weighted_terms(phi, actions, e * along[:, j], order=1)[1]
        return out

    def grad_dot(self, phi: np.ndarray, actions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """g_t . v_j for g_t = grad log pi(a_t | x_t) and vectors (n_params, m): (n, m), without
        forming the (n, n_params) gradients at once (slices of rows)."""
        step = max(1, _CACHE_ENTRIES // self.n_params)
        return np.concatenate([self.grad_log_prob(phi[s:s + step], actions[s:s + step]) @ vectors
                               for s in range(0, phi.shape[0], step)])

    def weighted_outer(self, phi: np.ndarray, actions: np.ndarray, weights: np.ndarray,
                       blocks: bool = False) -> np.ndarray:
        """sum_t w_t g_t g_t^T (the curvature of exp-affine terms), or its diagonal blocks along
        :attr:`param_blocks`; over slices of rows."""
        index = self.param_blocks
        out = np.zeros((index.shape[0], index.shape[1], index.shape[1]) if blocks
                       else (self.n_params, self.n_params))
        step = max(1, _CACHE_ENTRIES // self.n_params)
        for s in range(0, phi.shape[0], step):
            g = self.grad_log_prob(phi[s:s + step], actions[s:s + step])
            w = weights[s:s + step]
            if blocks:
                gb = g[:, index].transpose(1, 2, 0)  # (n_blocks, size, rows)
                out += (gb * w) @ gb.transpose(0, 2, 1)
            else:
                out += (g.T * w) @ g
        return out

    def weighted_terms(self, phi: np.ndarray, actions: np.ndarray, weights: np.ndarray,
                       order: int = 2, blocks: bool = False
                       ) -> tuple[float, np.ndarray | None, np.ndarray | None]:
        """sum_t w_t log pi(a_t|x_t), and for ``order`` >= 1 its gradient, for 2 its Hessian
        (None where not asked for); with ``blocks`` the Hessian's diagonal blocks instead (see
        :meth:`weighted_hessian_blocks`). Families override it to share work between the three."""
        value = float(weights @ self.log_prob(phi, actions))
        grad = weights @ self.grad_log_prob(phi, actions) if order >= 1 else None
        hess = None
        if order >= 2:
            hess = (self.weighted_hessian_blocks(phi, actions, weights) if blocks
                    else self.weighted_hessian(phi, actions, weights))
        return value, grad, hess

    def exp_affine_values(self, phi: np.ndarray, actions: np.ndarray, coef: np.ndarray,
                          delta: np.ndarray) -> np.ndarray:
        """c_t exp(g_t . delta) with g_t = grad log pi(a_t | x_t) at these parameters, where
        c_t < 0 (the exp-affine terms), 0 elsewhere: whole columns, since selecting the rows
        would copy them."""
        along = self.grad_dot(phi, actions, delta[:, None])[:, 0]
        with np.errstate(over="ignore"):  # far steps overflow: L = -inf there, the step refused
            return np.where(coef < 0, coef * np.exp(along), 0.0)

    def row_bound_terms(self, phi: np.ndarray, actions: np.ndarray, coef: np.ndarray,
                        anchor: Policy, anchor_log_prob: np.ndarray, order: int = 2,
                        blocks: bool = False
                        ) -> tuple[float, np.ndarray | None, np.ndarray | None]:
        """The one-step bound's data terms on these rows at these parameters theta, anchored
        at ``anchor`` (nu): sum_{c_t >= 0} c_t log pi_theta(a_t|x_t)
        + sum_{c_t < 0} c_t exp(g_t . (theta - nu)), g_t = grad log pi_nu(a_t|x_t), with the
        gradient and Hessian as :meth:`weighted_terms` gives them; ``anchor_log_prob`` is
        log pi_nu(a_t|x_t), which the coefficients were computed from. Families override it
        to share work between the two kinds of term."""
        value, grad, hess = self.weighted_terms(phi, actions, np.maximum(coef, 0.0), order, blocks)
        if not (coef < 0).any():
            return value, grad, hess
        e = anchor.exp_affine_values(phi, actions, coef, self.params - anchor.params)
        value += float(e.sum())
        if grad is not None:  # + sum e_t g_t: the weighted gradient of log pi at nu
            grad = grad + anchor.weighted_terms(phi, actions, e, order=1)[1]
        if hess is not None:
            hess = hess + anchor.weighted_outer(phi, actions, e, blocks)
        return value, grad, hess

    @abstractmethod
    def log_prob_expr(self, params: Any, phi: np.ndarray, actions: np.ndarray) -> Any:
        """The concave CVXPY expression of ``log_prob`` at the variable ``params``, shape (n,)."""

    def weighted_log_prob_expr(self, params: Any, phi: np.ndarray, actions: np.ndarray,
                               weights: np.ndarray) -> Any:
        """Concave CVXPY expression of sum_t weights_t log pi(a_t | x_t), for weights >= 0."""
        return weights @ self.log_prob_expr(params, phi, actions)

    # ---------------------------------------------------------------- fitting
    #: logits per step (a pass's temporaries grow with it)
    n_logits = 1

    @classmethod
    def starting(cls, features: Sequence[str], intercept: bool, logged: Any, train: Any,
                 **hyperparameters: Any) -> Policy:
        """The family's default starting point: theta = 0, after the checks the family needs
        of the logged actions (``logged``: the whole log as a data source, so that messages
        count its rows and the action space covers every part); statistics that set a
        starting value come from the training part ``train`` only. ``hyperparameters`` are
        the family's own (:attr:`hyperparameters`)."""
        return cls(features=features, intercept=intercept)

    def check_actions(self, source: Any) -> None:  # noqa: B027 (any action by default)
        """Raise a :class:`LogValidationError` when the logged actions are not this policy's."""

    # ---------------------------------------------------------------- use
    @property
    def stochastic(self) -> Policy:
        """The policy whose parameters this one deploys: itself, or a greedy form's base."""
        return self

    @abstractmethod
    def sample(self, X: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw one action per row of ``X``; returns (actions, their log-probabilities)."""

    def draw(self, phi: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """How a continuous family is deployed: one action per design row and its
        log-density, from ``rng`` in row order (a discrete family is drawn by inverse CDF
        from :meth:`DiscretePolicy.deployed`)."""
        raise NotImplementedError(f"a {self.family} policy is drawn from its probabilities")

    # ---------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        """The plain JSON form: ``family``, ``theta`` (nested lists), ``features``, ``intercept``..."""
        encoding = ({"encoding": self.features.to_dict()}
                    if isinstance(self.features, Features) else {})
        return {"format": FORMAT, "version": VERSION, "family": self.family,
                "features": list(self.features), **encoding, "intercept": self.intercept,
                **self._json_fields()}

    @abstractmethod
    def _json_fields(self) -> dict: ...

    def file_bytes_bound(self) -> int:
        """At most how many bytes :meth:`save` writes for a policy of this shape: 32 a
        parameter (the longest repr of a float64, its indentation, comma and newline), each
        design column's name as JSON quotes it, and 4 KiB for the rest."""
        names = sum(len(json.dumps(name)) + 8 for name in self.features)
        return 32 * self.n_params + names + 4096

    @classmethod
    def _from_spec(cls, theta: np.ndarray, features: list[str], intercept: bool,
                   spec: dict) -> Policy:
        """The family's policy from :meth:`from_dict`'s checked fields (each family reads its
        own: ``n_actions``, ``sigma``)."""
        raise PolicyFileError(f"a {cls.__name__} is not read from a spec")

    def to_json(self) -> str:
        """The text :meth:`save` writes: :meth:`to_dict` as indented JSON."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def save(self, path: str | os.PathLike) -> None:
        """Write the policy as JSON, atomically (:meth:`load` reads it back)."""
        write_text(path, self.to_json())

    #: the policy-file reader (:mod:`ipower_cvx.policies.files`), set by the package once the
    #: registry exists: the reader needs every family, which this module must not import
    _files: ClassVar[Any]

    @staticmethod
    def load(path: str | os.PathLike) -> Policy:
        """Read a policy file of any family (:func:`~ipower_cvx.policies.load_policy`)."""
        return Policy._files.load_policy(path)

    @staticmethod
    def from_dict(spec: Any) -> Policy:
        """Rebuild any family from :meth:`to_dict`'s form
        (:func:`~ipower_cvx.policies.policy_from_dict`)."""
        return Policy._files.policy_from_dict(spec)

    def _check_theta_shape(self, theta: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        theta = np.array(theta, dtype=np.float64)
        if theta.shape != shape:
            raise PolicyFileError(f"{self.family} 'theta' must have shape {shape} for "
                                  f"{len(self.features)} features"
                                  f"{' plus intercept' if self.intercept else ''}, got {theta.shape}")
        return theta

    def __repr__(self) -> str:
        return f"{type(self).__name__}(features={list(self.features)}, intercept={self.intercept})"


class DiscretePolicy(Policy):
    """A policy over the actions 0..K-1 (``n_actions`` = K): it owns the probabilities of every
    action, the scikit-learn and OBP views of them, and the greedy form."""

    discrete = True
    n_actions: int
    theta: np.ndarray

    @abstractmethod
    def probabilities(self, phi: np.ndarray) -> np.ndarray:
        """pi(a | x) for every action, from design rows: shape (n, K)."""

    def log_probabilities(self, phi: np.ndarray) -> np.ndarray:
        """log pi(a | x) for every action, (n, K); a family with a stable form overrides it."""
        with np.errstate(divide="ignore"):
            return np.log(self.probabilities(phi))

    def deployed(self, phi: np.ndarray, epsilon: float = 0.0) -> tuple[np.ndarray, Any]:
        """What acting draws from: (the probabilities (n, K) mixed with the uniform policy by
        ``epsilon``, the log-probability of given actions, one per row). A family with a
        cheaper exact form overrides it (softmax)."""
        log_p = mix_uniform(self.log_probabilities(phi), epsilon)
        rows = np.arange(log_p.shape[0])
        return np.exp(log_p), lambda actions: log_p[rows, actions]

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """Action probabilities, shape (n, K)."""
        return self.probabilities(self.design(X))

    def action_dist(self, X: np.ndarray) -> np.ndarray:
        """Action distribution in OBP's shape (n_rounds, n_actions, len_list=1)."""
        return self.predict_proba(X)[:, :, None]

    def check_actions(self, source: Any) -> None:
        """The logged actions are 0..K-1 with propensities <= 1."""
        source.discrete_actions(self.n_actions)

    @property
    def uniform_log_prob(self) -> float | None:
        """log(1/K) when theta = 0, the uniform policy every fit starts from: every step's
        log-probability, known without a product with the design (None otherwise)."""
        return None if self.theta.any() else -math.log(self.n_actions)

    def _uniform_log_prob(self, actions: np.ndarray) -> np.ndarray | None:
        constant = self.uniform_log_prob
        return None if constant is None else np.full(np.shape(actions)[0], constant)

    @classmethod
    def starting(cls, features, intercept, logged, train, **hyperparameters):
        policy = cls(features=features, intercept=intercept)
        policy.check_actions(logged)
        return policy

    @abstractmethod
    def argmax(self, phi: np.ndarray) -> np.ndarray:
        """The most probable action of each design row (ties to the smaller): shape (n,)."""

    def virtual_terms(self, phi: np.ndarray, weights: np.ndarray, probabilities: np.ndarray):
        """Log terms sum_{i,a} v_ia log pi_theta(a | x_i) of the rows (x_i, a) for every action
        a of each context, anchored at this policy (``probabilities``: its pi(a | x_i)): the
        doubly robust bound's direct term (a :class:`~ipower_cvx.terms.Term`). One row per
        positive weight; a family that holds every action's probabilities per context does
        better (softmax)."""
        from ..terms import RowLogTerms

        context, action = np.nonzero(weights > 0)
        return RowLogTerms(self, phi[context], action.astype(np.float64),
                           weights[context, action], np.log(probabilities[context, action]))


def mix_uniform(log_p: np.ndarray, epsilon: float) -> np.ndarray:
    """log((1 - epsilon) p + epsilon / K) for log-probabilities (n, K), with no underflow of
    p on the way."""
    if epsilon == 0.0:
        return log_p
    k = log_p.shape[1]
    if epsilon == 1.0:
        return np.full_like(log_p, -math.log(k))
    return np.logaddexp(math.log1p(-epsilon) + log_p, math.log(epsilon / k))


def discrete(policy: Policy) -> DiscretePolicy:
    """``policy`` itself, checked to be discrete (a reward model's q is over its actions)."""
    if not isinstance(policy, DiscretePolicy):
        raise ParameterError(f"a reward model needs a discrete policy (over actions 0..K-1), "
                             f"not {policy.family}")
    return policy
