r"""Display advertising in the paper's setting: learn a small modifier of a production bid.

Per impression:

* a context: one of ``n_segments`` buckets (traffic shares q_s), one-hot in ``x_0..x_{S-1}``;
* the production system's baseline bid b0_s: its estimate of the impression's value, off by a
  per-segment calibration error the learner can correct;
* the logging policy's bid modifier: bid = b0_s exp(m), m ~ Normal(theta0 . x, sigma^2), the
  gaussian family on the log-modifier (``action`` = m, ``propensity`` its density);
* an auction against unknown competitors: the highest competing bid h ~ LogNormal(mu_s, tau^2);
  the impression is won when bid > h and then costs h + kappa (bid - h), with kappa = 0.3:
  neither a second-price (kappa = 0) nor a first-price (kappa = 1) rule;
* a sale with probability p_s, worth v_s to the advertiser: ``reward``; the price: ``cost``.

True expected value and cost per impression of a gaussian policy with mean m_s and deviation
sigma are exact up to Gauss-Hermite quadrature over m (64 nodes), with the lognormal's closed
forms inside: P(h < b) = Phi(z), E[h 1{h < b}] = exp(mu + tau^2/2) Phi(z - tau), z = (ln b - mu)/tau.

Regenerate the bundled sample (``data_samples/auction_logs.parquet``) with::

    python -m ipower_cvx.simulators.auction --out data_samples/auction_logs.parquet
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd
from scipy.special import ndtr

from ..errors import ParameterError
from ..logs import write_parquet
from ..policies import GaussianPolicy
from . import ANSWER, CONTEXTS, stream

#: the seed and size of the bundled sample
SAMPLE = {"n_impressions": 20000, "n_segments": 6, "seed": 1612}
#: the price rule: cost = h + KAPPA (bid - h) when won
KAPPA = 0.3
_NODES, _WEIGHTS = np.polynomial.hermite_e.hermegauss(64)  # for E over Normal(0, 1)
_WEIGHTS = _WEIGHTS / _WEIGHTS.sum()


class AuctionSimulator:
    """Bid-modifier learning in a repeated auction with known expected value and cost.

    Parameters
    ----------
    n_segments : int
        Context buckets (one-hot features).
    sigma : float
        Standard deviation of the logging policy's log-modifier.
    seed : int
        Fixes the market (shares, values, conversion rates, competition, calibration errors).
    """

    def __init__(self, n_segments: int = 6, sigma: float = 0.3, seed: int = 0):
        if n_segments < 2:
            raise ParameterError(f"n_segments = {n_segments}: must be >= 2")
        rng = np.random.default_rng(seed)
        self.features = tuple(f"x_{s}" for s in range(n_segments))
        self.shares = rng.dirichlet(np.full(n_segments, 3.0))
        self.conversion = rng.uniform(0.1, 0.4, n_segments)
        self.sale_value = rng.uniform(5.0, 15.0, n_segments)
        expected = self.conversion * self.sale_value
        self.baseline_bid = 0.8 * expected * np.exp(rng.normal(0.0, 0.35, n_segments))
        self.competition_mu = np.log(expected) - 0.2 + rng.normal(0.0, 0.2, n_segments)
        self.competition_tau = 0.5
        self.logging_policy = GaussianPolicy(np.zeros(n_segments), features=self.features,
                                             intercept=False, sigma=sigma)

    # ------------------------------------------------------------------ the truth
    def _segment_means(self, policy: GaussianPolicy) -> tuple[np.ndarray, float]:
        # the closed form is the Gaussian family's
        if policy.family != "gaussian" or tuple(policy.features) != self.features:
            raise ParameterError(f"the auction takes a gaussian policy over {list(self.features)}")
        return policy.predict_mean(np.eye(len(self.features))), float(policy.sigma)

    def _per_segment(self, policy: GaussianPolicy) -> tuple[np.ndarray, np.ndarray]:
        """Expected (value, cost) per impression of each segment."""
        means, sigma = self._segment_means(policy)
        m = means[:, None] + sigma * _NODES[None, :]  # quadrature nodes of the log-modifier
        bid = self.baseline_bid[:, None] * np.exp(m)
        mu, tau = self.competition_mu[:, None], self.competition_tau
        z = (np.log(bid) - mu) / tau
        win = ndtr(z)
        paid_h = np.exp(mu + tau ** 2 / 2) * ndtr(z - tau)  # E[h 1{h < bid}]
        cost = (1 - KAPPA) * paid_h + KAPPA * bid * win
        value = win * (self.conversion * self.sale_value)[:, None]
        return value @ _WEIGHTS, cost @ _WEIGHTS

    def true_value(self, policy: GaussianPolicy) -> float:
        """Expected sale value per impression."""
        return float(self.shares @ self._per_segment(policy)[0])

    def true_cost(self, policy: GaussianPolicy) -> float:
        """Expected price paid per impression."""
        return float(self.shares @ self._per_segment(policy)[1])

    # ------------------------------------------------------------------ logs
    def sample(self, n_impressions: int, seed: int, policy: GaussianPolicy | None = None
               ) -> pd.DataFrame:
        """Logged impressions in the schema (one row each: a bandit log)."""
        policy = self.logging_policy if policy is None else policy
        self._segment_means(policy)
        rng = np.random.default_rng(seed)
        segment = rng.choice(len(self.features), size=n_impressions, p=self.shares)
        X = np.eye(len(self.features))[segment]
        modifier, logp = policy.sample(X, rng)
        frame = pd.DataFrame(X, columns=list(self.features))
        frame["action"] = modifier
        frame["propensity"] = np.exp(logp)
        frame["reward"], frame["cost"] = self.outcomes(X, modifier, rng)
        return frame

    def contexts_sample(self, n_impressions: int, seed: int) -> pd.DataFrame:
        """``n_impressions`` fresh impressions (their one-hot segments), to bid on; drawn from
        the seed's own stream (:func:`~ipower_cvx.simulators.stream`)."""
        segment = stream(seed, CONTEXTS).choice(len(self.features), size=n_impressions,
                                                p=self.shares)
        return pd.DataFrame(np.eye(len(self.features))[segment], columns=list(self.features))

    def answer(self, decisions: pd.DataFrame, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(sale value, price paid) of ``decisions`` (the segments' columns and ``action``,
        as ``act`` writes them), drawn from the seed's own stream: independent of ``act``'s."""
        X = decisions[list(self.features)].to_numpy(dtype=np.float64)
        return self.outcomes(X, decisions["action"].to_numpy(dtype=np.float64),
                             stream(seed, ANSWER))

    def outcomes(self, X: np.ndarray, modifier: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(sale value, price paid) of bidding ``modifier`` on impressions ``X``."""
        segment = np.argmax(X, axis=1)
        bid = self.baseline_bid[segment] * np.exp(modifier)
        competitor = np.exp(self.competition_mu[segment]
                            + self.competition_tau * rng.normal(size=len(X)))
        won = bid > competitor
        sale = won & (rng.random(len(X)) < self.conversion[segment])
        return (np.where(sale, self.sale_value[segment], 0.0),
                np.where(won, competitor + KAPPA * (bid - competitor), 0.0))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Write the bundled auction sample.")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    sim = AuctionSimulator(SAMPLE["n_segments"], seed=SAMPLE["seed"])
    frame = sim.sample(SAMPLE["n_impressions"], seed=SAMPLE["seed"] + 1)
    write_parquet(frame, args.out)
    print(f"{len(frame)} impressions written to {args.out}; logging policy: true value "
          f"{sim.true_value(sim.logging_policy):.4f}, true cost {sim.true_cost(sim.logging_policy):.4f}")


if __name__ == "__main__":
    main()
