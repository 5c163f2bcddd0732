"""A policy learned as a change of another: an offset column, a base policy.

The paper's production fit did not learn a bidding policy from scratch: it kept the production
system and learned a small modifier of its bids. Two things make a fit start there, and
:class:`ModifiedPolicy` holds both around any family:

* an **offset**: a logged column added to the linear predictor (the logit of the logistic, the
  mean of the Gaussian and the lognormal: with ``log b0`` logged, bid = b0 exp(theta . x +
  sigma eps)). It is one more design column whose weight is held at 1, so the family computes
  theta . x + o with nothing of its own changed. A softmax's offset is a list column C of one
  logit per action, read as the design columns C[0], ..., C[K-1]; logit k's weight on C[k] is
  held at 1, on the others at 0;
* a **base** policy (a fitted one): its weights are the origin, and the fit's parameters are
  the change from them, so that the ridge pulls towards the base.

The family's weights are ``origin + S delta``, S spreading ``delta`` over every weight but the
held ones: the optimiser sees ``delta`` (:attr:`params`), and every gradient, Hessian and
CVXPY expression is the family's own, restricted to it. The map is affine, so the bound stays
concave. At ``delta = 0`` the policy *is* the production one: with the production's logged
propensities every importance weight is 1.

A family whose parameters are not the weights of the design columns alone (the Gaussian's
learned sigma, in the natural parametrisation theta / sigma^2) takes a base but no offset:
its offset's natural weight would be 1 / sigma^2, which moves.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from ..errors import ParameterError
from ..features import element
from .base import DiscretePolicy, Policy


class ModifiedPolicy(Policy):
    """``inner``, a family's policy over the design with the offset column among its features,
    at weights ``origin + S delta``; ``offset`` the offset column (None: none), ``base`` the
    policy whose weights are the origin (None: 0, the offset's weight 1)."""

    discrete = False

    def __init__(self, inner: Policy, offset: str | None = None, base: Policy | None = None,
                 origin: np.ndarray | None = None):
        super().__init__(inner.features, inner.intercept)
        self.inner, self.offset, self.base = inner, offset, base
        self.held_inputs = _held_inputs(inner, offset)
        self._free = ~np.isin(inner.param_inputs, self.held_inputs)
        self.origin = (_origin(inner, self._free, self.held_inputs, base) if origin is None
                       else origin)
        if not np.array_equal(inner.params[~self._free], self.origin[~self._free]):
            raise ParameterError(f"offset column {offset!r}: its weights must be held (1 on "
                                 "its own logit, 0 on the others)")
        # the family's attributes that are not its parameters (n_actions, sigma, ...)
        for name in ("family", "n_actions", "n_logits", "groups_contexts", "hyperparameters"):
            if hasattr(inner, name):
                setattr(self, name, getattr(inner, name))

    @classmethod
    def around(cls, start: Policy, offset: str | None, base: Policy | None) -> ModifiedPolicy:
        """``start`` (its family's policy on a design that holds ``offset``'s column) at
        delta = 0: the base's weights, the offset's weight 1."""
        held = _held_inputs(start, offset)
        free = ~np.isin(start.param_inputs, held)
        return cls.of(start.with_params(_origin(start, free, held, base)), offset, base)

    @classmethod
    def on(cls, base: Policy) -> ModifiedPolicy:
        """A fit's start on ``base``: the base's family policy and offset column, at delta = 0
        (the base itself)."""
        base = base.stochastic
        inner = base.inner if isinstance(base, ModifiedPolicy) else base
        return cls.of(inner, base.offset, base)

    @staticmethod
    def of(inner: Policy, offset: str | None, base: Policy | None,
           origin: np.ndarray | None = None) -> ModifiedPolicy:
        """The modified policy of the right kind: a discrete one when ``inner`` is."""
        kind = DiscreteModifiedPolicy if isinstance(inner, DiscretePolicy) else ModifiedPolicy
        return kind(inner, offset, base, origin)

    def __getattr__(self, name: str) -> Any:
        # what a family holds beyond the Policy interface (sigma, predict_mean, draws,
        # theta): read off the family's policy; the parameter-space methods are all below
        if name.startswith("__") or name in ("inner", "origin", "_free", "_block_positions"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    # ------------------------------------------------------------ parameters
    @property
    def params(self) -> np.ndarray:
        return (self.inner.params - self.origin)[self._free]

    def with_params(self, params: np.ndarray) -> ModifiedPolicy:
        return type(self)(self.inner.with_params(self._spread(params, self.origin)), self.offset,
                          self.base, self.origin)

    def _spread(self, delta: np.ndarray, origin: np.ndarray | float = 0.0) -> np.ndarray:
        """``origin + S delta`` for delta of shape (n_params, ...) (S: the free weights')."""
        delta = np.asarray(delta, dtype=np.float64)
        out = np.zeros((self._free.size,) + delta.shape[1:])
        out[self._free] = delta
        return out + (origin if np.ndim(origin) == 0 else np.reshape(
            origin, (-1,) + (1,) * (delta.ndim - 1)))

    @property
    def param_inputs(self) -> np.ndarray:
        return self.inner.param_inputs[self._free]

    @property
    def fixed_inputs(self) -> np.ndarray:
        return self.held_inputs

    @property
    def param_blocks(self) -> np.ndarray:
        kept = self._block_positions
        if kept is None:
            return super().param_blocks
        keep, positions = kept
        renumber = np.cumsum(self._free) - 1
        return renumber[self.inner.param_blocks[keep][:, positions]]

    @cached_property
    def _block_positions(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The family's blocks restricted to the free weights: which blocks keep any, and
        which positions of each (None: not the same positions in each, so that the family's
        blocks are not this policy's; see :attr:`param_blocks`)."""
        free = self._free[self.inner.param_blocks]
        keep = free.any(axis=1)
        positions = free[keep]
        if positions.size and not (positions == positions[0]).all():
            return None
        return keep, np.flatnonzero(positions[0]) if positions.size else np.zeros(0, int)

    def restricted(self, inputs: np.ndarray, features) -> ModifiedPolicy:
        inner = self.inner.restricted(inputs, features)
        keep = np.isin(self.inner.param_inputs, inputs) | (self.inner.param_inputs < 0)
        return type(self)(inner, self.offset, self.base, self.origin[keep])

    # ------------------------------------------------------------ the family, restricted
    def _grad(self, g: np.ndarray | None) -> np.ndarray | None:
        return None if g is None else g[..., self._free]

    def _hess(self, h: np.ndarray | None, blocks: bool = False) -> np.ndarray | None:
        """A Hessian (or, ``blocks``, the family's diagonal blocks) on the free weights."""
        if h is None:
            return None
        if not blocks:
            return h[np.ix_(self._free, self._free)]
        keep, positions = self._block_positions  # type: ignore[misc]
        return h[keep][:, positions][:, :, positions]

    def _inner_blocks(self) -> bool:
        """Whether the family's blocks restricted are this policy's (else: its full
        Hessian, restricted then cut into this policy's blocks)."""
        return self._block_positions is not None and (
            self.diagonal_blocks == self.inner.diagonal_blocks)

    def _blocks_of(self, full: np.ndarray) -> np.ndarray:
        index = self.param_blocks
        return full[index[:, :, None], index[:, None, :]]

    @property
    def uniform_log_prob(self) -> float | None:
        return self.inner.uniform_log_prob

    def design(self, X):
        return self.inner.design(X)

    def log_prob(self, phi, actions):
        return self.inner.log_prob(phi, actions)

    def grad_log_prob(self, phi, actions):
        return self._grad(self.inner.grad_log_prob(phi, actions))

    def weighted_hessian(self, phi, actions, weights):
        return self._hess(self.inner.weighted_hessian(phi, actions, weights))

    def weighted_hessian_diagonal(self, phi, actions, weights):
        return self.inner.weighted_hessian_diagonal(phi, actions, weights)[self._free]

    def weighted_hessian_blocks(self, phi, actions, weights):
        if self._inner_blocks():
            return self._hess(self.inner.weighted_hessian_blocks(phi, actions, weights), True)
        if self.diagonal_blocks:
            return self.weighted_hessian_diagonal(phi, actions, weights)[:, None, None]
        return self._blocks_of(self.weighted_hessian(phi, actions, weights))

    def hvp_state(self, phi, actions, weights):
        return self.inner.hvp_state(phi, actions, weights)

    def weighted_hvp(self, phi, actions, weights, vectors, state=None):
        return self.inner.weighted_hvp(phi, actions, weights, self._spread(vectors),
                                       state)[self._free]

    def row_hvp_state(self, phi, actions, positive, exp_values, anchor):
        return self.inner.row_hvp_state(phi, actions, positive, exp_values, anchor.inner)

    def row_hvp(self, phi, actions, state, vectors):
        return self.inner.row_hvp(phi, actions, state, self._spread(vectors))[self._free]

    def grad_dot(self, phi, actions, vectors):
        return self.inner.grad_dot(phi, actions, self._spread(vectors))

    def weighted_outer(self, phi, actions, weights, blocks=False):
        if blocks and not self._inner_blocks():
            return self._blocks_of(self.weighted_outer(phi, actions, weights))
        return self._hess(self.inner.weighted_outer(phi, actions, weights, blocks), blocks)

    def weighted_terms(self, phi, actions, weights, order=2, blocks=False):
        inner_blocks = blocks and self._inner_blocks()
        value, grad, hess = self.inner.weighted_terms(phi, actions, weights, order, inner_blocks)
        hess = self._hess(hess, inner_blocks)
        if blocks and not inner_blocks and hess is not None:
            hess = self._blocks_of(hess)
        return value, self._grad(grad), hess

    def exp_affine_values(self, phi, actions, coef, delta):
        return self.inner.exp_affine_values(phi, actions, coef, self._spread(delta))

    def row_bound_terms(self, phi, actions, coef, anchor, anchor_log_prob, order=2,
                        blocks=False):
        inner_blocks = blocks and self._inner_blocks()
        value, grad, hess = self.inner.row_bound_terms(phi, actions, coef, anchor.inner,
                                                       anchor_log_prob, order, inner_blocks)
        hess = self._hess(hess, inner_blocks)
        if blocks and not inner_blocks and hess is not None:
            hess = self._blocks_of(hess)
        return value, self._grad(grad), hess

    def _weights_expr(self, params: Any) -> Any:
        from scipy import sparse

        free = np.flatnonzero(self._free)
        spread = sparse.csr_array((np.ones(free.size), (free, np.arange(free.size))),
                                  shape=(self._free.size, free.size))
        return spread @ params + self.origin

    def log_prob_expr(self, params, phi, actions):
        return self.inner.log_prob_expr(self._weights_expr(params), phi, actions)

    def weighted_log_prob_expr(self, params, phi, actions, weights):
        return self.inner.weighted_log_prob_expr(self._weights_expr(params), phi, actions,
                                                 weights)

    def check_actions(self, source) -> None:
        self.inner.check_actions(source)

    # ------------------------------------------------------------ use and JSON
    def sample(self, X, rng):
        return self.inner.sample(X, rng)

    def draw(self, phi, rng):
        return self.inner.draw(phi, rng)

    def to_dict(self) -> dict:
        spec = self.inner.to_dict()
        spec["offset"] = self.offset
        if self.base is not None:
            spec["base"] = _standalone(self.base).to_dict()
        return spec

    def _json_fields(self) -> dict:
        return self.inner._json_fields()

    def file_bytes_bound(self) -> int:
        base = 0 if self.base is None else self.base.file_bytes_bound()
        return self.inner.file_bytes_bound() + base

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.inner!r}, offset={self.offset!r}, "
                f"base={'yes' if self.base is not None else 'none'})")


class DiscreteModifiedPolicy(ModifiedPolicy, DiscretePolicy):
    """A modified discrete family: the probabilities and the argmax are its family's."""

    discrete = True
    inner: DiscretePolicy

    def probabilities(self, phi):
        return self.inner.probabilities(phi)

    def log_probabilities(self, phi):
        return self.inner.log_probabilities(phi)

    def deployed(self, phi, epsilon=0.0):
        return self.inner.deployed(phi, epsilon)

    def argmax(self, phi):
        return self.inner.argmax(phi)


def offset_columns(features, offset: str | None) -> list[str]:
    """The design columns of an offset: the column itself, or the elements ``C[0]``,
    ``C[1]``, ... of a list column C (a softmax's, one logit per action), in order."""
    if offset is None:
        return []
    if offset in features:
        return [offset]
    elements = sorted((k, name) for name in features
                      if (part := element(name)) is not None and part[0] == offset
                      for k in [part[1]])
    return [name for _, name in elements]


def _held_inputs(inner: Policy, offset: str | None) -> np.ndarray:
    """The design columns whose weights an offset holds; checked against the family: one per
    logit, and weights that are the design's alone."""
    names = list(inner.features)
    held = np.array([names.index(c) for c in offset_columns(names, offset)], dtype=np.int64)
    if offset is None:
        return held
    if np.any(inner.param_inputs < 0):
        raise ParameterError(f"offset_column {offset!r}: a {inner.family} policy whose "
                             "parameters are not the design's weights alone (a learned sigma) "
                             "takes no offset column: fix sigma (sigma=..., --sigma)")
    if held.size != inner.n_logits:
        raise ParameterError(f"offset_column {offset!r} gives {held.size} logit(s) per row, the "
                             f"{inner.family} policy has {inner.n_logits} (a list column of "
                             "one logit per action for softmax)")
    return held


def _origin(inner: Policy, free: np.ndarray, held: np.ndarray, base: Policy | None
            ) -> np.ndarray:
    """The weights at delta = 0: the base's (0 without one), and the held ones: logit k's
    weight 1 on the offset's k-th column, 0 on the others."""
    origin = np.zeros(inner.n_params) if base is None else _weights(base)
    if origin.shape != (inner.n_params,):
        raise ParameterError(f"base_policy: a {base.family} policy of {origin.size} weights, "  # type: ignore[union-attr]
                             f"the fit's {inner.family} policy has {inner.n_params}")
    logit = np.arange(inner.n_params) // inner.n_inputs  # every family's theta is row-major
    origin[~free] = 0.0
    for k, column in enumerate(held):
        origin[(inner.param_inputs == column) & (logit == k)] = 1.0
    return origin


def _weights(policy: Policy) -> np.ndarray:
    """A policy's family weights, whatever wraps them (a base's base is in them already)."""
    policy = policy.stochastic
    return np.array(policy.inner.params if isinstance(policy, ModifiedPolicy) else policy.params,
                    dtype=np.float64)


def _standalone(policy: Policy) -> Policy:
    """A policy as the next round embeds it: without its own base, whose weights its own
    already include, so that a chain of rounds does not nest a file in each."""
    policy = policy.stochastic
    if isinstance(policy, ModifiedPolicy):
        return policy.inner if policy.offset is None else ModifiedPolicy.of(
            policy.inner, policy.offset, None)
    return policy
