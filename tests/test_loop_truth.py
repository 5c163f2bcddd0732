"""The README's deployment loop tells the truth: with one seed for the contexts, ``act`` and the
world's answer (as the README runs it), the second round's held-out interval holds the true value
of the policy it estimates, over many seeds; and the world's draws are independent of ``act``'s.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import IPower, LoggedData, decide
from ipower_cvx.pooling import pooled
from ipower_cvx.scoring import Scorer
from ipower_cvx.simulators import ANSWER, CONTEXTS, stream
from ipower_cvx.simulators.bandit import SAMPLE, BanditSimulator

SEEDS = range(1, 13)


@pytest.fixture(scope="module")
def world():
    return BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                           SAMPLE["n_contexts"], seed=SAMPLE["seed"])


def _second_round(world, seed: int) -> tuple[float, float, float]:
    """(held-out CI low, high, true value) of the README's round2 policy, every draw of the
    round seeded with ``seed``."""
    round0 = world.sample(1500, seed=10_000 + seed).assign(round=0)
    round0["log_propensity"] = np.log(round0["propensity"])
    policy = IPower(policy="softmax").fit(round0).policy_
    contexts = world.contexts_sample(1500, seed=seed)
    decisions = decide(policy, contexts, seed=seed)
    round1 = decisions.assign(reward=world.answer(decisions, seed=seed), round=1)
    logs = LoggedData.from_frame(pd.concat([round0, round1], ignore_index=True),
                                 logger_column="round")
    logs = pooled(logs, [Scorer(world.logging_policy), Scorer(policy)])
    opt = IPower(policy="softmax", holdout=0.3, seed=seed).fit(logs)
    held = opt.holdout_estimate_
    return held.ci_low, held.ci_high, world.true_value(opt.policy_)


def test_the_loops_held_out_interval_holds_the_true_value(world):
    results = [_second_round(world, seed) for seed in SEEDS]
    covered = [low <= truth <= high for low, high, truth in results]
    # a 95% interval misses 4 or more of 12 with probability 2e-4; the correlated draws this
    # guards against put every interval above the truth (0.755 [0.702, 0.807] against 0.654)
    assert sum(covered) >= len(SEEDS) - 3, results
    centre = np.mean([(low + high) / 2 - truth for low, high, truth in results])
    width = np.mean([(high - low) / 2 for low, high, _ in results])
    assert abs(centre) < width / 2, (centre, width)  # no bias a third of an interval wide


def test_the_worlds_draws_are_independent_of_acts_for_the_same_seed(world):
    """act draws from default_rng(seed); the world's contexts and answers from their own
    children of SeedSequence(seed): over many seeds the uniforms are uncorrelated."""
    act = np.array([np.random.default_rng(s).random() for s in range(4000)])
    answer = np.array([stream(s, ANSWER).random() for s in range(4000)])
    contexts = np.array([stream(s, CONTEXTS).random() for s in range(4000)])
    for other in (answer, contexts):
        assert not np.allclose(act, other)
        assert abs(np.corrcoef(act, other)[0, 1]) < 4 / np.sqrt(len(act))  # 4 sd of 0
    # the answer is a Bernoulli of the action's mean reward, whatever act drew
    decisions = world.contexts_sample(20_000, seed=3).assign(action=2)
    rewards = world.answer(decisions, seed=3)
    means = world.mean_rewards(decisions[list(world.features)].to_numpy())[:, 2]
    assert abs(rewards.mean() - means.mean()) < 4 * np.sqrt(means.mean() / len(means))
