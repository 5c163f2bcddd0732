"""The policy families: log-concave in their parameters, each in one class.

Each family carries, side by side (as a CVXPY atom carries its value, gradient and curvature):

* numpy log-probabilities ``log_prob``, their gradients ``grad_log_prob`` and the weighted sum of
  their Hessians ``weighted_hessian``, vectorised over steps;
* the concave CVXPY expression of the same log-probabilities (``log_prob_expr``) and of their
  nonnegatively weighted sum (``weighted_log_prob_expr``, the form the inner program uses);
* sampling, and a plain JSON form (never pickle).

The math methods take the *design matrix* ``phi = policy.design(X)``: the features with a constant
1 appended as the last column unless ``intercept=False``. The user-facing methods
(``predict_proba``, ``action_dist``, ``predict_mean``, ``sample``) take raw features ``X``.

Every family is optimised over a flat parameter vector ``params`` (``policy.params``,
``policy.with_params``). For the logistic, softmax and fixed-sigma Gaussian families it is theta
itself (softmax: the (K, d) matrix, row-major). For the Gaussian with learned sigma it is the
natural parametrisation ``(theta / sigma^2, 1 / sigma^2)``, in which the log-density is jointly
concave.
"""

from __future__ import annotations

import json
import math
import os
from abc import ABC, abstractmethod
from typing import Any, ClassVar
from collections.abc import Sequence

import numpy as np

from ._atomic import write_text
from .errors import ParameterError, PolicyFileError, first_line

FORMAT = "ipower_cvx.policy"
VERSION = 1
#: a policy file larger than this is refused unread (a 10^6-parameter policy takes ~25 MB)
MAX_POLICY_BYTES = 256 << 20
#: the largest temporary (in floats) a Hessian accumulation forms at once
_SLICE_ENTRIES = 1 << 22
#: the same for the passes repeated many times at one point: temporaries that stay in cache
_CACHE_ENTRIES = 1 << 16
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


#: a fixed sigma outside this range makes (a - theta . x)^2 / sigma^2 overflow or vanish
SIGMA_RANGE = (1e-150, 1e150)


def _sigmoid(z: np.ndarray) -> np.ndarray:
    # one exp, of -|z| so that it never overflows (twice as fast as exp(-logaddexp(0, -z)))
    e = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0, e) / (1.0 + e)


def _log_sigmoid(z: np.ndarray) -> np.ndarray:
    # min(z, 0) - log1p(exp(-|z|)), in two arrays' memory
    z = np.asarray(z, dtype=np.float64)
    e = np.abs(z, out=np.empty_like(z))  # (a 0-d z stays an array: out= works on it)
    np.negative(e, out=e)
    np.exp(e, out=e)
    np.log1p(e, out=e)
    return np.subtract(np.minimum(z, 0.0), e, out=e)


def _softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise softmax of the logits z, computed in z's own memory (n x K temporaries would
    cost more than the arithmetic, twice over)."""
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    return z


def _gram(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sum_t weights_t phi_t phi_t^T, shape (d, d), over slices of rows that stay in cache
    (one d x n by n x d product runs at a third of the speed for a small d)."""
    d = phi.shape[1]
    out = np.zeros((d, d))
    step = max(256, (_CACHE_ENTRIES >> 1) // d)
    for s in range(0, phi.shape[0], step):
        rows = phi[s:s + step]
        out += (rows.T * weights[s:s + step]) @ rows
    return out


def _weighted_grams(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sum_t weights_tk phi_t phi_t^T for each column k of ``weights`` (n, K): shape (K, d, d).

    As one matrix product weights^T (phi (x) phi) over slices of rows, of the products on and
    above the diagonal only (the blocks are symmetric: half the work): K skinny products of
    d x n by n x d would each run far under the machine's speed."""
    n, d = phi.shape
    upper, lower = np.triu_indices(d)
    sums = np.zeros((weights.shape[1], upper.size))
    step = max(1, _CACHE_ENTRIES // upper.size)
    for s in range(0, n, step):
        rows = phi[s:s + step]
        sums += weights[s:s + step].T @ (rows[:, upper] * rows[:, lower])
    out = np.empty((weights.shape[1], d, d))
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
    #: the family's own settings, declared as :class:`~ipower_cvx.params.Param` fields (name,
    #: default, help, rule): ``IPower``'s arguments, the fit's flags and :meth:`starting`'s
    #: keywords (``sigma`` of the Gaussian, ``n_actions`` of the softmax)
    hyperparameters: ClassVar[tuple[dict[str, Any], ...]] = ()

    def __init__(self, features: Sequence[str], intercept: bool = True):
        self.features = tuple(str(f) for f in features)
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

    def design(self, X: np.ndarray) -> np.ndarray:
        """Features (n, len(features)) -> design matrix (n, n_inputs)."""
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
        one block per action; every other family: one block, the whole Hessian)."""
        return np.arange(self.n_params)[None, :]

    def weighted_hessian_blocks(self, phi: np.ndarray, actions: np.ndarray,
                                weights: np.ndarray) -> np.ndarray:
        """The diagonal blocks of :meth:`weighted_hessian` along :attr:`param_blocks`, shape
        (n_blocks, block_size, block_size)."""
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
    @abstractmethod
    def sample(self, X: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw one action per row of ``X``; returns (actions, their log-probabilities)."""

    # ---------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        """The plain JSON form: ``family``, ``theta`` (nested lists), ``features``, ``intercept``..."""
        return {"format": FORMAT, "version": VERSION, "family": self.family,
                "features": list(self.features), "intercept": self.intercept,
                **self._json_fields()}

    @abstractmethod
    def _json_fields(self) -> dict: ...

    @classmethod
    def _from_spec(cls, theta: np.ndarray, features: list[str], intercept: bool,
                   spec: dict) -> Policy:
        """The family's policy from :meth:`from_dict`'s checked fields (each family reads its
        own: ``n_actions``, ``sigma``)."""
        raise PolicyFileError(f"a {cls.__name__} is not read from a spec")

    def save(self, path: str | os.PathLike) -> None:
        """Write the policy as JSON, atomically."""
        write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @staticmethod
    def from_dict(spec: Any) -> Policy:
        """Rebuild any family from :meth:`to_dict`'s form; a malformed spec is a PolicyFileError."""
        if not isinstance(spec, dict):
            raise PolicyFileError("a policy must be a JSON object")
        # written by hand, a policy may leave out format and version; present, they must match
        if spec.get("format", FORMAT) != FORMAT:
            raise PolicyFileError(f"'format' is {spec['format']!r}: not {FORMAT!r}")
        if spec.get("version", VERSION) != VERSION or isinstance(spec.get("version"), bool):
            raise PolicyFileError(f"'version' is {spec['version']!r}: this ipower_cvx reads "
                                  f"version {VERSION}")
        family = spec.get("family")
        if family not in FAMILIES:
            raise PolicyFileError(f"unknown policy family {family!r}; known: {', '.join(FAMILIES)}")
        for key in ("theta", "features", "intercept"):
            if key not in spec:
                raise PolicyFileError(f"policy of family {family!r} has no {key!r}")
        features = spec["features"]
        if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
            raise PolicyFileError("'features' must be a list of column names")
        if not isinstance(spec["intercept"], bool):
            raise PolicyFileError("'intercept' must be true or false")
        try:
            theta = np.asarray(spec["theta"], dtype=np.float64)
        except (TypeError, ValueError):
            raise PolicyFileError("'theta' must be a (nested) list of numbers") from None
        if not np.all(np.isfinite(theta)):
            raise PolicyFileError("'theta' holds a NaN or infinite value")
        policy = FAMILIES[family]._from_spec(theta, features, spec["intercept"], spec)
        deploy = spec.get("deploy", "stochastic")
        if deploy not in ("stochastic", "greedy"):
            raise PolicyFileError(f"'deploy' is {deploy!r}: 'stochastic' or 'greedy'")
        return GreedyPolicy(policy) if deploy == "greedy" else policy

    @staticmethod
    def load(path: str | os.PathLike) -> Policy:
        """Read a policy saved by :meth:`save` (any family)."""
        if os.path.isdir(path):
            raise PolicyFileError(f"{path}: is a folder, not a policy file")
        try:
            size = os.path.getsize(path)
            if size > MAX_POLICY_BYTES:
                raise PolicyFileError(f"{path}: {size:,} bytes, more than a policy file holds "
                                      f"(at most {MAX_POLICY_BYTES:,})")
            with open(path) as handle:
                spec = json.load(handle)
        except FileNotFoundError:
            raise PolicyFileError(f"{path}: no such policy file") from None
        except RecursionError:
            raise PolicyFileError(f"{path}: not a policy file (JSON nested too deeply)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise PolicyFileError(f"{path}: not a JSON policy file "
                                  f"({first_line(exc)})") from None
        return Policy.from_dict(spec)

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
        from .terms import RowLogTerms

        context, action = np.nonzero(weights > 0)
        return RowLogTerms(self, phi[context], action.astype(np.float64),
                           weights[context, action], np.log(probabilities[context, action]))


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
        return (sign * _sigmoid(-z))[:, None] * phi

    def weighted_hessian(self, phi, actions, weights):
        z = phi @ self.theta
        curvature = weights * _sigmoid(z) * _sigmoid(-z)
        return -_gram(phi, curvature)

    def grad_dot(self, phi, actions, vectors):
        # g_t = sign_t (1 - pi(a_t | x_t)) phi_t
        sign, z = self._signed_logits(phi, actions)
        return (sign * _sigmoid(-z))[:, None] * (phi @ vectors)

    def weighted_outer(self, phi, actions, weights, blocks=False):
        _, z = self._signed_logits(phi, actions)
        outer = _gram(phi, weights * _sigmoid(-z) ** 2)
        return outer[None] if blocks else outer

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
        hess = _gram(phi, curvature)
        return grad, hess[None] if blocks else hess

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
        return cls(features=features, intercept=intercept, n_actions=k)

    def argmax(self, phi):
        return np.argmax(phi @ self.theta.T, axis=1)

    def virtual_terms(self, phi, weights, probabilities):
        """Every action of a context from its one design row (:class:`SoftLabelTerms`)."""
        from .terms import SoftLabelTerms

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
        return (resid[:, :, None] * phi[:, None, :]).reshape(phi.shape[0], -1)

    @property
    def param_blocks(self) -> np.ndarray:
        return np.arange(self.n_params).reshape(self.theta.shape)

    def weighted_hessian(self, phi, actions, weights):
        return self._hessian(phi, _softmax(phi @ self.theta.T), weights)

    def weighted_hessian_blocks(self, phi, actions, weights):
        return self._hessian_blocks(phi, _softmax(phi @ self.theta.T), weights)

    @staticmethod
    def _hessian_blocks(phi, p, weights):
        """-sum_t w_t p_tk (1 - p_tk) phi_t phi_t^T for each action k: shape (K, d, d)."""
        return -_weighted_grams(phi, weights[:, None] * p * (1.0 - p))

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
            kron = lambda v: (v[:, :, None] * phi[rows, None, :]).reshape(-1, k * d)  # noqa: E731
            left = kron(root[rows, None] * p[rows])
            hess -= left.T @ (left if nonnegative else kron(p[rows]))
        return -hess

    def hvp_state(self, phi, actions, weights):
        # the products need nothing else of the point: p_t, and w_t p_t
        p = _softmax(phi @ self.theta.T)
        return p, p * weights[:, None]

    def weighted_hvp(self, phi, actions, weights, vectors, state=None):
        # -H v = sum_t w_t (diag(p_t) - p_t p_t^T) (x) phi_t phi_t^T v: with u_tk = phi_t . v_k,
        # row t contributes w_t p_tk (u_tk - p_t . u_t) phi_t to block k
        k, d = self.theta.shape
        p, weighted = self.hvp_state(phi, actions, weights) if state is None else state
        m = vectors.shape[1]
        flat = vectors.T.reshape(m * k, d).T  # (d, m K)
        out = np.zeros((m * k, d))
        step = max(1, _CACHE_ENTRIES // (m * k))
        for s in range(0, phi.shape[0], step):
            rows = slice(s, s + step)
            u = (phi[rows] @ flat).reshape(-1, m, k)
            u -= np.einsum("tk,tmk->tm", p[rows], u)[:, :, None]  # u_tk - p_t . u_t
            u *= weighted[rows, None, :]
            out += u.reshape(-1, m * k).T @ phi[rows]
        return -out.reshape(m, k * d).T

    def grad_dot(self, phi, actions, vectors):
        # g_t . v = u_{t a_t} - p_t . u_t with u_tk = phi_t . v_k (v as K rows of d)
        k, d = self.theta.shape
        m = vectors.shape[1]
        a = np.asarray(actions).astype(np.int64)
        p = _softmax(phi @ self.theta.T)
        u = (phi @ vectors.T.reshape(m * k, d).T).reshape(-1, m, k)
        return u[np.arange(len(a)), :, a] - np.einsum("nk,njk->nj", p, u)

    def weighted_outer(self, phi, actions, weights, blocks=False):
        if not blocks:
            return super().weighted_outer(phi, actions, weights)
        # block k: sum_t w_t (1[a_t = k] - p_tk)^2 phi_t phi_t^T
        resid = -_softmax(phi @ self.theta.T)
        resid[np.arange(phi.shape[0]), np.asarray(actions).astype(np.int64)] += 1.0
        return _weighted_grams(phi, weights[:, None] * resid ** 2)

    def weighted_terms(self, phi, actions, weights, order=2, blocks=False):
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

    hyperparameters = (dict(name="sigma", default=None, help="Gaussian only: a fixed "
                            "standard deviation; omitted, sigma is learned.", low=SIGMA_RANGE[0],
                            high=SIGMA_RANGE[1], optional=True,
                            rule=f"between {SIGMA_RANGE[0]:g} and {SIGMA_RANGE[1]:g} (its square "
                            "must be a float64 number)"),)

    @classmethod
    def starting(cls, features, intercept, logged, train, sigma=None,
                 **hyperparameters):
        """Mean 0 and the fixed ``sigma``, or (sigma learned) the training actions' standard
        deviation: a zero precision is not a policy."""
        if sigma is not None:
            return cls(features=features, intercept=intercept, sigma=sigma)
        spread = train.action_moments()[1]
        return cls(features=features, intercept=intercept, sigma=spread if spread > 0 else 1.0,
                   learn_sigma=True)

    @property
    def params(self) -> np.ndarray:
        if not self.learn_sigma:
            return self.theta.copy()
        tau = 1.0 / self.sigma**2
        return np.append(self.theta * tau, tau)

    def with_params(self, params: np.ndarray) -> GaussianPolicy:
        params = np.asarray(params, dtype=np.float64)
        if not self.learn_sigma:
            return GaussianPolicy(params, features=self.features, intercept=self.intercept,
                                  sigma=self.sigma)
        tau = float(params[-1])
        if not tau > 0:
            raise ValueError(f"precision 1/sigma^2 = {tau} must be > 0")
        return GaussianPolicy(params[:-1] / tau, features=self.features, intercept=self.intercept,
                              sigma=tau**-0.5, learn_sigma=True)

    def log_prob(self, phi, actions):
        resid = np.asarray(actions, dtype=np.float64) - phi @ self.theta
        return -0.5 * (resid / self.sigma) ** 2 - math.log(self.sigma) - _LOG_SQRT_2PI

    def grad_log_prob(self, phi, actions):
        a = np.asarray(actions, dtype=np.float64)
        if not self.learn_sigma:
            return ((a - phi @ self.theta) / self.sigma**2)[:, None] * phi
        v, tau = self.params[:-1], 1.0 / self.sigma**2
        m = phi @ v
        return np.column_stack([(a - m / tau)[:, None] * phi,
                                -0.5 * a**2 + 0.5 * (m / tau) ** 2 + 0.5 / tau])

    def weighted_hessian(self, phi, actions, weights):
        if not self.learn_sigma:
            return -_gram(phi, weights) / self.sigma**2
        v, tau = self.params[:-1], 1.0 / self.sigma**2
        m = phi @ v
        d = phi.shape[1]
        hess = np.empty((d + 1, d + 1))
        hess[:d, :d] = -_gram(phi, weights) / tau
        hess[:d, d] = hess[d, :d] = phi.T @ (weights * m) / tau**2
        hess[d, d] = -np.sum(weights * m**2) / tau**3 - 0.5 * np.sum(weights) / tau**2
        return hess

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
        phi = self.design(X)
        actions = phi @ self.theta + self.sigma * rng.standard_normal(phi.shape[0])
        return actions, self.log_prob(phi, actions)

    def _json_fields(self):
        return {"theta": self.theta.tolist(), "sigma": self.sigma, "learn_sigma": self.learn_sigma}

    @classmethod
    def _from_spec(cls, theta, features, intercept, spec):
        sigma = spec.get("sigma")
        if not isinstance(sigma, (int, float)) or isinstance(sigma, bool):
            raise PolicyFileError("a gaussian policy needs a numeric 'sigma'")
        return cls(theta, features=features, intercept=intercept, sigma=sigma,
                   learn_sigma=bool(spec.get("learn_sigma", False)))


def discrete(policy: Policy) -> DiscretePolicy:
    """``policy`` itself, checked to be discrete (a reward model's q is over its actions)."""
    if not isinstance(policy, DiscretePolicy):
        raise ParameterError(f"a reward model needs a discrete policy (logistic, softmax), not "
                         f"{policy.family}")
    return policy


FAMILIES: dict[str, type[Policy]] = {
    "logistic": LogisticPolicy, "softmax": SoftmaxPolicy, "gaussian": GaussianPolicy}


class GreedyPolicy(DiscretePolicy):
    """The deterministic form of a discrete policy: a = argmax_k pi(k | x) (ties to the
    smaller action), so pi(a | x) is 1 for that action and 0 for the others. It is deployed
    and evaluated (its importance weights are 1{a = argmax} / p0), never optimised: the bound's
    log terms need a log-concave pi > 0.

    Saved as its base policy's JSON with ``"deploy": "greedy"``.
    """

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

    def _json_fields(self):
        return {**self.base._json_fields(), "deploy": "greedy"}
