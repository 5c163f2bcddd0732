"""One-step logs streamed or on Dask, row by row: the driver holds no vector of the log's
length, and the bound, the estimates and the fits equal the per-rollout ones."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from conftest import FAMILY_CASES, make_policy, random_params
from ipower_cvx import Budget, IPower, LoggedData
from ipower_cvx.estimators import OffPolicyEstimator, RowwiseEstimator
from ipower_cvx.datapass import ParquetStream
from ipower_cvx.policies import Policy


def _bandit(case, tmp_path, n=90, signed=True, seed=3):
    """A one-step log (no rollout column) of a random logging policy, in memory and on disk."""
    rng = np.random.default_rng(seed)
    logging = make_policy(case, 2, rng)
    X = rng.normal(size=(n, 2))
    actions, logp = logging.sample(X, rng)
    frame = pd.DataFrame(X, columns=list(logging.features))
    frame["action"] = actions
    frame["log_propensity"] = logp
    frame["reward"] = rng.normal(size=n) + (0.3 if signed else 3.0)
    frame["cost"] = rng.random(n)
    path = tmp_path / f"{case}.parquet"
    frame.to_parquet(path, index=False, row_group_size=17)
    return LoggedData.from_frame(frame), path, logging


def _close(a, b, rtol=1e-10):
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, float(np.abs(b).max())))


@pytest.mark.parametrize("case", FAMILY_CASES)
@pytest.mark.parametrize("cap", [None, 2.0])
def test_rowwise_bound_equals_the_per_rollout_bound(case, cap, tmp_path):
    data, path, logging = _bandit(case, tmp_path)
    rng = np.random.default_rng(8)
    zero = logging.with_params(np.zeros(logging.n_params)) if case != "gaussian_learned" else logging
    anchor = random_params(zero, rng, scale=0.3)
    reference = OffPolicyEstimator(data, zero)
    source = ParquetStream(path, batch_rows=13)
    rowwise = RowwiseEstimator(source, zero)
    for key, value in reference.at(anchor, cap).estimate.to_dict().items():
        assert rowwise.at(anchor, cap).estimate.to_dict()[key] == pytest.approx(value, rel=1e-10, nan_ok=True)
    a = reference.surrogate(anchor, cap=cap, cv=0.9, l2=1e-2)
    b = rowwise.surrogate(anchor, cap=cap, cv=0.9, l2=1e-2)
    assert (a.coef < 0).any() and b.n_exp == int((a.coef < 0).sum())
    for name in ("baseline", "constant", "scale", "anchor_value", "_term_size"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), rel=1e-10), name
    theta = random_params(zero, rng, scale=0.3)
    vectors = rng.normal(size=(zero.n_params, 2))
    for blocks in (False, True):
        for x, y in zip(b.model(theta, 2, blocks), a.model(theta, 2, blocks)):
            _close(x, y)
    _close(b.hvp(theta, vectors), a.hvp(theta, vectors))
    _close(b.hvp(theta, vectors), a.model(theta)[2] @ vectors)
    assert "totals" not in source.__dict__  # nothing per rollout was ever built


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_the_first_pass_at_the_anchor_brings_the_bounds_sums(case, tmp_path):
    data, path, logging = _bandit(case, tmp_path)
    zero = logging.with_params(np.zeros(logging.n_params)) if case != "gaussian_learned" else logging
    anchor = random_params(zero, np.random.default_rng(5), scale=0.3)
    reference = OffPolicyEstimator(data, zero).surrogate(anchor, cap=2.0, cv=0.9, l2=1e-2)
    source = ParquetStream(path, batch_rows=13)
    bound = RowwiseEstimator(source, zero).surrogate(anchor, cap=2.0, cv=0.9, l2=1e-2)
    before = source.passes
    for x, y in zip(bound.model(bound.anchor), reference.model(bound.anchor)):
        _close(x, y)
    for name in ("constant", "scale", "anchor_value", "_term_size"):
        assert getattr(bound, name) == pytest.approx(getattr(reference, name), rel=1e-10), name
    assert source.passes - before == 1


def test_the_logistic_row_terms_equal_the_generic_ones():
    """LogisticPolicy's one-product row terms against Policy's, which add the log terms at
    theta and the exp-affine terms of the anchor's gradients separately."""
    rng = np.random.default_rng(4)
    policy, anchor = (make_policy("logistic", 3, rng) for _ in range(2))
    phi = policy.design(rng.normal(size=(200, 3)))
    actions, _ = anchor.sample(rng.normal(size=(200, 3)), rng)
    coef = rng.normal(size=200)
    anchor_log_prob = anchor.log_prob(phi, actions)
    for order in (0, 1, 2):
        for blocks in (False, True):
            own = policy.row_bound_terms(phi, actions, coef, anchor, anchor_log_prob, order, blocks)
            generic = Policy.row_bound_terms(policy, phi, actions, coef, anchor, anchor_log_prob,
                                             order, blocks)
            for x, y in zip(own, generic):
                if y is None:
                    assert x is None
                else:
                    _close(x, y, rtol=1e-12)
    # and both against the definition, written here in plain numpy: the value, and central
    # finite differences of it for the gradient and the Hessian
    theta, nu = policy.params, anchor.params
    sign = 2 * actions - 1
    slope_nu = (sign / (1 + np.exp(sign * (phi @ nu))))[:, None] * phi  # grad log sigmoid(s z)

    def reference(t):
        log_prob = -np.logaddexp(0, -sign * (phi @ t))
        pos, neg = coef >= 0, coef < 0
        return coef[pos] @ log_prob[pos] + coef[neg] @ np.exp(slope_nu[neg] @ (t - nu))

    value, grad, hess = policy.row_bound_terms(phi, actions, coef, anchor, anchor_log_prob, 2)
    eye, h = np.eye(theta.size), 1e-5
    fd_grad = np.array([(reference(theta + h * e) - reference(theta - h * e)) / (2 * h)
                        for e in eye])
    k = 1e-4
    fd_hess = np.array([[(reference(theta + k * (a + b)) - reference(theta + k * (a - b))
                          - reference(theta - k * (a - b)) + reference(theta - k * (a + b)))
                         / (4 * k * k) for b in eye] for a in eye])
    assert value == pytest.approx(reference(theta), rel=1e-12)
    np.testing.assert_allclose(grad, fd_grad, rtol=1e-7, atol=1e-7 * np.abs(fd_grad).max())
    np.testing.assert_allclose(hess, fd_hess, rtol=1e-4, atol=1e-4 * np.abs(fd_hess).max())


@pytest.mark.parametrize("case", FAMILY_CASES)
def test_rowwise_fit_equals_the_in_memory_fit(case, tmp_path):
    data, path, _ = _bandit(case, tmp_path, n=150)
    kwargs = dict(policy=case.split("_")[0], iterations=3, cap=20.0, cv=0.99, l2=1e-2,
                  sigma=0.8 if case == "gaussian" else None, strategy="model")
    memory = IPower(compress=False, **kwargs).fit(data)
    source = ParquetStream(path, batch_rows=11)
    streamed = IPower(**kwargs).fit(source)
    assert "totals" not in source.__dict__
    _close(streamed.path_, memory.path_, rtol=1e-8)
    for key in ("ips", "snips", "ess", "baseline", "max_weight"):
        _close(streamed.history_[key].to_numpy(), memory.history_[key].to_numpy(), rtol=1e-9)
    for a, b in ((streamed.estimate_, memory.estimate_),
                 (streamed.cost_estimate_, memory.cost_estimate_),
                 (streamed.logging_estimate_, memory.logging_estimate_)):
        for key, value in b.to_dict().items():
            assert a.to_dict()[key] == pytest.approx(value, rel=1e-9, nan_ok=True), key


def test_rowwise_fit_on_dask_equals_the_in_memory_fit(tmp_path):
    pytest.importorskip("dask.distributed")
    from ipower_cvx.datapass import DaskSource

    data, path, _ = _bandit("softmax", tmp_path, n=150)
    kwargs = dict(policy="softmax", iterations=2, cap=20.0, cv=0.99, l2=1e-2, strategy="model")
    memory = IPower(compress=False, **kwargs).fit(data)
    source = DaskSource(path, scheduler="local", workers=2)
    try:
        fit = IPower(**kwargs).fit(source)
        assert "totals" not in source.__dict__
    finally:
        source.close()
    _close(fit.path_, memory.path_, rtol=1e-8)


def test_a_budget_on_a_streamed_one_step_log_builds_the_per_rollout_totals(tmp_path):
    data, path, _ = _bandit("logistic", tmp_path, n=150)
    kwargs = dict(policy="logistic", iterations=2, cap=20.0, cv=0.9, l2=1e-2, constraints=[Budget(ratio=0.95)],
                  strategy="model")
    memory = IPower(compress=False, **kwargs).fit(data)
    source = ParquetStream(path, batch_rows=11)
    streamed = IPower(**kwargs).fit(source)
    assert "totals" in source.__dict__
    _close(streamed.path_, memory.path_, rtol=1e-8)


@pytest.mark.parametrize("case", ["softmax", "logistic"])
def test_merged_rows_in_memory_count_their_multiplicities_row_by_row(case, tmp_path):
    """In memory the row-wise bound also serves merged logs (wide ones, see
    optimizer.ROWWISE_FLOATS): a merged row counts its multiplicity, as in the per-rollout
    bound of the same rows, and both equal the bound of the log as logged."""
    from ipower_cvx.datapass import InMemory, compress

    data, _, logging = _bandit(case, tmp_path, n=60)
    repeated = data.steps(np.tile(np.arange(60), 3), rollout_ids=np.arange(180),
                          starts=np.arange(180))
    merged = InMemory(*compress(repeated))
    assert merged.n_rollouts == 60 and merged.totals.n_logged == 180
    zero = logging.with_params(np.zeros(logging.n_params))
    anchor = random_params(zero, np.random.default_rng(2), scale=0.3)
    theta = random_params(zero, np.random.default_rng(3), scale=0.3)
    vectors = np.random.default_rng(4).normal(size=(zero.n_params, 2))
    rowwise = RowwiseEstimator(merged, zero)
    for reference in (OffPolicyEstimator(merged, zero), OffPolicyEstimator(repeated, zero)):
        for key, value in reference.at(anchor, 2.0).estimate.to_dict().items():
            assert rowwise.at(anchor, 2.0).estimate.to_dict()[key] == pytest.approx(
                value, rel=1e-10, nan_ok=True), key
        a = reference.surrogate(anchor, cap=2.0, cv=0.9, l2=1e-2)
        b = rowwise.surrogate(anchor, cap=2.0, cv=0.9, l2=1e-2)
        for x, y in zip(b.model(theta, 2), a.model(theta, 2)):
            _close(x, y)
        _close(b.hvp(theta, vectors), a.model(theta)[2] @ vectors)


@pytest.mark.parametrize("cv", [0.0, 0.9])
def test_softmax_row_terms_by_distinct_context_equal_the_per_rollout_bound(cv):
    """Contexts that repeat (12 distinct over 300 rows): in memory the row-wise softmax bound
    works per context (policies.softmax.Contexts); its value, gradient, Hessian blocks and
    Hessian-vector products equal the per-rollout bound's, built from every row's gradient."""
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.policies import SoftmaxPolicy
    from ipower_cvx.policies.softmax import Contexts

    rng = np.random.default_rng(6)
    pool = rng.normal(size=(12, 2))
    X = pool[rng.integers(0, 12, 300)]
    logging = SoftmaxPolicy(rng.normal(size=(4, 3)) * 0.5, features=["x_0", "x_1"])
    actions, logp = logging.sample(X, rng)
    frame = pd.DataFrame(X, columns=["x_0", "x_1"]).assign(
        action=actions.astype(int), log_propensity=logp,
        reward=(rng.random(300) < 0.3) + np.abs(rng.normal(size=300)) * 0.1)
    source = InMemory(LoggedData.from_frame(frame))
    zero = logging.with_params(np.zeros(logging.n_params))
    anchor, theta = (random_params(zero, np.random.default_rng(s), scale=0.3) for s in (7, 8))
    vectors = rng.normal(size=(zero.n_params, 3))
    a = OffPolicyEstimator(source, zero).surrogate(anchor, cap=3.0, cv=cv, l2=1e-2)
    b = RowwiseEstimator(source, zero).surrogate(anchor, cap=3.0, cv=cv, l2=1e-2)
    assert (a.coef < 0).any() == (cv > 0)
    for point in (anchor, theta):
        for blocks in (False, True):
            for x, y in zip(b.model(point, 2, blocks), a.model(point, 2, blocks)):
                _close(x, y)
        _close(b.hvp(point, vectors), a.model(point)[2] @ vectors)
    assert isinstance(source.chunks[0].__dict__["_coefficients"][1][0], Contexts)


@pytest.mark.parametrize("cv, cap", [(0.0, None), (0.99, 20.0), (0.99, 2.0)])
def test_an_in_memory_row_by_row_fit_reaches_clarabels_optimum(cv, cap, monkeypatch):
    """The row-wise bound in memory (for wide logs: forced here by ROWWISE_FLOATS = 0), its
    rows merged and its contexts repeating (so per distinct context): each iterate of the
    model strategy's fit equals the exact strategy's (one Clarabel program per step)."""
    from ipower_cvx import optimizer
    from ipower_cvx.policies import SoftmaxPolicy

    rng = np.random.default_rng(9)
    X = rng.integers(0, 3, size=(400, 2)).astype(float)  # 9 contexts
    logging = SoftmaxPolicy(rng.normal(size=(3, 3)) * 0.5, features=["x_0", "x_1"])
    actions, logp = logging.sample(X, rng)
    frame = pd.DataFrame(X, columns=["x_0", "x_1"]).assign(
        action=actions.astype(int), log_propensity=logp,
        reward=(rng.random(400) < 0.2 + 0.2 * (actions == X[:, 0])).astype(float))
    data = LoggedData.from_frame(frame)
    settings = dict(policy="softmax", iterations=3, cv=cv, cap=cap, l2=1e-3)
    exact = IPower(strategy="exact", **settings).fit(data)
    monkeypatch.setattr(optimizer, "ROWWISE_FLOATS", 0)
    model = IPower(strategy="model", **settings).fit(data)
    args = IPower(strategy="model", **settings).check_params()
    prepared = optimizer.prepare(args, data)
    assert isinstance(prepared.estimator, RowwiseEstimator) and prepared.source.totals.merged
    np.testing.assert_allclose(model.path_, exact.path_, atol=1e-6 * np.abs(exact.path_).max())


def test_contexts_group_only_rows_that_repeat():
    """Contexts.of: the distinct rows and each row's index among them when at most half are
    distinct (against a dictionary of the rows), None otherwise; a column with more distinct
    values than half the rows decides without sorting the rows."""
    from ipower_cvx.policies.softmax import Contexts

    rng = np.random.default_rng(3)
    phi = np.column_stack([rng.integers(0, 3, size=200), rng.integers(0, 2, size=200),
                           np.ones(200)]).astype(float)
    contexts = Contexts.of(phi)
    index = {row: i for i, row in enumerate(map(tuple, contexts.unique))}
    assert len(index) == 6 and contexts.unique.shape == (6, 3)
    assert [index[tuple(row)] for row in phi] == list(contexts.inverse)
    np.testing.assert_array_equal(contexts.rows(), phi)
    assert Contexts.of(rng.normal(size=(200, 3))) is None  # every row distinct
    # half the rows distinct in the second column only: still too many to group
    wide = np.column_stack([np.repeat(np.arange(100.0), 2), np.arange(200.0) % 150])
    assert Contexts.of(wide) is None
