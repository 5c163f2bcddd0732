"""A contextual bandit that knows the true value of every policy, for samples and tests.

Contexts are drawn uniformly from a finite population of ``n_contexts`` feature vectors (fixed by
the seed), so a policy's true expected reward is an exact finite sum, not a Monte-Carlo guess:

* discrete actions (``softmax``, or ``logistic`` with two actions): the reward of action k in
  context x is Bernoulli(sigmoid(beta_k . x + alpha_k)), and
  V(pi) = mean_x sum_k pi(k | x) sigmoid(beta_k . x + alpha_k);
* continuous actions (``gaussian``): the reward is exp(-(a - gamma . x)^2 / (2 h^2)) plus
  Normal(0, noise^2) noise (so it can be negative), and for a ~ Normal(m, s^2)
  V(pi) = mean_x h / sqrt(h^2 + s^2) exp(-(m(x) - gamma . x)^2 / (2 (h^2 + s^2))).

The logging policy is of the same family, mildly informed about the best action. With
``n_segments`` L, every context also has a categorical ``segment`` (one of L city names, fixed
by the seed) that shifts each action's logit by delta_{k, segment}; the logging policy does not
read it, a policy fitted with ``--categorical segment`` can.

Regenerate the bundled samples (``data_samples/bandit_logs.parquet``, and the one with the
categorical column) with::

    python -m ipower_cvx.simulators.bandit --out data_samples/bandit_logs.parquet
    python -m ipower_cvx.simulators.bandit --segments 8 --out data_samples/bandit_segments.parquet
"""

from __future__ import annotations

import argparse
from typing import Any, cast

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..features import Features
from ..logs import write_parquet
from ..policies import GaussianPolicy, LogisticPolicy, Policy, SoftmaxPolicy, discrete
from . import ANSWER, CONTEXTS, stream

#: the seed and sizes of the bundled sample
SAMPLE: dict[str, Any] = {"family": "softmax", "n_rounds": 3000, "n_features": 4,
                          "n_actions": 5, "n_contexts": 200, "seed": 20161229}
#: the segments' names (``n_segments`` of them)
CITIES = ("Amsterdam", "Berlin", "Cairo", "Delhi", "Lagos", "Lima", "Oslo", "Paris", "Quito",
          "Seoul", "Tokyo", "Zurich")


class BanditSimulator:
    """A contextual bandit with known expected rewards.

    Parameters
    ----------
    family : {"softmax", "logistic", "gaussian"}
    n_features : int
    n_actions : int
        Discrete families only (logistic has 2).
    n_contexts : int
        Size of the context population.
    seed : int
        Fixes the contexts, the reward model and the logging policy.
    noise : float
        Gaussian family: standard deviation of the reward noise.
    n_segments : int
        Discrete families: the levels of the categorical ``segment`` column (0: none).
    """

    def __init__(self, family: str = "softmax", n_features: int = 4, n_actions: int = 5,
                 n_contexts: int = 200, seed: int = 0, noise: float = 0.1,
                 n_segments: int = 0):
        if family not in ("softmax", "logistic", "gaussian"):
            raise ParameterError(f"family = {family!r}: must be softmax, logistic or gaussian")
        if not 0 <= n_segments <= len(CITIES) or (n_segments and family == "gaussian"):
            raise ParameterError(f"n_segments = {n_segments}: 0 to {len(CITIES)}, discrete "
                                 "families only")
        rng = np.random.default_rng(seed)
        self.family = family
        self.n_actions = 2 if family == "logistic" else int(n_actions)
        self.features = tuple(f"x_{j}" for j in range(n_features))
        self.contexts = rng.normal(size=(n_contexts, n_features))
        self.noise = float(noise)
        if family == "gaussian":
            self.gamma = rng.normal(size=n_features)
            self.width = 1.0
            theta0 = np.append(0.3 * self.gamma + 0.2 * rng.normal(size=n_features), 0.0)
            self.logging_policy: Policy = GaussianPolicy(theta0, features=self.features, sigma=1.0)
        else:
            k = self.n_actions
            self.beta = rng.normal(size=(k, n_features))
            self.alpha = rng.normal(scale=0.5, size=k) - 1.0
            theta0 = 0.3 * np.column_stack([self.beta, self.alpha]) + 0.3 * rng.normal(size=(k, n_features + 1))
            if family == "logistic":
                self.logging_policy = LogisticPolicy(theta0[1] - theta0[0], features=self.features)
            else:
                self.logging_policy = SoftmaxPolicy(theta0, features=self.features, n_actions=k)
        # drawn after everything else, so that a world without segments is the same as before
        self.segments = (np.asarray(CITIES[:n_segments])[rng.integers(0, n_segments, n_contexts)]
                         if n_segments else None)
        self.delta = (2.0 * rng.normal(size=(n_segments, self.n_actions)) if n_segments
                      else None)

    def mean_rewards(self, X: np.ndarray, segments: np.ndarray | None = None) -> np.ndarray:
        """Discrete families: expected reward of each action, shape (n, n_actions), in
        contexts ``X`` of these ``segments`` (names; with n_segments)."""
        logits = X @ self.beta.T + self.alpha
        if self.delta is not None:
            if segments is None:
                raise ParameterError("this world has segments: give each context's")
            logits = logits + self.delta[np.searchsorted(CITIES, segments)]
        return 1.0 / (1.0 + np.exp(-logits))

    def _frame(self, index: np.ndarray) -> pd.DataFrame:
        """The contexts at ``index`` in the schema's columns (and their segment)."""
        frame = pd.DataFrame(self.contexts[index], columns=list(self.features))
        if self.segments is not None:
            frame["segment"] = self.segments[index]
        return frame

    def _design(self, policy: Policy) -> np.ndarray:
        """The context population as ``policy`` reads it (its categorical part encoded)."""
        features = policy.features
        if not isinstance(features, Features):
            return self.contexts
        frame = self._frame(np.arange(len(self.contexts)))
        X = np.empty((len(frame), len(features)))
        X[:, :len(features.numeric)] = frame[list(features.numeric)].to_numpy()
        features.encode([frame[c] for c in features.categorical], X[:, len(features.numeric):])
        return X

    def true_value(self, policy: Policy) -> float:
        """The exact expected reward of ``policy`` over the context population."""
        X = self.contexts
        if policy.family == "gaussian":  # the closed form of this family's value
            policy = cast(GaussianPolicy, policy)
            s2 = policy.sigma**2 + self.width**2
            gap = policy.predict_mean(X) - X @ self.gamma
            return float(np.mean(self.width / np.sqrt(s2) * np.exp(-gap**2 / (2 * s2))))
        probabilities = discrete(policy).predict_proba(self._design(policy))
        return float(np.mean(np.sum(probabilities * self.mean_rewards(X, self.segments),
                                    axis=1)))

    def sample(self, n_rounds: int, seed: int, policy: Policy | None = None) -> pd.DataFrame:
        """Log ``n_rounds`` rounds of ``policy`` (the logging policy by default) in the schema."""
        policy = self.logging_policy if policy is None else policy
        rng = np.random.default_rng(seed)
        index = rng.integers(0, len(self.contexts), n_rounds)
        X = self.contexts[index]
        actions, logp = policy.sample(X, rng)
        frame = self._frame(index)
        frame["action"] = actions.astype(np.int64) if policy.discrete else actions
        frame["propensity"] = np.exp(logp)
        frame["reward"] = self.rewards(X, actions, rng, frame.get("segment"))
        return frame

    def contexts_sample(self, n_rounds: int, seed: int) -> pd.DataFrame:
        """``n_rounds`` fresh contexts (the features, and the segment in a world with
        segments), for a deployed policy to act on; drawn from the seed's own stream
        (:func:`~ipower_cvx.simulators.stream`), independent of ``act``'s for any seed."""
        return self._frame(stream(seed, CONTEXTS).integers(0, len(self.contexts), n_rounds))

    def answer(self, decisions: pd.DataFrame, seed: int) -> np.ndarray:
        """The world's rewards for ``decisions`` (the contexts' columns and ``action``, as
        ``act`` writes them), drawn from the seed's own stream: independent of the draws that
        chose the actions, whatever seed ``act`` was given."""
        X = decisions[list(self.features)].to_numpy(dtype=np.float64)
        return self.rewards(X, decisions["action"].to_numpy(), stream(seed, ANSWER),
                            decisions.get("segment"))

    def rewards(self, X: np.ndarray, actions: np.ndarray, rng: np.random.Generator,
                segments: Any = None) -> np.ndarray:
        """The rewards of ``actions`` taken in contexts ``X`` (of these ``segments``, in a
        world with segments): what the world answers."""
        if self.family == "gaussian":
            mean = np.exp(-(actions - X @ self.gamma) ** 2 / (2 * self.width**2))
            return mean + self.noise * rng.standard_normal(len(X))
        segments = None if segments is None else np.asarray(segments)
        mean = self.mean_rewards(X, segments)[np.arange(len(X)),
                                               np.asarray(actions).astype(np.int64)]
        return (rng.random(len(X)) < mean).astype(np.float64)


def main(argv: list[str] | None = None) -> None:
    """The bundled sample's world on the command line: its log (the default), its logging
    policy, fresh contexts, or the rewards of decisions ``act`` took (the README's loop)."""
    parser = argparse.ArgumentParser(description="Write the bundled contextual-bandit sample, "
                                     "its logging policy, fresh contexts, or the world's "
                                     "answer to decisions.")
    parser.add_argument("--out", required=True)
    parser.add_argument("--rounds", type=int, default=SAMPLE["n_rounds"])
    parser.add_argument("--seed", type=int, default=SAMPLE["seed"],
                        help="of the draws (the world is always the sample's)")
    parser.add_argument("--segments", type=int, default=0, metavar="L",
                        help="the sample's world with a categorical 'segment' column of L "
                        f"levels (at most {len(CITIES)})")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--logging-policy", action="store_true",
                      help="write the policy that logged the sample (JSON)")
    mode.add_argument("--contexts", type=int, metavar="N",
                      help="write N fresh contexts (the features and an id column)")
    mode.add_argument("--answer", metavar="DECISIONS",
                      help="the rewards of act's decisions: write them as a log in the sample's "
                      "columns")
    args = parser.parse_args(argv)
    sim = BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                          SAMPLE["n_contexts"], seed=SAMPLE["seed"], n_segments=args.segments)
    if args.logging_policy:
        sim.logging_policy.save(args.out)
    elif args.contexts is not None:
        write_parquet(sim.contexts_sample(args.contexts, args.seed).assign(
            id=np.arange(args.contexts)), args.out)
    elif args.answer is not None:
        decisions = pd.read_parquet(args.answer)
        rewards = sim.answer(decisions, args.seed)
        kept = [*sim.features, *(["segment"] if sim.segments is not None else []), "action",
                "propensity"]
        write_parquet(decisions[kept].assign(reward=rewards), args.out)
    else:
        write_parquet(sim.sample(args.rounds, seed=args.seed + 1), args.out)


if __name__ == "__main__":
    main()
