"""Estimators against their closed forms and scipy's intervals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ipower_cvx import estimate
from ipower_cvx.estimators import WeightMoments


def test_estimates_closed_forms():
    rng = np.random.default_rng(0)
    R = rng.normal(size=200) + 1.0
    w = rng.lognormal(sigma=0.7, size=200)
    est = estimate(R, np.log(w))
    assert est.ips == pytest.approx(np.mean(R * w))
    assert est.snips == pytest.approx(np.sum(R * w) / np.sum(w))
    assert est.ess == pytest.approx(np.sum(w) ** 2 / np.sum(w**2))
    b = np.sum(R * w**2) / np.sum(w**2)
    assert est.cv == pytest.approx(b + np.mean((R - b) * w))
    low, high = stats.t.interval(0.95, df=199, loc=np.mean(R * w), scale=stats.sem(R * w))
    assert (est.ci_low, est.ci_high) == (pytest.approx(low), pytest.approx(high))
    assert est.max_weight == pytest.approx(w.max())


def test_cap_and_logging_policy():
    R = np.array([1.0, 2.0, 3.0, 4.0])
    capped = estimate(R, np.log([1.0, 1.0, 1.0, 100.0]), cap=10.0)
    assert capped.ips == pytest.approx((1 + 2 + 3 + 40) / 4) and capped.max_weight == pytest.approx(10.0)
    logging = estimate(R, np.zeros(4))
    assert logging.ips == logging.snips == pytest.approx(2.5) and logging.ess == pytest.approx(4)


def test_interval_covers_truth_at_its_rate():
    """Across many simulated logs the IPS interval covers the true value about 95% of the time."""
    rng = np.random.default_rng(3)
    # weights 0.5 or 1.5 with equal chance (mean 1); reward mean 0.5 where the weight is 1.5
    truth = 0.5 * (1.5 * 0.5) + 0.5 * (0.5 * 0.0)
    hits = 0
    for _ in range(400):
        w = rng.choice([0.5, 1.5], size=300)
        R = rng.normal(loc=np.where(w > 1, 0.5, 0.0))
        est = estimate(R, np.log(w))
        hits += est.ci_low <= truth <= est.ci_high
    # binomial(400, 0.95) has standard deviation 4.4
    assert abs(hits - 380) < 14


@pytest.mark.parametrize("cap", [None, 3.0])
def test_moments_of_pieces_give_the_estimates_of_the_whole(cap):
    """A log cut into pieces of every size, merged: the same estimates as in one piece, which
    test_estimates_closed_forms holds to the closed forms (large log weights included)."""
    rng = np.random.default_rng(4)
    R = rng.normal(size=500) + 0.5
    log_w = rng.normal(scale=1.5, size=500) + np.where(rng.random(500) < 0.01, 300.0, 0.0)
    counts = rng.integers(1, 4, size=500).astype(float)
    whole = estimate(R, log_w, cap, counts).to_dict()
    cuts = np.sort(rng.choice(np.arange(1, 500), size=12, replace=False))
    pieces = [WeightMoments.of(r, lw, cap, m) for r, lw, m in
              zip(np.split(R, cuts), np.split(log_w, cuts), np.split(counts, cuts))]
    merged = WeightMoments.total(pieces).estimate().to_dict()
    for key, value in whole.items():
        assert merged[key] == pytest.approx(value, rel=1e-10, abs=1e-300, nan_ok=True), key
    # and the closed forms with multiplicities, written out
    w = np.exp(np.minimum(log_w, np.log(cap)) if cap else log_w)
    assert whole["ips"] == pytest.approx(counts @ (R * w) / counts.sum(), rel=1e-12)
    assert whole["mean_weight"] == pytest.approx(counts @ w / counts.sum(), rel=1e-12)
    se = np.sqrt(counts @ (w * (R - whole["snips"])) ** 2) / (counts @ w)
    assert whole["snips_ci_high"] - whole["snips"] == pytest.approx(
        stats.t.ppf(0.975, counts.sum() - 1) * se, rel=1e-9)


@pytest.mark.parametrize("cap", [None, 20.0, 0.5])
def test_the_logging_policys_moments_are_the_weighted_ones_with_weights_one(cap):
    """The logging policy's fast path (no weight vector) gives every estimate the general
    path gives with log weights 0, with and without multiplicities."""
    rng = np.random.default_rng(1)
    values, counts = rng.normal(size=301), rng.integers(1, 4, 301).astype(float)
    for m in (None, counts):
        fast = WeightMoments.of(values, None, cap, m).estimate().to_dict()
        general = WeightMoments.of(values, np.zeros(301), cap, m).estimate().to_dict()
        for key, value in general.items():
            assert fast[key] == pytest.approx(value, rel=1e-13, nan_ok=True), key


def test_the_optimal_baseline_of_weights_that_all_underflowed_is_the_mean_return():
    from ipower_cvx.estimators import optimal_baseline

    returns = np.array([1.0, 2.0, 6.0])
    assert optimal_baseline(returns, np.zeros(3)) == pytest.approx(3.0)
    assert optimal_baseline(returns, np.zeros(3), np.array([1.0, 1.0, 2.0])) == pytest.approx(3.75)
    w = np.array([1.0, 2.0, 0.0])  # and otherwise sum R w^2 / sum w^2
    assert optimal_baseline(returns, w) == pytest.approx((1 + 8) / 5)
