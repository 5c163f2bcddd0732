"""The model strategy at scale: data-pass speed, time per outer iteration, peak memory.

Run:  python benchmarks/scale.py                 # 10^5, 10^6, 10^7 steps in memory
      python benchmarks/scale.py --sizes "" --grid 1e6  # the grid of shapes alone
      python benchmarks/scale.py --streamed 5e7  # plus a streamed Parquet log of 5x10^7 steps

Each size runs in a fresh subprocess, so its peak RSS is its own. The log is a logistic
bandit: 4 Gaussian features, a logistic logging policy, nonnegative rewards, written to Parquet
first. Per size it prints, every comparison measured side by side in the same process:

* ``load_s``: ``LoggedData.from_parquet`` (read and validation), and its ratio to pyarrow's
  ``read_table`` of the same file (``arrow_read_s``);
* ``fit_s``: ``IPower("logistic", iterations=1, cv=0, cap=None).fit(data)`` end to end from a
  LoggedData, default settings otherwise (duplicate detection included), and ``fit_passes``;
* ``sklearn_s``: scikit-learn's ``LogisticRegression(solver="newton-cholesky")`` on the same
  weighted problem (the bound's coefficients as sample weights, ``C = 1 / (2 l2)``, the
  intercept as a penalised column as in ipower_cvx), handed only the rows of nonzero weight as a
  user who knows it would; ``glum_s``, glum's binomial GLM on the same rows when installed;
  ``fit_over_sklearn``; ``file_fit_over_arrow_sklearn``: (load + fit) over (pyarrow read to
  numpy + scikit-learn); ``rel_gap_sklearn`` between the two answers;
* ``pass_s``: one data pass (value, gradient and Hessian of the log terms, as each model step
  takes), against the BLAS floor X^T (h X) + X^T g on the same rows (``pass_over_blas``);
* ``iter_s``: wall time per outer iteration of ``IPower(strategy="model")`` with cap 20,
  cv 0.99 (signed returns: log and exp-affine terms), 3 iterations; ``peak_rss_mib``;
* at 10^5 steps, the exact strategy on the same signed bound, and its ratio to the model one;
* ``cli_first_row_s``: from launching ``ipower-cvx fit FILE`` to its first history row
  (read, validation, merging, the starting policy's pass), ``cli_fixed_s`` (the same on the
  file's first 1,000 rows: Python start-up, imports, argument checks), ``cli_read_s``
  (pyarrow's read), each the median of 5 runs, and ``cli_first_row_over_arrow`` = (first row
  - fixed) / read; ``cli_import_s``, the imports alone.

``--grid N``: at N rows, each logging policy (uniform, logistic, skewed: logits scaled by 0, 1,
4) with clicks for rewards, rare (0.3%) and common (50%): the T = 1, cv = 0 fit and its inner
step beside scikit-learn's newton-cholesky on the same weighted rows (``prob_gap``, the largest
difference in probability), and the default T = 5 fit; the worst and the best ratio.

``--streamed N`` writes an N-row bandit log (one step per rollout; ``--rollout-length L`` for
rollouts of L steps) to Parquet in row groups of 2^20 rows (a temporary directory, or
``--path``) and runs 3 outer iterations of the model strategy on it streamed, in a fresh
process: time per iteration, passes, the driver's peak RSS, and the time per iteration and row
against the in-memory run at 10^7 rows when it is in ``--sizes``; ``--dask`` also runs it on a
local Dask cluster of 2 workers: the workers' peak RSS and the largest difference in theta;
``--cache-dir DIR`` also runs it streamed with its decoded pieces cached in DIR.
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


#: the grid's logging policies: the scale of the logging policy's logits
LOGGING = {"uniform": 0.0, "logistic": 1.0, "skewed": 4.0}


def make_frame(n: int, seed: int, rollout_length: int | None = None, offset: int = 0,
               logging: str = "logistic", rate: float | None = None) -> pd.DataFrame:
    """n logged steps of a logistic logging policy (logits scaled by LOGGING[logging]);
    rollouts of ``rollout_length`` steps. Rewards: the right action plus noise, clipped at 0;
    or, with ``rate``, clicks (0/1) with about that share positive, likelier for the right
    action."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, N_FEATURES))
    z = LOGGING[logging] * (x @ np.array([0.5, -0.3, 0.2, 0.0]) + 0.1)
    p_right = 1 / (1 + np.exp(-z))
    action = (rng.random(n) < p_right).astype(np.int64)
    propensity = np.where(action == 1, p_right, 1 - p_right)
    best = (x[:, 0] - x[:, 2] > 0).astype(np.int64)
    if rate is None:
        reward = np.clip((action == best) + 0.3 * rng.normal(size=n), 0.0, None)
    else:
        reward = (rng.random(n) < rate * np.where(action == best, 1.5, 0.5)).astype(np.float64)
    frame = pd.DataFrame(x, columns=[f"x_{j}" for j in range(N_FEATURES)])
    if rollout_length:
        rows = offset + np.arange(n)
        frame.insert(0, "rollout", rows // rollout_length)
        frame.insert(1, "step", rows % rollout_length)
    frame["action"] = action
    frame["propensity"] = propensity
    frame["reward"] = reward
    return frame


def newton_cholesky(X, y, weights):
    """scikit-learn's answer to the same weighted problem (C = 1 / (2 l2), the intercept a
    penalised column of X)."""
    from sklearn.linear_model import LogisticRegression

    return LogisticRegression(solver="newton-cholesky", C=1 / (2 * L2), fit_intercept=False,
                              tol=1e-10, max_iter=100).fit(X, y, sample_weight=weights)


def sklearn_power(X1, actions, rewards, log_propensities, iterations: int) -> list[np.ndarray]:
    """Iterative PoWER at cv = 0 with scikit-learn as the inner solver, as a user who knows it
    would write it: each iteration the weights c_i = R_i pi_theta(a_i | x_i) / p_i / N at the
    current theta, then newton-cholesky on the rows of c_i > 0, warm-started from theta. The
    thetas of iterations 1 ... T."""
    from sklearn.linear_model import LogisticRegression

    model = LogisticRegression(solver="newton-cholesky", C=1 / (2 * L2), fit_intercept=False,
                               tol=1e-10, max_iter=100, warm_start=True)
    sign, theta, path = 2.0 * actions - 1.0, np.zeros(X1.shape[1]), []
    for _ in range(iterations):
        log_pi = -np.logaddexp(0.0, -sign * (X1 @ theta))
        c = rewards * np.exp(log_pi - log_propensities) / rewards.size
        keep = c > 0
        theta = model.fit(X1[keep], actions[keep], sample_weight=c[keep]).coef_.ravel().copy()
        path.append(theta)
    return path


def run_in_memory(n: int) -> dict:
    import pyarrow.parquet as pq
    import sklearn.linear_model  # noqa: F401  (imported before anything is timed)

    from ipower_cvx import IPower, LoggedData, LogisticPolicy
    from ipower_cvx.estimators import OffPolicyEstimator
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.program import solve_model, solve_surrogate

    out = {"steps": n}
    tmp = tempfile.TemporaryDirectory()
    path = Path(tmp.name) / "log.parquet"
    make_frame(n, seed=1).to_parquet(path, index=False)
    # first, in a process of its own: the CLI runs beside nothing large, and the reads it is
    # compared with leave nothing in this process's peak memory
    out.update(_child(["--cli-file", str(path)]))

    # the whole T = 1, cv = 0 fit (nonnegative rewards: a weighted logistic regression), from a
    # LoggedData and from the file, beside scikit-learn on the same weighted rows
    t0 = time.perf_counter()
    table = pq.read_table(path)
    out["arrow_read_s"] = time.perf_counter() - t0
    columns = {c: table.column(c).to_numpy() for c in table.column_names}
    out["arrow_read_numpy_s"] = time.perf_counter() - t0
    del table
    t0 = time.perf_counter()
    data = LoggedData.from_parquet(path)
    out["load_s"] = time.perf_counter() - t0
    out["load_over_arrow"] = out["load_s"] / out["arrow_read_s"]
    t0 = time.perf_counter()
    fit = IPower("logistic", iterations=1, cv=0.0, cap=None, l2=L2).fit(data)
    out["fit_s"] = time.perf_counter() - t0
    out["fit_passes"] = int(fit.history_["passes"].sum())

    start = LogisticPolicy(features=data.feature_names)
    source = InMemory(data)
    surrogate = OffPolicyEstimator(source, start).surrogate(start.params, cap=None, cv=0.0, l2=L2)
    keep = surrogate.coef > 0  # the rows a user who knows scikit-learn would hand it
    X1 = np.column_stack([np.column_stack([columns[f"x_{j}"] for j in range(N_FEATURES)]),
                          np.ones(n)])
    t0 = time.perf_counter()
    sk = newton_cholesky(X1[keep], columns["action"][keep], surrogate.coef[keep])
    out["sklearn_s"] = time.perf_counter() - t0
    out["fit_over_sklearn"] = out["fit_s"] / out["sklearn_s"]
    out["file_fit_over_arrow_sklearn"] = ((out["load_s"] + out["fit_s"])
                                          / (out["arrow_read_numpy_s"] + out["sklearn_s"]))
    out["rel_gap_sklearn"] = float(np.linalg.norm(fit.policy_.params - sk.coef_.ravel())
                                   / np.linalg.norm(sk.coef_))
    try:
        from glum import GeneralizedLinearRegressor

        t0 = time.perf_counter()
        GeneralizedLinearRegressor(family="binomial", alpha=2 * L2 / surrogate.coef[keep].sum(),
                                   fit_intercept=False, gradient_tol=1e-10).fit(
            X1[keep], columns["action"][keep], sample_weight=surrogate.coef[keep])
        out["glum_s"] = time.perf_counter() - t0
    except ImportError:
        pass

    # one data pass (value, gradient, Hessian of the log terms) against the BLAS floor on the
    # same rows: X^T (h X) + X^T g
    weights = np.random.default_rng(0).random(n)
    source.weighted_loglik(start, weights)  # the design matrix is then kept, as in a fit
    t0 = time.perf_counter()
    source.weighted_loglik(start, weights)
    out["pass_s"] = time.perf_counter() - t0
    out["pass_rows_s"] = n / out["pass_s"]
    h, g = np.random.default_rng(1).random(n), np.random.default_rng(2).random(n)
    t0 = time.perf_counter()
    X1.T @ (h[:, None] * X1) + X1.T @ g[:, None]
    out["blas_floor_s"] = time.perf_counter() - t0
    out["pass_over_blas"] = out["pass_s"] / out["blas_floor_s"]

    t0 = time.perf_counter()
    signed = IPower("logistic", iterations=3, cap=20.0, cv=0.99, l2=L2, strategy="model",
                    compress=False).fit(source)
    out["iter_s"] = (time.perf_counter() - t0) / signed.n_iter_
    out["peak_rss_mib"] = _rss_mib()
    if n <= 100_000:  # the exact program: one exponential cone per step
        bound = OffPolicyEstimator(source, start).surrogate(start.params, cap=20.0, cv=0.99, l2=L2)
        t0 = time.perf_counter()
        exact = solve_surrogate(bound)
        out["exact_step_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fast = solve_model(bound)
        out["model_signed_step_s"] = time.perf_counter() - t0
        out["exact_over_model"] = out["exact_step_s"] / out["model_signed_step_s"]
        out["rel_gap_exact"] = float(np.linalg.norm(fast.params - exact.params)
                                     / np.linalg.norm(exact.params))
    tmp.cleanup()
    return out


def run_grid_shape(n: int, logging: str, rate: float) -> dict:
    """One shape of the grid: the T = 1, cv = 0 fit from a LoggedData and its inner step,
    beside scikit-learn's newton-cholesky on the same weighted rows (those of c_i > 0); the
    T = 5 fit at cv = 0 beside the same loop with newton-cholesky inside (:func:`sklearn_power`);
    and the default T = 5 fit (cv 0.99, cap 20), which no peer solves."""
    import sklearn.linear_model  # noqa: F401  (imported before anything is timed)

    from ipower_cvx import IPower, LoggedData, LogisticPolicy
    from ipower_cvx.estimators import OffPolicyEstimator
    from ipower_cvx.datapass import InMemory
    from ipower_cvx.program import solve_model

    frame = make_frame(n, seed=1, logging=logging, rate=rate)
    data = LoggedData.from_frame(frame)
    out = {"shape": f"{n:.0e}:{logging}:{rate}", "positive": float((frame["reward"] > 0).mean())}
    t0 = time.perf_counter()
    fit = IPower("logistic", iterations=1, cv=0.0, cap=None, l2=L2).fit(data)
    out["fit_s"] = time.perf_counter() - t0
    out["passes"] = int(fit.history_["passes"].sum())
    start = LogisticPolicy(features=data.feature_names)
    bound = OffPolicyEstimator(InMemory(data), start).surrogate(start.params, cap=None, cv=0.0,
                                                                l2=L2)
    t0 = time.perf_counter()
    solve_model(bound)
    out["step_s"] = time.perf_counter() - t0
    keep = bound.coef > 0
    X1 = np.column_stack([frame.filter(like="x_").to_numpy(), np.ones(n)])
    t0 = time.perf_counter()
    sk = newton_cholesky(X1[keep], frame["action"][keep], bound.coef[keep])
    out["sklearn_s"] = time.perf_counter() - t0
    out["fit_over_sklearn"] = out["fit_s"] / out["sklearn_s"]
    out["step_over_sklearn"] = out["step_s"] / out["sklearn_s"]
    out["prob_gap"] = float(np.abs(fit.policy_.predict_proba(X1[:, :-1])[:, 1]
                                   - sk.predict_proba(X1)[:, 1]).max())
    # T = 5 at cv = 0: every iteration a weighted logistic regression, so scikit-learn can
    # run the same loop (sklearn_power); tol = 0, so that both take five steps
    t0 = time.perf_counter()
    five = IPower("logistic", iterations=5, cv=0.0, cap=None, l2=L2, tol=0.0).fit(data)
    out["T5_cv0_s"] = time.perf_counter() - t0
    out["T5_cv0_passes"] = int(five.history_["passes"].sum())
    t0 = time.perf_counter()
    path = sklearn_power(X1, frame["action"].to_numpy(), frame["reward"].to_numpy(),
                         np.log(frame["propensity"].to_numpy()), 5)
    out["sklearn_T5_s"] = time.perf_counter() - t0
    out["T5_over_sklearn"] = out["T5_cv0_s"] / out["sklearn_T5_s"]
    sk_theta = path[-1]
    out["T5_prob_gap"] = float(np.abs(five.policy_.predict_proba(X1[:, :-1])[:, 1]
                                      - 1 / (1 + np.exp(-X1 @ sk_theta))).max())
    out["T5_iterations"] = five.n_iter_
    t0 = time.perf_counter()
    default = IPower("logistic", iterations=5).fit(data)
    out["default_T5_s"] = time.perf_counter() - t0
    out["default_T5_passes"] = int(default.history_["passes"].sum())
    return out


def _seconds_to_first_row(path: Path) -> float:
    """Seconds from launching ``ipower-cvx fit`` on ``path`` to its first history row."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "ipower_cvx", "fit", str(path), "--policy",
                             "logistic", "--iterations", "1", "--cv", "0", "--cap", "none"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    first = None
    for line in proc.stderr:
        if first is None and line.split()[:2] == ["0", "start"]:
            first = time.perf_counter() - t0
    if proc.wait() or first is None:
        raise SystemExit(f"ipower-cvx fit {path} failed")
    return first


def cli_first_row(path: Path, repeats: int = 5) -> dict:
    """The CLI's first history row (iteration 0: read, validated, merged, the starting
    policy's pass and estimates done) against pyarrow's read of the file.

    The fixed cost (Python start-up, imports, argument checks) is the same command's first
    row on the log's first 1,000 rows; each time is the median of ``repeats`` runs,
    interleaved: ``cli_first_row_over_arrow`` = (first row - fixed cost) / pyarrow's read.
    ``cli_import_s`` is the imports alone, for reference."""
    import pyarrow.parquet as pq

    small = path.with_name("first_rows.parquet")
    pq.write_table(pq.read_table(path).slice(0, 1000), small)
    reads, firsts, fixed = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pq.read_table(path)
        reads.append(time.perf_counter() - t0)
        firsts.append(_seconds_to_first_row(path))
        fixed.append(_seconds_to_first_row(small))
    t1 = time.perf_counter()
    # what fit imports (the package itself loads its heavy modules lazily)
    subprocess.run([sys.executable, "-c", "import ipower_cvx.optimizer, ipower_cvx.datapass"],
                   check=True)
    read, first, base = (float(np.median(v)) for v in (reads, firsts, fixed))
    return {"cli_first_row_s": first, "cli_fixed_s": base, "cli_read_s": read,
            "cli_import_s": time.perf_counter() - t1,
            "cli_first_row_over_arrow": (first - base) / read}


def write_streamed(n: int, path: Path, rollout_length: int | None = None,
                   batch: int = 2_000_000) -> None:
    """An n-step log on disk in row groups of 2^20 rows: a bandit log (no rollout column)
    unless ``rollout_length`` is given."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    writer = None
    for k, offset in enumerate(range(0, n, batch)):
        table = pa.Table.from_pandas(make_frame(min(batch, n - offset), seed=100 + k,
                                                rollout_length=rollout_length, offset=offset),
                                     preserve_index=False)
        if writer is None:
            writer = pq.ParquetWriter(path, table.schema)
        writer.write_table(table, row_group_size=1 << 20)
    writer.close()


def run_streamed(path: Path, scheduler: str | None = None, cache_dir: str | None = None) -> dict:
    """3 outer iterations (cap 20, cv 0.99, model strategy) streamed, or on a local Dask
    cluster of 2 workers; peak RSS of this process (the driver) and of each worker."""
    from ipower_cvx import IPower
    from ipower_cvx.datapass import DaskSource, ParquetStream

    t0 = time.perf_counter()
    source = (ParquetStream(path, cache_dir=cache_dir) if scheduler is None
              else DaskSource(path, scheduler=scheduler, workers=2))
    open_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = IPower("logistic", iterations=3, cap=20.0, cv=0.99, l2=L2, strategy="model").fit(source)
    seconds = time.perf_counter() - t0
    out = {"steps": source.n_steps, "rollouts": source.n_rollouts,
           "back_end": scheduler or ("streamed, cached" if cache_dir else "streamed"),
           "open_s": open_s, "iterations": fit.n_iter_,
           "fit_s": seconds, "iter_s": seconds / fit.n_iter_,
           "passes_per_iteration": float(fit.history_["passes"].iloc[1:].mean()),
           "open_rows_s": source.n_steps / open_s, "driver_peak_rss_mib": _rss_mib(),
           "ips_logging": fit.logging_estimate_.ips, "ips_new": fit.estimate_.ips,
           "theta": fit.policy_.params.tolist()}
    if scheduler is not None:
        peaks = source.client.run(_rss_mib)
        out["worker_peak_rss_mib"] = sorted(peaks.values())
        source.close()
    return out


def _child(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1e5,1e6,1e7")
    parser.add_argument("--streamed", type=float, help="also run a streamed log of this many steps")
    parser.add_argument("--rollout-length", type=int, help="steps per rollout of the streamed "
                        "log (default: a bandit log, one step each)")
    parser.add_argument("--dask", action="store_true", help="also run the streamed log on a "
                        "local Dask cluster of 2 workers, and compare the thetas")
    parser.add_argument("--path", help="where to write the streamed log (default: a temp dir)")
    parser.add_argument("--cache-dir", help="also run the streamed log with its decoded pieces "
                        "cached in this folder (ParquetStream(cache_dir=...))")
    parser.add_argument("--grid", type=float, metavar="N", help="also run the grid of logging "
                        "policies (uniform, logistic, skewed) and reward rates (0.3%%, 50%%) "
                        "at N rows, T = 1 beside scikit-learn")
    parser.add_argument("--grid-shape", help=argparse.SUPPRESS)
    parser.add_argument("--one", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--stream-file", help=argparse.SUPPRESS)
    parser.add_argument("--cli-file", help=argparse.SUPPRESS)
    parser.add_argument("--scheduler", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_in_memory(int(args.one))))
        return
    if args.grid_shape:
        n, logging, rate = args.grid_shape.split(":")
        print(json.dumps(run_grid_shape(int(float(n)), logging, float(rate))))
        return
    if args.cli_file:
        print(json.dumps(cli_first_row(Path(args.cli_file))))
        return
    if args.stream_file:
        print(json.dumps(run_streamed(Path(args.stream_file), args.scheduler, args.cache_dir)))
        return

    rows = [_child(["--one", str(int(float(s)))]) for s in args.sizes.split(",") if s]
    if rows:
        table = pd.DataFrame(rows).set_index("steps")
        with pd.option_context("display.width", 200, "display.max_columns", 30,
                               "display.float_format", "{:.4g}".format):
            print(table.T)
    if len(rows) > 1:
        first, last = rows[0], rows[-1]
        growth = (last["iter_s"] / first["iter_s"]) / (last["steps"] / first["steps"])
        print(f"time per iteration grows {growth:.2f}x as fast as the rows "
              f"({first['steps']:.0e} -> {last['steps']:.0e}; 1.00 is linear)")
    if args.grid:
        grid = pd.DataFrame([_child(["--grid-shape", f"{args.grid}:{logging}:{rate}"])
                             for logging in LOGGING for rate in (0.003, 0.5)]).set_index("shape")
        with pd.option_context("display.width", 200, "display.max_columns", 30,
                               "display.float_format", "{:.4g}".format):
            print(grid)
        for column in ("fit_over_sklearn", "step_over_sklearn", "T5_over_sklearn"):
            print(f"{column}: worst {grid[column].max():.2f} ({grid[column].idxmax()}), "
                  f"best {grid[column].min():.2f} ({grid[column].idxmin()})")
    if args.streamed:
        n = int(args.streamed)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(args.path) if args.path else Path(tmp) / "streamed.parquet"
            t0 = time.perf_counter()
            if not path.exists():
                write_streamed(n, path, args.rollout_length)
            print(f"wrote {n:.1e} steps to Parquet in {time.perf_counter() - t0:.0f} s")
            streamed = _child(["--stream-file", str(path)])
            print(json.dumps({k: v for k, v in streamed.items() if k != "theta"}, indent=1))
            runs = [streamed]
            if args.cache_dir:
                cached = _child(["--stream-file", str(path), "--cache-dir", args.cache_dir])
                print(json.dumps({k: v for k, v in cached.items() if k != "theta"}, indent=1))
                runs.append(cached)
            reference = next((r for r in rows if r["steps"] == 10**7), None)
            for run in runs if reference is not None else ():
                per_row = run["iter_s"] / run["steps"]
                print(f"{run['back_end']} time per iteration and row / in memory at 10^7: "
                      f"{per_row / (reference['iter_s'] / reference['steps']):.2f}")
            if args.dask:
                dask = _child(["--stream-file", str(path), "--scheduler", "local"])
                print(json.dumps({k: v for k, v in dask.items() if k != "theta"}, indent=1))
                gap = np.abs(np.subtract(dask["theta"], streamed["theta"])).max()
                print(f"Dask theta - streamed theta: {gap:.1e} (largest entry)")


if __name__ == "__main__":
    main()
