"""Cartpole through gymnasium: log rollouts of a logistic policy in the schema, and evaluate one.

The paper's policy is stochastic and linear: in state s (cart position and velocity, pole angle
and angular velocity) the cart is pushed right (action 1) with probability sigmoid(s . theta), no
intercept. Any saved logistic policy over the four state features ``x_0..x_3`` works too.

N rollouts run side by side in gymnasium's numpy-vectorised ``CartPoleVectorEnv``, each for one
episode of at most H steps. That env resets in NEXT_STEP mode: the call after a termination
returns a reset state, not a step of the same episode. So each rollout is logged from its first
state until the step whose action ended it (reward 1, as gymnasium gives), and never after: no
terminal state and no post-termination step appear. A rollout also ends after H steps.

Seeding: ``seed`` seeds both the environments' starting states and the policy's action draws
(``numpy.random.default_rng(seed)``), so a seed reproduces the rows exactly.

gymnasium is an optional extra (``pip install '.[cartpole]'`` from a checkout), imported only here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..errors import MissingExtraError, ParameterError, PolicyFileError, install_hint
from ..policies import LogisticPolicy, Policy

#: the state features, in gymnasium's order: cart position, cart velocity, pole angle, pole
#: angular velocity
STATE_FEATURES = ("x_0", "x_1", "x_2", "x_3")


def _vector_env(n: int):
    try:
        from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
    except ImportError:
        raise MissingExtraError("Cartpole needs gymnasium: "
                                f"{install_hint('cartpole', 'gymnasium')}") from None
    # gymnasium's own time limit is set beyond the horizon: the horizon is enforced here
    return CartPoleVectorEnv(num_envs=n, max_episode_steps=10**9)


def linear_policy(theta) -> LogisticPolicy:
    """The paper's policy: P(right | s) = sigmoid(s . theta), no intercept."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (4,) or not np.isfinite(theta).all():
        raise ParameterError(f"theta = {theta.tolist()}: must be 4 finite numbers (one per state feature)")
    return LogisticPolicy(theta, features=STATE_FEATURES, intercept=False)


def check_policy(policy: Policy) -> Policy:
    """A policy Cartpole can run: logistic (stochastic, or its greedy form) over exactly the
    state features."""
    if policy.family != "logistic":
        raise PolicyFileError(f"Cartpole has two actions: it takes a logistic policy (or its "
                              f"greedy form), not a {policy.family} policy")
    if tuple(policy.features) != STATE_FEATURES:
        raise PolicyFileError(f"a Cartpole policy takes the features {list(STATE_FEATURES)}, "
                              f"this one takes {list(policy.features)}")
    return policy


@dataclass(frozen=True)
class Rollouts:
    """N Cartpole rollouts: the logged steps (the schema's columns) and each rollout's return."""

    steps: pd.DataFrame
    returns: np.ndarray


def roll_out(policy: Policy, n_rollouts: int, horizon: int, seed: int) -> Rollouts:
    """Run ``n_rollouts`` episodes of at most ``horizon`` steps; log every step taken."""
    policy = check_policy(policy)
    if n_rollouts < 1 or horizon < 1:
        raise ParameterError(f"rollouts = {n_rollouts}, horizon = {horizon}: both must be >= 1")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
        raise ParameterError(f"seed = {seed!r}: must be a whole number in [0, 2^64)")
    env = _vector_env(n_rollouts)
    rng = np.random.default_rng(seed)
    state, _ = env.reset(seed=seed)
    alive = np.ones(n_rollouts, dtype=bool)
    logged = []  # (rollout ids, step, states, actions, log-propensities) per time step
    for t in range(horizon):
        s = state.astype(np.float64)
        actions, logp = policy.sample(s, rng)
        ids = np.flatnonzero(alive)
        logged.append((ids, t, s[ids], actions[ids], logp[ids]))
        state, _, terminated, _, _ = env.step(actions.astype(np.int64))
        alive &= ~terminated  # a terminated rollout's next call is a reset: never logged
        if not alive.any():
            break
    env.close()
    rollout = np.concatenate([ids for ids, *_ in logged])
    frame = pd.DataFrame(np.concatenate([s for _, _, s, _, _ in logged]),
                         columns=list(STATE_FEATURES))
    frame.insert(0, "rollout", rollout)
    frame.insert(1, "step", np.concatenate([np.full(ids.size, t) for ids, t, *_ in logged]))
    frame["action"] = np.concatenate([a for *_, a, _ in logged]).astype(np.int64)
    frame["propensity"] = np.exp(np.concatenate([lp for *_, lp in logged]))
    frame["reward"] = 1.0
    frame = frame.sort_values(["rollout", "step"], kind="stable", ignore_index=True)
    returns = np.bincount(rollout, minlength=n_rollouts).astype(np.float64)
    return Rollouts(steps=frame, returns=returns)


def evaluate(policy: Policy, n_rollouts: int, seed: int, horizon: int = 400) -> dict:
    """Mean return over ``n_rollouts`` fresh rollouts, with its standard error."""
    returns = roll_out(policy, n_rollouts, horizon, seed).returns
    stderr = float(returns.std(ddof=1) / np.sqrt(returns.size)) if returns.size > 1 else float("nan")
    return {"mean_return": float(returns.mean()), "stderr": stderr, "rollouts": int(returns.size),
            "horizon": int(horizon), "seed": int(seed)}
