"""True regret of the learned policies on Open Bandit Pipeline's synthetic benchmark, side by
side with Vowpal Wabbit and Open Bandit Pipeline's IPWLearner, in one process.

Run:  python benchmarks/synthetic_regret.py [--seeds 5] [--rounds 10000]

Needs the peers (benchmark-only, see benchmarks/open_bandit.py for the install lines).

Per seed: ``SyntheticBanditDataset(n_actions=10, dim_context=5, logistic rewards, linear
behaviour policy)`` logs ``--rounds`` rounds; every learner fits on them; its true value is
computed by OBP from the expected rewards of 20,000 fresh contexts
(``calc_ground_truth_policy_value``), and regret = (value of the best action in each context) -
(the policy's value). Learners:

* ipower_cvx, ``IPower(policy="softmax", iterations=5)`` (defaults otherwise): the stochastic
  iterate, its greedy (argmax) form (``deploy="greedy"``), and ``deploy="auto"`` with
  ``holdout=0.3, select="holdout"`` (the form and iterate chosen on held-out rounds);
* ``vw --cb_explore_adf``: its exploration distribution, and its greedy (argmax) choice;
* ``obp IPWLearner(LogisticRegression)``: deterministic.

Beside the regrets, each fit's seconds and their ratio to VW's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

#: fresh contexts on which every learned policy's true value is computed
TEST_ROUNDS = 20_000


def logged_frame(feedback: dict) -> pd.DataFrame:
    X = feedback["context"]
    frame = pd.DataFrame(X, columns=[f"x_{j}" for j in range(X.shape[1])])
    frame["action"] = feedback["action"].astype(np.int64)
    frame["propensity"] = feedback["pscore"]
    frame["reward"] = feedback["reward"].astype(np.float64)
    return frame


def _shared(x: np.ndarray) -> str:
    return "shared |s " + " ".join(f"f{j}:{v:g}" for j, v in enumerate(x) if v)


def fit_vw(frame: pd.DataFrame, n_actions: int):
    """VW's contextual bandit learner, one pass (as benchmarks/open_bandit.py runs it)."""
    from vowpalwabbit import Workspace

    X = frame.filter(like="x_").to_numpy()
    actions, cost, prob = (frame["action"].to_numpy(), -frame["reward"].to_numpy(),
                           frame["propensity"].to_numpy())
    vw = Workspace("--cb_explore_adf --quiet")
    for i in range(len(frame)):
        vw.learn([_shared(X[i])] + [(f"0:{cost[i]:g}:{prob[i]:g} " if k == actions[i] else "")
                                    + f"|a item{k}" for k in range(n_actions)])
    return vw


def vw_proba(vw, X: np.ndarray, n_actions: int) -> np.ndarray:
    return np.array([vw.predict([_shared(x)] + [f"|a item{k}" for k in range(n_actions)])
                     for x in X])


def main() -> None:
    from obp.dataset import SyntheticBanditDataset, linear_behavior_policy, logistic_reward_function
    from obp.policy import IPWLearner
    from sklearn.linear_model import LogisticRegression

    from ipower_cvx import IPower, LoggedData

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=10_000)
    args = parser.parse_args()
    k, rows = 10, []
    for seed in range(args.seeds):
        dataset = SyntheticBanditDataset(n_actions=k, dim_context=5, random_state=seed,
                                         reward_function=logistic_reward_function,
                                         behavior_policy_function=linear_behavior_policy)
        feedback = dataset.obtain_batch_bandit_feedback(n_rounds=args.rounds)
        test = dataset.obtain_batch_bandit_feedback(n_rounds=TEST_ROUNDS)
        frame = logged_frame(feedback)
        best = float(test["expected_reward"].max(axis=1).mean())

        def add(label: str, dist: np.ndarray, seconds: float) -> None:
            value = dataset.calc_ground_truth_policy_value(
                expected_reward=test["expected_reward"], action_dist=dist[:, :, None])
            rows.append({"seed": seed, "learner": label, "regret": best - value,
                         "seconds": seconds})

        data = LoggedData.from_frame(frame)
        for label, kwargs in (("stochastic", {}), ("greedy", {"deploy": "greedy"}),
                              ("auto, held out", {"deploy": "auto", "holdout": 0.3,
                                                  "select": "holdout", "seed": seed})):
            t0 = time.perf_counter()
            fit = IPower(policy="softmax", iterations=5, **kwargs).fit(data)
            add(f"ipower_cvx T=5 {label}", fit.policy_.predict_proba(test["context"]),
                time.perf_counter() - t0)
        t0 = time.perf_counter()
        vw = fit_vw(frame, k)
        seconds = time.perf_counter() - t0
        proba = vw_proba(vw, test["context"], k)
        vw.finish()
        add("vw --cb_explore_adf (its exploration)", proba, seconds)
        add("vw --cb_explore_adf, greedy", np.eye(k)[proba.argmax(axis=1)], seconds)
        t0 = time.perf_counter()
        learner = IPWLearner(n_actions=k,
                             base_classifier=LogisticRegression(C=100, max_iter=10_000))
        learner.fit(context=feedback["context"], action=feedback["action"],
                    reward=feedback["reward"], pscore=feedback["pscore"])
        add("obp IPWLearner(LogisticRegression)", learner.predict(context=test["context"])[:, :, 0],
            time.perf_counter() - t0)
        print(f"seed {seed}: ipower auto chose iterate {fit.selected_iteration_} "
              f"({fit.deployed_})", flush=True)
    table = pd.DataFrame(rows).groupby("learner").agg(
        regret=("regret", "mean"), regret_sd=("regret", "std"), seconds=("seconds", "mean"))
    table["seconds / vw"] = table["seconds"] / table.loc["vw --cb_explore_adf, greedy", "seconds"]
    print(f"OBP synthetic: {k} actions, 5 context features, {args.rounds:,} logged rounds, "
          f"{args.seeds} seeds; regret against the best action per context (true values on "
          f"{TEST_ROUNDS:,} fresh contexts)")
    with pd.option_context("display.width", 200, "display.float_format", "{:.4f}".format):
        print(table.sort_values("regret"))


if __name__ == "__main__":
    main()
