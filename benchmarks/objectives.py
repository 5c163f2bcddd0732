"""The true value of the policies each objective learns, as the outer iterations T grow.

Run:  python benchmarks/objectives.py [--seeds 20] [--sizes 500,2000,10000] [--jobs 2]
      [--objectives ips,dr] [--reward-model logistic]

Two settings, each knowing every policy's true value:

* ``bandit``: ``ipower_cvx.simulators.bandit.BanditSimulator("softmax", n_features=4,
  n_actions=5)``, the bundled sample's simulator, a new population and logging policy per seed;
  the true value is its exact finite sum.
* ``obp``: Open Bandit Pipeline's ``SyntheticBanditDataset(n_actions=10, dim_context=5,
  logistic rewards, linear behaviour policy)``; the true value is OBP's
  ``calc_ground_truth_policy_value`` on 20,000 fresh contexts (needs obp, benchmark-only:
  see benchmarks/open_bandit.py for the install line).

Per setting, size and seed, one fit per objective with the defaults (cap 20, cv 0.99, l2 1e-4;
crm's lambda 1; dr's reward model ``--reward-model``, by default "logistic", the
well-specified one for both settings' 0/1 rewards, cross-fitted) and ``iterations=20, tol=0``: the
iterate after T outer iterations is exactly what ``iterations=T`` returns, so T = 1, 5, 20 are
read off one fit's ``path_``. Printed: the mean true value and its standard deviation over the
seeds, the logging policy's beside them, and each cell's ratio to ips at the same T.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd

OBJECTIVES = ("ips", "snips", "dr", "crm")
T_VALUES = (1, 5, 20)
TEST_ROUNDS = 20_000


def _bandit(n: int, seed: int):
    from ipower_cvx.simulators.bandit import BanditSimulator

    sim = BanditSimulator("softmax", n_features=4, n_actions=5, seed=1000 + seed)
    frame = sim.sample(n, seed=seed)
    return frame, sim.true_value, sim.true_value(sim.logging_policy)


def _obp(n: int, seed: int):
    from obp.dataset import SyntheticBanditDataset, linear_behavior_policy, logistic_reward_function

    dataset = SyntheticBanditDataset(n_actions=10, dim_context=5, random_state=seed,
                                     reward_function=logistic_reward_function,
                                     behavior_policy_function=linear_behavior_policy)
    feedback = dataset.obtain_batch_bandit_feedback(n_rounds=n)
    test = dataset.obtain_batch_bandit_feedback(n_rounds=TEST_ROUNDS)
    X = feedback["context"]
    frame = pd.DataFrame(X, columns=[f"x_{j}" for j in range(X.shape[1])])
    frame["action"] = feedback["action"].astype(np.int64)
    frame["propensity"] = feedback["pscore"]
    frame["reward"] = feedback["reward"].astype(np.float64)

    def truth(policy) -> float:
        dist = policy.predict_proba(test["context"])[:, :, None]
        return float(dataset.calc_ground_truth_policy_value(
            expected_reward=test["expected_reward"], action_dist=dist))

    logging = float(np.mean(np.sum(test["pi_b"][:, :, 0] * test["expected_reward"], axis=1)))
    return frame, truth, logging


SETTINGS = {"bandit": _bandit, "obp": _obp}


def run_cell(setting: str, n: int, seed: int, objectives: tuple[str, ...] = OBJECTIVES,
             reward_model: str = "logistic") -> list[dict]:
    """The objectives' true values at T = 1, 5, 20 on one logged sample."""
    from ipower_cvx import IPower, LoggedData

    frame, truth, logging = SETTINGS[setting](n, seed)
    data = LoggedData.from_frame(frame)
    rows = []
    for objective in objectives:
        extra = {"reward_model": reward_model} if objective == "dr" else {}
        started = time.perf_counter()
        fit = IPower(policy="softmax", iterations=max(T_VALUES), tol=0.0, objective=objective,
                     seed=seed, **extra).fit(data)
        seconds = time.perf_counter() - started
        last = len(fit.path_) - 1
        for t in T_VALUES:
            policy = fit.policy_.with_params(fit.path_[min(t, last)])
            rows.append({"setting": setting, "n": n, "seed": seed, "objective": objective,
                         "T": t, "true_value": truth(policy), "logging": logging,
                         "seconds": seconds})
    return rows


def _paired_against_ips(frame: pd.DataFrame, objectives: tuple[str, ...]) -> pd.DataFrame:
    """Per setting, size and T, each objective's mean gap to ips over the seeds and the
    standard error of that mean (the same logged sample per seed, so the gap is paired)."""
    values = frame.pivot_table(index=["setting", "n", "T", "seed"], columns="objective",
                               values="true_value")
    gaps = values[[o for o in objectives if o != "ips"]].sub(values["ips"], axis=0)
    grouped = gaps.groupby(level=["setting", "n", "T"])
    mean, se = grouped.mean(), grouped.sem()
    return mean.round(4).astype(str) + " (" + se.round(4).astype(str) + ")"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--sizes", default="500,2000,10000")
    parser.add_argument("--settings", default="bandit,obp")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--reward-model", default="logistic",
                        help="dr's reward model (both settings' rewards are 0/1)")
    parser.add_argument("--objectives", default=",".join(OBJECTIVES),
                        help="a comma-separated subset of " + ",".join(OBJECTIVES))
    parser.add_argument("--csv", help="also write every fit's row here")
    args = parser.parse_args()
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    objectives = tuple(args.objectives.split(","))
    cells = [(setting, n, seed, objectives, args.reward_model)
             for setting in args.settings.split(",") for n in sizes for seed in range(args.seeds)]
    started = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = [row for part in pool.map(run_cell, *zip(*cells)) for row in part]
    frame = pd.DataFrame(rows)
    if args.csv:
        frame.to_csv(args.csv, index=False)
    table = frame.groupby(["setting", "n", "T", "objective"]).agg(
        mean=("true_value", "mean"), sd=("true_value", "std"), logging=("logging", "mean"),
        seconds=("seconds", "mean")).reset_index()
    wide = table.pivot_table(index=["setting", "n", "T"], columns="objective",
                             values=["mean", "sd"])
    means = wide["mean"][list(objectives)]
    print(f"{args.seeds} seeds per cell; {len(cells)} samples, {len(frame) // len(T_VALUES)} "
          f"fits in {time.perf_counter() - started:.0f} s with {args.jobs} processes")
    print("logging policy's true value (mean over seeds):")
    print(table.groupby(["setting", "n"])["logging"].mean().round(4).to_string())
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print("true value of the learned policy: mean and sd over seeds")
        print(wide.round(4).to_string())
        print("mean true value relative to ips's at the same T:")
        print(means.div(means["ips"], axis=0).round(4).to_string())
        if "ips" in objectives:
            print("paired by seed, each objective's true value less ips's: mean (standard error)")
            print(_paired_against_ips(frame, objectives).to_string())
        print("mean seconds per fit (T = 20):")
        print(table[table["T"] == max(T_VALUES)].pivot_table(
            index=["setting", "n"], columns="objective", values="seconds").round(2).to_string())


if __name__ == "__main__":
    main()
