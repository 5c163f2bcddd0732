"""``act`` against its floor, side by side in one run: how fast a saved softmax policy turns
contexts into decisions, and how soon the command gives its first row.

Run:  python benchmarks/act.py [--rows 1000000] [--repeats 5]

Prints, for a softmax with K = 80 actions over d = 23 inputs (22 features and the intercept):

* ``floor``: numpy alone on the same contexts in memory: the logits product, a softmax, one
  inverse-CDF draw per row and the chosen propensity, in batches of 65,536 rows;
* ``scorer``: ``Scorer.decide`` on the same contexts (ipower_cvx.scoring, in memory);
* ``act``: the command end to end, from the Parquet file to the decisions file (read, checks,
  decisions, every column passed through and written), in a child process;
* the ratios of the last two to the floor (the issue's target for the scorer: at most 1.5x);
* the first-row time: ``act`` on a 1,000-row file against ``python -c "import numpy, pyarrow"``,
  both in child processes, interleaved, with bytecode as an installed package has it (medians
  of ``--repeats``); the target: at most 1.5x.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

K, D = 80, 23
BATCH = 1 << 16


def floor(X: np.ndarray, theta: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The least any scorer does: logits, softmax, one draw per row, the propensity."""
    out = np.empty(len(X))
    for i in range(0, len(X), BATCH):
        x = X[i:i + BATCH]
        z = x @ theta[:, :-1].T + theta[:, -1]
        z -= z.max(axis=1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=1, keepdims=True)
        cdf = np.cumsum(p, axis=1)
        a = (cdf <= rng.random(len(x))[:, None]).sum(axis=1).clip(max=K - 1)
        out[i:i + BATCH] = p[np.arange(len(x)), a]
    return out


def _median_seconds(commands: list[list[str]], repeats: int) -> list[float]:
    """Each command's median time in a child process, the commands interleaved (so that a
    passing load weighs on all of them), after one warm-up run each. The children may write
    bytecode (``PYTHONDONTWRITEBYTECODE`` unset), as an installed package has its own, which
    pip compiles."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    times: list[list[float]] = [[] for _ in commands]
    for run in range(repeats + 1):
        for argv, kept in zip(commands, times):
            started = time.perf_counter()
            subprocess.run(argv, check=True, capture_output=True, env=env)
            if run:
                kept.append(time.perf_counter() - started)
    return [statistics.median(kept) for kept in times]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    from ipower_cvx.policies import SoftmaxPolicy
    from ipower_cvx.scoring import Scorer

    rng = np.random.default_rng(0)
    names = [f"x_{j}" for j in range(D - 1)]
    theta = rng.normal(scale=0.3, size=(K, D))
    policy = SoftmaxPolicy(theta, features=names, intercept=True, n_actions=K)
    X = rng.normal(size=(args.rows, D - 1))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        policy.save(folder / "p.json")
        pq.write_table(pa.table({n: X[:, j] for j, n in enumerate(names)}), folder / "c.parquet")
        pq.write_table(pa.table({n: X[:1000, j] for j, n in enumerate(names)}),
                       folder / "small.parquet")
        scorer = Scorer(policy)
        timings = {}
        for name, run in [("floor", lambda: floor(X, theta, np.random.default_rng(1))),
                          ("scorer", lambda: scorer.decide(X, np.random.default_rng(1)))]:
            runs = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                run()
                runs.append(time.perf_counter() - started)
            timings[name] = statistics.median(runs)
        command = [sys.executable, "-m", "ipower_cvx", "act", str(folder / "p.json")]
        timings["act"], = _median_seconds(
            [command + [str(folder / "c.parquet"), "--out", str(folder / "d.parquet")]],
            args.repeats)
        first, imports = _median_seconds(
            [command + [str(folder / "small.parquet"), "--out", str(folder / "s.parquet")],
             [sys.executable, "-c", "import numpy, pyarrow"]], args.repeats)
    rate = {k: args.rows / v for k, v in timings.items()}
    print(json.dumps({"rows": args.rows, "K": K, "d": D, "seconds": timings,
                      "rows_per_s": rate,
                      "scorer_over_floor": timings["scorer"] / timings["floor"],
                      "act_over_floor": timings["act"] / timings["floor"],
                      "first_row_s": first, "import_numpy_pyarrow_s": imports,
                      "first_row_over_imports": first / imports}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
