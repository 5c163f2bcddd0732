"""Estimating a saved policy on logs: the whole log, or the held-out part of a fit's split; and
its gain over the logging policy on the same rollouts, with a paired interval."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .estimators import OffPolicyEstimator
from .datapass import InMemory
from .errors import ParameterError
from .estimates import Estimate, _t_quantile, importance_weights
from .logs import LoggedData
from .objectives import doubly_robust, with_dr
from .policies import Policy
from .reward_models import QTable, reward_values
from .split import SELECTION, TRAIN, Split


def evaluate(policy: Policy, logs: LoggedData | Any | str | os.PathLike, cap: float | None = None,
             holdout: float | None = None, seed: int = 0,
             holdout_column: str | None = None, reward_model: str | QTable | None = None
             ) -> tuple[Estimate, str]:
    """IPS, SNIPS, ESS and their intervals for ``policy`` on ``logs`` (a LoggedData, a pandas
    DataFrame or pyarrow Table in the schema, or a Parquet path), with weights capped at ``cap`` (None: unbiased). With ``holdout`` (and the
    fit's ``seed``) or ``holdout_column``, on the held-out rollouts of that split only: the ones
    a fit with the same arguments never saw. With a ``reward_model`` (one-step logs; see
    :mod:`ipower_cvx.reward_models`) the estimate's DR fields are set: q
    cross-fitted on the whole log, or on a held-out part fitted on the rest of it.
    Returns (the estimate, "all" or "holdout")."""
    from .params import PARAMS

    import pandas as pd
    import pyarrow as pa

    seed = PARAMS["seed"].check(seed)
    cap, holdout = PARAMS["cap"].check(cap), PARAMS["holdout"].check(holdout)
    if isinstance(logs, pd.DataFrame):
        logs = LoggedData.from_frame(logs, features=policy.features,
                                     holdout_column=holdout_column)
    elif isinstance(logs, pa.Table):
        logs = LoggedData.from_arrow(logs, features=policy.features,
                                     holdout_column=holdout_column)
    elif isinstance(logs, (str, os.PathLike)):
        logs = LoggedData.from_parquet(logs, features=policy.features,
                                       holdout_column=holdout_column)
    elif not isinstance(logs, LoggedData):
        raise ParameterError(f"logs: a LoggedData, a pandas DataFrame, a pyarrow Table or a "
                             f"Parquet path, not {type(logs).__name__}")
    policy.check_actions(InMemory(logs))  # the checks a fit's data source answers
    part, rest = "all", None
    if holdout is not None or holdout_column is not None:
        if holdout_column is not None and logs.marked is None:
            raise ParameterError(f"holdout_column = {holdout_column!r}: read the log with "
                             f"LoggedData.from_parquet(..., holdout_column={holdout_column!r})")
        split = Split(holdout=holdout or 0.0, seed=seed, column=holdout_column)
        held = split.parts(logs.rollout_ids, logs.marked) != TRAIN
        if not held.any():
            raise ParameterError("the held-out part of the split is empty")
        logs, rest, part = logs.select(held), logs.select(~held), "holdout"
    objective = OffPolicyEstimator(logs, policy)
    est = objective.estimate_of(policy, cap)
    if reward_model is not None:
        q = (reward_values(reward_model, policy, logs, seed=seed)[0] if rest is None
             else reward_values(reward_model, policy, rest, [logs], seed=seed, own=False)[1][0])
        assert q is not None
        est = with_dr(est, doubly_robust(objective, policy, q, cap))
    return est, part


def log_weights(policy: Policy, data: LoggedData) -> np.ndarray:
    """Each rollout's log importance weight log pi(a | x) - log pi_0(a | x), summed over its
    steps (uncapped)."""
    loglik = policy.log_prob(policy.design(data.design(False)), data.actions)
    return data.rollout_sum(loglik) - data.logging_loglik


@dataclass(frozen=True)
class Gain:
    r"""A policy's gain over the logging policy, estimated on the same rollouts: the mean of
    :math:`d_i = R_i (w_i - 1)` (the policy's IPS term minus the logging policy's), with a
    paired Student-t interval at :data:`~ipower_cvx.estimates.LEVEL`. Uncapped, it is unbiased
    on rollouts the fit never saw."""

    gain: float
    ci_low: float
    ci_high: float
    n_rollouts: int
    #: which rollouts: "holdout" (the fit's held-out part) or "all"
    data: str

    def to_dict(self) -> dict:
        return asdict(self)


def gain(policy: Policy, data: LoggedData, part: np.ndarray | None = None,
         data_name: str = "all", cap: float | None = None) -> Gain:
    """The :class:`Gain` of ``policy`` on ``data``'s rollouts (those ``part`` marks), with
    the weights capped at ``cap`` (None: unbiased; the logging policy's own weights are then
    min(1, cap), as in its capped estimate)."""
    if part is not None:
        data = data.select(part)
    own = 1.0 if cap is None else min(1.0, cap)
    terms = data.returns * (importance_weights(log_weights(policy, data), cap) - own)
    n = terms.size
    mean = float(terms.mean())
    half = _t_quantile(n) * float(terms.std(ddof=1)) / np.sqrt(n) if n > 1 else float("nan")
    return Gain(mean, mean - half, mean + half, n, data_name)


def held_out_part(data: LoggedData, split: Split, part: int = SELECTION) -> np.ndarray:
    """Which of ``data``'s rollouts are in ``split``'s ``part`` (the selection part: what the
    fit's held-out estimates are on)."""
    return split.parts(data.rollout_ids, data.marked) == part
