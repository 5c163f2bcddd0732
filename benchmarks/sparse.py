"""Sparse designs side by side with their peers, in one run.

Run:  python benchmarks/sparse.py [--rows 1000000] [--levels 100000] [--skip-obd]

1. **A one-step logistic log with a categorical column of 10^5 levels** (and 10 numeric
   columns), 10^6 rows, written to Parquet. ipower_cvx's T = 1 fit from the file
   (``IPower(policy="logistic", iterations=1, cv=0, categorical=["city"])``; cv = 0 and rewards
   in {0, 1}, so that the step is a weighted logistic regression and scikit-learn solves the
   same problem), in a child process whose peak RSS is read, beside scikit-learn's
   ``LogisticRegression`` on the same CSR matrix (built by ipower_cvx's encoding, the intercept
   a column of it: penalised alike) with the same weights c_i = r_i w_i / N and C = 1 / (2 l2).
   Each scikit-learn solver that takes CSR and sample weights is tried at tolerances from 1e-4
   down, and the fastest whose probabilities agree with ipower_cvx's to 1e-6 is reported. The
   default fit (cv 0.99, so exp-affine rows) is timed too.
2. **The Open Bandit Dataset sample's raw strings, hashed** (``--hash-bits 12``): a softmax over
   its 80 items, the four user features and the slate position as categorical columns, the
   default T = 5 fit on the first 70% of the rounds by timestamp, the last 30% held out, beside
   Vowpal Wabbit's ``--cb_explore_adf`` on the same rows with its own hashing of the same
   strings (one pass, building its example strings timed). Needs Open Bandit Pipeline's
   sample and Vowpal Wabbit (see benchmarks/open_bandit.py for their install lines).

Every figure is printed with its ratio to the peer's run in the same process.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

L2 = 1e-4  # IPower's default


def write_log(path: Path, rows: int, levels: int, seed: int = 0) -> None:
    """Contexts of 10 numeric columns and a city of ``levels`` levels (each seen), a logging
    policy that leans on x_0 (propensities 0.27-0.73), clicks whose odds follow the city and
    the action (about 22% positive)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(rows, 10))
    city = np.concatenate([np.arange(levels), rng.integers(0, levels, rows - levels)])
    rng.shuffle(city)
    p1 = 1 / (1 + np.exp(-np.clip(0.5 * x[:, 0], -1, 1)))
    action = (rng.random(rows) < p1).astype(np.int64)
    effect = rng.normal(size=levels)
    logit = effect[city] * (2 * action - 1) + 0.4 * x[:, 1] - 1.5
    frame = pd.DataFrame(x, columns=[f"x_{j}" for j in range(10)])
    frame["city"] = pd.Categorical.from_codes(city, [f"city{j}" for j in range(levels)])
    frame["action"] = action
    frame["propensity"] = np.where(action == 1, p1, 1 - p1)
    frame["reward"] = (rng.random(rows) < 1 / (1 + np.exp(-logit))).astype(np.float64)
    frame.to_parquet(path, index=False)


CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from ipower_cvx import IPower
fit = IPower(policy="logistic", iterations=1, categorical=["city"], **json.loads(sys.argv[2]))
fit.fit(sys.argv[1])
seconds = time.perf_counter() - t0
fit.policy_.save(sys.argv[3])
row = fit.history_.iloc[-1]
print(json.dumps({"seconds": seconds, "step_seconds": float(row["solve_seconds"]),
                  "passes": int(fit.history_["passes"].sum()),
                  "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run_fit(path: Path, settings: dict, out: Path) -> dict:
    """ipower_cvx's fit from the file in a child process: its seconds (imports included),
    the inner step's, and the process's peak RSS."""
    proc = subprocess.run([sys.executable, "-c", CHILD, str(path), json.dumps(settings),
                           str(out)], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def sklearn_problem(path: Path, policy_path: Path):
    """The same CSR matrix (intercept included), labels, weights c_i = r_i w_i / N at the
    uniform start, and ipower_cvx's fitted probabilities of action 1."""
    from ipower_cvx import LoggedData, load_policy

    policy = load_policy(policy_path)
    data = LoggedData.from_parquet(path, features=policy.features)
    design = data.design(True)
    w = np.minimum(np.exp(np.log(0.5) - data.log_propensities), 20.0)  # cap 20 (default)
    weights = data.rewards * w / data.n_steps
    return design, data.actions.astype(np.int64), weights, policy.probabilities(design)[:, 1]


def run_sklearn(design, labels, weights, target) -> tuple[dict, list[dict]]:
    """Each solver and tolerance: seconds and the largest probability gap to ``target``; the
    fastest within 1e-6."""
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression

    warnings.simplefilter("ignore", ConvergenceWarning)

    tried = []
    for solver in ("lbfgs", "newton-cg", "liblinear", "saga"):
        for tol in (1e-4, 1e-6, 1e-8, 1e-10):
            # (max_iter bounds saga's epochs, each a pass: it stops there, and its gap says
            # how close it came)
            model = LogisticRegression(C=1 / (2 * L2), fit_intercept=False, solver=solver,
                                       tol=tol, max_iter=100 if solver == "saga" else 1000)
            t0 = time.perf_counter()
            model.fit(design, labels, sample_weight=weights)
            seconds = time.perf_counter() - t0
            gap = float(np.abs(model.predict_proba(design)[:, 1] - target).max())
            tried.append({"solver": solver, "tol": tol, "seconds": seconds, "gap": gap})
            print(f"  scikit-learn {solver} tol {tol:g}: {seconds:.3g} s, probabilities "
                  f"within {gap:.2g}", flush=True)
            if gap <= 1e-6 or seconds > 60:
                break  # a tighter tolerance only takes longer
    agreeing = [t for t in tried if t["gap"] <= 1e-6]
    return (min(agreeing, key=lambda t: t["seconds"]) if agreeing else {}), tried


def logistic_table(rows: int, levels: int, tmp: Path) -> None:
    path = tmp / "sparse_logistic.parquet"
    write_log(path, rows, levels)
    same = run_fit(path, {"cv": 0.0}, tmp / "same.json")
    default = run_fit(path, {}, tmp / "default.json")
    design, labels, weights, target = sklearn_problem(path, tmp / "same.json")
    csr_mib = (design.data.nbytes + design.indices.nbytes + design.indptr.nbytes) / 2**20
    print(f"One-step logistic log: {rows:,} rows, 10 numeric columns and a city of "
          f"{levels:,} levels ({design.shape[1]:,} design columns, {design.nnz:,} non-zeros, "
          f"CSR {csr_mib:.0f} MiB); {labels.mean():.0%} action 1, {(weights > 0).mean():.0%} "
          "rewards positive", flush=True)
    best, _ = run_sklearn(design, labels, weights, target)
    if not best:
        print("no scikit-learn solver agreed with ipower_cvx's probabilities to 1e-6")
        return
    reference = best["seconds"]
    table = pd.DataFrame([
        {"run": "ipower_cvx T = 1 fit, cv 0 (the same problem), from the file", **same},
        {"run": "  its inner step", "seconds": same["step_seconds"]},
        {"run": "ipower_cvx T = 1 fit, defaults (cv 0.99), from the file", **default},
        {"run": f"scikit-learn {best['solver']} tol {best['tol']:g} (CSR in memory)",
         "seconds": reference}]).set_index("run")
    table["seconds / sklearn"] = table["seconds"] / reference
    table = table.drop(columns="step_seconds")
    print(table.to_string(float_format="{:.3g}".format))
    budget = 3 * csr_mib + 200
    print(f"peak RSS {same['peak_mib']:.0f} MiB (cv 0) and {default['peak_mib']:.0f} MiB "
          f"(defaults), against 3 x CSR + 200 MiB = {budget:.0f} MiB")


def vw_time_split(frame: pd.DataFrame, columns: list[str]) -> dict:
    """Vowpal Wabbit's --cb_explore_adf on the training rounds, its own hashing of the raw
    strings; its held-out IPS on the rest."""
    from vowpalwabbit import Workspace

    def shared(row) -> str:
        return "shared |s " + " ".join(f"{c}={row[c]}" for c in columns)

    train, held = frame[~frame["held"]], frame[frame["held"]]
    k = int(frame["action"].max()) + 1
    t0 = time.perf_counter()
    vw = Workspace("--cb_explore_adf --quiet")
    for row in train.itertuples(index=False):
        row = row._asdict()
        lines = [shared(row)] + [(f"0:{-row['reward']:g}:{row['propensity']:g} "
                                  if a == row["action"] else "") + f"|a item{a}"
                                 for a in range(k)]
        vw.learn(lines)
    seconds = time.perf_counter() - t0
    proba = np.array([vw.predict([shared(row._asdict())] + [f"|a item{a}" for a in range(k)])
                      for row in held.itertuples(index=False)])
    vw.finish()
    chosen = proba[np.arange(len(held)), held["action"].to_numpy()]
    return {"seconds": seconds, "held-out IPS": float(np.mean(
        held["reward"].to_numpy() * chosen / held["propensity"].to_numpy()))}


def obd_table(tmp: Path) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from open_bandit import USER_FEATURES, raw_frame

    from ipower_cvx import IPower

    frame = raw_frame()
    columns = USER_FEATURES + ["position"]
    path = tmp / "obd_raw.parquet"
    frame.to_parquet(path, index=False)
    t0 = time.perf_counter()
    fit = IPower(policy="softmax", iterations=5, categorical=columns, hash_bits=12,
                 holdout_column="held").fit(path)
    ours = {"seconds": time.perf_counter() - t0, "held-out IPS": fit.holdout_estimate_.ips,
            "passes": int(fit.history_["passes"].sum())}
    vw = vw_time_split(frame, columns)
    table = pd.DataFrame([{"run": "ipower_cvx softmax T = 5, --hash-bits 12 (4,096 buckets), "
                                  "from the file", **ours},
                          {"run": "vw --cb_explore_adf, its own hashing", **vw}]).set_index("run")
    table["seconds / vw"] = table["seconds"] / vw["seconds"]
    print(f"\nOpen Bandit Dataset sample, raw strings hashed: {len(frame):,} rounds, 80 items, "
          f"{fit.policy_.n_params:,} parameters; trained on the first "
          f"{int((~frame['held']).sum()):,} rounds by time, IPS on the last "
          f"{int(frame['held'].sum()):,} (logging: {fit.logging_holdout_estimate_.ips:.5f})")
    print(table.to_string(float_format="{:.4g}".format))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--levels", type=int, default=100_000)
    parser.add_argument("--skip-obd", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        logistic_table(args.rows, args.levels, Path(tmp))
        if not args.skip_obd:
            obd_table(Path(tmp))


if __name__ == "__main__":
    main()
