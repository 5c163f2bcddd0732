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

Regenerate the bundled samples (``data_samples/auction_logs.parquet``, and the production
bidder's ``data_samples/production_logs.parquet``, see :class:`ProductionBidder`) with::

    python -m ipower_cvx.simulators.auction --out data_samples/auction_logs.parquet
    python -m ipower_cvx.simulators.auction --production --out data_samples/production_logs.parquet \\
        --contexts data_samples/production_contexts.parquet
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


class ProductionBidder:
    """The paper's production setting: a production bidder whose bids are misplaced, and a
    modifier of its bids learned from its own logs.

    Per impression, with contexts x ~ Normal(0, I) in ``x_0..x_{d-1}``:

    * the impression's expected sale value V(x) = exp(v0 + v . x) (a sale with probability
      :data:`CONVERSION`, worth V(x) / CONVERSION);
    * the production's bid b0(x) = 0.8 V(x) exp(g . x): its value estimate, misplaced by a
      tilt g the learner can undo; ``log_b0`` is logged, the offset of the modifier's fit;
    * the logged bid b = b0(x) exp(sigma eps), eps ~ Normal(0, 1): the lognormal family with
      ``log_b0`` as its offset at theta = 0 (``action`` = b, ``propensity`` its density);
    * the auction of :class:`AuctionSimulator`: the highest competing bid h ~ LogNormal(mu(x),
      tau^2), mu(x) = ln V(x) - 0.2 + c . x, the price h + KAPPA (b - h) when won.

    Given a context and a bid, the expected value V(x) Phi(z) and price (1 - KAPPA)
    exp(mu + tau^2/2) Phi(z - tau) + KAPPA b Phi(z), z = (ln b - mu) / tau, are closed forms;
    a lognormal policy's, over its eps, are 64-node Gauss-Hermite sums of them, per context.
    """

    def __init__(self, n_features: int = 4, sigma: float = 0.3, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.features = tuple(f"x_{j}" for j in range(n_features))
        self.sigma = float(sigma)
        self.value_level, self.value_tilt = np.log(2.0), rng.normal(0.0, 0.3, n_features)
        self.misplacement = rng.normal(0.0, 0.3, n_features)
        self.competition_tilt = rng.normal(0.0, 0.2, n_features)
        self.competition_tau = 0.5

    def _value(self, X: np.ndarray) -> np.ndarray:
        return np.exp(self.value_level + X @ self.value_tilt)

    def log_production_bid(self, X: np.ndarray) -> np.ndarray:
        return np.log(0.8 * self._value(X)) + X @ self.misplacement

    def _competition_mu(self, X: np.ndarray) -> np.ndarray:
        """mu(x), the log-location of the highest competing bid."""
        return np.log(self._value(X)) - 0.2 + X @ self.competition_tilt

    def expected(self, X: np.ndarray, bid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Expected (sale value, price) of bidding ``bid`` (broadcast against the rows of
        ``X``, one column per bid) on impressions ``X``."""
        value, mu = self._value(X), self._competition_mu(X)
        if np.ndim(bid) == 2:
            value, mu = value[:, None], mu[:, None]
        tau = self.competition_tau
        z = (np.log(bid) - mu) / tau
        win = ndtr(z)
        price = (1 - KAPPA) * np.exp(mu + tau ** 2 / 2) * ndtr(z - tau) + KAPPA * bid * win
        return value * win, price

    def contexts(self, n: int, seed: int) -> pd.DataFrame:
        """``n`` impressions' contexts and production log-bids."""
        X = np.random.default_rng(seed).normal(size=(n, len(self.features)))
        frame = pd.DataFrame(X, columns=list(self.features))
        frame["log_b0"] = self.log_production_bid(X)
        return frame

    def truth(self, policy, contexts: pd.DataFrame) -> tuple[float, float]:
        """Expected (value, cost) per impression of a lognormal ``policy`` (over the features
        and ``log_b0``, its offset) on ``contexts``, exact up to the quadrature."""
        X = contexts[list(policy.features)].to_numpy()
        log_mean = np.log(policy.predict_mean(X)) - policy.sigma ** 2 / 2
        return self._lognormal_truth(contexts, log_mean, policy.sigma)

    def production_truth(self, contexts: pd.DataFrame) -> tuple[float, float]:
        """The logging policy's (value, cost) per impression: b0 exp(sigma eps)."""
        return self._lognormal_truth(contexts, contexts["log_b0"].to_numpy(), self.sigma)

    def _lognormal_truth(self, contexts: pd.DataFrame, log_mean: np.ndarray, sigma: float
                         ) -> tuple[float, float]:
        """Mean (value, price) of bids exp(log_mean + sigma eps) over eps (Gauss-Hermite)
        and over ``contexts``."""
        bids = np.exp(log_mean[:, None] + sigma * _NODES[None, :])
        value, price = self.expected(contexts[list(self.features)].to_numpy(), bids)
        return float(np.mean(value @ _WEIGHTS)), float(np.mean(price @ _WEIGHTS))

    def sample(self, n: int, seed: int) -> pd.DataFrame:
        """The production's logs: one row per impression, in the schema, with ``log_b0``."""
        rng = np.random.default_rng(seed)
        frame = self.contexts(n, int(rng.integers(2 ** 63)))
        X = frame[list(self.features)].to_numpy()
        log_b0 = frame["log_b0"].to_numpy()
        eps = rng.normal(size=n)
        bid = np.exp(log_b0 + self.sigma * eps)
        value = self._value(X)
        competitor = np.exp(self._competition_mu(X) + self.competition_tau * rng.normal(size=n))
        won = bid > competitor
        sale = won & (rng.random(n) < CONVERSION)
        frame["action"] = bid
        # the density of the bid in its own units: Normal(log b0, sigma^2) at log b over b
        frame["propensity"] = (np.exp(-eps ** 2 / 2) / (np.sqrt(2 * np.pi) * self.sigma * bid))
        frame["reward"] = np.where(sale, value / CONVERSION, 0.0)
        frame["cost"] = np.where(won, competitor + KAPPA * (bid - competitor), 0.0)
        return frame


#: the production bidder's chance that a won impression sells
CONVERSION = 0.2


#: the seed and size of the bundled production sample (``data_samples/production_logs.parquet``)
PRODUCTION_SAMPLE = {"n_impressions": 10000, "contexts": 1000, "seed": 35}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Write a bundled auction sample.")
    parser.add_argument("--out", required=True)
    parser.add_argument("--production", action="store_true", help="the production bidder's "
                        "logs (ProductionBidder), not the segments' auction")
    parser.add_argument("--contexts", help="--production: also write fresh impressions to bid "
                        "on here (their features and log_b0)")
    args = parser.parse_args(argv)
    if args.production:
        world = ProductionBidder(seed=PRODUCTION_SAMPLE["seed"])
        frame = world.sample(PRODUCTION_SAMPLE["n_impressions"], seed=PRODUCTION_SAMPLE["seed"])
        write_parquet(frame, args.out)
        if args.contexts:
            write_parquet(world.contexts(PRODUCTION_SAMPLE["contexts"], seed=1), args.contexts)
        value, cost = world.production_truth(world.contexts(200_000, seed=0))
        print(f"{len(frame)} impressions written to {args.out}; production: true value "
              f"{value:.4f}, true cost {cost:.4f} per impression")
        return
    sim = AuctionSimulator(SAMPLE["n_segments"], seed=SAMPLE["seed"])
    frame = sim.sample(SAMPLE["n_impressions"], seed=SAMPLE["seed"] + 1)
    write_parquet(frame, args.out)
    print(f"{len(frame)} impressions written to {args.out}; logging policy: true value "
          f"{sim.true_value(sim.logging_policy):.4f}, true cost {sim.true_cost(sim.logging_policy):.4f}")


if __name__ == "__main__":
    main()
