"""The same fits at two commits, to show that a refactoring changed no answer.

Run in each checkout (the package imported from it), then compare:

    git worktree add ../before COMMIT
    (cd ../before && PYTHONPATH=. python ../main/benchmarks/same_answers.py --out before.json)
    PYTHONPATH=. python benchmarks/same_answers.py --against ../before/before.json

Each fit is a path of parameters (every iterate); the comparison prints, per fit, the largest
absolute difference and the largest parameter, then the largest difference over all fits. The
fits: softmax ips (exact and model), crm, dr with a ridge reward model, a held-out selection with
deploy auto, and the Gaussian auction with a linearised and a conservative budget and with a
fixed sigma, on the bundled samples.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parent.parent / "data_samples"


def fits() -> dict[str, list]:
    from ipower_cvx import Budget, IPower, LoggedData

    bandit = LoggedData.from_parquet(SAMPLES / "bandit_logs.parquet")
    auction = LoggedData.from_parquet(SAMPLES / "auction_logs.parquet")
    cases = {
        "softmax ips T=5 exact": (bandit, dict(policy="softmax", iterations=5, strategy="exact")),
        "softmax ips T=5 model": (bandit, dict(policy="softmax", iterations=5, strategy="model")),
        "softmax crm T=3": (bandit, dict(policy="softmax", iterations=3, objective="crm")),
        "softmax dr T=2": (bandit, dict(policy="softmax", iterations=2, objective="dr",
                                        reward_model="ridge")),
        "softmax held out, deploy auto": (bandit, dict(policy="softmax", iterations=4,
                                                       holdout=0.5, select="holdout",
                                                       deploy="auto", seed=3)),
        "gaussian budget 0.9 linearised": (auction, dict(
            policy="gaussian", iterations=3, constraints=[Budget("cost", ratio=0.9)])),
        "gaussian budget 0.9 conservative": (auction, dict(
            policy="gaussian", iterations=3, strategy="exact",
            constraints=[Budget("cost", ratio=0.9, form="conservative")])),
        "gaussian sigma fixed": (auction, dict(policy="gaussian", sigma=0.5, iterations=3)),
    }
    return {name: IPower(**kw).fit(data).path_.tolist() for name, (data, kw) in cases.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write this checkout's fits here (JSON)")
    parser.add_argument("--against", help="compare this checkout's fits with a file of --out")
    args = parser.parse_args()
    now = fits()
    if args.out:
        Path(args.out).write_text(json.dumps(now))
    if args.against:
        before = json.loads(Path(args.against).read_text())
        worst = 0.0
        for name, path in now.items():
            a, b = np.array(before[name]), np.array(path)
            diff = float(np.max(np.abs(a - b))) if a.shape == b.shape else float("inf")
            worst = max(worst, diff)
            print(f"{name:34s} largest |difference| {diff:.3g}   largest |parameter| "
                  f"{np.max(np.abs(b)):.3g}")
        print(f"largest parameter difference over all fits: {worst:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
