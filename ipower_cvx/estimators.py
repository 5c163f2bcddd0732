r"""Off-policy estimates of a policy's expected return from logged rollouts.

With returns :math:`R_i` and importance weights :math:`w_i` (capped or not):

.. math::

    \mathrm{IPS} = \frac1N \sum_i R_i w_i, \qquad
    \mathrm{SNIPS} = \frac{\sum_i R_i w_i}{\sum_i w_i}, \qquad
    \mathrm{CV} = b^* + \frac1N \sum_i (R_i - b^*) w_i, \qquad
    \mathrm{ESS} = \frac{(\sum_i w_i)^2}{\sum_i w_i^2}

with :math:`b^* = \sum_i R_i w_i^2 / \sum_i w_i^2` (see :func:`ipower_cvx.bounds.optimal_baseline`).

Confidence intervals (95%) treat the rollouts as independent draws:

* IPS is the mean of the terms :math:`y_i = R_i w_i`: Student-t interval ``mean +- t_{N-1} sd(y)/sqrt(N)``;
* SNIPS is a ratio of means: the delta method gives the standard error
  :math:`\sqrt{\sum_i w_i^2 (R_i - \mathrm{SNIPS})^2} / \sum_i w_i`, with the same t quantile.

Without a cap, IPS and CV are unbiased and the IPS interval is asymptotically exact; with a cap
all three are biased towards the logging policy, and the intervals describe the capped estimator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

from .bounds import importance_weights, optimal_baseline

#: coverage of the reported confidence intervals
LEVEL = 0.95


@dataclass(frozen=True)
class Estimate:
    """Off-policy estimates of one policy's expected return on one log."""

    ips: float
    snips: float
    cv: float
    baseline: float
    ess: float
    max_weight: float
    ci_low: float
    ci_high: float
    snips_ci_low: float
    snips_ci_high: float
    n_rollouts: int

    def to_dict(self) -> dict:
        return asdict(self)


def effective_sample_size(weights: np.ndarray, counts: np.ndarray | None = None) -> float:
    """(sum w)^2 / sum w^2: N for equal weights, 1 when one weight dominates.

    ``counts`` repeats weight i ``counts[i]`` times (merged identical rows).
    """
    w = weights / weights.max()
    m = np.ones_like(w) if counts is None else counts
    return float((m @ w) ** 2 / (m @ (w * w)))


def _t_quantile(n: int) -> float:
    return float(stats.t.ppf(0.5 + LEVEL / 2, df=n - 1)) if n > 1 else float("nan")


def estimate(returns: np.ndarray, log_weights: np.ndarray, cap: float | None = None,
             counts: np.ndarray | None = None) -> Estimate:
    """Every estimate of :mod:`ipower_cvx.estimators` for one policy.

    Parameters
    ----------
    returns : ndarray (n_rollouts,)
        R_i.
    log_weights : ndarray (n_rollouts,)
        l_i(theta) - l_0i, the log of the uncapped importance weights (zeros for the logging policy).
    cap : float or None
        Cap on the weights.
    counts : ndarray (n_rollouts,), optional
        Multiplicity of each rollout (identical rows merged); every sum counts rollout i
        ``counts[i]`` times, so the estimates equal those on the unmerged log.
    """
    m = np.ones_like(returns) if counts is None else np.asarray(counts, dtype=np.float64)
    n = int(round(m.sum()))
    w = importance_weights(log_weights, cap)
    terms = returns * w
    ips = float(m @ terms / n)
    snips = float(m @ terms / (m @ w))
    b = optimal_baseline(returns, w, m)
    q = _t_quantile(n)
    se_ips = (float(np.sqrt(m @ (terms - ips) ** 2 / (n - 1)) / np.sqrt(n)) if n > 1
              else float("nan"))
    se_snips = float(np.sqrt(m @ (w * (returns - snips)) ** 2) / (m @ w))
    return Estimate(ips=ips, snips=snips, cv=float(b + m @ ((returns - b) * w) / n), baseline=b,
                    ess=effective_sample_size(w, m), max_weight=float(w.max()),
                    ci_low=ips - q * se_ips, ci_high=ips + q * se_ips,
                    snips_ci_low=snips - q * se_snips, snips_ci_high=snips + q * se_snips,
                    n_rollouts=n)
