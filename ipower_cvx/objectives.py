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

import numpy as np

from .bounds import AnchorState, OffPolicyObjective, Surrogate
from .errors import ParameterError
from .estimators import Estimate, _t_quantile, importance_weights
from .policies import GaussianPolicy, Policy, SoftmaxPolicy, discrete
from .reward_models import ContinuousQ, QValues
from .terms import ExpAffineTerms, RowLogTerms, SoftLabelTerms, Term

def doubly_robust(objective: OffPolicyObjective, policy: Policy, q: QValues, cap: float | None,
                  log_weights: np.ndarray | None = None) -> tuple[float, float, float]:
    """DR of any ``policy`` (a greedy one too) on the one-step log of ``objective``, with the
    reward model's q (``QValues``: an (n, K) table, or a ContinuousQ whose direct term is a
    Monte Carlo average), and its 95% Student-t interval (the rows' terms y_i = w_i (R_i - q_i)
    + sum_a pi(a | x_i) q(x_i, a) taken as independent draws): (value, low, high).
    ``log_weights`` are l(theta) - l_0, when known."""
    if log_weights is None:
        log_weights = objective.source.loglik(policy) - objective.logging_loglik
    w = importance_weights(log_weights, cap)
    logged, direct = _logged_and_direct(objective, policy, q)
    y = w * (objective.returns - logged) + direct
    m, n = objective.counts, float(objective.n_logged)
    mean = float(m @ y) / n
    sd = float(np.sqrt(m @ (y - mean) ** 2 / (n - 1))) if n > 1 else float("nan")
    half = float(_t_quantile(int(round(n))) * sd / np.sqrt(n))
    return mean, mean - half, mean + half


def _logged_and_direct(objective: OffPolicyObjective, policy: Policy, q: QValues
                       ) -> tuple[np.ndarray, np.ndarray]:
    """q(x_i, a_i) at the logged actions, and the direct term sum_a pi(a | x_i) q(x_i, a)."""
    if isinstance(q, ContinuousQ):
        return q.logged, q.direct(gaussian(policy), objective.phi)
    rows = np.arange(q.shape[0])
    probabilities = discrete(policy).probabilities(objective.phi)
    return (q[rows, objective.actions.astype(np.int64)],
            np.einsum("ik,ik->i", probabilities, q))


def with_dr(est: Estimate, dr: tuple[float, float, float]) -> Estimate:
    """``est`` with its DR fields set."""
    return replace(est, dr=dr[0], dr_ci_low=dr[1], dr_ci_high=dr[2])


class Objective(ABC):
    """An estimator the loop maximises: its value at an iterate and its bound at an anchor.
    A new objective is a subclass and an entry in :data:`OBJECTIVES`."""

    def penalised(self, objective: OffPolicyObjective, state: AnchorState, cap: float | None,
                  baseline: float, l2: float = 0.0) -> float:
        """The objective at the iterate of ``state`` (its estimates and log weights) minus
        ``l2`` ||theta||^2; ``baseline`` is the control variate of the anchor's bound."""
        params = state.params
        return float(self.value(objective, state, cap, baseline) - l2 * params @ params)

    @abstractmethod
    def value(self, objective: OffPolicyObjective, state: AnchorState, cap: float | None,
              baseline: float) -> float:
        """The objective at the iterate of ``state``."""

    @abstractmethod
    def surrogate(self, objective: OffPolicyObjective, state: AnchorState, *, cap: float | None,
                  cv: float, baseline: float | None, l2: float) -> Surrogate:
        """Its concave lower bound at the iterate of ``state``, tight there."""


class IPS(Objective):
    """b + (1/N) sum m_i (R_i - b) w_i: the paper's objective (b = cv b*, or ``baseline``)."""

    def penalised(self, objective, state, cap, baseline, l2=0.0):
        est, params = state.estimate, state.params  # one expression: the stop test compares
        # these to 1e-13
        return float(baseline + est.ips - baseline * est.mean_weight - l2 * params @ params)

    def value(self, objective, state, cap, baseline):
        return self.penalised(objective, state, cap, baseline)

    def surrogate(self, objective, state, *, cap, cv, baseline, l2):
        return objective.surrogate(state.params, cap=cap, cv=cv, baseline=baseline, l2=l2,
                                   state=state)


class SNIPS(Objective):
    """The self-normalised estimate, by Dinkelbach's method: the ips bound with b = SNIPS(nu)."""

    def value(self, objective, state, cap, baseline):
        return float(state.estimate.snips)

    def surrogate(self, objective, state, *, cap, cv, baseline, l2):
        return objective.surrogate(state.params, cap=cap, baseline=state.estimate.snips, l2=l2,
                                   state=state)


@dataclass(frozen=True)
class DoublyRobust(Objective):
    """(1/N) sum m_i [w_i (R_i - q_i) + sum_a pi(a | x_i) q(x_i, a)], with ``q`` the reward
    model's values on the loop's rows (cross-fitted): an (n, K) table for discrete actions;
    for real ones a :class:`~ipower_cvx.reward_models.ContinuousQ`, the sum over actions then
    being M draws from pi_nu at each anchor, importance-weighted (docs/design.md)."""

    q: QValues

    def value(self, objective, state, cap, baseline):
        policy = objective.policy.with_params(state.params)
        return doubly_robust(objective, policy, self.q, cap, objective.log_weights_of(state))[0]

    def surrogate(self, objective, state, *, cap, cv, baseline, l2):
        anchor, n, m = state.params, objective.n_logged, objective.counts
        policy = objective.policy.with_params(anchor)
        w = importance_weights(objective.log_weights_of(state), cap)
        loglik = objective.log_weights_of(state) + objective.logging_loglik
        phi = objective.phi
        if isinstance(self.q, ContinuousQ):
            sampled, offset = self._sampled_rows(objective, policy, self.q)
            coef = m * (objective.returns - self.q.logged) * w / n
            return objective.bound(anchor, loglik, coef, 0.0, l2, sampled, offset)
        q = self.q
        coef = m * (objective.returns - q[np.arange(q.shape[0]),
                                          objective.actions.astype(np.int64)]) * w / n
        # sum_a pi(a|x) q(x, a) = min_a q + sum_a pi(a|x) (q(x, a) - min_a q): every virtual
        # coefficient >= 0, so the virtual rows are log terms only
        low = q.min(axis=1)
        probabilities = discrete(policy).probabilities(phi)
        virtual = (m / n)[:, None] * probabilities * (q - low[:, None])
        extra: tuple[Term, ...]
        if isinstance(policy, SoftmaxPolicy):  # every action of a context from its one row
            extra = (SoftLabelTerms(objective.policy, phi, virtual,
                                    policy.log_probabilities(phi)),)
        else:
            context, action = np.nonzero(virtual > 0)
            extra = (RowLogTerms(objective.policy, phi[context], action.astype(np.float64),
                                 virtual[context, action],
                                 np.log(probabilities[context, action])),)
        return objective.bound(anchor, loglik, coef, 0.0, l2, extra, float(m @ low) / n)

    @staticmethod
    def _sampled_rows(objective: OffPolicyObjective, anchor: Policy, q: ContinuousQ
                      ) -> tuple[tuple[Term, ...], float]:
        """Real actions: the virtual rows (x_i, a_ij), a_ij the M draws from pi_nu, with
        coefficients v_ij = m_i q(x_i, a_ij) / (M N) of the ratios pi_theta / pi_nu: log
        terms where v >= 0, exp-affine ones (slope grad log pi_nu(a_ij | x_i)) where v < 0."""
        policy = gaussian(anchor)
        phi = objective.phi
        draws = q.actions_of(policy, phi)
        values = q.predict(draws)
        n, k = draws.shape
        v = ((objective.counts / (objective.n_logged * k))[:, None] * values).ravel()
        rows, actions = np.repeat(np.arange(n), k), draws.ravel()
        extra: tuple[Term, ...] = ()
        pos, neg = v > 0, v < 0
        if pos.any():
            extra += (RowLogTerms(objective.policy, phi[rows[pos]], actions[pos], v[pos],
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

    def value(self, objective, state, cap, baseline):
        mean, second = _moments(_centred(objective, state, cap, baseline), objective)
        return float(baseline + mean - self.variance_penalty
                     * np.sqrt(max(second - mean ** 2, 0.0) / objective.n_logged))

    def surrogate(self, objective, state, *, cap, cv, baseline, l2):
        b = float(baseline) if baseline is not None else cv * state.estimate.baseline
        n = objective.n_logged
        x = _centred(objective, state, cap, b)
        mean, second = _moments(x, objective)
        s = float(np.sqrt(max(second - mean ** 2, 0.0)))
        # sqrt(V) <= V / (2 s) + s / 2 holds for any s > 0; a zero variance (every X_i equal)
        # takes the smallest s float64 resolves on the terms' scale (tight up to it)
        s = max(s, 1e-12 * max(float(np.abs(x).max()), 1e-300))
        alpha = self.variance_penalty / (2.0 * s * np.sqrt(n))
        kappa = 1.0 + 2.0 * alpha * mean
        m = objective.counts
        coef = kappa * m * x / n
        square = -alpha * m * x * x / n
        exp_rows, squared_rows = coef < 0, square < 0
        anchor = state.params
        grads = objective.loglik_grad(anchor, exp_rows | squared_rows)  # one pass for both
        index = np.cumsum(exp_rows | squared_rows) - 1
        loglik = objective.log_weights_of(state) + objective.logging_loglik
        extra = (ExpAffineTerms(square[squared_rows], 2.0 * grads[index[squared_rows]], anchor),)
        offset = -alpha * mean ** 2 - self.variance_penalty * s / (2.0 * np.sqrt(n))
        return objective.bound(anchor, loglik, coef, b, l2, extra, offset,
                               exp_grad=grads[index[exp_rows]])


#: the objectives by name (``IPower(objective=...)``, ``--objective``)
OBJECTIVES: dict[str, type[Objective]] = {"ips": IPS, "snips": SNIPS, "dr": DoublyRobust,
                                          "crm": VariancePenalised}


def make_objective(name: str, variance_penalty: float = 1.0, q: QValues | None = None
                   ) -> Objective:
    """The objective ``name`` with its parameters: crm's lambda, dr's q."""
    if name == "crm":
        return VariancePenalised(variance_penalty)
    if name == "dr":
        if q is None:
            raise ParameterError("objective = 'dr' needs a reward model's q(x, a)")
        return DoublyRobust(q)
    return OBJECTIVES[name]()


def _centred(objective: OffPolicyObjective, state: AnchorState, cap: float | None,
             b: float) -> np.ndarray:
    """X_i = (R_i - b) w_i."""
    return (objective.returns - b) * importance_weights(objective.log_weights_of(state), cap)


def _moments(x: np.ndarray, objective: OffPolicyObjective) -> tuple[float, float]:
    """(sum m_i X_i / N, sum m_i X_i^2 / N)."""
    m, n = objective.counts, objective.n_logged
    return float(m @ x) / n, float(m @ (x * x)) / n


def gaussian(policy: Policy) -> GaussianPolicy:
    if not isinstance(policy, GaussianPolicy):
        raise ParameterError(f"a reward model over real actions needs a gaussian policy, not "
                         f"{policy.family}")
    return policy
