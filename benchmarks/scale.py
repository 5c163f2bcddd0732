"""The model strategy at scale: data-pass speed, time per outer iteration, peak memory.

Run:  python benchmarks/scale.py                 # 10^5, 10^6, 10^7 steps in memory
      python benchmarks/scale.py --streamed 5e7  # plus a streamed Parquet log of 5x10^7 steps

Each size runs in a fresh subprocess, so its peak RSS is its own (read before any reference
runs in that process). The log is a logistic bandit: 4 Gaussian features, a logistic logging
policy, nonnegative rewards. Per size it prints:

* ``pass_rows_s``: rows per second of one full data pass (value, gradient and Hessian of the log
  terms, as each model step takes);
* ``iter_s``: wall time per outer iteration of ``IPower(strategy="model")`` (cap 20, cv 0.99,
  3 iterations: signed returns, log and exp-affine terms);
* ``peak_rss_mib`` of that fit;
* the T = 1, cv = 0 step (nonnegative rewards: a weighted logistic regression) by the model
  strategy and by scikit-learn's ``LogisticRegression(solver="newton-cholesky")`` with the
  bound's coefficients as sample weights, ``C = 1 / (2 l2)`` and the intercept as a penalised
  column (as in ipower_cvx), in the same process: both times, their ratio and the relative
  distance between the answers;
* at 10^5 steps, the exact strategy on the same bound, and its ratio to the model strategy.

``--streamed N`` writes an N-step log of rollouts of 50 steps to Parquet (a temporary directory,
or ``--path``) and runs 3 outer iterations of the model strategy on it streamed, in a fresh
process: time per iteration and peak RSS (the target is under 2 GiB).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

L2 = 1e-4
N_FEATURES = 4


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_frame(n: int, seed: int, rollout_length: int | None = None, offset: int = 0) -> pd.DataFrame:
    """n logged steps of a logistic logging policy; rollouts of ``rollout_length`` steps."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, N_FEATURES))
    z = x @ np.array([0.5, -0.3, 0.2, 0.0]) + 0.1
    p_right = 1 / (1 + np.exp(-z))
    action = (rng.random(n) < p_right).astype(np.int64)
    propensity = np.where(action == 1, p_right, 1 - p_right)
    best = (x[:, 0] - x[:, 2] > 0).astype(np.int64)
    reward = np.clip((action == best) + 0.3 * rng.normal(size=n), 0.0, None)
    frame = pd.DataFrame(x, columns=[f"x_{j}" for j in range(N_FEATURES)])
    if rollout_length:
        rows = offset + np.arange(n)
        frame.insert(0, "rollout", rows // rollout_length)
        frame.insert(1, "step", rows % rollout_length)
    frame["action"] = action
    frame["propensity"] = propensity
    frame["reward"] = reward
    return frame


def run_in_memory(n: int) -> dict:
    from sklearn.linear_model import LogisticRegression

    from ipower_cvx import IPower, LoggedData, LogisticPolicy
    from ipower_cvx.bounds import OffPolicyObjective
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.program import solve_model, solve_surrogate

    data = LoggedData.from_frame(make_frame(n, seed=1))
    source = InMemory(data)
    start = LogisticPolicy(features=data.feature_names)
    out = {"steps": n}

    weights = np.random.default_rng(0).random(n)
    t0 = time.perf_counter()
    source.weighted_loglik(start, weights)
    out["pass_rows_s"] = n / (time.perf_counter() - t0)

    t0 = time.perf_counter()
    fit = IPower("logistic", iterations=3, cap=20.0, cv=0.99, l2=L2, strategy="model",
                 compress=False).fit(source)
    out["iter_s"] = (time.perf_counter() - t0) / fit.n_iter_
    out["peak_rss_mib"] = _rss_mib()

    # the T = 1, cv = 0 step against scikit-learn's weighted logistic regression
    objective = OffPolicyObjective(source, start)
    surrogate = objective.surrogate(start.params, cap=None, cv=0.0, l2=L2)
    t0 = time.perf_counter()
    model = solve_model(surrogate)
    out["model_step_s"] = time.perf_counter() - t0
    X1 = np.column_stack([data.features, np.ones(n)])
    t0 = time.perf_counter()
    sk = LogisticRegression(solver="newton-cholesky", C=1 / (2 * L2), fit_intercept=False,
                            tol=1e-10, max_iter=100).fit(X1, data.actions.astype(int),
                                                         sample_weight=surrogate.coef)
    out["sklearn_s"] = time.perf_counter() - t0
    out["model_over_sklearn"] = out["model_step_s"] / out["sklearn_s"]
    out["rel_gap_sklearn"] = float(np.linalg.norm(model.params - sk.coef_.ravel())
                                   / np.linalg.norm(sk.coef_))
    if n <= 100_000:  # the exact program: one exponential cone per step
        signed = objective.surrogate(start.params, cap=20.0, cv=0.99, l2=L2)
        t0 = time.perf_counter()
        exact = solve_surrogate(signed)
        out["exact_step_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fast = solve_model(signed)
        out["model_signed_step_s"] = time.perf_counter() - t0
        out["exact_over_model"] = out["exact_step_s"] / out["model_signed_step_s"]
        out["rel_gap_exact"] = float(np.linalg.norm(fast.params - exact.params)
                                     / np.linalg.norm(exact.params))
    return out


def write_streamed(n: int, path: Path, batch: int = 2_000_000) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    writer = None
    for k, offset in enumerate(range(0, n, batch)):
        table = pa.Table.from_pandas(make_frame(min(batch, n - offset), seed=100 + k,
                                                rollout_length=50, offset=offset),
                                     preserve_index=False)
        if writer is None:
            writer = pq.ParquetWriter(path, table.schema)
        writer.write_table(table, row_group_size=1 << 20)
    writer.close()


def run_streamed(path: Path) -> dict:
    from ipower_cvx import IPower
    from ipower_cvx.datapass import ParquetStream

    t0 = time.perf_counter()
    source = ParquetStream(path)
    open_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = IPower("logistic", iterations=3, cap=20.0, cv=0.99, l2=L2, strategy="model").fit(source)
    seconds = time.perf_counter() - t0
    return {"steps": source.n_steps, "rollouts": source.n_rollouts, "open_s": open_s,
            "iterations": fit.n_iter_, "fit_s": seconds, "iter_s": seconds / fit.n_iter_,
            "pass_rows_s": source.n_steps / open_s, "peak_rss_mib": _rss_mib(),
            "ips_logging": fit.logging_estimate_.ips, "ips_new": fit.estimate_.ips}


def _child(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1e5,1e6,1e7")
    parser.add_argument("--streamed", type=float, help="also run a streamed log of this many steps")
    parser.add_argument("--path", help="where to write the streamed log (default: a temp dir)")
    parser.add_argument("--one", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--stream-file", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_in_memory(int(args.one))))
        return
    if args.stream_file:
        print(json.dumps(run_streamed(Path(args.stream_file))))
        return

    rows = [_child(["--one", str(int(float(s)))]) for s in args.sizes.split(",")]
    table = pd.DataFrame(rows).set_index("steps")
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(table.T)
    if len(rows) > 1:
        first, last = rows[0], rows[-1]
        growth = (last["iter_s"] / first["iter_s"]) / (last["steps"] / first["steps"])
        print(f"time per iteration grows {growth:.2f}x as fast as the rows "
              f"({first['steps']:.0e} -> {last['steps']:.0e}; 1.00 is linear)")
    if args.streamed:
        n = int(args.streamed)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(args.path) if args.path else Path(tmp) / "streamed.parquet"
            t0 = time.perf_counter()
            if not path.exists():
                write_streamed(n, path)
            print(f"wrote {n:.1e} steps to Parquet in {time.perf_counter() - t0:.0f} s")
            print(json.dumps(_child(["--stream-file", str(path)]), indent=1))


if __name__ == "__main__":
    main()
