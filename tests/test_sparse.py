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


# ---------------------------------------------------------------- fits on sparse designs
from ipower_cvx import IPower, LoggedData, ParameterError, decide, load_policy  # noqa: E402
from ipower_cvx.features import Encoding, Features  # noqa: E402

from test_features import CATEGORICAL, _hashed_by_hand, _log, _one_hot_by_hand, _outcomes  # noqa: E402,I001


def _hand(frame, bits=None):
    """The dense matrix built by hand beside the outcomes, and its feature names."""
    if bits is None:
        hand = _one_hot_by_hand(frame, CATEGORICAL)
    else:
        hashed = _hashed_by_hand(frame, CATEGORICAL, bits)
        hand = pd.concat([frame[["x_0"]], pd.DataFrame(
            hashed, columns=[f"h{k}" for k in range(1 << bits)], index=frame.index)], axis=1)
    return pd.concat([hand, _outcomes(frame)], axis=1), list(hand.columns)


@pytest.mark.parametrize("family", ["softmax", "logistic"])
@pytest.mark.parametrize("bits", [None, 3])
def test_a_sparse_fit_is_the_fit_on_the_dense_matrix_built_by_hand(family, bits):
    frame = _log()
    if family == "logistic":
        frame = frame.assign(action=frame["action"] % 2, propensity=0.5)
    data = LoggedData.from_frame(frame, features=Encoding(tuple(CATEGORICAL), hash_bits=bits,
                                                          sparse=True))
    hand, names = _hand(frame, bits)
    by_hand = LoggedData.from_frame(hand, features=names)
    assert data.sparse and sparse.issparse(data.design(True))
    np.testing.assert_array_equal(data.design(True).toarray(), by_hand.design(True))
    fits = [IPower(policy=family, iterations=3).fit(d) for d in (data, by_hand)]
    np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, atol=1e-8)
    # the estimates on the train and held-out parts follow the parameters
    assert fits[0].history_["ips"].to_numpy() == pytest.approx(
        fits[1].history_["ips"].to_numpy(), rel=1e-9)


@pytest.mark.parametrize("family, levels, bits, dense", [("softmax", 30, 8, True),
                                                        ("logistic", 150, 10, False)])
def test_a_fit_on_the_columns_the_training_rows_touch_is_the_whole_fit(family, levels, bits,
                                                                       dense):
    """Hashed buckets no training row touches are set aside (ipower_cvx.narrowing), the
    narrow design held dense up to SPARSE_WIDTH columns, CSR beyond: the fit equals the fit
    on the whole matrix built by hand, held-out rows that touch those buckets included."""
    from ipower_cvx.optimizer import prepare

    frame = _log(1200)
    if family == "logistic":
        frame = frame.assign(action=frame["action"] % 2, propensity=0.5)
    rng = np.random.default_rng(5)
    held = np.arange(len(frame)) >= 840
    new = held & (rng.random(len(frame)) < 0.3)  # levels only held-out rows have
    frame["city"] = np.where(new, [f"new{i}" for i in range(len(frame))],
                             [f"c{v}" for v in rng.integers(0, levels, len(frame))])
    frame["held"] = held
    columns = (*CATEGORICAL, "city")
    data = LoggedData.from_frame(frame, features=Encoding(columns, hash_bits=bits, sparse=True),
                                 holdout_column="held")
    hashed = _hashed_by_hand(frame, list(columns), bits)
    untouched = ~(hashed[~held] != 0).any(axis=0)
    assert untouched.sum() > (1 << bits) // 2 and (hashed[held][:, untouched] != 0).any()
    names = [f"h{k}" for k in range(1 << bits)]
    hand = pd.concat([frame[["x_0"]], pd.DataFrame(hashed, columns=names, index=frame.index),
                      _outcomes(frame), frame[["held"]]], axis=1)
    by_hand = LoggedData.from_frame(hand, features=["x_0", *names], holdout_column="held")
    settings = dict(policy=family, iterations=3, holdout_column="held")
    narrowing = prepare(IPower(**settings).check_params(), data).narrowing
    assert narrowing is not None and narrowing.dense == dense
    fits = [IPower(**settings).fit(d) for d in (data, by_hand)]
    wide = np.append(False, untouched)  # the design's columns: x_0, the buckets (then the 1)
    assert np.all(fits[0].policy_.theta[..., :-1][..., wide] == 0)
    np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, atol=1e-8)
    np.testing.assert_allclose(fits[0].path_, fits[1].path_, atol=1e-8)
    for column in ("ips", "holdout_ips", "holdout_ess"):
        assert fits[0].history_[column].to_numpy() == pytest.approx(
            fits[1].history_[column].to_numpy(), rel=1e-8), column


def test_a_start_with_a_weight_on_an_untouched_column_is_not_narrowed():
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.narrowing import Narrowing

    frame = _log(300)
    data = LoggedData.from_frame(frame, features=Encoding(tuple(CATEGORICAL), hash_bits=8))
    start = SoftmaxPolicy(features=data.feature_names, n_actions=3)
    assert Narrowing.of(InMemory(data), start) is not None
    untouched = np.flatnonzero(~(data.design(False).toarray() != 0).any(axis=0))
    theta = start.theta.copy()
    theta[1, untouched[0]] = 0.5
    assert Narrowing.of(InMemory(data), start.with_params(theta.ravel())) is None


def test_memory_follows_the_non_zeros():
    """One value and one 32-bit column index per numeric and categorical column and row, and
    the 1: the CSR matrix's bytes, whatever the number of levels."""
    frame = _wide_log(2000, levels=1500)
    data = LoggedData.from_frame(frame, features=Encoding(("city",)))
    design = data.design(True)
    per_row = 3  # x_0, the city's level, the 1
    assert data.sparse and design.nnz == per_row * len(frame)
    held = design.data.nbytes + design.indices.nbytes + design.indptr.nbytes
    assert held == 12 * per_row * len(frame) + 4 * (len(frame) + 1)
    assert design.shape[1] == 2 + frame["city"].nunique()


@pytest.mark.parametrize("back_end", ["stream", "cache", "dask"])
@pytest.mark.parametrize("bits", [None, 4])
def test_sparse_in_memory_streamed_cached_and_dask_agree(tmp_path, back_end, bits, request):
    if back_end == "dask":
        pytest.importorskip("distributed")
    from ipower_cvx.datapass import open_source

    frame = _log(1200)
    frame.loc[1190:, "country"] = "JP"  # a level only the last piece holds
    frame.to_parquet(tmp_path / "logs.parquet", index=False, row_group_size=300)
    encoding = Encoding(tuple(CATEGORICAL), hash_bits=bits, sparse=True)
    where = {"stream": {"stream": True, "batch_rows": 300},
             "cache": {"stream": True, "batch_rows": 300, "cache_dir": tmp_path},
             "dask": {}}[back_end]
    if back_end == "dask":
        where = {"scheduler": request.getfixturevalue("dask_scheduler")}
    source = open_source(tmp_path / "logs.parquet", features=encoding, **where)
    try:
        data = LoggedData.from_frame(frame, features=encoding)
        assert source.feature_names == data.feature_names and source.feature_names.sparse
        fits = [IPower(policy="softmax", iterations=3, holdout=0.3).fit(d)
                for d in (source, data)]
        np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, rtol=1e-9,
                                   atol=1e-12)
        assert fits[0].holdout_estimate_.ips == pytest.approx(fits[1].holdout_estimate_.ips,
                                                             rel=1e-9)
    finally:
        source.close()
    if back_end == "cache":
        assert not list(tmp_path.glob(".ipower-cvx-*"))  # the cache file is gone


def _wide_log(n: int = 3000, levels: int = 1500, seed: int = 0) -> pd.DataFrame:
    """A logistic log whose reward follows a city of ``levels`` levels (wider than
    BLOCK_MAX, so the model strategy works Hessian-free), 8% of rewards positive."""
    rng = np.random.default_rng(seed)
    city = rng.integers(0, levels, n)
    effect = rng.normal(size=levels)
    action = (rng.random(n) < 0.3).astype(int)
    x = rng.normal(size=n)
    logit = effect[city] * (2 * action - 1) + 0.5 * x - 2.8
    return pd.DataFrame({"x_0": x, "city": [f"c{v}" for v in city], "action": action,
                         "propensity": np.where(action == 1, 0.3, 0.7),
                         "reward": (rng.random(n) < 1 / (1 + np.exp(-logit))).astype(float)})


def test_hessian_free_reaches_clarabels_exact_optimum():
    """Above BLOCK_MAX parameters the logistic family's model steps are Hessian-free (the
    diagonal preconditioner, Hessian-vector products); its T = 1 optimum equals the exact
    strategy's (CVXPY and Clarabel on the dense matrix built by hand) to 1e-6."""
    frame = _wide_log()
    data = LoggedData.from_frame(frame, features=Encoding(("city",)))
    assert data.sparse and data.n_features > policy_base.BLOCK_MAX
    fit = IPower(policy="logistic", iterations=1, l2=1e-3).fit(data)
    assert fit.policy_.diagonal_blocks
    dense = LoggedData(features=data.design(False).toarray(), feature_names=tuple(
        f"f{j}" for j in range(data.n_features)), actions=data.actions,
        log_propensities=data.log_propensities, rewards=data.rewards, costs=None,
        rollout_ids=data.rollout_ids, starts=data.starts, source_rows=data.source_rows)
    exact = IPower(policy="logistic", iterations=1, l2=1e-3, strategy="exact").fit(dense)
    scale = max(1.0, float(np.abs(exact.policy_.theta).max()))
    np.testing.assert_allclose(fit.policy_.theta, exact.policy_.theta, atol=1e-6 * scale)


@pytest.mark.parametrize("sigma", [0.8, None])
def test_a_hessian_free_gaussian_fit_equals_the_dense_hessians(sigma, monkeypatch):
    """The Gaussian family Hessian-free (BLOCK_MAX under its parameter count) and with its
    exact Hessian reach the same optimum, sigma fixed or learned, on a sparse design."""
    rng = np.random.default_rng(3)
    n = 800
    city = rng.choice([f"c{j}" for j in range(12)], n)
    shift = {f"c{j}": 0.3 * j - 1.5 for j in range(12)}
    action = rng.normal(size=n)
    frame = pd.DataFrame({"x_0": rng.normal(size=n), "city": city, "action": action,
                          "propensity": np.exp(-action**2 / 2) / np.sqrt(2 * np.pi)})
    frame["reward"] = np.exp(-(action - frame["city"].map(shift))**2)
    data = LoggedData.from_frame(frame, features=Encoding(("city",), sparse=True))
    settings = dict(policy="gaussian", sigma=sigma, iterations=2, strategy="model")
    dense_hessian = IPower(**settings).fit(data)
    assert not dense_hessian.policy_.diagonal_blocks
    monkeypatch.setattr(policy_base, "BLOCK_MAX", 3)
    free = IPower(**settings).fit(data)
    assert free.policy_.diagonal_blocks
    np.testing.assert_allclose(free.policy_.params, dense_hessian.policy_.params, rtol=1e-7,
                               atol=1e-9)


def test_the_policy_file_acts_on_new_contexts_through_the_sparse_design(tmp_path):
    frame = _wide_log(1500, levels=200)
    fit = IPower(policy="logistic", iterations=2, categorical=["city"]).fit(frame)
    assert isinstance(fit.policy_.features, Features) and fit.policy_.features.sparse
    fit.policy_.save(tmp_path / "p.json")
    loaded = load_policy(tmp_path / "p.json")
    assert loaded.features.sparse and loaded.features == fit.policy_.features
    new = _wide_log(60, levels=250, seed=4)[["x_0", "city"]]
    decided = decide(loaded, new, probabilities=True)
    known = {name.split("=", 1)[1]: j for j, name in enumerate(loaded.features) if "=" in name}
    X = np.zeros((len(new), len(loaded.features)))
    X[:, 0] = new["x_0"]
    for i, city in enumerate(new["city"]):
        if city in known:
            X[i, known[city]] = 1.0
    p1 = 1 / (1 + np.exp(-(X @ loaded.theta[:-1] + loaded.theta[-1])))
    np.testing.assert_allclose(decided["probability_1"].to_numpy(), p1, rtol=1e-12)
    assert sum(c not in known for c in new["city"]) > 0  # unseen levels were among them


def test_a_fitted_reward_model_on_a_sparse_design_is_refused():
    frame = _log(300)
    with pytest.raises(ParameterError, match="reward_model = 'ridge' fits on a dense design"):
        IPower(policy="softmax", iterations=1, objective="dr", reward_model="ridge").fit(
            LoggedData.from_frame(frame, features=Encoding(tuple(CATEGORICAL), sparse=True)))


def test_the_feature_scale_of_a_sparse_design_is_the_dense_ones():
    """What a failed solve's message reads (loop.scale_cause): each feature's largest
    magnitude, without the intercept, from the CSR design as held."""
    from ipower_cvx.datapass import open_source

    frame = _wide_log(600, levels=300)
    frame["x_0"] *= -40.0
    data = LoggedData.from_frame(frame, features=Encoding(("city",)))
    dense = np.abs(data.design(False).toarray()).max(axis=0)
    np.testing.assert_array_equal(open_source(data, batch_rows=250).feature_scale(), dense)
