r"""Off-policy estimates of a policy's expected return from logged rollouts.

With returns :math:`R_i` and importance weights :math:`w_i` (capped or not):

.. math::

    \mathrm{IPS} = \frac1N \sum_i R_i w_i, \qquad
    \mathrm{SNIPS} = \frac{\sum_i R_i w_i}{\sum_i w_i}, \qquad
    \mathrm{CV} = b^* + \frac1N \sum_i (R_i - b^*) w_i, \qquad
    \mathrm{ESS} = \frac{(\sum_i w_i)^2}{\sum_i w_i^2}

with :math:`w_i = \min(e^{l_i(\theta) - l_{0i}}, \mathrm{cap})` (:func:`importance_weights`) and
:math:`b^* = \sum_i R_i w_i^2 / \sum_i w_i^2` (:func:`optimal_baseline`). Every estimate follows
from a few moments of the weights (:class:`WeightMoments`), which add up piece by piece: a
streamed log is estimated without holding one float per rollout.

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

from .errors import LogValidationError

#: rows per block of :meth:`WeightMoments.of`: a block's temporaries stay in cache
_BLOCK = 1 << 16
# exp() overflows float64 above this; weights that large mean the estimator is meaningless anyway
_MAX_LOG_WEIGHT = 700.0


def capped_log_weights(log_weights: np.ndarray, cap: float | None) -> np.ndarray:
    """log w_i = min(log_weights_i, log cap).

    Raises a :class:`LogValidationError` when an uncapped weight would overflow float64.
    """
    if cap is not None:
        return np.minimum(log_weights, np.log(cap))
    if log_weights.max(initial=-np.inf) > _MAX_LOG_WEIGHT:  # one reduction decides
        too_big = log_weights > _MAX_LOG_WEIGHT
        i = int(np.argmax(too_big))
        raise LogValidationError(
            "propensity", f"an importance weight exceeds exp({_MAX_LOG_WEIGHT:.0f}) "
            f"(log weight {log_weights[i]:.1f} at rollout {i}): set a cap", int(too_big.sum()), i)
    return log_weights


def importance_weights(log_weights: np.ndarray, cap: float | None) -> np.ndarray:
    """w_i = min(exp(log_weights_i), cap), computed without overflow when capped (see
    :func:`capped_log_weights`)."""
    return np.exp(capped_log_weights(log_weights, cap))


def optimal_baseline(returns: np.ndarray, weights: np.ndarray,
                     counts: np.ndarray | None = None) -> float:
    """b* = sum_i R_i w_i^2 / sum_i w_i^2, the minimiser of the second moment of (R - b) w.

    It is the mean return when every weight is 1. ``counts`` repeats rollout i ``counts[i]`` times.
    """
    top = float(weights.max())
    if not top > 0:  # every weight underflowed to 0: any b gives (R - b) w = 0; take the
        w2 = np.ones_like(returns)  # mean return, as for weights all alike
    else:
        w2 = (weights / top) ** 2  # scale-free, so no overflow
    if counts is not None:
        w2 = w2 * counts
    return float(returns @ w2 / w2.sum())


#: coverage of the reported confidence intervals
LEVEL = 0.95
#: the cap of the estimates that must be unbiased (held out, a budget's cost): none in effect,
#: finite only so that a weight of e^700 does not overflow
UNCAPPED = 1e300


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
    #: (1/N) sum_i w_i: 1 in expectation without a cap
    mean_weight: float = float("nan")
    #: sample standard deviations of the terms R_i w_i and of the weights w_i (for bounds)
    y_sd: float = float("nan")
    w_sd: float = float("nan")
    #: the doubly robust estimate and its interval, when a reward model was given (see
    #: :func:`ipower_cvx.objectives.doubly_robust`)
    dr: float = float("nan")
    dr_ci_low: float = float("nan")
    dr_ci_high: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)


def _t_quantile(n: int) -> float:
    from scipy.special import stdtrit  # Student's t quantile; scipy.stats loads for a second

    return float(stdtrit(n - 1, 0.5 + LEVEL / 2)) if n > 1 else float("nan")


@dataclass(frozen=True)
class WeightMoments:
    r"""Sufficient statistics of one policy's (capped) importance weights w_i and the values
    R_i (returns or costs) on a log, from which every estimate of :func:`estimate` follows.

    They are computed piece by piece (:meth:`of`) and added (:meth:`merge`), so a log streamed
    in batches or spread over Dask workers needs no vector of its length on the driver. Sums
    are kept relative to ``top``, the largest log weight (no overflow for weights up to
    e^700), and the second moments as centred sums merged by Chan's formula (no cancellation):

    * n = sum m_i, s_w = sum m_i w_i, s_w2 = sum m_i w_i^2 (m_i the multiplicities);
    * y_i = R_i w_i: its mean and sum m_i (y_i - mean)^2;
    * R under the weights m_i w_i^2: its mean (b*) and sum m_i w_i^2 (R_i - b*)^2.
    """

    n: float
    top: float
    s_w: float
    s_w2: float
    y_mean: float
    y_m2: float
    r_mean: float
    r_m2: float

    @classmethod
    def of(cls, values: np.ndarray, log_weights: np.ndarray | None, cap: float | None = None,
           counts: np.ndarray | None = None) -> WeightMoments:
        """The moments of one piece (arrays of the piece's rollouts); ``log_weights`` None is
        the logging policy (every weight min(1, cap))."""
        if values.size > _BLOCK:  # block by block, merged: each block's temporaries stay in cache
            if log_weights is not None and cap is None:
                capped_log_weights(log_weights, None)  # an error names the rollout among all
            return cls.total(cls.of(values[i:i + _BLOCK],
                                    None if log_weights is None else log_weights[i:i + _BLOCK],
                                    cap, None if counts is None else counts[i:i + _BLOCK])
                             for i in range(0, values.size, _BLOCK))
        if log_weights is None:
            return cls._uniform(values, cap, counts)
        lw = capped_log_weights(log_weights, cap)
        top = float(lw.max())
        if not np.isfinite(top):  # every weight 0 (a greedy policy that takes no logged action)
            top = 0.0
        w = lw - top if lw is log_weights else np.subtract(lw, top, out=lw)  # theirs, or ours
        np.exp(w, out=w)
        # with m the multiplicities (without counts, plain sums: no vector of ones) and
        # y = R w: s_w = m.w, s_w2 = (m w).w, sum m y = (m w).R, sum m w^2 R = (m w).y
        n = float(values.size if counts is None else np.sum(counts))
        y = values * w
        mw = w if counts is None else counts * w
        s_w, s_w2 = float(mw.sum()), float(mw @ w)
        y_mean = float(mw @ values) / n
        r_mean = float(mw @ y) / s_w2 if s_w2 > 0 else 0.0
        y -= y_mean
        dr = values - r_mean
        dr *= w  # w (R - b*)
        if counts is None:
            return cls(n=n, top=top, s_w=s_w, s_w2=s_w2, y_mean=y_mean, y_m2=float(y @ y),
                       r_mean=r_mean, r_m2=float(dr @ dr))
        # sum m (y - mean)^2 and sum m w^2 (R - b*)^2, with m w's memory for the products
        y_m2 = float(np.multiply(counts, y, out=mw) @ y)
        return cls(n=n, top=top, s_w=s_w, s_w2=s_w2, y_mean=y_mean, y_m2=y_m2, r_mean=r_mean,
                   r_m2=float(np.multiply(counts, dr, out=mw) @ dr))

    @classmethod
    def _uniform(cls, values: np.ndarray, cap: float | None, counts: np.ndarray | None
                 ) -> WeightMoments:
        """The moments when every weight is the same (relative weights all 1): plain sums,
        without a vector of weights."""
        top = min(0.0, float(np.log(cap))) if cap is not None else 0.0
        n = float(values.size if counts is None else np.sum(counts))
        total = float(values.sum() if counts is None else counts @ values)
        mean = total / n
        centred = values - mean
        m2 = float(centred @ centred if counts is None else (counts * centred) @ centred)
        return cls(n=n, top=top, s_w=n, s_w2=n, y_mean=mean, y_m2=m2, r_mean=mean, r_m2=m2)

    def _at(self, top: float) -> WeightMoments:
        """The same moments relative to a larger ``top``."""
        f = float(np.exp(self.top - top))
        return WeightMoments(n=self.n, top=top, s_w=self.s_w * f, s_w2=self.s_w2 * f * f,
                             y_mean=self.y_mean * f, y_m2=self.y_m2 * f * f, r_mean=self.r_mean,
                             r_m2=self.r_m2 * f * f)

    def merge(self, other: WeightMoments) -> WeightMoments:
        """The moments of both pieces together."""
        top = max(self.top, other.top)
        a, b = self._at(top), other._at(top)
        n = a.n + b.n
        dy = b.y_mean - a.y_mean
        s_w2 = a.s_w2 + b.s_w2
        dr = b.r_mean - a.r_mean
        if s_w2 == 0:
            dr, s_w2_share = 0.0, 0.0
        else:
            s_w2_share = b.s_w2 / s_w2
        return WeightMoments(
            n=n, top=top, s_w=a.s_w + b.s_w, s_w2=s_w2,
            y_mean=a.y_mean + dy * b.n / n, y_m2=a.y_m2 + b.y_m2 + dy * dy * a.n * b.n / n,
            r_mean=a.r_mean + dr * s_w2_share,
            r_m2=a.r_m2 + b.r_m2 + dr * dr * a.s_w2 * s_w2_share)

    @staticmethod
    def total(pieces) -> WeightMoments:
        pieces = list(pieces)
        out = pieces[0]
        for piece in pieces[1:]:
            out = out.merge(piece)
        return out

    def estimate(self) -> Estimate:
        """Every estimate of :func:`estimate`, from the moments alone."""
        n, scale = int(round(self.n)), float(np.exp(self.top))
        ips = self.y_mean * scale
        if self.s_w == 0:  # no weight at all: IPS is 0, the ratios are undefined
            nan = float("nan")
            return Estimate(ips=ips, snips=nan, cv=nan, baseline=nan, ess=0.0, max_weight=0.0,
                            ci_low=ips, ci_high=ips, snips_ci_low=nan, snips_ci_high=nan,
                            n_rollouts=n, mean_weight=0.0, y_sd=0.0, w_sd=0.0)
        snips = self.y_mean * self.n / self.s_w
        b = self.r_mean
        q = _t_quantile(n)
        se_ips = float(np.sqrt(self.y_m2 / (n - 1)) * scale / np.sqrt(n)) if n > 1 else float("nan")
        # sum m w^2 (R - snips)^2 = r_m2 + s_w2 (b* - snips)^2
        se_snips = float(np.sqrt(self.r_m2 + self.s_w2 * (b - snips) ** 2) / self.s_w)
        mean_weight = self.s_w * scale / self.n
        y_sd = w_sd = float("nan")
        if n > 1:
            y_sd = float(np.sqrt(self.y_m2 / (n - 1))) * scale
            w_sd = float(np.sqrt(max(self.s_w2 - self.s_w ** 2 / self.n, 0.0) / (n - 1))) * scale
        return Estimate(ips=ips, snips=snips, cv=float(b + ips - b * mean_weight), baseline=b,
                        ess=self.s_w ** 2 / self.s_w2, max_weight=scale,
                        ci_low=ips - q * se_ips, ci_high=ips + q * se_ips,
                        snips_ci_low=snips - q * se_snips, snips_ci_high=snips + q * se_snips,
                        n_rollouts=n, mean_weight=mean_weight, y_sd=y_sd, w_sd=w_sd)


def estimate(returns: np.ndarray, log_weights: np.ndarray, cap: float | None = None,
             counts: np.ndarray | None = None) -> Estimate:
    """Every estimate of :mod:`ipower_cvx.estimates` for one policy.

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
    return WeightMoments.of(np.asarray(returns, dtype=np.float64),
                            np.asarray(log_weights, dtype=np.float64), cap, counts).estimate()
