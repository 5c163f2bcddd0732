"""Which inner solver for an unconstrained Hessian-free step: the trust region alone, or
L-BFGS first (scipy's, one pass an evaluation) and the trust region from where it stops.

Run:  python benchmarks/inner_solvers.py
      python benchmarks/inner_solvers.py --shapes 100x50x1e5:uniform:0.5  # K x d x rows:logging:rate

Each shape (the softmax logs of ``benchmarks/softmax_wide.py``) runs in a process of its own,
one BLAS thread, cv = 0: the step from theta = 0 (where a fit starts; the softmax's
preconditioner blocks are then one Gram) and the step from the first step's optimum (where
every later outer iteration starts; they are K Grams). Both solvers finish with the trust
region's verified optimum, so only the time and the data passes differ; ``prob_gap`` is the
largest difference of the two optima's probabilities. Times are the best of ``--repeats``.
``rule`` is what :func:`ipower_cvx.program.model.starts_quasi_newton` picks (``QN_BLOCK_MIN``), and
``rule_is_faster`` whether that pick took less time.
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


def run(shape: str, repeats: int) -> list[dict]:
    from ipower_cvx import SoftmaxPolicy
    from ipower_cvx._threads import blas_threads
    from ipower_cvx.bounds import OffPolicyEstimator
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.program import model, solve_model

    size, logging, rate = shape.split(":")
    k, d, n = (int(float(v)) for v in size.split("x"))
    data = make_data(k, d, n, logging, float(rate))
    start = SoftmaxPolicy(features=data.feature_names, n_actions=k)
    source = InMemory(data)
    estimator = OffPolicyEstimator(source, start)
    rule = model.starts_quasi_newton
    modes = {"trust region": lambda hessian, *_: False,
             "L-BFGS first": lambda hessian, *_: hessian == "free"}
    rows = []
    with blas_threads(1):
        first = solve_model(estimator.surrogate(start.params, cap=None, cv=0.0, l2=L2)).params
        for anchor_name, anchor in (("theta = 0", start.params), ("first optimum", first)):
            found = {}
            for name, starts in modes.items():
                model.starts_quasi_newton = starts
                seconds = []
                for _ in range(repeats):
                    surrogate = estimator.surrogate(anchor, cap=None, cv=0.0, l2=L2)
                    before = source.passes
                    t0 = time.perf_counter()
                    params = solve_model(surrogate).params
                    seconds.append(time.perf_counter() - t0)
                    passes = source.passes - before
                found[name] = (min(seconds), passes, params)
            model.starts_quasi_newton = rule
            picked = "L-BFGS first" if rule("free", d, anchor, False) else "trust region"
            p = [start.with_params(v[2]).predict_proba(data.features) for v in found.values()]
            (t_tr, n_tr, _), (t_qn, n_qn, _) = found.values()
            rows.append({"shape": shape, "anchor": anchor_name, "trust_region_s": t_tr,
                         "trust_region_passes": n_tr, "lbfgs_first_s": t_qn,
                         "lbfgs_first_passes": n_qn, "prob_gap": float(np.abs(p[0] - p[1]).max()),
                         "rule": picked, "rule_is_faster": found[picked][0] == min(t_tr, t_qn)})
    return rows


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
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(table)
    best = np.minimum(table["trust_region_s"], table["lbfgs_first_s"])
    picked = np.where(table["rule"] == "L-BFGS first", table["lbfgs_first_s"],
                      table["trust_region_s"])
    print(f"the rule's pick / the faster: worst {np.max(picked / best):.2f}, "
          f"total {picked.sum() / best.sum():.2f} (trust region alone: "
          f"{table['trust_region_s'].sum() / best.sum():.2f}, L-BFGS first always: "
          f"{table['lbfgs_first_s'].sum() / best.sum():.2f})")


if __name__ == "__main__":
    main()
