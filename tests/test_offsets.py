"""Offsets and base policies (issue 35, items 1 and 2): a fit that starts at the production
policy and learns a modifier of it. Checked against closed forms (theta = 0 is the production
policy: every weight 1), against scipy's densities and finite differences, against the plain
family on shifted actions (a Gaussian's offset is a shift of its action), and across the three
back ends."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout

import cvxpy as cp
import numpy as np
import pandas as pd
import pytest
from scipy import stats
from scipy.special import expit, log_softmax

from ipower_cvx import IPower, Policy, cli, evaluate
from ipower_cvx.policies import LogisticPolicy, ModifiedPolicy, SoftmaxPolicy


def _cli(*argv) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main([str(a) for a in argv])
    return code, err.getvalue()


def _logistic_log(n=2000, seed=0) -> pd.DataFrame:
    """A production logistic policy whose logit ``prod`` is logged (not a function of x)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    logit = 0.8 * x[:, 0] - 0.3 + 0.5 * rng.normal(size=n)
    p1 = expit(logit)
    a = (rng.random(n) < p1).astype(np.int64)
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "prod": logit, "action": a,
                         "propensity": np.where(a == 1, p1, 1 - p1),
                         "reward": (a == (x[:, 1] > 0)).astype(float)})


def _bid_log(n=2000, seed=0, sigma=0.3) -> pd.DataFrame:
    """Bids b = b0 exp(sigma eps) around a logged production bid b0 (``log_b0``); the reward
    peaks where the log-bid is log b0 + 0.4 x_1, a modifier the fit can learn."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    log_b0 = 1.0 + 0.5 * x[:, 0] + 0.2 * rng.normal(size=n)
    bid = np.exp(log_b0 + sigma * rng.normal(size=n))
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "log_b0": log_b0, "action": bid,
                         "propensity": stats.lognorm.pdf(bid, s=sigma, scale=np.exp(log_b0)),
                         "reward": np.exp(-(np.log(bid) - log_b0 - 0.4 * x[:, 1]) ** 2)})


@pytest.mark.parametrize("family, make, extra", [
    ("logistic", _logistic_log, {"offset_column": "prod"}),
    ("lognormal", _bid_log, {"offset_column": "log_b0", "sigma": 0.3})])
def test_at_zero_the_offset_policy_is_the_production_one(family, make, extra):
    df = make()
    opt = IPower(policy=family, iterations=2, **extra).fit(df)
    start = opt.history_.iloc[0]
    # every weight 1: the effective sample size is the number of rows, the IPS the mean reward
    assert start["ess"] == pytest.approx(len(df), rel=1e-9)
    assert start["ips"] == pytest.approx(df["reward"].mean(), rel=1e-9)
    at_zero = opt.policy_.with_params(np.zeros(opt.policy_.n_params))
    phi = at_zero.design(df[list(at_zero.features)].to_numpy())
    logged = np.log(df["propensity"].to_numpy())
    np.testing.assert_allclose(at_zero.log_prob(phi, df["action"].to_numpy()), logged, atol=1e-9)
    # and it is evaluated on its own so
    assert evaluate(at_zero, df)[0].ips == pytest.approx(df["reward"].mean(), rel=1e-12)
    assert opt.history_["ips"].iloc[-1] > start["ips"]


def test_the_offset_enters_the_predictor_as_scipy_says():
    df = _bid_log(200)
    rng = np.random.default_rng(3)
    opt = IPower(policy="lognormal", sigma=0.3, offset_column="log_b0")
    start = opt.set_params(iterations=1).fit(df).policy_
    delta = rng.normal(size=start.n_params) * 0.3
    moved = start.with_params(delta)
    assert np.array_equal(moved.params, delta)
    X = df[["x_0", "x_1", "log_b0"]].to_numpy()
    phi = moved.design(X)
    mean = np.column_stack([X[:, :2], np.ones(len(X))]) @ delta + df["log_b0"].to_numpy()
    expected = stats.lognorm.logpdf(df["action"], s=0.3, scale=np.exp(mean))
    np.testing.assert_allclose(moved.log_prob(phi, df["action"].to_numpy()), expected,
                               rtol=1e-10, atol=1e-10)
    logistic = LogisticPolicy(features=["x_0", "x_1", "prod"])
    mod = ModifiedPolicy.around(logistic, "prod", None).with_params(delta)
    L = _logistic_log(200)
    XL = L[["x_0", "x_1", "prod"]].to_numpy()
    z = np.column_stack([XL[:, :2], np.ones(len(XL))]) @ delta + XL[:, 2]
    a = L["action"].to_numpy()
    np.testing.assert_allclose(mod.log_prob(mod.design(XL), a),
                               np.where(a == 1, np.log(expit(z)), np.log(expit(-z))), rtol=1e-12)


def _softmax_base(seed=0, n=600, k=4):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 2))
    base = SoftmaxPolicy(rng.normal(size=(k, 3)) * 0.7, features=["x_0", "x_1"], n_actions=k)
    p = base.probabilities(base.design(X))
    a = np.array([rng.choice(k, p=row) for row in p])
    df = pd.DataFrame({"x_0": X[:, 0], "x_1": X[:, 1], "action": a,
                       "propensity": p[np.arange(n), a],
                       "reward": (a == (X[:, 0] > 0) + (X[:, 1] > 0)).astype(float)})
    return base, df


def test_derivatives_and_cvxpy_expression_of_a_modified_policy():
    """The gradient and Hessian in delta against finite differences of the log-probabilities,
    the CVXPY expression's value against them, the Hessian's blocks against the Hessian."""
    base, df = _softmax_base(n=50)
    mod = ModifiedPolicy.on(base)
    rng = np.random.default_rng(4)
    delta = rng.normal(size=mod.n_params) * 0.2
    pol = mod.with_params(delta)
    phi = pol.design(df[["x_0", "x_1"]].to_numpy())
    a = df["action"].to_numpy()
    w = rng.random(len(a))
    h = 1e-6
    grad = pol.grad_log_prob(phi, a)
    for j in range(0, mod.n_params, 3):
        e = np.zeros(mod.n_params)
        e[j] = h
        fd = (mod.with_params(delta + e).log_prob(phi, a)
              - mod.with_params(delta - e).log_prob(phi, a)) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, atol=1e-7)
        gfd = (w @ mod.with_params(delta + e).grad_log_prob(phi, a)
               - w @ mod.with_params(delta - e).grad_log_prob(phi, a)) / (2 * h)
        np.testing.assert_allclose(pol.weighted_hessian(phi, a, w)[j], gfd, atol=1e-6)
    # the probabilities are the base family's at base + delta
    theta = base.theta + delta.reshape(base.theta.shape)
    expected = log_softmax(phi @ theta.T, axis=1)[np.arange(len(a)), a]
    np.testing.assert_allclose(pol.log_prob(phi, a), expected, rtol=1e-12)
    var = cp.Variable(mod.n_params)
    var.value = delta
    np.testing.assert_allclose(pol.log_prob_expr(var, phi, a).value, expected, rtol=1e-9)
    hess = pol.weighted_hessian(phi, a, w)
    blocks = pol.weighted_hessian_blocks(phi, a, w)
    for b, index in enumerate(pol.param_blocks):
        np.testing.assert_allclose(blocks[b], hess[np.ix_(index, index)], atol=1e-12)
    v = rng.normal(size=(mod.n_params, 2))
    np.testing.assert_allclose(pol.weighted_hvp(phi, a, w, v), hess @ v, atol=1e-10)


def test_a_gaussian_offset_is_a_shift_of_the_action():
    """N(theta . x + o, sigma^2) at a is N(theta . x, sigma^2) at a - o: the offset fit equals
    the plain fit on the shifted actions, iterate by iterate (an independent fit)."""
    rng = np.random.default_rng(5)
    n = 1500
    x = rng.normal(size=(n, 2))
    o = 2.0 + x[:, 0] + 0.3 * rng.normal(size=n)
    a = o + 0.5 * rng.normal(size=n)
    df = pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "o": o, "action": a,
                       "propensity": stats.norm.pdf(a, loc=o, scale=0.5),
                       "reward": np.exp(-(a - o - 0.5 * x[:, 1]) ** 2)})
    shifted = df.drop(columns="o").assign(action=a - o)
    for strategy in ("exact", "model"):
        with_offset = IPower(policy="gaussian", sigma=0.5, offset_column="o", iterations=4,
                             strategy=strategy).fit(df)
        plain = IPower(policy="gaussian", sigma=0.5, iterations=4, strategy=strategy).fit(shifted)
        np.testing.assert_allclose(with_offset.policy_.params, plain.policy_.params, atol=1e-8)
        np.testing.assert_allclose(with_offset.history_["ips"], plain.history_["ips"], rtol=1e-9)


def _numpy_ips(policy, df, cap):
    phi = policy.design(df[list(policy.features)].to_numpy())
    w = np.exp(policy.log_prob(phi, df["action"].to_numpy()) - np.log(df["propensity"]))
    return float(np.mean(np.minimum(w, cap) * df["reward"]))


def test_a_base_policy_is_iteration_zero_and_round_after_round(tmp_path):
    base, df = _softmax_base()
    first = IPower(policy="softmax", base_policy=base, iterations=3).fit(df)
    assert first.history_["ess"].iloc[0] == pytest.approx(len(df), rel=1e-9)
    assert first.history_["ips"].iloc[0] == pytest.approx(df["reward"].mean(), rel=1e-12)
    path = tmp_path / "round1.json"
    first.policy_.save(path)
    spec = json.loads(path.read_text())
    assert spec["base"]["theta"] == base.theta.tolist() and "base" not in spec["base"]
    # the next round starts at the last deployed policy: iteration 0 is its estimate
    again = Policy.load(path)
    second = IPower(policy="softmax", base_policy=str(path), iterations=2).fit(df)
    assert second.history_["ips"].iloc[0] == pytest.approx(_numpy_ips(again, df, 20.0), rel=1e-10)
    assert second.history_["ips"].iloc[0] == pytest.approx(evaluate(again, df, cap=20.0)[0].ips,
                                                            rel=1e-12)
    saved = json.loads(second.policy_.to_json())
    assert "base" not in saved["base"]  # a chain of rounds does not nest the files
    np.testing.assert_allclose(saved["base"]["theta"], again.theta, rtol=1e-15)


@pytest.mark.parametrize("extra", [[], ["--stream"], ["--scheduler", "local", "--workers", "1"]])
def test_in_memory_streamed_and_dask_agree(tmp_path, extra):
    df = _bid_log(1500, seed=2)
    logs = tmp_path / "bids.parquet"
    df.to_parquet(logs)
    out = tmp_path / "p.json"
    code, err = _cli("fit", logs, "--policy", "lognormal", "--sigma", "0.3", "--offset-column",
                     "log_b0", "--iterations", "3", "--out", out, *extra)
    assert code == 0, err
    fitted = Policy.load(out)
    assert fitted.offset == "log_b0"
    reference = IPower(policy="lognormal", sigma=0.3, offset_column="log_b0", iterations=3,
                       strategy="model").fit(df).policy_
    np.testing.assert_allclose(fitted.params, reference.params, atol=1e-8)
    # act reads the offset from the contexts: its draws are log-normal about b0 e^(theta . x)
    contexts = tmp_path / "ctx.parquet"
    df[["x_0", "x_1", "log_b0"]].to_parquet(contexts)
    decisions = tmp_path / "d.parquet"
    assert _cli("act", out, contexts, "--out", decisions, "--seed", "1")[0] == 0
    drawn = np.log(pd.read_parquet(decisions)["action"].to_numpy())
    mean = df[["x_0", "x_1"]].assign(one=1.0).to_numpy() @ fitted.params + df["log_b0"]
    z = (drawn - mean) / 0.3
    assert abs(z.mean()) < 4 / np.sqrt(len(z)) and abs(z.std() - 1) < 4 / np.sqrt(2 * len(z))
    # the next round on this back end: iteration 0 is the base, the fit the in-memory one's
    again = tmp_path / "round2.json"
    code, err = _cli("fit", logs, "--policy", "lognormal", "--base-policy", out, "--iterations",
                     "2", "--out", again, *extra)
    assert code == 0, err
    second = IPower(policy="lognormal", base_policy=fitted, iterations=2,
                    strategy="model").fit(df)
    np.testing.assert_allclose(Policy.load(again).params, second.policy_.params, atol=1e-8)
    assert second.history_["ips"].iloc[0] == pytest.approx(_numpy_ips(fitted, df, 20.0),
                                                           rel=1e-10)


def test_what_an_offset_refuses(tmp_path):
    df = _logistic_log(300)
    logs, bare = tmp_path / "l.parquet", tmp_path / "bare.parquet"
    df.to_parquet(logs)
    df.drop(columns="prod").to_parquet(bare)
    out = tmp_path / "p.json"
    assert _cli("fit", logs, "--policy", "logistic", "--offset-column", "prod", "--iterations",
                "1", "--out", out)[0] == 0
    for argv in (("evaluate", out, bare), ("act", out, bare, "--out", tmp_path / "d.parquet"),
                 ("fit", bare, "--policy", "logistic", "--init", out),
                 ("fit", bare, "--policy", "logistic", "--offset-column", "prod")):
        code, err = _cli(*argv)
        assert code == 2 and "'prod'" in err and "missing" in err and len(err.splitlines()) == 1
    code, err = _cli("fit", logs, "--policy", "softmax", "--offset-column", "prod")
    assert code == 2 and "'prod'" in err and "list column" in err
    code, err = _cli("fit", logs, "--policy", "logistic", "--base-policy", out, "--offset-column",
                     "prod")
    assert code == 2 and "not both" in err
    with pytest.raises(Exception, match="fix sigma"):
        IPower(policy="lognormal", offset_column="log_b0").fit(_bid_log(200))
    with pytest.raises(Exception, match="not both"):
        IPower(policy="logistic", base_policy=Policy.load(out), init=Policy.load(out)).fit(df)


def _softmax_offset_log(n=1500, k=4, seed=0) -> pd.DataFrame:
    """A production softmax whose logits (not a function of x alone) are logged as one list
    column, ``prod``."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    logits = x @ rng.normal(size=(2, k)) + 0.5 * rng.normal(size=(n, k))
    p = np.exp(log_softmax(logits, axis=1))
    a = np.array([rng.choice(k, p=row) for row in p])
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "prod": list(logits), "action": a,
                         "propensity": p[np.arange(n), a],
                         "reward": (a == (x[:, 0] > 0) + 2 * (x[:, 1] > 0)).astype(float)})


@pytest.mark.parametrize("extra", [[], ["--stream"], ["--scheduler", "local", "--workers", "1"]])
def test_a_softmax_offset_is_a_list_column_of_logits(tmp_path, extra):
    df = _softmax_offset_log()
    logs = tmp_path / "logs.parquet"
    df.to_parquet(logs)
    out = tmp_path / "p.json"
    code, err = _cli("fit", logs, "--policy", "softmax", "--offset-column", "prod",
                     "--iterations", "3", "--out", out, *extra)
    assert code == 0, err
    reference = IPower(policy="softmax", offset_column="prod", iterations=3,
                       strategy="model").fit(df)
    assert reference.history_["ess"].iloc[0] == pytest.approx(len(df), rel=1e-9)
    assert reference.history_["ips"].iloc[0] == pytest.approx(df["reward"].mean(), rel=1e-12)
    fitted = Policy.load(out)
    np.testing.assert_allclose(fitted.params, reference.policy_.params, atol=1e-8)
    # theta . x + o_k, written out: act's probabilities are its softmax
    theta = fitted.params.reshape(4, 3)
    logits = (df[["x_0", "x_1"]].assign(one=1.0).to_numpy() @ theta.T
              + np.stack(df["prod"].to_numpy()))
    contexts, decisions = tmp_path / "ctx.parquet", tmp_path / "d.parquet"
    df[["x_0", "x_1", "prod"]].to_parquet(contexts)
    assert _cli("act", out, contexts, "--out", decisions, "--probabilities")[0] == 0
    got = pd.read_parquet(decisions)[[f"probability_{k}" for k in range(4)]].to_numpy()
    np.testing.assert_allclose(got, np.exp(log_softmax(logits, axis=1)), rtol=1e-10)
    assert evaluate(fitted, logs)[0].ips == pytest.approx(evaluate(fitted, df)[0].ips, rel=1e-12)


def test_a_list_offset_of_the_wrong_length_is_one_line(tmp_path):
    df = _softmax_offset_log(300)
    df.at[7, "prod"] = df.at[7, "prod"][:3]
    logs = tmp_path / "logs.parquet"
    df.to_parquet(logs)
    for extra in ([], ["--stream"]):
        code, err = _cli("fit", logs, "--policy", "softmax", "--offset-column", "prod",
                         "--n-actions", "4", *extra)
        assert code == 2 and "'prod'" in err and "4 numbers" in err and "row 7" in err, err
        assert len(err.splitlines()) == 1
