r"""The estimators the outer loop can maximise, each with its concave lower bound at an anchor
nu (derived in docs/design.md). With w_i = w_i(theta) the (capped) importance weights,
m_i the multiplicities, N = sum m_i and b the control variate:

* ``ips``: J(theta) = b + (1/N) sum_i m_i (R_i - b) w_i, the paper's objective;
* ``snips``: S(theta) = sum_i m_i R_i w_i / sum_i m_i w_i, maximised by Dinkelbach's method: the
  IPS bound with b = S(nu) recomputed at every anchor; any theta whose bound beats its value
  at nu has S(theta) > S(nu) (uncapped);
* ``dr`` (bandits, a reward model q): (1/N) sum_i m_i [w_i (R_i - q(x_i, a_i))
  + sum_a pi_theta(a | x_i) q(x_i, a)]; for discrete actions the second sum is bounded by log
  terms on virtual rows (x_i, a) after subtracting min_a q(x_i, a), which leaves it unchanged
  since the probabilities sum to one; for real ones it is M draws from pi_nu, importance-
  weighted, each a log or exp-affine term by the sign of q;
* ``crm``: mu(theta) - lambda sqrt(V(theta) / N), with X_i = (R_i - b) w_i, mu = b + mean X and
  V = mean X^2 - (mean X)^2 (counterfactual risk minimisation, as in POEM); bounded through
  sqrt(V) <= V / (2 s) + s / 2 (s = sqrt V(nu)), mean(X)^2 >= its tangent at nu and
  X_i^2 <= X_i(nu)^2 exp(2 g_i . (theta - nu)).

Every bound equals its objective at nu and lies below it everywhere without a cap, so the
objective never decreases across outer iterations (the MM property).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from .bounds import Surrogate
from .errors import ParameterError
from .estimates import Estimate, _t_quantile, importance_weights
from .estimators import AnchorState, BoundSettings, OffPolicyEstimator
from .policies import Policy, discrete
from .reward_models import VIRTUAL_ACTIONS, ContinuousQ, QValues
from .terms import ExpAffineTerms, RowLogTerms, Term

def doubly_robust(estimator: OffPolicyEstimator, policy: Policy, q: QValues, cap: float | None,
                  log_weights: np.ndarray | None = None) -> tuple[float, float, float]:
    """DR of any ``policy`` (a greedy one too) on the one-step log of ``objective``, with the
    reward model's q (``QValues``: an (n, K) table, or a ContinuousQ whose direct term is a
    Monte Carlo average), and its 95% Student-t interval (the rows' terms y_i = w_i (R_i - q_i)
    + sum_a pi(a | x_i) q(x_i, a) taken as independent draws): (value, low, high).
    ``log_weights`` are l(theta) - l_0, when known."""
    if log_weights is None:
        log_weights = estimator.source.loglik(policy) - estimator.logging_loglik
    w = importance_weights(log_weights, cap)
    logged, direct = _logged_and_direct(estimator, policy, q)
    y = w * (estimator.returns - logged) + direct
    m, n = estimator.counts, float(estimator.n_logged)
    mean = float(m @ y) / n
    sd = float(np.sqrt(m @ (y - mean) ** 2 / (n - 1))) if n > 1 else float("nan")
    half = float(_t_quantile(int(round(n))) * sd / np.sqrt(n))
    return mean, mean - half, mean + half


def _logged_and_direct(estimator: OffPolicyEstimator, policy: Policy, q: QValues
                       ) -> tuple[np.ndarray, np.ndarray]:
    """q(x_i, a_i) at the logged actions, and the direct term sum_a pi(a | x_i) q(x_i, a)."""
    if isinstance(q, ContinuousQ):
        return q.logged, q.direct(real_actions(policy), estimator.phi)
    rows = np.arange(q.shape[0])
    probabilities = discrete(policy).probabilities(estimator.phi)
    return (q[rows, estimator.actions.astype(np.int64)],
            np.einsum("ik,ik->i", probabilities, q))


def with_dr(est: Estimate, dr: tuple[float, float, float]) -> Estimate:
    """``est`` with its DR fields set."""
    return replace(est, dr=dr[0], dr_ci_low=dr[1], dr_ci_high=dr[2])


class Objective(ABC):
    """What the outer loop maximises: its value at an iterate and its concave bound at an
    anchor, over the training part's importance-sampled estimator (:class:`OffPolicyEstimator`).

    An objective describes itself, so that the fit never branches on its name: ``name``,
    whether it ``needs_reward_model`` (set through :meth:`with_reward_model`), whether it
    ``streams`` (is maximised row by row on a streamed or distributed one-step log, with no
    per-rollout vector on the driver), whether its bound may hold an exp-affine term for
    ``every_rollout`` (the memory guard counts their gradients), and how many rows its bound
    reads per logged step (:meth:`rows_per_step`). A new objective is a subclass; an entry in
    :data:`OBJECTIVES` also names it for ``--objective``. ``IPower(objective=...)`` takes a
    name or an instance."""

    name: ClassVar[str] = ""
    needs_reward_model: ClassVar[bool] = False
    streams: ClassVar[bool] = False
    every_rollout: ClassVar[bool] = False
    #: the objective's own settings, declared as :class:`~ipower_cvx.params.Param` fields
    #: (name, default None meaning "not given", help, rule): ``IPower`` arguments and ``fit``
    #: flags once the objective is in :data:`OBJECTIVES`, and :meth:`from_params`' fields
    parameters: ClassVar[tuple[dict[str, Any], ...]] = ()

    @classmethod
    def from_params(cls, params: Any) -> Objective:
        """The objective of this class named by ``--objective``, with the fit's arguments
        (``params``: the checked IPower parameters): its own :attr:`parameters` where they
        were given, the dataclass's defaults elsewhere."""
        given = {spec["name"]: getattr(params, spec["name"], None) for spec in cls.parameters}
        return cls(**{k: v for k, v in given.items() if v is not None})

    def with_reward_model(self, q: QValues) -> Objective:
        """This objective with a reward model's values on the loop's rows (unused by most)."""
        return self

    def rows_per_step(self, policy: Policy) -> int:
        """Rows its bound holds per logged step (the exact strategy's size grows with them)."""
        return 1

    def penalised(self, estimator: OffPolicyEstimator, state: AnchorState, cap: float | None,
                  baseline: float, l2: float = 0.0) -> float:
        """The objective at the iterate of ``state`` (its estimates and log weights) minus
        ``l2`` ||theta||^2; ``baseline`` is the control variate of the anchor's bound."""
        params = state.params
        return float(self.value(estimator, state, cap, baseline) - l2 * params @ params)

    @abstractmethod
    def value(self, estimator: OffPolicyEstimator, state: AnchorState, cap: float | None,
              baseline: float) -> float:
        """The objective at the iterate of ``state``."""

    @abstractmethod
    def surrogate(self, estimator: OffPolicyEstimator, state: AnchorState,
                  bound: BoundSettings) -> Surrogate:
        """Its concave lower bound at the iterate of ``state``, tight there, built as ``bound``
        says (cap, control variate, ridge)."""

    def reanchored(self, estimator: OffPolicyEstimator, state: AnchorState,
                   surrogate: Surrogate, params: np.ndarray,
                   bound: BoundSettings) -> Surrogate | None:
        """The bound at the same anchor ``state`` with the parts that need no importance
        weight re-anchored at ``params`` (None: nothing to re-anchor). See
        :meth:`DoublyRobust.reanchored`."""
        return None


class IPS(Objective):
    """b + (1/N) sum m_i (R_i - b) w_i: the paper's objective (b = cv b*, or ``baseline``)."""

    name, streams = "ips", True

    def penalised(self, estimator, state, cap, baseline, l2=0.0):
        est, params = state.estimate, state.params  # one expression: the stop test compares
        # these to 1e-13
        return float(baseline + est.ips - baseline * est.mean_weight - l2 * params @ params)

    def value(self, estimator, state, cap, baseline):
        return self.penalised(estimator, state, cap, baseline)

    def surrogate(self, estimator, state, bound):
        return estimator.surrogate(state.params, **bound.of_estimator(), state=state)


class SNIPS(Objective):
    """The self-normalised estimate, by Dinkelbach's method: the ips bound with b = SNIPS(nu)."""

    name, streams = "snips", True

    def value(self, estimator, state, cap, baseline):
        return float(state.estimate.snips)

    def surrogate(self, estimator, state, bound):
        return estimator.surrogate(state.params, cap=bound.cap, baseline=state.estimate.snips,
                                   l2=bound.l2, state=state)


@dataclass(frozen=True)
class DoublyRobust(Objective):
    """(1/N) sum m_i [w_i (R_i - q_i) + sum_a pi(a | x_i) q(x_i, a)], with ``q`` the reward
    model's values on the loop's rows (cross-fitted): an (n, K) table for discrete actions;
    for real ones a :class:`~ipower_cvx.reward_models.ContinuousQ`, the sum over actions then
    being M draws from pi_nu at each anchor, importance-weighted (docs/design.md)."""

    q: QValues | None = None

    name: ClassVar[str] = "dr"
    needs_reward_model: ClassVar[bool] = True
    every_rollout: ClassVar[bool] = True

    def with_reward_model(self, q):
        return replace(self, q=q)

    def _q(self) -> QValues:
        if self.q is None:
            raise ParameterError("objective = 'dr' needs a reward model's q(x, a) "
                                 "(reward_model=...)")
        return self.q

    def rows_per_step(self, policy):
        """The logged row and its virtual rows (x_i, a), one per action (or per draw)."""
        return 1 + getattr(policy, "n_actions", VIRTUAL_ACTIONS)

    def value(self, estimator, state, cap, baseline):
        policy = estimator.policy.with_params(state.params)
        return doubly_robust(estimator, policy, self._q(), cap, estimator.log_weights_of(state))[0]

    def reanchored(self, estimator, state, surrogate, params, bound):
        """The direct term sum_a pi_theta(a | x) q(x, a) needs no importance weight: its
        minorant is re-anchored at ``params`` (mu) while the logged rows' terms stay anchored at
        nu (``state``). Each such bound lies below f = (the logged terms' bound at nu) + (the
        exact direct term) and touches it at mu, so maximising them in turn never lowers f,
        itself below the objective and tight at nu: MM within the step, the steps no longer
        cut short by a direct term bounded at nu alone (docs/design.md)."""
        if isinstance(self._q(), ContinuousQ):
            return None  # (its virtual actions are draws from pi_nu)
        return self.surrogate(estimator, state, bound, direct_at=params,
                              exp_grad=surrogate.exp_grad)

    def surrogate(self, estimator, state, bound, direct_at=None, exp_grad=None):
        cap, l2 = bound.cap, bound.l2  # its control variate is q's: no cv, no baseline
        anchor, n, m = state.params, estimator.n_logged, estimator.counts
        policy = estimator.policy.with_params(anchor)
        w = importance_weights(estimator.log_weights_of(state), cap)
        loglik = estimator.log_weights_of(state) + estimator.logging_loglik
        phi = estimator.phi
        q = self._q()
        if isinstance(q, ContinuousQ):
            sampled, offset = self._sampled_rows(estimator, policy, q)
            coef = m * (estimator.returns - q.logged) * w / n
            return estimator.bound(anchor, loglik, coef, 0.0, l2, sampled, offset)
        coef = m * (estimator.returns - q[np.arange(q.shape[0]),
                                          estimator.actions.astype(np.int64)]) * w / n
        # sum_a pi(a|x) q(x, a) = min_a q + sum_a pi(a|x) (q(x, a) - min_a q): every virtual
        # coefficient >= 0, so the virtual rows are log terms only
        low = q.min(axis=1)
        direct = discrete(policy if direct_at is None else policy.with_params(direct_at))
        probabilities = direct.probabilities(phi)
        virtual = (m / n)[:, None] * probabilities * (q - low[:, None])
        extra = (direct.virtual_terms(phi, virtual, probabilities),)
        return estimator.bound(anchor, loglik, coef, 0.0, l2, extra, float(m @ low) / n,
                               exp_grad=exp_grad)

    @staticmethod
    def _sampled_rows(estimator: OffPolicyEstimator, anchor: Policy, q: ContinuousQ
                      ) -> tuple[tuple[Term, ...], float]:
        """Real actions: the virtual rows (x_i, a_ij), a_ij the M draws from pi_nu, with
        coefficients v_ij = m_i q(x_i, a_ij) / (M N) of the ratios pi_theta / pi_nu: log
        terms where v >= 0, exp-affine ones (slope grad log pi_nu(a_ij | x_i)) where v < 0."""
        policy = real_actions(anchor)
        phi = estimator.phi
        draws = q.actions_of(policy, phi)
        values = q.predict(draws)
        n, k = draws.shape
        v = ((estimator.counts / (estimator.n_logged * k))[:, None] * values).ravel()
        rows, actions = np.repeat(np.arange(n), k), draws.ravel()
        extra: tuple[Term, ...] = ()
        pos, neg = v > 0, v < 0
        if pos.any():
            extra += (RowLogTerms(estimator.policy, phi[rows[pos]], actions[pos], v[pos],
                                  policy.log_prob(phi[rows[pos]], actions[pos])),)
        if neg.any():
            extra += (ExpAffineTerms(v[neg], policy.grad_log_prob(phi[rows[neg]], actions[neg]),
                                     policy.params),)
        return extra, 0.0


@dataclass(frozen=True)
class VariancePenalised(Objective):
    """mu - lambda sqrt(V / N) with X_i = (R_i - b) w_i (counterfactual risk minimisation);
    ``variance_penalty`` is lambda."""

    variance_penalty: float = 1.0

    name: ClassVar[str] = "crm"
    every_rollout: ClassVar[bool] = True
    parameters = (dict(name="variance_penalty", default=None, help="crm's lambda: maximise "
                       "mean - lambda sqrt(variance / N) (1 unless given).", low=0,
                       optional=True, metavar="LAMBDA"),)

    def __post_init__(self) -> None:
        # the bound needs lambda >= 0 (a negative one rewards variance: no lower bound)
        value = self.variance_penalty
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise ParameterError(f"variance_penalty = {value!r}: must be a number >= 0, not "
                                 f"{type(value).__name__}")
        if not (np.isfinite(value) and value >= 0):
            raise ParameterError(f"variance_penalty = {value!r}: must be a finite number >= 0")
        object.__setattr__(self, "variance_penalty", float(value))

    def value(self, estimator, state, cap, baseline):
        mean, second = _moments(_centred(estimator, state, cap, baseline), estimator)
        return float(baseline + mean - self.variance_penalty
                     * np.sqrt(max(second - mean ** 2, 0.0) / estimator.n_logged))

    def surrogate(self, estimator, state, bound):
        cap, baseline, l2 = bound.cap, bound.baseline, bound.l2
        b = float(baseline) if baseline is not None else bound.cv * state.estimate.baseline
        n = estimator.n_logged
        x = _centred(estimator, state, cap, b)
        mean, second = _moments(x, estimator)
        s = float(np.sqrt(max(second - mean ** 2, 0.0)))
        # sqrt(V) <= V / (2 s) + s / 2 holds for any s > 0; a zero variance (every X_i equal)
        # takes the smallest s float64 resolves on the terms' scale (tight up to it)
        s = max(s, 1e-12 * max(float(np.abs(x).max()), 1e-300))
        alpha = self.variance_penalty / (2.0 * s * np.sqrt(n))
        kappa = 1.0 + 2.0 * alpha * mean
        m = estimator.counts
        coef = kappa * m * x / n
        square = -alpha * m * x * x / n
        exp_rows, squared_rows = coef < 0, square < 0
        anchor = state.params
        grads = estimator.loglik_grad(anchor, exp_rows | squared_rows)  # one pass for both
        index = np.cumsum(exp_rows | squared_rows) - 1
        loglik = estimator.log_weights_of(state) + estimator.logging_loglik
        extra = (ExpAffineTerms(square[squared_rows], 2.0 * grads[index[squared_rows]], anchor),)
        offset = -alpha * mean ** 2 - self.variance_penalty * s / (2.0 * np.sqrt(n))
        return estimator.bound(anchor, loglik, coef, b, l2, extra, offset,
                               exp_grad=grads[index[exp_rows]])


#: the objectives by name (``IPower(objective=...)``, ``--objective``)
OBJECTIVES: dict[str, type[Objective]] = {cls.name: cls for cls in (IPS, SNIPS, DoublyRobust,
                                                                    VariancePenalised)}


def resolve_objective(spec: Any, params: Any) -> Objective:
    """The objective ``spec`` names (with the fit's arguments ``params``), or ``spec`` itself
    when it is an :class:`Objective`. An objective's own parameter given beside an objective
    that does not take it, or beside an instance that holds its own, is refused."""
    named = OBJECTIVES.get(spec) if isinstance(spec, str) else None
    own = {s["name"] for s in (type(spec) if isinstance(spec, Objective) else named or
                                Objective).parameters}
    for cls in OBJECTIVES.values():
        for name in (s["name"] for s in cls.parameters):
            value = getattr(params, name, None)
            if value is None:
                continue
            if isinstance(spec, Objective) and name in own:
                raise ParameterError(f"{name} = {value!r} and objective = {spec!r}: the "
                                     f"instance holds its own {name}; give one of them")
            if name not in own:
                raise ParameterError(f"{name} = {value!r}: not a setting of the objective "
                                     f"{getattr(spec, 'name', spec)!r} ({cls.name}'s)")
    if isinstance(spec, Objective):
        return spec
    if isinstance(spec, str) and spec in OBJECTIVES:
        return OBJECTIVES[spec].from_params(params)
    raise ParameterError(f"objective = {spec!r}: must be one of {', '.join(OBJECTIVES)}, or "
                         "an Objective")


def _centred(estimator: OffPolicyEstimator, state: AnchorState, cap: float | None,
             b: float) -> np.ndarray:
    """X_i = (R_i - b) w_i."""
    return (estimator.returns - b) * importance_weights(estimator.log_weights_of(state), cap)


def _moments(x: np.ndarray, estimator: OffPolicyEstimator) -> tuple[float, float]:
    """(sum m_i X_i / N, sum m_i X_i^2 / N)."""
    m, n = estimator.counts, estimator.n_logged
    return float(m @ x) / n, float(m @ (x * x)) / n


def real_actions(policy: Policy) -> Any:
    """``policy`` itself, checked to be a family of real actions that draws them from noise
    (``draws``): the doubly robust direct term's Monte Carlo sum needs it."""
    if policy.discrete or not callable(getattr(policy, "draws", None)):
        raise ParameterError(f"a reward model over real actions needs a family of real "
                             f"actions with draws(phi, noise), not {policy.family}")
    return policy
