"""Small random problems shared by the tests: logs of a random logging policy of each family."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import GaussianPolicy, LoggedData, LogisticPolicy, Policy, SoftmaxPolicy

#: (family label, constructor) for every family, learned and fixed sigma both
FAMILY_CASES = ("logistic", "softmax", "gaussian", "gaussian_learned")


def make_policy(case: str, n_features: int, rng: np.random.Generator, scale: float = 0.5) -> Policy:
    """A policy of the given case with random parameters."""
    names = [f"x_{j}" for j in range(n_features)]
    d = n_features + 1
    if case == "logistic":
        return LogisticPolicy(scale * rng.normal(size=d), features=names)
    if case == "softmax":
        return SoftmaxPolicy(scale * rng.normal(size=(3, d)), features=names, n_actions=3)
    if case == "gaussian":
        return GaussianPolicy(scale * rng.normal(size=d), features=names, sigma=0.8)
    return GaussianPolicy(scale * rng.normal(size=d), features=names, sigma=0.8, learn_sigma=True)


def make_logs(case: str, seed: int, n_rollouts: int = 12, max_steps: int = 3, n_features: int = 2,
              signed: bool = True) -> tuple[LoggedData, Policy]:
    """Logs of a random logging policy; returns (data, a zero-parameter policy of the family)."""
    rng = np.random.default_rng(seed)
    logging = make_policy(case, n_features, rng)
    lengths = rng.integers(1, max_steps + 1, n_rollouts)
    n = int(lengths.sum())
    X = rng.normal(size=(n, n_features))
    actions, logp = logging.sample(X, rng)
    rewards = rng.normal(size=n) + (0.3 if signed else 3.0)
    if not signed:
        rewards = np.abs(rewards)
    frame = pd.DataFrame(X, columns=list(logging.features))
    frame["rollout"] = np.repeat(np.arange(n_rollouts), lengths)
    frame["step"] = np.concatenate([np.arange(k) for k in lengths])
    frame["action"] = actions
    frame["log_propensity"] = logp
    frame["reward"] = rewards
    data = LoggedData.from_frame(frame)
    return data, logging


def random_params(policy: Policy, rng: np.random.Generator, scale: float = 0.5) -> np.ndarray:
    """Random parameters in the family's domain (a learned precision stays positive)."""
    params = policy.params + scale * rng.normal(size=policy.n_params)
    if isinstance(policy, GaussianPolicy) and policy.learn_sigma:
        params[-1] = abs(params[-1]) + 0.3
    return params


@pytest.fixture
def sample_path():
    from pathlib import Path

    return Path(__file__).resolve().parent.parent / "data_samples" / "bandit_logs.parquet"


@pytest.fixture(scope="session")
def dask_scheduler():
    """The address of one Dask cluster (a scheduler and one worker process on 127.0.0.1),
    shared by the tests that need a cluster but do not test its start: each connects to it
    as to a running scheduler, which costs a client, not a cluster."""
    distributed = pytest.importorskip("distributed")
    import logging

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1",
                                  silence_logs=logging.CRITICAL) as cluster:
        yield cluster.scheduler_address
