"""Wide softmax policies (recommenders with many actions): the T = 1, cv = 0 step against
scikit-learn's multinomial logistic regression, side by side in one process.

Run:  python benchmarks/softmax_wide.py                    # the three shapes below
      python benchmarks/softmax_wide.py --shapes 80x23x1e4  # K x d x rows

With cv = 0, no cap and nonnegative rewards, the first inner step of iPoWER from theta = 0 is a
weighted multinomial logistic regression: maximise sum_i c_i log pi_theta(a_i | x_i) -
l2 ||theta||^2 with c_i = R_i w_i / N. scikit-learn's ``LogisticRegression(solver="lbfgs")``
solves the same problem given ``sample_weight = c_i``, ``C = 1 / (2 l2)`` and the intercept as a
penalised feature column (``fit_intercept=False``), on the rows with c_i > 0 (the best input a
user who knows it would give it: zero-weight rows change nothing). Each shape runs in a fresh
process; per shape it prints:

* ``fit_s``: ``IPower(policy="softmax", iterations=1, cv=0, cap=None).fit(data)`` end to end,
  from a LoggedData (default strategy, so "model" with Hessian-free steps at this size);
* ``step_s``: the inner step alone (``solve_model`` on the same surrogate);
* ``sklearn_s`` at its default ``tol`` (1e-4) and ``sklearn_tight_s`` at ``tol=1e-8``, each with
  the largest difference of predicted probabilities from ours on the logged contexts;
* ``dense_step_s``: the same step forming the exact Hessian (shapes up to p = 2,000);
* ``exact_gap``: at 10^4 rows and p <= 2,000, the largest relative difference between the model
  strategy's theta and the exact strategy's (one CVXPY program over every row), when
  ``--exact`` is given (it takes minutes);
* ``peak_rss_mib`` of the whole process.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import pandas as pd

L2 = 1e-4
SHAPES = "80x23x1e4,80x23x1e5,100x50x1e5"


def make_data(k: int, d: int, n: int, seed: int = 0):
    """n logged rounds of a softmax logging policy over d - 1 Gaussian features plus intercept;
    Bernoulli rewards whose rate depends on the action and the context."""
    from ipower_cvx import LoggedData, SoftmaxPolicy

    rng = np.random.default_rng(seed)
    names = [f"x_{j}" for j in range(d - 1)]
    X = rng.normal(size=(n, d - 1))
    logging = SoftmaxPolicy(0.3 * rng.normal(size=(k, d)), features=names, n_actions=k)
    actions, logp = logging.sample(X, rng)
    beta = rng.normal(size=(k, d)) / np.sqrt(d)
    rate = 1 / (1 + np.exp(-(logging.design(X) * beta[actions.astype(int)]).sum(axis=1) + 1))
    frame = pd.DataFrame(X, columns=names)
    frame["action"] = actions.astype(np.int64)
    frame["log_propensity"] = logp
    frame["reward"] = (rng.random(n) < rate).astype(np.float64)
    return LoggedData.from_frame(frame)


def run(k: int, d: int, n: int, exact: bool) -> dict:
    from sklearn.linear_model import LogisticRegression

    from ipower_cvx import IPower, SoftmaxPolicy
    from ipower_cvx.bounds import OffPolicyEstimator
    from ipower_cvx.program import solve_model, solve_surrogate

    data = make_data(k, d, n)
    out = {"shape": f"K={k} d={d} n={n:.0e}", "params": k * d}
    t0 = time.perf_counter()
    fit = IPower(policy="softmax", iterations=1, cv=0.0, cap=None, l2=L2, n_actions=k).fit(data)
    out["fit_s"] = time.perf_counter() - t0
    out["strategy"] = fit.strategy_

    start = SoftmaxPolicy(features=data.feature_names, n_actions=k)
    surrogate = OffPolicyEstimator(data, start).surrogate(start.params, cap=None, cv=0.0, l2=L2)
    t0 = time.perf_counter()
    step = solve_model(surrogate)
    out["step_s"] = time.perf_counter() - t0
    ours = start.with_params(step.params).predict_proba(data.features)
    out["fit_equals_step"] = float(np.abs(fit.policy_.params - step.params).max())

    keep = surrogate.coef > 0
    X1 = np.column_stack([data.features, np.ones(n)])[keep]
    for label, tol in (("sklearn", 1e-4), ("sklearn_tight", 1e-8)):
        t0 = time.perf_counter()
        sk = LogisticRegression(solver="lbfgs", C=1 / (2 * L2), fit_intercept=False, tol=tol,
                                max_iter=100_000).fit(X1, data.actions[keep].astype(int),
                                                      sample_weight=surrogate.coef[keep])
        out[f"{label}_s"] = time.perf_counter() - t0
        theirs = sk.predict_proba(np.column_stack([data.features, np.ones(n)]))
        out[f"{label}_prob_gap"] = float(np.abs(theirs - ours).max())
        out[f"step_over_{label}"] = out["step_s"] / out[f"{label}_s"]
        out[f"fit_over_{label}"] = out["fit_s"] / out[f"{label}_s"]
    if k * d <= 2000:
        t0 = time.perf_counter()
        dense = solve_model(surrogate, hessian="dense")
        out["dense_step_s"] = time.perf_counter() - t0
        out["dense_gap"] = float(np.abs(dense.params - step.params).max()
                                 / np.abs(dense.params).max())
    if exact and n <= 10_000 and k * d <= 2000:
        t0 = time.perf_counter()
        reference = solve_surrogate(surrogate)
        out["exact_step_s"] = time.perf_counter() - t0
        out["exact_gap"] = float(np.abs(reference.params - step.params).max()
                                 / np.abs(reference.params).max())
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", default=SHAPES, help=f"K x d x rows, comma-separated "
                        f"(default {SHAPES})")
    parser.add_argument("--exact", action="store_true", help="also the exact strategy at 10^4 rows")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        k, d, n = args.one.split("x")
        print(json.dumps(run(int(k), int(d), int(float(n)), args.exact)))
        return
    rows = []
    for shape in args.shapes.split(","):
        proc = subprocess.run([sys.executable, __file__, "--one", shape]
                              + (["--exact"] if args.exact else []), capture_output=True, text=True)
        if proc.returncode:
            raise SystemExit(proc.stderr)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(pd.DataFrame(rows).set_index("shape").T)


if __name__ == "__main__":
    main()
