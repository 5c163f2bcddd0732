r"""Trust in a learned policy: confidence bounds on the safety part, and the deploy gate that
tests the one candidate there (the parts are :mod:`ipower_cvx.split`'s; the iterate is chosen
by :mod:`ipower_cvx.selection`), in the manner of high-confidence off-policy improvement
(Thomas, Theocharous and Ghavamzadeh, 2015).

The gate (:func:`gate`) passes when a (1 - delta/2) lower bound on the candidate's value exceeds a
(1 - delta/2) upper bound on the logging policy's value, both on the safety part; by the union
bound both hold together with probability at least 1 - delta, so a pass wrongly claims an
improvement at most a fraction delta of the time. Both bounds are on the means of

.. math:: X_i = \min(w_i, c) (R_i - R_{lo}) / (R_{hi} - R_{lo}) \in [0, c]

for the candidate (weights capped at c, which only lowers the mean, since the shifted returns are
nonnegative: the capped estimator's expectation is at most the true value) and of
:math:`(R_i - R_{lo}) / (R_{hi} - R_{lo}) \in [0, 1]` for the logging policy, with [R_lo, R_hi]
the range of every logged return (an assumption: no return lies outside it). Two bounds:

* ``"t"`` (the default): one-sided Student-t, as high-confidence policy improvement does in
  practice. It assumes the mean of the X_i is close to normal: the capped X_i are bounded, so
  the central limit theorem makes this accurate once the safety part holds a few hundred
  rollouts, but not exact, most of all when the weights are skewed (a few at the cap);
* ``"bernstein"``: Maurer and Pontil's (2009) empirical Bernstein bound for variables in [0, b],

  .. math:: \mathbb{E} X \ge \bar X - \sqrt{2 V \ln(2/\delta) / n} - 7 b \ln(2/\delta) / (3 (n - 1)),

  which assumes only independent rollouts and bounded returns (no normality), at the price of
  a range term 7 c ln(2/delta) / 3n: with c = 20 it needs thousands of safety rollouts to pass.

The sample standard deviation is replaced by an upper bound from the moments of w R and w
(sd(w (R - R_lo)) <= sd(w R) + |R_lo| sd(w)), which only lowers the bound.

With budgets B_1..B_m the gate also needs, for each, a (1 - delta/(2 + m)) upper bound on the
candidate's cost at or under B_k (the 2 + m bounds then share delta). Costs have no cap that keeps an upper bound valid,
so that one is a one-sided Student-t bound on the uncapped cost IPS: approximate, and optimistic
when the weights are heavy-tailed (see docs/safety.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any
from dataclasses import dataclass


from .estimates import UNCAPPED, Estimate

if TYPE_CHECKING:
    from .params import Settings

# ------------------------------------------------------------------ bounds
def bernstein_lower(mean: float, sd_bound: float, n: int, b: float, delta: float) -> float:
    """Maurer-Pontil empirical Bernstein lower bound on E X for X in [0, b], n draws, given the
    sample mean and an upper bound on the sample standard deviation; holds w.p. >= 1 - delta."""
    if n < 2:
        return -math.inf
    log_term = math.log(2.0 / delta)
    return mean - math.sqrt(2.0 * sd_bound ** 2 * log_term / n) - 7.0 * b * log_term / (3.0 * (n - 1))


def t_lower(mean: float, sd: float, n: int, delta: float) -> float:
    """One-sided (1 - delta) Student-t lower bound on a mean: exact for normal draws, and by the
    central limit theorem approximately so for bounded ones."""
    if n < 2:
        return -math.inf
    from scipy.special import stdtrit  # Student's t quantile; scipy.stats loads for a second

    return mean - float(stdtrit(n - 1, 1 - delta)) * sd / math.sqrt(n)


BOUNDS = ("t", "bernstein")


def _lower(mean: float, sd: float, n: int, b: float, delta: float, bound: str) -> float:
    return bernstein_lower(mean, sd, n, b, delta) if bound == "bernstein" else t_lower(mean, sd, n, delta)


def value_lower_bound(est: Estimate, low: float, high: float, cap: float, delta: float,
                      bound: str = "t") -> float:
    """(1 - delta) lower bound on a policy's true value from its estimate with weights capped
    at ``cap`` on returns within [low, high] (see the module's docstring)."""
    width = max(high - low, 1e-300)
    mean = (est.ips - low * est.mean_weight) / width
    sd = (est.y_sd + abs(low) * est.w_sd) / width  # sd(w (R - low)) <= sd(w R) + |low| sd(w)
    return low + width * _lower(mean, sd, est.n_rollouts, cap, delta, bound)


def logging_upper_bound(est: Estimate, low: float, high: float, delta: float,
                        bound: str = "t") -> float:
    """(1 - delta) upper bound on the logging policy's value from its on-policy estimate (all
    weights 1), returns within [low, high]."""
    width = max(high - low, 1e-300)
    mean = (high - est.ips) / width  # 1 - X, also in [0, 1]: its lower bound is X's upper one
    return high - width * _lower(mean, est.y_sd / width, est.n_rollouts, 1.0, delta, bound)


def cost_upper_bound(est: Estimate, delta: float) -> float:
    """One-sided (1 - delta) Student-t upper bound on the mean of the terms w_i S_i."""
    return -t_lower(-est.ips, est.y_sd, est.n_rollouts, delta)


@dataclass(frozen=True)
class GateResult:
    """The deploy gate's verdict, and the bounds it compared (all on the safety part)."""

    passed: bool
    delta: float
    value_lower: float
    logging_upper: float
    #: per constraint in the gate: (its name, its bound, its level: a budget's cost column,
    #: the cost's upper bound, B)
    costs: tuple[tuple[str, float, float], ...] = ()
    n_rollouts: int = 0
    #: per constraint: whether its bound met its level
    met: tuple[bool, ...] = ()

    @property
    def cost_upper(self) -> float | None:
        """The first budget's cost upper bound."""
        return self.costs[0][1] if self.costs else None

    @property
    def budget(self) -> float | None:
        """The first budget's B."""
        return self.costs[0][2] if self.costs else None

    def describe(self) -> str:
        pct = f"{100 * (1 - self.delta):g}%"
        text = (f"{pct} lower bound on the new policy's value {self.value_lower:.5g} "
                f"{'>' if self.value_lower > self.logging_upper else '<='} the logging policy's "
                f"upper bound {self.logging_upper:.5g}")
        for (name, bound, level), met in zip(self.costs, self.met):
            text += (f"; '{name}' bound {bound:.5g} {'meets' if met else 'misses'} its level "
                     f"{level:.5g}")
        return text + f" (safety data: {self.n_rollouts} rollouts)"

    def to_dict(self) -> dict:
        return dict(passed=self.passed, delta=self.delta, value_lower=self.value_lower,
                    logging_upper=self.logging_upper, cost_upper=self.cost_upper,
                    budget=self.budget, n_rollouts=self.n_rollouts,
                    costs=[dict(column=c, cost_upper=u, budget=b) for c, u, b in self.costs])


def gate(candidate: Estimate, logging: Estimate, return_range: tuple[float, float],
         cap: float, delta: float,
         constraints: Sequence[tuple[str, Callable[[float], tuple[float, bool]], float]] = (),
         bound: str = "t") -> GateResult:
    """Test one candidate once on the safety part (see the module's docstring);
    ``constraints`` holds, per constraint in the gate, (its name, its check, its level): the
    check takes the share of delta and gives (its bound, whether the level is met), as
    :func:`gate_check` does."""
    share = delta / (2 + len(constraints))
    low, high = return_range
    lower = value_lower_bound(candidate, low, high, cap, share, bound)
    upper = logging_upper_bound(logging, low, high, share, bound)
    results = [check(share) for _, check, _ in constraints]
    passed = lower > upper and all(ok for _, ok in results)
    return GateResult(passed=bool(passed), delta=delta, value_lower=lower, logging_upper=upper,
                      costs=tuple((name, bound_, level) for (name, _, level), (bound_, _)
                                  in zip(constraints, results)),
                      n_rollouts=candidate.n_rollouts, met=tuple(ok for _, ok in results))


#: the weight cap of the gate's lower bound when the fit has none (the bound needs one)
GATE_CAP = 20.0


def gate_check(constraint: Any, estimate: Estimate, delta: float) -> tuple[float, bool]:
    """A constraint's one-sided 1 - delta bound on the safety part, and whether it meets the
    constraint's level: its own ``gate_bound``, else (a budget's) the upper Student-t bound at
    or under ``level``."""
    own = getattr(constraint, "gate_bound", None)
    if callable(own):
        bound, ok = own(estimate, delta)
        return float(bound), bool(ok)
    bound = cost_upper_bound(estimate, delta)
    return bound, bound <= float(constraint.level)


def deploy_gate(safety, policy, args: Settings, budgets: Sequence, parts: tuple) -> GateResult:
    """The gate step: the one candidate ``policy`` tested once on the safety part (its
    estimator ``safety``), with the return range of every part of the log (``parts``) and
    each budget's cost bound."""
    low = min(p.return_range[0] for p in parts)
    high = max(p.return_range[1] for p in parts)
    cap = args.cap if args.cap is not None else GATE_CAP
    assert args.safety is not None, "the gate runs with a delta only"
    checks = [(c.name, lambda share, c=c, est=est: gate_check(c, est, share), c.level)
              for c in budgets if (est := c.gate_estimate(safety, policy)) is not None]
    return gate(safety.estimate_of(policy, cap), safety.logging_estimate(UNCAPPED),
                (low, high), cap, args.safety, checks, args.safety_bound)
