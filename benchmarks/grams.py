"""The softmax's K weighted Grams sum_t w_tk x_t x_t^T (its Hessian blocks: the Hessian-free
step's preconditioner, the dense Hessian's diagonal), as the package forms them, beside the
two ways it chooses between, in one process: one product of the d (d + 1) / 2 pairwise
column products of each row, and K products of d x n by n x d.

Run:  python benchmarks/grams.py [--rows 32768] [--repeats 5] [--shapes 100x50 10x50 ...]

32,768 rows is what a preconditioner is summed over (PRECONDITIONER_ROWS). Each figure is the
fastest of --repeats (interleaved, so that a noisy spell hits every way alike); the ratio is
the package's time over the faster of the two ways.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ipower_cvx.policies.base import _gram, _weighted_grams

SHAPES = ("10x10", "10x50", "10x100", "30x23", "30x50", "40x100", "100x23", "100x50",
          "100x100", "100x150", "100x200")


def one_product(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The pairwise products' route, over slices of 128 rows or more (as the package)."""
    upper, lower = np.triu_indices(phi.shape[1])
    sums = np.zeros((weights.shape[1], upper.size))
    step = max(128, (1 << 16) // upper.size)
    for s in range(0, phi.shape[0], step):
        rows = phi[s:s + step]
        sums += weights[s:s + step].T @ (rows[:, upper] * rows[:, lower])
    return sums


def k_products(phi: np.ndarray, weights: np.ndarray) -> list:
    return [_gram(phi, weights[:, j]) for j in range(weights.shape[1])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1 << 15)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--shapes", nargs="*", default=SHAPES, help="K x d")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'K':>4} {'d':>4} {'package s':>10} {'one product':>12} {'K products':>11} "
          f"{'ratio':>6}")
    worst = 0.0
    for shape in args.shapes:
        k, d = map(int, shape.split("x"))
        phi, weights = rng.normal(size=(args.rows, d)), rng.random((args.rows, k))
        ways = dict(package=_weighted_grams, one=one_product, loop=k_products)
        times: dict[str, list[float]] = {name: [] for name in ways}
        for _ in range(args.repeats):
            for name, way in ways.items():
                start = time.perf_counter()
                way(phi, weights)
                times[name].append(time.perf_counter() - start)
        best = {name: min(t) for name, t in times.items()}
        ratio = best["package"] / min(best["one"], best["loop"])
        worst = max(worst, ratio)
        print(f"{k:>4} {d:>4} {best['package']:>10.3f} {best['one']:>12.3f} "
              f"{best['loop']:>11.3f} {ratio:>6.2f}")
    print(f"worst ratio to the faster way: {worst:.2f}")


if __name__ == "__main__":
    main()
