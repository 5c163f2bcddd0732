"""The tests' shared references: the formulas of docs/design.md written again with scipy,
independent of the package's classes, and the command-line runner. Tests import them from
here, never from one another."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from scipy import optimize, special, stats

from conftest import make_logs
from ipower_cvx import LoggedData, LogisticPolicy, SoftmaxPolicy


def run(*args, cwd=None):
    """``ipower-cvx ARGS`` in a process of its own."""
    return subprocess.run([sys.executable, "-m", "ipower_cvx", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def reference_log_prob(policy, params, phi, a):
    """log pi written from the formulas with scipy, independent of the family classes."""
    if isinstance(policy, LogisticPolicy):
        return special.log_expit((2 * a - 1) * (phi @ params))
    if isinstance(policy, SoftmaxPolicy):
        z = phi @ params.reshape(policy.n_actions, -1).T
        return z[np.arange(len(a)), a.astype(int)] - special.logsumexp(z, axis=1)
    if policy.learn_sigma:
        tau = params[-1]
        mean, sd = phi @ params[:-1] / tau, tau**-0.5
    else:
        mean, sd = phi @ params, policy.sigma
    return stats.norm.logpdf(a, loc=mean, scale=sd)


def reference_weights(data, policy, params, cap=None):
    """w_i(theta) = exp(l_i(theta) - l_0i), capped, from scipy's log-densities."""
    phi = policy.design(data.features)
    l = np.add.reduceat(reference_log_prob(policy, params, phi, data.actions), data.starts)
    w = np.exp(l - data.logging_loglik)
    return w if cap is None else np.minimum(w, cap)


def reference_estimate(estimator, params, baseline):
    """J_hat(theta) = b + mean (R_i - b) w_i(theta)."""
    data = estimator.data
    w = reference_weights(data, estimator.policy, params)
    return baseline + np.mean((data.returns - baseline) * w)


def estimated_cost(data, policy, params, cap=None, column=0):
    """C_hat(theta) = (1/N) sum_i S_i w_i(theta) of one cost column."""
    return float(np.mean(data.total_costs[:, column] * reference_weights(data, policy, params,
                                                                         cap)))


def with_costs(case: str, seed: int, signed_costs: bool = False, **kwargs):
    """A log of ``make_logs`` with a cost column that the action moves."""
    data, logging = make_logs(case, seed=seed, **kwargs)
    frame = data.to_frame()
    rng = np.random.default_rng(seed + 100)
    base = 1.0 + 0.5 * np.tanh(frame["action"].to_numpy()) + 0.2 * rng.random(len(frame))
    frame["cost"] = base - (1.3 if signed_costs else 0.0)
    return LoggedData.from_frame(frame), logging


def reference_surrogate(s):
    """L_nu(theta) written again from docs/design.md's formula, with scipy's log-densities."""
    obj = s.estimator
    data = obj.data

    def value(theta):
        l = np.add.reduceat(reference_log_prob(obj.policy, theta, obj.phi, data.actions),
                            data.starts)
        pos, neg = s.coef >= 0, s.coef < 0
        out = s.baseline + s.coef[pos] @ (1 + l[pos] - s.anchor_loglik[pos])
        out += s.coef[neg] @ np.exp(obj.loglik_grad(s.anchor)[neg] @ (theta - s.anchor))
        return out - s.l2 * theta @ theta

    return value


def scipy_argmax(s):
    """argmax of :func:`reference_surrogate` by scipy: L-BFGS-B, then exact Newton steps."""
    value = reference_surrogate(s)
    bounds = None
    if getattr(s.estimator.policy, "learn_sigma", False):  # the precision must stay positive
        bounds = [(None, None)] * (s.anchor.size - 1) + [(1e-6, None)]
    result = optimize.minimize(lambda p: -value(p), s.anchor, jac=lambda p: -s.gradient(p),
                               method="L-BFGS-B", bounds=bounds,
                               options={"maxiter": 10000, "gtol": 1e-13, "ftol": 1e-15})
    # finish with exact Newton steps on scipy's side so both ends are converged to 1e-10
    return optimize.minimize(lambda p: -value(p), result.x, jac=lambda p: -s.gradient(p),
                             hess=lambda p: -s.hessian(p), method="trust-exact",
                             options={"gtol": 1e-12}).x
