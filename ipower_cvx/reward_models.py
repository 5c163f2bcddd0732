"""Reward models q(x, a) for the doubly robust objective and estimates (discrete actions).

A model is either fitted here, cross-fitted so that no row is scored by a model that saw it
(:class:`RewardModel`: scikit-learn's ``Ridge``, ``LogisticRegression`` for 0/1 rewards, or
``HistGradientBoostingRegressor``; the ``reward`` extra), or read from the log
(:class:`QTable`: precomputed columns q_0 .. q_{K-1}, one per action).

The linear models see [x, onehot(a), x * onehot(a)]: one linear function of x per action,
with a shared ridge penalty, evaluated for every action without building the (n K) rows.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import LogValidationError
from .logs import LoggedData, _bounded_column, parquet_parts

REWARD_MODELS = ("ridge", "logistic", "hgb")
#: folds of the cross-fitting
FOLDS = 5


def _sklearn():
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise ImportError("a fitted reward model needs scikit-learn: pip install "
                          "'ipower-cvx[reward]' (or give precomputed q columns)") from None


@dataclass(frozen=True)
class QTable:
    """Precomputed q(x, a): ``values`` (n_input_rows, K), row r for the log's input row r."""

    values: np.ndarray
    columns: tuple[str, ...] = ()

    def q(self, data: LoggedData) -> np.ndarray:
        """q(x_i, a) on the rows of ``data`` (any part of the log it was read from)."""
        if self.values.shape[0] <= int(data.source_rows.max()):
            raise ValueError(f"the q columns have {self.values.shape[0]:,} rows, the log "
                             f"{int(data.source_rows.max()) + 1:,}: read them from the same log")
        return self.values[data.source_rows]

    @classmethod
    def from_frame(cls, frame, columns: Sequence[str]) -> "QTable":
        """The ``columns`` (q_0 .. q_{K-1}, in action order) of a frame in the log's schema."""
        if len(columns) < 2:
            raise ValueError("q columns: give one per action (at least 2)")
        missing = [c for c in columns if c not in frame.columns]
        if missing:
            raise LogValidationError(missing[0], "q column is missing")
        return cls(np.column_stack([_bounded_column(frame, c) for c in columns]), tuple(columns))

    @classmethod
    def from_parquet(cls, path: str | os.PathLike, columns: Sequence[str]) -> "QTable":
        """The ``columns`` of a Parquet log (a file or a folder of parts), row for row."""
        parts = parquet_parts(path)
        missing = [c for c in columns if c not in parts.schema.names]
        if missing:
            raise LogValidationError(missing[0], "q column is missing")
        return cls.from_frame(parts.read(list(columns)).to_pandas(), columns)


def _linear_design(features: np.ndarray, actions: np.ndarray, k: int) -> np.ndarray:
    onehot = np.zeros((actions.size, k))
    onehot[np.arange(actions.size), actions] = 1.0
    return np.hstack([features, onehot, (onehot[:, :, None] * features[:, None, :])
                      .reshape(actions.size, -1)])


class RewardModel:
    """A cross-fitted reward model of kind ``kind`` (in :data:`REWARD_MODELS`)."""

    def __init__(self, kind: str, folds: int = FOLDS, seed: int = 0):
        if kind not in REWARD_MODELS:
            raise ValueError(f"reward_model = {kind!r}: must be one of {', '.join(REWARD_MODELS)}"
                             " or precomputed q columns")
        _sklearn()
        self.kind, self.folds, self.seed = kind, int(folds), int(seed)

    def _check(self, data: LoggedData) -> None:
        if self.kind == "logistic":
            bad = ~np.isin(data.rewards, (0.0, 1.0))
            if bad.any():
                first = int(np.argmax(bad))
                raise LogValidationError("reward", "reward_model 'logistic' needs rewards 0 "
                                         "or 1 (use 'ridge' or 'hgb')", int(bad.sum()),
                                         int(data.source_rows[first]))

    def _fit(self, features, actions, rewards, weights, k: int):
        from sklearn.ensemble import HistGradientBoostingRegressor
        from sklearn.linear_model import LogisticRegression, Ridge

        if self.kind == "hgb":
            model = HistGradientBoostingRegressor(categorical_features=[features.shape[1]],
                                                  random_state=self.seed)
            return model.fit(np.column_stack([features, actions]), rewards,
                             sample_weight=weights)
        design = _linear_design(features, actions, k)
        if self.kind == "ridge":
            return Ridge(alpha=1.0).fit(design, rewards, sample_weight=weights)
        if np.unique(rewards).size < 2:  # one class in the fold: q is that reward
            return float(rewards[0])
        return LogisticRegression(max_iter=1000).fit(design, rewards, sample_weight=weights)

    def _predict(self, model, features: np.ndarray, k: int) -> np.ndarray:
        """q(x_i, a) for every action: (n, K)."""
        n, d = features.shape
        if isinstance(model, float):
            return np.full((n, k), model)
        if self.kind == "hgb":
            return np.column_stack([model.predict(np.column_stack([features, np.full(n, a)]))
                                    for a in range(k)])
        beta = np.ravel(model.coef_)
        delta = beta[d + k:].reshape(k, d)
        z = (features @ beta[:d])[:, None] + beta[d:d + k] + features @ delta.T
        z = z + float(np.ravel(model.intercept_)[0])
        return z if self.kind == "ridge" else 1.0 / (1.0 + np.exp(-z))

    def cross_fitted(self, data: LoggedData, k: int, counts: np.ndarray | None = None
                     ) -> np.ndarray:
        """q(x_i, a) (n_steps, K) on a one-step log, each fold's rows scored by the model
        fitted on the other folds (rows split at random, seeded)."""
        self._check(data)
        n = data.n_steps
        folds = np.random.default_rng(self.seed).permutation(n) % max(min(self.folds, n), 2)
        actions = data.actions.astype(np.int64)
        q = np.empty((n, k))
        for fold in np.unique(folds):
            fit_rows, score_rows = folds != fold, folds == fold
            model = self._fit(data.features[fit_rows], actions[fit_rows], data.rewards[fit_rows],
                              None if counts is None else counts[fit_rows], k)
            q[score_rows] = self._predict(model, data.features[score_rows], k)
        return q

    def fitted(self, data: LoggedData, k: int, counts: np.ndarray | None = None):
        """The model fitted on all of ``data``: a function from a log to its q (n, K), for
        parts the model never saw (held out)."""
        self._check(data)
        model = self._fit(data.features, data.actions.astype(np.int64), data.rewards,
                          counts, k)
        return lambda other: self._predict(model, other.features, k)


def _checked(model: "str | QTable", data: LoggedData, k: int) -> "RewardModel | QTable":
    if data.n_rollouts != data.n_steps:
        raise ValueError("a reward model needs a one-step (bandit) log: every rollout a "
                         "single row")
    if isinstance(model, QTable):
        if model.values.shape[1] != k:
            raise ValueError(f"the q columns give {model.values.shape[1]} actions, the policy "
                             f"has {k}")
        return model
    return RewardModel(model)


def cross_fitted_q(model: "str | QTable", data: LoggedData, k: int,
                   counts: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """q(x, a) (n, K) on the one-step log ``data``, each row from a model that never saw it
    (cross-fitted; or the precomputed columns)."""
    checked = _checked(model, data, k)
    if isinstance(checked, QTable):
        return checked.q(data)
    return RewardModel(checked.kind, seed=seed).cross_fitted(data, k, counts)


def held_out_q(model: "str | QTable", data: LoggedData, others: Sequence[LoggedData], k: int,
               counts: np.ndarray | None = None, seed: int = 0) -> list[np.ndarray]:
    """q(x, a) on each log of ``others`` from the model fitted on all of ``data``, which never
    saw them (or the precomputed columns)."""
    checked = _checked(model, data, k)
    if isinstance(checked, QTable):
        return [checked.q(other) for other in others]
    if not others:
        return []
    predict = RewardModel(checked.kind, seed=seed).fitted(data, k, counts)
    return [predict(other) for other in others]
