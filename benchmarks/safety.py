"""The deploy gate's error rate and power, by simulation, and held-out against train estimates.

Run:  python benchmarks/safety.py [--seeds 500] [--delta 0.05]

1. Error rate: bandit logs from ``ipower_cvx.simulators.bandit`` where nothing can be improved:
   rewards that do not depend on the context or the action (every policy has the logging
   policy's value), and a Gaussian logging policy at the reward's peak (with sigma fixed, the
   best of its family). Any pass of the gate claims an improvement that does not exist. Over ``--seeds`` seeds, the fraction of runs
   that pass must be at most delta; printed with its Clopper-Pearson 95% interval, for both
   bounds.
2. Power: the bundled sample's setting (its simulator and seed), the fraction of seeds whose
   gate passes, by number of logged rows.
3. On the bundled sample itself: train and held-out estimates against the true value per
   iteration (the simulator's), averaged over split seeds: how much closer the held-out one is.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy import stats

from ipower_cvx import IPower, LoggedData
from ipower_cvx.simulators.bandit import SAMPLE, BanditSimulator

SAMPLE_PATH = Path(__file__).resolve().parent.parent / "data_samples" / "bandit_logs.parquet"


def null_logs(seed: int, n: int) -> LoggedData:
    sim = BanditSimulator("softmax", n_features=3, n_actions=4, seed=seed)
    sim.beta[:] = 0.0
    sim.alpha[:] = -0.4
    return LoggedData.from_frame(sim.sample(n, seed=seed + 1))


def optimal_logs(seed: int, n: int) -> LoggedData:
    """A Gaussian logging policy at the reward's peak: with sigma fixed, none is better."""
    from ipower_cvx import GaussianPolicy

    sim = BanditSimulator("gaussian", n_features=3, seed=seed)
    sim.logging_policy = GaussianPolicy(np.append(sim.gamma, 0.0), features=sim.features,
                                        sigma=1.0)
    return LoggedData.from_frame(sim.sample(n, seed=seed + 1))


def rate(passes: int, runs: int) -> str:
    ci = stats.binomtest(passes, runs).proportion_ci(0.95)
    return f"{passes}/{runs} = {passes / runs:.3f} [95% CI {ci.low:.3f}, {ci.high:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=500)
    parser.add_argument("--delta", type=float, default=0.05)
    parser.add_argument("--rows", type=int, default=3000, help="rows of each null log")
    parser.add_argument("--only-sample", action="store_true", help="part 3 alone")
    args = parser.parse_args()
    started = time.perf_counter()
    fit = dict(policy="softmax", iterations=5, safety=args.delta)

    sim = BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                          SAMPLE["n_contexts"], seed=SAMPLE["seed"])
    if args.only_sample:
        return _sample(sim, started)
    print(f"1. error rate ({args.rows} rows, delta {args.delta:g}, T = 5, holdout 0.5 of which "
          "half safety): any pass claims an improvement that does not exist")
    for setting, logs, family in (
            ("rewards independent of the action (softmax)", null_logs, dict(policy="softmax")),
            ("logging policy optimal (gaussian, sigma 1)", optimal_logs,
             dict(policy="gaussian", sigma=1.0))):
        for bound in ("t", "bernstein"):
            passes = sum(IPower(**{**fit, **family}, safety_bound=bound, seed=s)
                         .fit(logs(s, args.rows)).gate_.passed for s in range(args.seeds))
            print(f"   {setting}, {bound:9s}: passes {rate(passes, args.seeds)}")

    print("2. power on the bundled sample's setting (fraction of seeds that pass)")
    power_seeds = max(args.seeds // 10, 20)
    for rows in (500, 1000, 3000, 10000):
        for bound in ("t", "bernstein"):
            passes = sum(IPower(**fit, safety_bound=bound, seed=s).fit(
                LoggedData.from_frame(sim.sample(rows, seed=s))).gate_.passed
                for s in range(power_seeds))
            print(f"   {rows:6d} rows, {bound:9s}: {rate(passes, power_seeds)}")

    _sample(sim, started)


def _sample(sim: BanditSimulator, started: float) -> None:
    print("3. the bundled sample (data_samples/bandit_logs.parquet), T = 10, holdout 0.3: "
          "estimate - truth per iteration, averaged over 20 split seeds")
    data = LoggedData.from_parquet(SAMPLE_PATH)
    train_err, held_err = [], []
    for seed in range(20):
        opt = IPower(policy="softmax", iterations=10, holdout=0.3, seed=seed).fit(data)
        truth = np.array([sim.true_value(opt.policy_.with_params(p)) for p in opt.path_])
        train_err.append(opt.history_["ips"].to_numpy() - truth)
        held_err.append(opt.history_["holdout_ips"].to_numpy() - truth)
    train_err, held_err = np.array(train_err), np.array(held_err)
    print("   iter  train-truth (mean, |mean|)  holdout-truth (mean, |mean|)")
    for t in range(train_err.shape[1]):
        print(f"   {t:4d}  {train_err[:, t].mean():+.4f} {np.abs(train_err[:, t]).mean():.4f}"
              f"              {held_err[:, t].mean():+.4f} {np.abs(held_err[:, t]).mean():.4f}")
    print(f"   over iterations 1-10: mean signed error train {train_err[:, 1:].mean():+.4f}, "
          f"holdout {held_err[:, 1:].mean():+.4f}; mean |error| train "
          f"{np.abs(train_err[:, 1:]).mean():.4f}, holdout {np.abs(held_err[:, 1:]).mean():.4f}")
    print(f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
