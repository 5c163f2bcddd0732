"""The lognormal family (issue 35, item 3): positive actions, log a ~ Normal(theta . x, sigma^2),
the logged propensity the density in the action's own units. Checked against scipy's lognormal,
against the Gaussian fit on log a (the same importance weights), and as act deploys it."""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from ipower_cvx import IPower, LoggedData, Policy, cli
from ipower_cvx.policies import LognormalPolicy


def _log(n=3000, seed=0) -> pd.DataFrame:
    """Bids logged by a lognormal policy (log-mean 0.3 x_0, sd 0.5); the reward peaks where
    the log-bid is 0.5 x_1."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    log_bid = 0.3 * x[:, 0] + 0.5 * rng.normal(size=n)
    bid = np.exp(log_bid)
    return pd.DataFrame({"x_0": x[:, 0], "x_1": x[:, 1], "action": bid,
                         "propensity": stats.lognorm.pdf(bid, s=0.5, scale=np.exp(0.3 * x[:, 0])),
                         "reward": np.exp(-(log_bid - 0.5 * x[:, 1]) ** 2)})


def _cli(*argv) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main([str(a) for a in argv])
    return code, err.getvalue()


@pytest.mark.parametrize("learn_sigma", [False, True])
def test_the_density_is_scipys_lognormal(learn_sigma):
    rng = np.random.default_rng(1)
    policy = LognormalPolicy(rng.normal(size=3), features=["x_0", "x_1"], sigma=0.7,
                             learn_sigma=learn_sigma)
    X = rng.normal(size=(50, 2))
    phi = policy.design(X)
    a = rng.lognormal(size=50)
    expected = stats.lognorm.logpdf(a, s=0.7, scale=np.exp(phi @ policy.theta))
    np.testing.assert_allclose(policy.log_prob(phi, a), expected, rtol=1e-12)
    # the gradient in the family's parameters, against a central finite difference
    params, h = policy.params, 1e-6
    grad = policy.grad_log_prob(phi, a)
    for j in range(params.size):
        step = np.zeros_like(params)
        step[j] = h
        fd = (policy.with_params(params + step).log_prob(phi, a)
              - policy.with_params(params - step).log_prob(phi, a)) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-6, atol=1e-8)
    # the CVXPY expression holds the same values (the Jacobian included)
    import cvxpy as cp

    theta = cp.Variable(params.size)
    theta.value = params
    np.testing.assert_allclose(policy.log_prob_expr(theta, phi, a).value, expected, rtol=1e-9)
    w = rng.random(50)
    assert policy.weighted_log_prob_expr(theta, phi, a, w).value == pytest.approx(
        float(w @ expected), rel=1e-9)


@pytest.mark.parametrize("strategy", ["exact", "model"])
@pytest.mark.parametrize("sigma", [None, 0.5])
def test_a_lognormal_fit_is_the_gaussian_fit_on_log_actions(strategy, sigma):
    """pi(a) / pi_0(a) = N(log a) / N_0(log a): the weights of the Gaussian on log a, with the
    propensities of log a (p x a). The two fits are one, iterate by iterate."""
    frame = _log()
    kwargs = dict(iterations=3, strategy=strategy, sigma=sigma)
    lognormal = IPower("lognormal", **kwargs).fit(frame)
    gaussian = IPower("gaussian", **kwargs).fit(
        frame.assign(action=np.log(frame["action"]),
                     propensity=frame["propensity"] * frame["action"]))
    np.testing.assert_allclose(lognormal.path_, gaussian.path_, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(lognormal.history_["ips"], gaussian.history_["ips"], rtol=1e-9)
    assert lognormal.history_["ips"].iloc[-1] > lognormal.history_["ips"].iloc[0]


def test_act_draws_positive_bids_from_the_policy(tmp_path):
    """An intercept-only policy: act's bids are positive, their logs' mean and sd within 4
    standard errors of theta and sigma, each propensity scipy's density of its bid."""
    policy = LognormalPolicy(np.array([0.0, -0.4]), features=["x_0"], sigma=0.6)
    policy.save(tmp_path / "p.json")
    contexts = pd.DataFrame({"x_0": np.zeros(20000)})
    contexts.to_parquet(tmp_path / "c.parquet")
    code, err = _cli("act", tmp_path / "p.json", tmp_path / "c.parquet", "--out",
                     tmp_path / "d.parquet", "--seed", 3)
    assert code == 0, err
    d = pd.read_parquet(tmp_path / "d.parquet")
    assert (d["action"] > 0).all()
    log_bid = np.log(d["action"])
    n = len(d)
    assert abs(log_bid.mean() - (-0.4)) < 4 * 0.6 / np.sqrt(n)
    assert abs(log_bid.std() - 0.6) < 4 * 0.6 / np.sqrt(2 * n)
    np.testing.assert_allclose(d["propensity"], stats.lognorm.pdf(d["action"], s=0.6,
                                                                  scale=np.exp(-0.4)),
                               rtol=1e-10)
    assert isinstance(Policy.load(tmp_path / "p.json"), LognormalPolicy)


def test_the_command_line_fits_it_and_refuses_a_bid_that_is_not_positive(tmp_path):
    frame = _log(1000)
    frame.to_parquet(tmp_path / "bids.parquet")
    memory, streamed = (_cli("fit", tmp_path / "bids.parquet", "--policy", "lognormal",
                             "--iterations", 2, "--sigma", 0.5, "--out", tmp_path / f"{name}.json",
                             *extra)
                        for name, extra in (("m", []), ("s", ["--stream", "--batch-rows", 300])))
    assert memory[0] == 0 and streamed[0] == 0, (memory, streamed)
    a, b = (Policy.load(tmp_path / f"{name}.json") for name in ("m", "s"))
    np.testing.assert_allclose(a.params, b.params, rtol=0, atol=1e-9)
    frame.loc[7, "action"] = 0.0
    frame.to_parquet(tmp_path / "zero.parquet")
    for extra in ([], ["--stream"]):
        code, err = _cli("fit", tmp_path / "zero.parquet", "--policy", "lognormal", *extra)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "column 'action': must be > 0 for a lognormal policy" in err
    data = LoggedData.from_frame(_log(200))
    with pytest.raises(Exception, match="not a setting of the lognormal family"):
        IPower("lognormal", n_actions=3).fit(data)
