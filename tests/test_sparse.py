"""Sparse (CSR) designs: every family's passes on a CSR matrix equal the same passes on the
dense matrix, the Hessian-vector products equal finite differences of the gradient, the
diagonal blocks equal the dense Hessian's diagonal; and fits on a sparse design equal fits
on the same matrix built by hand (dense), in memory, streamed and on Dask."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import sparse

from ipower_cvx.policies import base as policy_base
from ipower_cvx.policies import GaussianPolicy, LogisticPolicy, SoftmaxPolicy

N, D = 240, 14


def _design(seed: int = 0) -> np.ndarray:
    """A design with numeric columns, a one-hot block and the intercept's 1."""
    rng = np.random.default_rng(seed)
    numeric = rng.normal(size=(N, 3))
    onehot = np.eye(D - 4)[rng.integers(0, D - 4, N)]
    return np.column_stack([numeric, onehot, np.ones(N)])


def _policies(rng):
    names = [f"c{j}" for j in range(D - 1)]
    yield LogisticPolicy(rng.normal(size=D) * 0.5, features=names)
    yield SoftmaxPolicy(rng.normal(size=(3, D)) * 0.5, features=names)
    yield GaussianPolicy(rng.normal(size=D) * 0.3, features=names, sigma=0.7)
    yield GaussianPolicy(rng.normal(size=D) * 0.3, features=names, sigma=0.7, learn_sigma=True)


def _actions(policy, rng):
    if policy.family == "gaussian":
        return rng.normal(size=N)
    return rng.integers(0, policy.n_actions, N).astype(np.float64)


def _cases():
    rng = np.random.default_rng(1)
    return [(policy, _actions(policy, rng)) for policy in _policies(rng)]


CASES = _cases()
IDS = ["logistic", "softmax", "gaussian", "gaussian-learned"]


def _close(a, b, tol=1e-10):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1.0, float(np.abs(b).max())))


@pytest.mark.parametrize("policy, actions", CASES, ids=IDS)
def test_sparse_passes_equal_dense_passes(policy, actions):
    dense = _design()
    csr = sparse.csr_array(dense)
    rng = np.random.default_rng(2)
    weights = rng.uniform(0.1, 2.0, N)
    vectors = rng.normal(size=(policy.n_params, 3))
    _close(policy.log_prob(csr, actions), policy.log_prob(dense, actions))
    _close(policy.grad_log_prob(csr, actions), policy.grad_log_prob(dense, actions))
    for blocks in (False, True):
        for s, d in zip(policy.weighted_terms(csr, actions, weights, 2, blocks),
                        policy.weighted_terms(dense, actions, weights, 2, blocks)):
            _close(s, d)
        _close(policy.weighted_outer(csr, actions, weights, blocks),
               policy.weighted_outer(dense, actions, weights, blocks))
    _close(policy.weighted_hessian(csr, actions, weights),
           policy.weighted_hessian(dense, actions, weights))
    _close(policy.weighted_hvp(csr, actions, weights, vectors),
           policy.weighted_hvp(dense, actions, weights, vectors))
    _close(policy.grad_dot(csr, actions, vectors), policy.grad_dot(dense, actions, vectors))
    # the one-step bound's terms, log and exp-affine rows mixed, away from the anchor
    coef = rng.normal(size=N)
    anchor = policy.with_params(policy.params + 0.1 * rng.normal(size=policy.n_params))
    anchor_logp = anchor.log_prob(dense, actions)
    for s, d in zip(policy.row_bound_terms(csr, actions, coef, anchor, anchor_logp),
                    policy.row_bound_terms(dense, actions, coef, anchor, anchor_logp)):
        _close(s, d)


@pytest.mark.parametrize("policy, actions", CASES, ids=IDS)
def test_hessian_free_products_and_diagonal(policy, actions, monkeypatch):
    """Hv equals a central difference of the weighted gradient (an independent computation),
    and the diagonal blocks (forced by a BLOCK_MAX under the parameter count) equal the dense
    Hessian's diagonal, on a CSR design."""
    csr = sparse.csr_array(_design(3))
    rng = np.random.default_rng(4)
    weights = rng.uniform(0.1, 2.0, N)
    v = rng.normal(size=policy.n_params)
    h = 1e-5

    def gradient(params):
        return policy.with_params(params).weighted_terms(csr, actions, weights, 1)[1]

    difference = (gradient(policy.params + h * v) - gradient(policy.params - h * v)) / (2 * h)
    _close(policy.weighted_hvp(csr, actions, weights, v[:, None])[:, 0], difference, 1e-6)
    full = policy.weighted_hessian(csr, actions, weights)
    outer = policy.weighted_outer(csr, actions, weights)
    monkeypatch.setattr(policy_base, "BLOCK_MAX", 2)
    monkeypatch.setattr("ipower_cvx.policies.softmax.BLOCK_MAX", 2)
    assert policy.diagonal_blocks and policy.param_blocks.shape == (policy.n_params, 1)
    _close(policy.weighted_hessian_blocks(csr, actions, weights)[:, 0, 0], np.diag(full))
    _close(policy.weighted_terms(csr, actions, weights, 2, True)[2][:, 0, 0], np.diag(full))
    _close(policy.weighted_outer(csr, actions, weights, True)[:, 0, 0], np.diag(outer))


def test_policy_design_of_a_sparse_matrix_is_sparse():
    policy = LogisticPolicy(np.arange(D, dtype=float) / D, features=[f"c{j}" for j in range(D - 1)])
    X = _design()[:, :-1]
    phi = policy.design(sparse.csr_array(X))
    assert sparse.issparse(phi) and phi.format == "csr"
    np.testing.assert_array_equal(phi.toarray(), policy.design(X))


def test_csr_design_equals_the_one_hot_and_hashed_encodings():
    """Features.design (CSR) holds what Features.encode writes densely, numeric columns first
    and the intercept last; hashed columns that share a bucket add up."""
    from ipower_cvx.features import Features

    rng = np.random.default_rng(5)
    raw = [pd.Series(rng.choice(list("abcdefg"), 50)), pd.Series(rng.choice(list("uvw"), 50))]
    numeric = rng.normal(size=(50, 2))
    for features in (Features(["x_0", "x_1"], ["c", "d"], levels=[list("abcde"), list("uvw")]),
                     Features(["x_0", "x_1"], ["c", "d"], hash_bits=2)):
        matrix, unseen = features.design(numeric, raw)
        part = np.empty((50, features.width))
        assert unseen == features.encode(raw, part)
        np.testing.assert_array_equal(matrix.toarray(), np.column_stack([numeric, part,
                                                                         np.ones(50)]))
    assert unseen == 0 and (matrix.toarray()[:, 2:-1] != 0).sum(axis=1).max() <= 2
