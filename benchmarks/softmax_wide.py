"""Wide softmax policies (recommenders with many actions): the T = 1, cv = 0 step against
scikit-learn's multinomial logistic regression, side by side in one process.

Run:  python benchmarks/softmax_wide.py                 # the grid below
      python benchmarks/softmax_wide.py --shapes 80x23x1e4:uniform:0.5  # K x d x rows:logging:rate

The grid: K = 80 actions over d = 23 inputs (the Open Bandit Dataset's shape, 1,840
parameters) at 10^4 rows, under a uniform, a softmax and a skewed logging policy (logits of
scale 0, 0.3 and 1.5), with rare (0.3%) and common (50%) rewards; and 10^5 rows of the softmax
logging policy, common rewards. The table ends with the worst and the best ratio.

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
* ``sklearn_s`` at the loosest ``tol`` of 1e-4, 1e-6, 1e-8, 1e-10 whose predicted probabilities
  agree with ours to 1e-6 on the logged contexts (``sklearn_tol``, ``sklearn_prob_gap``), and
  ``fit_over_sklearn``, ``step_over_sklearn``: the ratios the acceptance reads;
* ``passes``: the fit's data passes (its history's);
* ``T5_cv0_s``: the T = 5 fit at cv = 0 (``tol=0``: five steps), beside ``sklearn_T5_s``, the
  same loop with lbfgs inside (:func:`sklearn_power`: the weights recomputed from its own
  iterate each time, warm-started, at the loosest tolerance from the one found above down
  whose last iterate's probabilities agree with ours to 1e-6: ``sklearn_T5_tol``,
  ``T5_prob_gap``; ``sklearn_T5_first_s`` at the first tolerance tried), and their ratio
  ``T5_over_sklearn``;
* ``absent_actions``: actions no weighted row took. scikit-learn leaves them out of its model
  where ours keeps every action, so with rare rewards the two solve different problems and no
  ratio is given (the worst and best are over the shapes where the problems are the same);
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
SHAPES = ",".join([f"80x23x1e4:{logging}:{rate}" for logging in ("uniform", "softmax", "skewed")
                   for rate in (0.003, 0.5)] + ["80x23x1e5:softmax:0.5"])
#: the scale of the logging policy's logits
LOGGING = {"uniform": 0.0, "softmax": 0.3, "skewed": 1.5}


def make_data(k: int, d: int, n: int, logging: str = "softmax", rate: float = 0.27,
              seed: int = 0):
    """n logged rounds of a softmax logging policy (logits of scale LOGGING[logging]) over
    d - 1 Gaussian features plus intercept; Bernoulli rewards whose log-odds depend on the
    action and the context, shifted so that about ``rate`` of them are positive."""
    from ipower_cvx import LoggedData, SoftmaxPolicy

    rng = np.random.default_rng(seed)
    names = [f"x_{j}" for j in range(d - 1)]
    X = rng.normal(size=(n, d - 1))
    policy = SoftmaxPolicy(LOGGING[logging] * rng.normal(size=(k, d)), features=names,
                           n_actions=k)
    actions, logp = policy.sample(X, rng)
    beta = rng.normal(size=(k, d)) / np.sqrt(d)
    odds = (policy.design(X) * beta[actions.astype(int)]).sum(axis=1) + np.log(rate / (1 - rate))
    frame = pd.DataFrame(X, columns=names)
    frame["action"] = actions.astype(np.int64)
    frame["log_propensity"] = logp
    frame["reward"] = (rng.random(n) < 1 / (1 + np.exp(-odds))).astype(np.float64)
    return LoggedData.from_frame(frame)


def sklearn_power(data, k: int, keep: np.ndarray, tol: float, iterations: int) -> np.ndarray:
    """Iterative PoWER at cv = 0 with scikit-learn's lbfgs as the inner solver, as a user who
    knows it would write it: each iteration the weights c_i = R_i pi_theta(a_i | x_i) / p_i / N
    at the current theta (theta = 0 first: pi = 1 / K), then lbfgs on the rows of c_i > 0,
    warm-started. The last iterate's probabilities on the logged contexts (an action no
    weighted row took has probability 0: scikit-learn has no column for it)."""
    from sklearn.linear_model import LogisticRegression

    n = data.n_rollouts
    X1 = np.column_stack([data.features, np.ones(n)])
    labels = data.actions.astype(int)
    model = LogisticRegression(solver="lbfgs", C=1 / (2 * L2), fit_intercept=False, tol=tol,
                               max_iter=100_000, warm_start=True)
    probabilities = np.full((n, k), 1.0 / k)
    for _ in range(iterations):
        pi = probabilities[np.arange(n), labels]
        c = data.rewards * pi * np.exp(-data.log_propensities) / n
        model.fit(X1[keep], labels[keep], sample_weight=c[keep])
        probabilities = np.zeros_like(probabilities)
        probabilities[:, model.classes_] = model.predict_proba(X1)
    return probabilities


def run(k: int, d: int, n: int, logging: str, rate: float, exact: bool) -> dict:
    from sklearn.linear_model import LogisticRegression

    from ipower_cvx import IPower, SoftmaxPolicy
    from ipower_cvx.estimators import OffPolicyEstimator
    from ipower_cvx.program import solve_model, solve_surrogate

    data = make_data(k, d, n, logging, rate)
    out = {"shape": f"K={k} d={d} n={n:.0e} {logging} {rate:g}", "params": k * d,
           "positive": float((data.rewards > 0).mean())}
    t0 = time.perf_counter()
    fit = IPower(policy="softmax", iterations=1, cv=0.0, cap=None, l2=L2, n_actions=k).fit(data)
    out["fit_s"] = time.perf_counter() - t0
    out["strategy"], out["passes"] = fit.strategy_, int(fit.history_["passes"].sum())

    start = SoftmaxPolicy(features=data.feature_names, n_actions=k)
    surrogate = OffPolicyEstimator(data, start).surrogate(start.params, cap=None, cv=0.0, l2=L2)
    t0 = time.perf_counter()
    step = solve_model(surrogate)
    out["step_s"] = time.perf_counter() - t0
    ours = start.with_params(step.params).predict_proba(data.features)
    out["fit_equals_step"] = float(np.abs(fit.policy_.params - step.params).max())

    keep = surrogate.coef > 0
    X1 = np.column_stack([data.features, np.ones(n)])[keep]
    labels = data.actions[keep].astype(int)
    for tol in (1e-4, 1e-6, 1e-8, 1e-10):
        t0 = time.perf_counter()
        sk = LogisticRegression(solver="lbfgs", C=1 / (2 * L2), fit_intercept=False, tol=tol,
                                max_iter=100_000).fit(X1, labels,
                                                      sample_weight=surrogate.coef[keep])
        out["sklearn_s"], out["sklearn_tol"] = time.perf_counter() - t0, tol
        # (a class absent from the weighted rows has no column: its probability is 0)
        theirs = np.zeros_like(ours)
        theirs[:, sk.classes_] = sk.predict_proba(np.column_stack([data.features, np.ones(n)]))
        out["sklearn_prob_gap"] = float(np.abs(theirs - ours).max())
        if out["sklearn_prob_gap"] <= 1e-6:
            break
    # scikit-learn drops the actions no weighted row took, where ours keeps all K: with rare
    # rewards that is another problem, and its probabilities stay apart (no ratio then)
    out["absent_actions"] = k - len(sk.classes_)
    same = out["sklearn_prob_gap"] <= 1e-6
    out["step_over_sklearn"] = out["step_s"] / out["sklearn_s"] if same else float("nan")
    out["fit_over_sklearn"] = out["fit_s"] / out["sklearn_s"] if same else float("nan")
    if same:  # T = 5 at cv = 0, beside the same loop with scikit-learn's fit inside
        t0 = time.perf_counter()
        five = IPower(policy="softmax", iterations=5, cv=0.0, cap=None, l2=L2, n_actions=k,
                      tol=0.0).fit(data)
        out["T5_cv0_s"] = time.perf_counter() - t0
        out["T5_cv0_passes"] = int(five.history_["passes"].sum())
        five_probs = five.policy_.predict_proba(data.features)
        for tol in (t for t in (1e-6, 1e-8, 1e-10, 1e-12) if t <= out["sklearn_tol"]):
            t0 = time.perf_counter()  # (five steps each a little off can add up: tighter)
            theirs = sklearn_power(data, k, surrogate.coef > 0, tol, 5)
            out["sklearn_T5_s"], out["sklearn_T5_tol"] = time.perf_counter() - t0, tol
            out.setdefault("sklearn_T5_first_s", out["sklearn_T5_s"])  # at the T = 1 tol
            out["T5_prob_gap"] = float(np.abs(five_probs - theirs).max())
            if out["T5_prob_gap"] <= 1e-6:
                break
        out["T5_over_sklearn"] = out["T5_cv0_s"] / out["sklearn_T5_s"]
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
        size, logging, rate = (args.one.split(":") + ["softmax", "0.27"])[:3]
        k, d, n = size.split("x")
        print(json.dumps(run(int(k), int(d), int(float(n)), logging, float(rate), args.exact)))
        return
    rows = []
    for shape in args.shapes.split(","):
        proc = subprocess.run([sys.executable, __file__, "--one", shape]
                              + (["--exact"] if args.exact else []), capture_output=True, text=True)
        if proc.returncode:
            raise SystemExit(proc.stderr)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    table = pd.DataFrame(rows).set_index("shape")
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(table.T)
    for column in ("fit_over_sklearn", "step_over_sklearn", "T5_over_sklearn"):  # same problems
        ratios = table[column].dropna()
        print(f"{column}: worst {ratios.max():.3g} ({ratios.idxmax()}), best {ratios.min():.3g} "
              f"({ratios.idxmin()})")


if __name__ == "__main__":
    main()
