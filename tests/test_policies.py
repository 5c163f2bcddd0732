"""Each family: numpy log-probabilities equal the CVXPY expression's value; gradients and
Hessians equal finite differences; sampling matches the probabilities; JSON round-trips."""

from __future__ import annotations

import json

import cvxpy as cp
import numpy as np
import pytest
from scipy.optimize import approx_fprime

from conftest import FAMILY_CASES, make_policy, random_params
from ipower_cvx import GaussianPolicy, LogisticPolicy, PolicyFileError, SoftmaxPolicy, load_policy
from reference import reference_log_prob


def _data(case, seed, n=9):
    rng = np.random.default_rng(seed)
    policy = make_policy(case, 2, rng)
    X = rng.normal(size=(n, 2))
    actions, _ = policy.sample(X, rng)
    return policy, policy.design(X), actions, rng


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("seed", range(3))
def test_log_prob_matches_reference_and_cvxpy(case, seed):
    policy, phi, a, rng = _data(case, seed)
    params = random_params(policy, rng)
    moved = policy.with_params(params)
    expected = reference_log_prob(policy, params, phi, a)
    np.testing.assert_allclose(moved.log_prob(phi, a), expected, rtol=1e-10, atol=1e-12)

    var = cp.Variable(policy.n_params)
    var.value = params
    expr = policy.log_prob_expr(var, phi, a)
    assert expr.is_concave()
    np.testing.assert_allclose(expr.value, expected, rtol=1e-9, atol=1e-10)

    w = rng.uniform(0.1, 2.0, size=len(a))
    weighted = policy.weighted_log_prob_expr(var, phi, a, w)
    assert weighted.is_concave() and weighted.is_dcp()
    np.testing.assert_allclose(weighted.value, w @ expected, rtol=1e-9)


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_gradient_and_hessian_match_finite_differences(case):
    policy, phi, a, rng = _data(case, 11)
    params = random_params(policy, rng)
    moved = policy.with_params(params)
    eps = 1e-6
    for t in range(len(a)):
        f = lambda p: reference_log_prob(policy, p, phi[t:t + 1], a[t:t + 1])[0]
        np.testing.assert_allclose(moved.grad_log_prob(phi, a)[t], approx_fprime(params, f, eps),
                                   rtol=1e-4, atol=1e-6)
    w = rng.uniform(0.1, 2.0, size=len(a))
    grad_sum = lambda p: w @ policy.with_params(p).grad_log_prob(phi, a)
    numeric = np.column_stack([(grad_sum(params + eps * e) - grad_sum(params - eps * e)) / (2 * eps)
                               for e in np.eye(policy.n_params)])
    np.testing.assert_allclose(moved.weighted_hessian(phi, a, w), numeric, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_hessian_blocks_and_products_match_finite_differences(case):
    """Hessian-vector products and the diagonal blocks along param_blocks, against central
    differences of the weighted gradient (signed weights: the cost bound's are)."""
    policy, phi, a, rng = _data(case, 12, n=30)
    params = random_params(policy, rng)
    moved = policy.with_params(params)
    w = rng.uniform(-0.5, 2.0, size=len(a))
    eps = 1e-6
    grad_sum = lambda p: w @ policy.with_params(p).grad_log_prob(phi, a)  # noqa: E731
    vectors = rng.normal(size=(policy.n_params, 3))
    numeric = np.column_stack([(grad_sum(params + eps * v) - grad_sum(params - eps * v)) / (2 * eps)
                               for v in vectors.T])
    np.testing.assert_allclose(moved.weighted_hvp(phi, a, w, vectors), numeric, rtol=1e-5,
                               atol=1e-6)
    full = np.column_stack([(grad_sum(params + eps * e) - grad_sum(params - eps * e)) / (2 * eps)
                            for e in np.eye(policy.n_params)])
    index = policy.param_blocks
    assert sorted(index.ravel()) == list(range(policy.n_params))
    for block, idx in zip(moved.weighted_hessian_blocks(phi, a, w), index):
        np.testing.assert_allclose(block, full[np.ix_(idx, idx)], rtol=1e-5, atol=1e-6)
    # weighted_terms, the families' fused pass, against the reference written with scipy: its
    # value, central differences of that value, and the Hessian's differences above
    reference = lambda p: w @ reference_log_prob(policy, p, phi, a)  # noqa: E731
    gradient = np.array([(reference(params + eps * e) - reference(params - eps * e)) / (2 * eps)
                         for e in np.eye(policy.n_params)])
    for blocks in (False, True):
        value, grad, hess = moved.weighted_terms(phi, a, w, order=2, blocks=blocks)
        assert value == pytest.approx(reference(params), rel=1e-10)
        np.testing.assert_allclose(grad, gradient, rtol=1e-6, atol=1e-7)
        expected = (np.stack([full[np.ix_(idx, idx)] for idx in index]) if blocks else full)
        np.testing.assert_allclose(hess, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("d", [3, 1100])
def test_softmax_blocks_at_the_uniform_policy_match_finite_differences(d):
    """At theta = 0 the K blocks are one Gram formed once (and, beyond BLOCK_MAX columns,
    their diagonals): against central differences of the weighted gradient."""
    rng = np.random.default_rng(5)
    k, n = 3, 40
    policy = SoftmaxPolicy(np.zeros((k, d)), features=[f"x_{j}" for j in range(d - 1)],
                           n_actions=k)
    phi = policy.design(rng.normal(size=(n, d - 1)))
    a = rng.integers(0, k, size=n)
    w = rng.uniform(-0.5, 2.0, size=n)
    eps = 1e-6
    grad_sum = lambda p: w @ policy.with_params(p).grad_log_prob(phi, a)  # noqa: E731
    columns = range(d) if d < 10 else rng.choice(k * d, size=6, replace=False)
    for j in columns:  # column j of the Hessian: its entries in j's own block
        e = np.zeros(k * d)
        e[j] = eps
        column = (grad_sum(e) - grad_sum(-e)) / (2 * eps)
        block = policy.weighted_hessian_blocks(phi, a, w)
        if d < 10:
            idx = policy.param_blocks[j // d]
            np.testing.assert_allclose(block[j // d][:, j % d], column[idx], rtol=1e-6, atol=1e-8)
        else:  # diagonal blocks: one parameter each
            assert block.shape == (k * d, 1, 1)
            assert block[j, 0, 0] == pytest.approx(column[j], rel=1e-6, abs=1e-8)


@pytest.mark.parametrize("k, d", [(3, 5), (60, 45), (10, 45), (60, 160)])
def test_weighted_grams_match_the_per_action_sums(k, d):
    """The K weighted Grams, by one product over slices of rows (few columns, or many
    actions) or one Gram per action: against a sum over rows of w_tk x_t x_t^T."""
    from ipower_cvx.policies.base import _weighted_grams

    rng = np.random.default_rng(k + d)
    phi, w = rng.normal(size=(300, d)), rng.uniform(-1.0, 2.0, size=(300, k))
    np.testing.assert_allclose(_weighted_grams(phi, w), np.einsum("tk,ti,tj->kij", w, phi, phi),
                               rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("z", [np.float64(3.0), np.array(-800.0), np.array([]),
                               np.linspace(-50, 50, 3 * 70_001).reshape(-1, 3)[:, ::2],
                               np.array([1e300, -1e300, 0.0])])
def test_log_sigmoid_matches_logaddexp(z):
    """log sigmoid(z), over cache-sized blocks: against -logaddexp(0, -z), any shape."""
    from ipower_cvx.policies.base import _log_sigmoid

    out = _log_sigmoid(z)
    assert out.shape == np.shape(z)
    np.testing.assert_allclose(out, -np.logaddexp(0.0, -np.asarray(z)), rtol=1e-15, atol=2e-16)


def test_softmax_hessian_in_slices_equals_one_piece(monkeypatch):
    """The softmax Hessian is accumulated over slices of rows: slicing changes nothing."""
    from ipower_cvx.policies import base, softmax

    policy, phi, a, rng = _data("softmax", 13, n=50)
    moved = policy.with_params(random_params(policy, rng))
    w = rng.uniform(0.0, 2.0, size=len(a))
    whole = moved.weighted_hessian(phi, a, w)
    for module in (base, softmax):  # the slice sizes, where the passes read them
        monkeypatch.setattr(module, "_SLICE_ENTRIES", 7)
        monkeypatch.setattr(module, "_CACHE_ENTRIES", 7)
    np.testing.assert_allclose(moved.weighted_hessian(phi, a, w), whole, rtol=1e-12, atol=1e-13)
    vectors = rng.normal(size=(policy.n_params, 2))
    np.testing.assert_allclose(moved.weighted_hvp(phi, a, w, vectors), whole @ vectors,
                               rtol=1e-10, atol=1e-12)


def test_softmax_value_and_gradient_in_slices(monkeypatch):
    """Value and gradient (the L-BFGS passes) are summed over slices of rows beyond a few
    thousand: against the reference log-probabilities and the per-row gradients."""
    from ipower_cvx.policies import softmax

    monkeypatch.setattr(softmax, "_CACHE_ENTRIES", 7)  # slices of 256 rows
    policy, phi, a, rng = _data("softmax", 14, n=600)
    params = random_params(policy, rng)
    moved = policy.with_params(params)
    w = rng.uniform(0.0, 2.0, size=len(a))
    value, grad, _ = moved.weighted_terms(phi, a, w, order=1)
    assert value == pytest.approx(w @ reference_log_prob(policy, params, phi, a), rel=1e-12)
    np.testing.assert_allclose(grad, w @ moved.grad_log_prob(phi, a), rtol=1e-10, atol=1e-12)
    assert moved.weighted_terms(phi, a, w, order=0)[0] == pytest.approx(value, rel=1e-13)
    # the probabilities that pass kept serve this point's Hessian-vector products on the same
    # design, and only there: against the Hessian formed from probabilities of its own
    vectors = rng.normal(size=(policy.n_params, 2))
    for design in (phi, 0.5 * phi):
        expected = moved.weighted_hessian(design, a, w) @ vectors
        np.testing.assert_allclose(moved.weighted_hvp(design, a, w, vectors), expected,
                                   rtol=1e-10, atol=1e-12)


def test_sampling_matches_probabilities():
    rng = np.random.default_rng(0)
    policy = SoftmaxPolicy(rng.normal(size=(4, 3)), features=["x_0", "x_1"], n_actions=4)
    X = np.tile([[0.3, -1.2]], (40000, 1))
    actions, logp = policy.sample(X, rng)
    freq = np.bincount(actions.astype(int), minlength=4) / len(actions)
    np.testing.assert_allclose(freq, policy.predict_proba(X[:1])[0], atol=0.01)
    np.testing.assert_allclose(np.exp(logp), policy.predict_proba(X)[np.arange(len(X)), actions.astype(int)])

    gauss = GaussianPolicy([0.5, -1.0, 2.0], features=["x_0", "x_1"], sigma=0.7)
    draws, _ = gauss.sample(X, rng)
    assert abs(draws.mean() - gauss.predict_mean(X[:1])[0]) < 0.02
    assert abs(draws.std() - 0.7) < 0.02


def test_predict_shapes():
    X = np.zeros((5, 2))
    logit = LogisticPolicy([1.0, 2.0, 0.0], features=["a", "b"])
    assert logit.predict_proba(X).shape == (5, 2) and logit.action_dist(X).shape == (5, 2, 1)
    soft = SoftmaxPolicy(features=["a", "b"], n_actions=4)
    np.testing.assert_allclose(soft.action_dist(X), 0.25)
    assert soft.action_dist(X).shape == (5, 4, 1)
    with pytest.raises(ValueError, match="columns"):
        soft.predict_proba(np.zeros((5, 3)))


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_json_round_trip(case, tmp_path):
    policy, phi, a, rng = _data(case, 5)
    policy = policy.with_params(random_params(policy, rng))
    path = tmp_path / "p.json"
    policy.save(path)
    spec = json.loads(path.read_text())
    assert spec["family"] == policy.family and spec["features"] == ["x_0", "x_1"]
    assert isinstance(spec["theta"], list) and spec["intercept"] is True
    loaded = load_policy(path)
    assert type(loaded) is type(policy)
    np.testing.assert_array_equal(loaded.params, policy.params)
    np.testing.assert_array_equal(loaded.log_prob(phi, a), policy.log_prob(phi, a))


@pytest.mark.parametrize("content, match", [
    ("not json", "not a JSON policy file"),
    ("[1, 2]", "JSON object"),
    ('{"family": "tree", "theta": [1], "features": [], "intercept": true}', "unknown policy family"),
    ('{"family": "logistic", "features": ["a"], "intercept": true}', "no 'theta'"),
    ('{"family": "logistic", "theta": [1, 2, 3], "features": ["a"], "intercept": true}', "shape"),
    ('{"family": "logistic", "theta": ["a", 2], "features": ["a"], "intercept": true}', "numbers"),
    ('{"family": "softmax", "theta": [[1, 2]], "features": ["a"], "intercept": true}', "n_actions"),
    ('{"family": "gaussian", "theta": [1, 2], "features": ["a"], "intercept": true, "sigma": -1}', "positive"),
    ('{"family": "gaussian", "theta": [1, NaN], "features": ["a"], "intercept": true, "sigma": 1}', "NaN"),
])
def test_malformed_policy_files(tmp_path, content, match):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(PolicyFileError, match=match):
        load_policy(path)


def test_missing_policy_file(tmp_path):
    with pytest.raises(PolicyFileError, match="no such policy file"):
        load_policy(tmp_path / "nope.json")
