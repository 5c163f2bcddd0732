"""The deployment loop as a user runs it, on the bandit and the auction simulators: log a round,
fit, act on fresh contexts with the fitted policy, join the world's rewards to the decisions,
and fit again on the logs so far, for several rounds.

Run:  python benchmarks/loop.py [--rounds 5] [--rows 2000] [--seeds 3]

Three ways of using the logs, each its own chain of deployments from the same round 0:

* ``balance``: every round so far, each row weighed against the mixture of the policies the
  rounds deployed (the balance heuristic: ``--logger-column round --logger-policies ...``);
* ``own``: every round so far, each row with the propensity it was logged with;
* ``last``: the last round alone.

Each fit is ``IPower(policy=family).fit(log)`` with the default settings; each deployment is
the fitted stochastic policy through ``Policy.act`` (what ``ipower-cvx act`` runs). The table
gives, per round, the true value (the simulator's closed form) of the policy deployed in it,
as mean +- standard error over seeds; round 0 is the logging policy. Then the balance
heuristic's bias and variance: 200 seeds of two rounds from two very different loggers, IPS of
a fixed target against the per-row propensities and against the mixture.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import pandas as pd

from ipower_cvx import IPower, LoggedData, SoftmaxPolicy, evaluate
from ipower_cvx.pooling import pooled
from ipower_cvx.scoring import Scorer
from ipower_cvx.simulators.auction import AuctionSimulator
from ipower_cvx.simulators.bandit import BanditSimulator

WAYS = ("balance", "own", "last")


def _world(name: str, seed: int):
    """(simulator, family, a function (decisions, seed) -> the columns the world answers)."""
    if name == "bandit":
        sim = BanditSimulator("softmax", 4, 5, 200, seed=seed)
        return sim, "softmax", lambda decided, s: {"reward": sim.answer(decided, s)}
    sim = AuctionSimulator(seed=seed)
    return sim, "gaussian", lambda decided, s: dict(zip(("reward", "cost"),
                                                        sim.answer(decided, s)))


def _fit(family: str, frames: list[pd.DataFrame], way: str, deployed: list) -> object:
    if way == "last":
        return IPower(policy=family).fit(LoggedData.from_frame(frames[-1]))
    data = LoggedData.from_frame(pd.concat(frames, ignore_index=True), logger_column="round")
    if way == "balance":
        data = pooled(data, [Scorer(p) for p in deployed])
    return IPower(policy=family).fit(data)


def run_loop(name: str, rounds: int, rows: int, seed: int) -> dict[str, list[float]]:
    """Per way, the true value of the policy deployed in each round."""
    sim, family, world = _world(name, seed)
    first = sim.sample(rows, seed=10_000 + seed).assign(round=0)
    first["log_propensity"] = np.log(first["propensity"])  # the columns act writes
    values = {}
    for way in WAYS:
        frames, deployed = [first], [sim.logging_policy]
        values[way] = [sim.true_value(sim.logging_policy)]
        for r in range(1, rounds):
            policy = _fit(family, frames, way, deployed).policy_
            deployed.append(policy)
            values[way].append(sim.true_value(policy))
            contexts = sim.contexts_sample(rows, seed=1_000 * seed + r)
            decisions = policy.act(contexts, seed=1_000 * seed + r)
            answers = world(decisions, 1_000 * seed + r)  # its own stream: independent
            frames.append(decisions.assign(**answers, round=r))
    return values


def balance_check(seeds: int = 200, n0: int = 300, n1: int = 900) -> dict[str, float]:
    """IPS of a fixed target over ``seeds`` logs of two rounds (the simulator's logging policy,
    then its logits reversed and tripled): each estimate's mean, standard error and variance."""
    sim = BanditSimulator("softmax", 4, 5, 200, seed=1)
    p0 = sim.logging_policy
    p1 = SoftmaxPolicy(3 * p0.theta[::-1], features=p0.features, n_actions=5)
    target = SoftmaxPolicy(np.roll(p0.theta, 1, axis=0) * 2, features=p0.features, n_actions=5)
    own, mixed = [], []
    for seed in range(seeds):
        frame = pd.concat([sim.sample(n0, 2 * seed, p0).assign(round=0),
                           sim.sample(n1, 2 * seed + 1, p1).assign(round=1)], ignore_index=True)
        data = LoggedData.from_frame(frame, logger_column="round")
        own.append(evaluate(target, data)[0].ips)
        mixed.append(evaluate(target, pooled(data, [Scorer(p0), Scorer(p1)]))[0].ips)
    out = {"truth": sim.true_value(target)}
    for key, values in (("own", own), ("balance", mixed)):
        out |= {f"{key}_mean": float(np.mean(values)),
                f"{key}_se": float(np.std(values, ddof=1) / np.sqrt(seeds)),
                f"{key}_var": float(np.var(values, ddof=1))}
    return out


def _mean_se(values: np.ndarray) -> str:
    se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
    return f"{values.mean():.4f} +- {se:.4f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--rows", type=int, default=2000)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    for name in ("bandit", "auction"):
        started = time.perf_counter()
        runs = [run_loop(name, args.rounds, args.rows, seed) for seed in range(args.seeds)]
        print(f"\n{name}: true value of the policy deployed in each round "
              f"({args.rows} rows a round, mean +- se over {args.seeds} seeds, "
              f"{time.perf_counter() - started:.0f} s)")
        # each seed is another world too: the differences are paired, seed by seed
        print("| round | " + " | ".join(WAYS) + " | balance - own | balance - last |")
        print("|---|" + "---|" * (len(WAYS) + 2))
        for r in range(args.rounds):
            per_way = {way: np.array([run[way][r] for run in runs]) for way in WAYS}
            columns = [*per_way.values(), per_way["balance"] - per_way["own"],
                       per_way["balance"] - per_way["last"]]
            print(f"| {r} | " + " | ".join(_mean_se(v) for v in columns) + " |")
    check = balance_check()
    print("\nbalance heuristic, 200 seeds of two rounds (300 and 900 rows):")
    print(f"  true value {check['truth']:.4f}")
    for key in ("own", "balance"):
        print(f"  {key:8s} IPS mean {check[f'{key}_mean']:.4f} (se {check[f'{key}_se']:.4f}), "
              f"variance {check[f'{key}_var']:.5f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
