"""The paper's production experiment on a simulator: a lognormal modifier of a production
bidder's bids, at a constant true cost, for T = 1..100 outer iterations.

Run:  python benchmarks/production.py [--rows 100000] [--seeds 3] [--iterations 100]
      [--figure docs/production.png]

The world is ``ipower_cvx.simulators.auction.ProductionBidder``: a production bidder whose bids
are misplaced (a tilt of its value estimate), its logs the lognormal family around its own bid,
``log_b0`` the offset. Per seed, a new world and log, written to Parquet and fitted from the file
as a user runs it::

    IPower(policy="lognormal", sigma=0.3, offset_column="log_b0", iterations=100,
           constraints=[Budget("cost", ratio=1.0, equality=True)]).fit(path)

with every other setting at its default (cap 20, cv 0.99, l2 1e-4, tol 1e-9), and once more
with ``cap=None``. The iterate after T outer iterations is what ``iterations=T`` returns (the
loop's steps do not depend on how many follow; past a stop, the iterate it stopped at), so
every T is read off one fit's ``path_`` (a fit that fails is read off its checkpoint, and
the T past its failure keep its last iterate: the stop is printed). The truth of each iterate, value and cost per
impression, is the simulator's closed form on 200,000 fresh contexts.

Printed: per T, the true value's change against the T = 1 iterate's and the true cost's change
against the production's (mean over seeds, and the worst seed's), and the wall time per outer
iteration against a plain fit's (no budget) in the same process.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from ipower_cvx import Budget, IPower
from ipower_cvx.errors import SolverError
from ipower_cvx.policies import LognormalPolicy, ModifiedPolicy
from ipower_cvx.simulators.auction import ProductionBidder

SHOWN = (1, 2, 5, 10, 20, 50, 100)
FRESH = 200_000


def run_seed(seed: int, rows: int, iterations: int, folder: Path, l2: float) -> dict:
    world = ProductionBidder(seed=seed)
    path = folder / f"production_{seed}.parquet"
    world.sample(rows, seed=seed + 1000).to_parquet(path)
    fresh = world.contexts(FRESH, seed=seed + 2000)
    value0, cost0 = world.production_truth(fresh)
    out = {}
    at_zero = ModifiedPolicy.around(LognormalPolicy(features=[*world.features, "log_b0"],
                                                  sigma=world.sigma), "log_b0", None)
    grid = np.unique(np.r_[np.round(np.logspace(0, np.log10(iterations), 30)), SHOWN])
    grid = grid[grid <= iterations].astype(int)
    for label, cap in (("cap 20", 20.0), ("cap none", None)):
        checkpoint = folder / f"fit_{seed}_{label}.ckpt"  # what a failed fit had reached
        opt = IPower(policy="lognormal", sigma=world.sigma, offset_column="log_b0",
                     iterations=iterations, cap=cap, checkpoint=checkpoint, l2=l2,
                     constraints=[Budget("cost", ratio=1.0, equality=True)])
        start = time.perf_counter()
        try:
            opt.fit(str(path))
            iterates, stop = opt.path_, opt.stop_reason_
        except SolverError as exc:
            with np.load(checkpoint) as saved:
                iterates = saved["path"]
            stop = f"SolverError after iteration {len(iterates) - 1}: {exc.message}"
        seconds = time.perf_counter() - start
        last = len(iterates) - 1
        truth = {t: world.truth(at_zero.with_params(iterates[t]), fresh)
                 for t in {min(t, last) for t in grid} | {1}}
        at = {t: truth[min(t, last)] for t in grid}
        out[label] = dict(T=grid, value=np.array([at[t][0] / truth[1][0] - 1 for t in grid]),
                          cost=np.array([at[t][1] / cost0 - 1 for t in grid]),
                          value_vs_production=np.array([at[t][0] / value0 - 1 for t in grid]),
                          per_iteration=seconds / max(last, 1), stop=stop, reached=last)
    plain = IPower(policy="lognormal", sigma=world.sigma, offset_column="log_b0",
                   iterations=iterations)
    start = time.perf_counter()
    plain.fit(str(path))
    out["plain per iteration"] = (time.perf_counter() - start) / max(len(plain.path_) - 1, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--l2", type=float, default=1e-4, help="the ridge (default: the fit's "
                        "default, 1e-4)")
    parser.add_argument("--figure", help="write the figure here (needs matplotlib)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        runs = [run_seed(seed, args.rows, args.iterations, Path(folder), args.l2)
                for seed in range(args.seeds)]
    print(f"{args.rows:,} logged impressions per seed, {args.seeds} seeds, l2 {args.l2:g}; "
          f"truth on {FRESH:,} "
          "fresh contexts. value: change against the T = 1 iterate's; cost: against the "
          "production's (mean over seeds, worst seed in brackets)")
    for label in ("cap 20", "cap none"):
        print(f"\n{label}\n{'T':>4} {'value vs T=1':>22} {'value vs production':>22} "
              f"{'cost vs production':>22}")
        for t in (t for t in SHOWN if t <= args.iterations):
            i = int(np.flatnonzero(runs[0][label]["T"] == t)[0])
            value = np.array([r[label]["value"][i] for r in runs])
            gain = np.array([r[label]["value_vs_production"][i] for r in runs])
            cost = np.array([r[label]["cost"][i] for r in runs])
            worst = cost[np.argmax(np.abs(cost))]
            print(f"{t:>4} {value.mean():>+13.2%} [{value.min():+.2%}] "
                  f"{gain.mean():>+13.2%} [{gain.min():+.2%}] "
                  f"{cost.mean():>+13.2%} [{worst:+.2%}]")
        per = np.mean([r[label]["per_iteration"] for r in runs])
        plain = np.mean([r["plain per iteration"] for r in runs])
        print(f"seconds per outer iteration: {per:.3f} (plain fit without the budget "
              f"{plain:.3f}, ratio {per / plain:.2f}); stops: "
              f"{sorted({r[label]['stop'] for r in runs})}")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
        t = runs[0]["cap 20"]["T"]
        for label, style in (("cap 20", "-"), ("cap none", "--")):
            value = np.mean([r[label]["value"] for r in runs], axis=0)
            cost = np.mean([r[label]["cost"] for r in runs], axis=0)
            left.plot(t, 100 * value, style, label=label)
            right.plot(t, 100 * cost, style, label=label)
        left.set(xscale="log", xlabel="outer iterations T",
                 ylabel="true value vs T = 1 (%)", title="value improvement")
        right.set(xscale="log", xlabel="outer iterations T",
                  ylabel="true cost vs production (%)", title="cost change (symlog)")
        right.set_yscale("symlog", linthresh=2)  # the grey band: within 2%; beyond, it runs away
        right.axhspan(-2, 2, color="0.9", zorder=0)
        for ax in (left, right):
            ax.grid(alpha=0.3)
            ax.legend()
        fig.tight_layout()
        fig.savefig(args.figure, dpi=120)
        print(f"figure written to {args.figure}")


if __name__ == "__main__":
    main()
