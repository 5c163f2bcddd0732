"""Which inner solver for an unconstrained Hessian-free step: the trust region alone (the
package's), or L-BFGS first (scipy's, one pass of value and gradient an evaluation) and the
trust region from where it stops.

Run:  python benchmarks/inner_solvers.py
      python benchmarks/inner_solvers.py --shapes 100x50x1e5:uniform:0.5  # K x d x rows:logging:rate

Each shape (the softmax logs of ``benchmarks/softmax_wide.py``, cv = 0) runs in a process of
its own and reports, for both solvers:

* the step from theta = 0, where a fit starts (the softmax's preconditioner blocks are then one
  Gram), and the step from the first step's optimum, where the next outer iteration starts
  (they are K Grams), on one BLAS thread, best of ``--repeats``;
* the whole T = 5 fit at cv = 0 (``tol=0``), default settings otherwise, with the
  fit's inner steps swapped for L-BFGS first in the second run.

Both solvers end with the trust region's verified optimum, so only time and data passes
differ; ``prob_gap`` is the largest difference of the two optima's probabilities.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).parent))
from softmax_wide import L2, make_data  # noqa: E402

SHAPES = ("80x23x1e4:uniform:0.5,80x23x1e4:softmax:0.5,80x23x1e4:skewed:0.5,"
          "100x50x1e5:uniform:0.5,100x50x1e5:skewed:0.5")
#: L-BFGS stops once its gradient is this far under the anchor's (largest entry)
GTOL = 1e-4


def lbfgs_first(surrogate, solver="CLARABEL", constraint=None, hessian="auto"):
    """L-BFGS on the surrogate's value and gradient (order-1 passes) to GTOL, then the trust
    region from there; constrained steps as the package takes them."""
    from scipy.optimize import minimize

    from ipower_cvx.program import solve_model

    if constraint is not None:
        return solve_model(surrogate, solver, constraint, hessian)
    scale, l2 = surrogate.scale, surrogate.l2

    def negated(theta):
        value, grad, _ = surrogate.model(theta, order=1)
        return (-(value - l2 * theta @ theta) / scale, -(grad - 2 * l2 * theta) / scale)

    first = negated(surrogate.anchor)[1]
    point = minimize(negated, surrogate.anchor, jac=True, method="L-BFGS-B",
                     options={"maxcor": 10, "ftol": 1e-15, "maxiter": 300, "maxfun": 300,
                              "gtol": GTOL * float(np.abs(first).max())}).x
    return solve_model(surrogate, solver, constraint, hessian, start=point)


def _steps(estimator, source, data, start, repeats: int) -> list[dict]:
    from ipower_cvx.program import solve_model

    solvers = {"trust_region": solve_model, "lbfgs_first": lbfgs_first}
    first = solve_model(estimator.surrogate(start.params, cap=None, cv=0.0, l2=L2)).params
    rows = []
    for anchor_name, anchor in (("theta = 0", start.params), ("first optimum", first)):
        row, optima = {"anchor": anchor_name}, []
        for name, solve in solvers.items():
            seconds = []
            for _ in range(repeats):
                surrogate = estimator.surrogate(anchor, cap=None, cv=0.0, l2=L2)
                before = source.passes
                t0 = time.perf_counter()
                params = solve(surrogate).params
                seconds.append(time.perf_counter() - t0)
            row[f"{name}_s"], row[f"{name}_passes"] = min(seconds), source.passes - before
            optima.append(start.with_params(params).predict_proba(data.features))
        row["prob_gap"] = float(np.abs(optima[0] - optima[1]).max())
        rows.append(row)
    return rows


def run(shape: str, repeats: int) -> list[dict]:
    from ipower_cvx import IPower, SoftmaxPolicy, optimizer
    from ipower_cvx._threads import blas_threads
    from ipower_cvx.estimators import OffPolicyEstimator
    from ipower_cvx.datapass import InMemory

    size, logging, rate = shape.split(":")
    k, d, n = (int(float(v)) for v in size.split("x"))
    data = make_data(k, d, n, logging, float(rate))
    start = SoftmaxPolicy(features=data.feature_names, n_actions=k)
    source = InMemory(data)
    with blas_threads(1):
        rows = _steps(OffPolicyEstimator(source, start), source, data, start, repeats)
    fit_row, package = {"anchor": "T = 5 fit"}, optimizer.solve_model
    for name, solve in (("trust_region", package), ("lbfgs_first", lbfgs_first)):
        optimizer.solve_model = solve  # the fit's inner steps (benchmark only)
        t0 = time.perf_counter()
        five = IPower(policy="softmax", iterations=5, cv=0.0, cap=None, l2=L2, n_actions=k,
                      tol=0.0).fit(data)
        fit_row[f"{name}_s"] = time.perf_counter() - t0
        fit_row[f"{name}_passes"] = int(five.history_["passes"].sum())
        fit_row[f"{name}_probs"] = five.policy_.predict_proba(data.features)
    optimizer.solve_model = package
    fit_row["prob_gap"] = float(np.abs(fit_row.pop("trust_region_probs")
                                       - fit_row.pop("lbfgs_first_probs")).max())
    return [{"shape": shape, **row} for row in (*rows, fit_row)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", default=SHAPES)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run(args.one, args.repeats)))
        return
    rows = []
    for shape in args.shapes.split(","):
        proc = subprocess.run([sys.executable, __file__, "--one", shape, "--repeats",
                               str(args.repeats)], capture_output=True, text=True)
        if proc.returncode:
            raise SystemExit(proc.stderr)
        rows += json.loads(proc.stdout.strip().splitlines()[-1])
        print(json.dumps(rows[-1]), file=sys.stderr)
    table = pd.DataFrame(rows).set_index(["shape", "anchor"])
    table["lbfgs_first_over_trust_region"] = table["lbfgs_first_s"] / table["trust_region_s"]
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(table)
    ratio = table["lbfgs_first_over_trust_region"]
    for part, rows_of in (("steps", ratio.drop("T = 5 fit", level="anchor")),
                          ("T = 5 fits", ratio.xs("T = 5 fit", level="anchor"))):
        print(f"L-BFGS first / trust region alone, {part}: best {rows_of.min():.2f}, worst "
              f"{rows_of.max():.2f}")


if __name__ == "__main__":
    main()
