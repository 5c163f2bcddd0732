"""Reward models q(x, a) for the doubly robust objective and estimates.

A model is either fitted here, cross-fitted so that no row is scored by a model that saw it
(:class:`RewardModel`: scikit-learn's ``Ridge``, ``LogisticRegression`` for 0/1 rewards, or
``HistGradientBoostingRegressor``; the ``reward`` extra), or read from the log
(:class:`QTable`: precomputed columns q_0 .. q_{K-1}, one per action).

For discrete actions the linear models see [x, onehot(a), x * onehot(a)]: one linear function
of x per action, with a shared ridge penalty, evaluated for every action without building the
(n K) rows; q is an (n, K) table. For real actions they see [x, a, a^2, a x] and q is a
:class:`ContinuousQ`, evaluated at any actions (the direct term's draws).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import partial
from typing import Any
from collections.abc import Callable, Sequence

import numpy as np

from .errors import LogValidationError, MissingExtraError, ParameterError, install_hint
from .features import SPARSE_WIDTH
from .logs import LoggedData, _bounded_column
from .storage import parquet_parts
from .policies import Policy, discrete

REWARD_MODELS = ("ridge", "logistic", "hgb")
#: folds of the cross-fitting
FOLDS = 5
#: draws per context of a continuous policy's action, for the direct term of DR
VIRTUAL_ACTIONS = 16


def _sklearn():
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise MissingExtraError("a fitted reward model needs scikit-learn (or give precomputed "
                                f"q columns): {install_hint('reward', 'scikit-learn')}") from None


@dataclass(frozen=True)
class QTable:
    """Precomputed q(x, a): ``values`` (n_input_rows, K), row r for the log's input row r."""

    values: np.ndarray

    def q(self, data: LoggedData) -> np.ndarray:
        """q(x_i, a) on the rows of ``data`` (any part of the log it was read from)."""
        if self.values.shape[0] <= int(data.source_rows.max()):
            raise ParameterError(f"the q columns have {self.values.shape[0]:,} rows, the log "
                             f"{int(data.source_rows.max()) + 1:,}: read them from the same log")
        return self.values[data.source_rows]

    @classmethod
    def from_frame(cls, frame, columns: Sequence[str]) -> QTable:
        """The ``columns`` (q_0 .. q_{K-1}, in action order) of a frame in the log's schema."""
        if len(columns) < 2:
            raise ParameterError("q columns: give one per action (at least 2)")
        missing = [c for c in columns if c not in frame.columns]
        if missing:
            raise LogValidationError(missing[0], "q column is missing")
        return cls(np.column_stack([_bounded_column(frame, c) for c in columns]))

    @classmethod
    def from_parquet(cls, path: str | os.PathLike, columns: Sequence[str]) -> QTable:
        """The ``columns`` of a Parquet log (a file or a folder of parts), row for row."""
        parts = parquet_parts(path)
        missing = [c for c in columns if c not in parts.schema.names]
        if missing:
            raise LogValidationError(missing[0], "q column is missing")
        return cls.from_frame(parts.read(list(columns)).to_pandas(), columns)


@dataclass(frozen=True, eq=False)
class ContinuousQ:
    """q(x_i, a) of a continuous action on the rows of one log: ``logged`` at the logged
    actions, ``predict`` at any others ((n, M) actions to (n, M) values), and the direct term
    E_{a ~ pi(.|x_i)} q(x_i, a) of a real-action policy estimated by M draws (Gaussian: a = mean + sigma z)
    with fixed standard normals ``noise`` (n, M): the same draws for every policy, so that
    estimates of nearby policies are comparable."""

    predict: Callable[[np.ndarray], np.ndarray]
    logged: np.ndarray
    noise: np.ndarray

    def actions_of(self, policy: Any, phi: np.ndarray) -> np.ndarray:
        """The M draws of each context's action under ``policy`` (a real-action family's
        ``draws`` from the fixed noise), (n, M)."""
        return policy.draws(phi, self.noise)

    def direct(self, policy: Any, phi: np.ndarray) -> np.ndarray:
        """(1/M) sum_j q(x_i, a_ij), (n,)."""
        return self.predict(self.actions_of(policy, phi)).mean(axis=1)


#: q of a one-step log: (n, K) for discrete actions, a ContinuousQ for real ones
QValues = np.ndarray | ContinuousQ


def _continuous_design(features: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[x, a, a^2, a x]: a reward peaked in the action (as a bid's or a dose's) is quadratic."""
    a = actions[:, None]
    return np.hstack([features, a, a * a, a * features])


def _linear_design(features: np.ndarray, actions: np.ndarray, k: int) -> np.ndarray:
    onehot = np.zeros((actions.size, k))
    onehot[np.arange(actions.size), actions] = 1.0
    return np.hstack([features, onehot, (onehot[:, :, None] * features[:, None, :])
                      .reshape(actions.size, -1)])


class RewardModel:
    """A cross-fitted reward model of kind ``kind`` (in :data:`REWARD_MODELS`)."""

    def __init__(self, kind: str, folds: int = FOLDS, seed: int = 0):
        if kind not in REWARD_MODELS:
            raise ParameterError(f"reward_model = {kind!r}: must be one of {', '.join(REWARD_MODELS)}"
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

    def _fit(self, features, actions, rewards, weights, k: int | None):
        """The model on these rows: over K discrete actions, or (``k`` None) real ones."""
        from sklearn.ensemble import HistGradientBoostingRegressor
        from sklearn.linear_model import LogisticRegression, Ridge

        if self.kind == "hgb":
            model = HistGradientBoostingRegressor(
                categorical_features="from_dtype" if k is None else [features.shape[1]],
                random_state=self.seed % 2 ** 32)  # scikit-learn takes 32-bit seeds
            return model.fit(np.column_stack([features, actions]), rewards,
                             sample_weight=weights)
        design = (_continuous_design(features, actions) if k is None
                  else _linear_design(features, actions, k))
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

    def _predict_continuous(self, model, features: np.ndarray, actions: np.ndarray
                            ) -> np.ndarray:
        """q(x_i, a_ij) for actions (n, M): (n, M)."""
        n, m = actions.shape
        if isinstance(model, float):
            return np.full((n, m), model)
        x, a = np.repeat(features, m, axis=0), actions.ravel()
        if self.kind == "hgb":
            values = model.predict(np.column_stack([x, a]))
        elif self.kind == "ridge":
            values = model.predict(_continuous_design(x, a))
        else:
            values = model.predict_proba(_continuous_design(x, a))[:, 1]
        return values.reshape(n, m)

    def _folds(self, n: int) -> np.ndarray:
        return np.random.default_rng(self.seed).permutation(n) % max(min(self.folds, n), 2)

    def continuous(self, data: LoggedData, counts: np.ndarray | None = None,
                   others: Sequence[LoggedData] = ()) -> tuple[ContinuousQ, list[ContinuousQ]]:
        """Real actions: q on ``data`` cross-fitted (each row through the model of the other
        folds), and on each of ``others`` through the model fitted on all of ``data``; the
        draws ``noise`` are seeded."""
        self._check(data)
        folds = self._folds(data.n_steps)
        weight = (lambda rows: None) if counts is None else (lambda rows: counts[rows])
        models = {fold: self._fit(data.design(False)[folds != fold], data.actions[folds != fold],
                                  data.rewards[folds != fold], weight(folds != fold), None)
                  for fold in np.unique(folds)}

        def predict(actions: np.ndarray) -> np.ndarray:
            out = np.empty(actions.shape)
            for fold, model in models.items():
                rows = folds == fold
                out[rows] = self._predict_continuous(model, data.design(False)[rows], actions[rows])
            return out

        rng = np.random.default_rng(self.seed)
        own = ContinuousQ(predict, predict(data.actions[:, None])[:, 0],
                          rng.standard_normal((data.n_steps, VIRTUAL_ACTIONS)))
        if not others:
            return own, []
        whole = self._fit(data.design(False), data.actions, data.rewards, counts, None)
        held = []
        for other in others:
            at = partial(self._predict_continuous, whole, other.design(False))
            held.append(ContinuousQ(at, at(other.actions[:, None])[:, 0],
                                    rng.standard_normal((other.n_steps, VIRTUAL_ACTIONS))))
        return own, held

    def cross_fitted(self, data: LoggedData, k: int, counts: np.ndarray | None = None
                     ) -> np.ndarray:
        """q(x_i, a) (n_steps, K) on a one-step log, each fold's rows scored by the model
        fitted on the other folds (rows split at random, seeded)."""
        self._check(data)
        n = data.n_steps
        folds = self._folds(n)
        actions = data.actions.astype(np.int64)
        q = np.empty((n, k))
        for fold in np.unique(folds):
            fit_rows, score_rows = folds != fold, folds == fold
            model = self._fit(data.design(False)[fit_rows], actions[fit_rows], data.rewards[fit_rows],
                              None if counts is None else counts[fit_rows], k)
            q[score_rows] = self._predict(model, data.design(False)[score_rows], k)
        return q

    def fitted(self, data: LoggedData, k: int, counts: np.ndarray | None = None):
        """The model fitted on all of ``data``: a function from a log to its q (n, K), for
        parts the model never saw (held out)."""
        self._check(data)
        model = self._fit(data.design(False), data.actions.astype(np.int64), data.rewards,
                          counts, k)
        return lambda other: self._predict(model, other.design(False), k)


def reward_values(model: str | QTable, policy: Policy, data: LoggedData,
                  others: Sequence[LoggedData] = (), counts: np.ndarray | None = None,
                  seed: int = 0, own: bool = True) -> tuple[QValues | None, list[QValues]]:
    """q of ``policy``'s actions on the one-step log ``data``, cross-fitted (each row from a
    model that never saw it; None unless ``own``), and on each log of ``others`` from the
    model fitted on all of ``data``, which never saw them. Discrete policies get (n, K)
    tables, Gaussian ones :class:`ContinuousQ`; precomputed columns (a QTable) serve
    discrete policies only."""
    if data.n_rollouts != data.n_steps:
        raise ParameterError("a reward model needs a one-step (bandit) log: every rollout a "
                         "single row")
    if isinstance(model, QTable):
        k = discrete(policy).n_actions
        if model.values.shape[1] != k:
            raise ParameterError(f"the q columns give {model.values.shape[1]} actions, the policy "
                             f"has {k}")
        return (model.q(data) if own else None), [model.q(other) for other in others]
    if data.sparse:
        raise ParameterError(f"reward_model = {model!r} fits on a dense design, and this log's "
                             "categorical columns make a sparse one: give the q columns "
                             "(--q-columns), or fewer levels (a categorical part of at most "
                             f"{SPARSE_WIDTH} columns stays dense)")
    fitted = RewardModel(model, seed=seed)
    if not policy.discrete:
        q, held = fitted.continuous(data, counts, others)
        return (q if own else None), list(held)
    k = discrete(policy).n_actions
    table = fitted.cross_fitted(data, k, counts) if own else None
    if not others:
        return table, []
    predict = fitted.fitted(data, k, counts)
    return table, [predict(other) for other in others]
