"""The default fit beside other work, side by side in one run: quiet, with one core busy (a
plain Python loop), and with a second fit running beside it, for the default (the cores this
process may use, or one for small passes: this log's), --threads auto (less those that other work keeps busy, measured at each outer
iteration), 1 and 2.

Run:  python benchmarks/threads.py [--rows 10000] [--repeats 3]

The log has the Open Bandit sample's shape (80 actions, 22 features and the intercept: a
softmax of 1,840 parameters, uniform logging, 0.4% clicks), written once to Parquet. Each
figure is ``ipower-cvx fit FILE --policy softmax --iterations 5`` end to end in a child
process (the median of --repeats), and its ratio to the quiet run with the same threads.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

BUSY = "while True: pass"


def write_log(path: Path, rows: int) -> None:
    rng = np.random.default_rng(0)
    X = (rng.random((rows, 22)) < 0.3).astype(float)
    frame = pd.DataFrame(X, columns=[f"x_{j}" for j in range(22)])
    frame["action"] = rng.integers(0, 80, rows)
    frame["propensity"] = 1 / 80
    frame["reward"] = (rng.random(rows) < 0.004 * (1 + X[:, 0] * (frame["action"] < 10))
                       ).astype(float)
    frame.to_parquet(path, index=False)


def fit_seconds(path: Path, threads: str | None, beside: str | None) -> float:
    """One fit's wall time, with ``beside`` ("busy" or "fit") running next to it."""
    argv = [sys.executable, "-m", "ipower_cvx", "fit", str(path), "--policy", "softmax",
            "--iterations", "5"] + ([] if threads is None else ["--threads", threads])
    other = None
    if beside == "busy":
        other = subprocess.Popen([sys.executable, "-c", BUSY])
    elif beside == "fit":
        other = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.perf_counter()
        done = subprocess.run(argv, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
    finally:
        if other is not None:
            other.kill()
            other.wait()
    if done.returncode:
        raise SystemExit(done.stderr)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.parquet"
        write_log(path, args.rows)
        rows = []
        for threads in (None, "auto", "1", "2"):
            quiet = None
            for beside in (None, "busy", "fit"):
                seconds = statistics.median(fit_seconds(path, threads, beside)
                                            for _ in range(args.repeats))
                quiet = quiet or seconds
                rows.append({"--threads": threads or "default", "beside": beside or "nothing",
                             "seconds": seconds, "/ quiet": seconds / quiet})
    print(f"softmax, 80 actions x 23 inputs, {args.rows:,} rows, T = 5, medians of "
          f"{args.repeats}:")
    print(pd.DataFrame(rows).to_string(index=False, float_format="{:.3g}".format))


if __name__ == "__main__":
    main()
