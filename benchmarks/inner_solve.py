"""Time and peak memory of one exact inner step, beside scipy on the same surrogate.

Run:  python benchmarks/inner_solve.py

Each case runs in a fresh subprocess so that its peak RSS is its own. A case builds a bandit log
of the given size from the simulator, anchors the bound at theta = 0 with cap 20 and cv 0.99
(signed shifted returns, so log terms and exp-affine terms both appear), and then:

* ``exact``: ``program.solve_surrogate`` (CVXPY build + Clarabel + verification);
* ``scipy``: ``scipy.optimize.minimize(method="trust-exact")`` on the same numpy surrogate, with
  its gradient and Hessian, from the same start;

and prints both times, their ratio, the distance between the two answers and the peak RSS.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time

import numpy as np

CASES = [("logistic", 1_000, 2), ("logistic", 10_000, 2), ("logistic", 100_000, 2),
         ("softmax", 10_000, 10)]


def run_case(family: str, n: int, k: int) -> dict:
    from scipy import optimize

    from ipower_cvx import LoggedData
    from ipower_cvx.estimators import OffPolicyEstimator
    from ipower_cvx.program import solve_surrogate
    from ipower_cvx.simulators.bandit import BanditSimulator

    sim = BanditSimulator(family, n_features=5, n_actions=k, n_contexts=max(1000, n // 10), seed=1)
    data = LoggedData.from_frame(sim.sample(n, seed=2))
    start = sim.logging_policy.with_params(np.zeros(sim.logging_policy.n_params))
    surrogate = OffPolicyEstimator(data, start).surrogate(start.params, cap=20.0, cv=0.99, l2=1e-4)

    t0 = time.perf_counter()
    solution = solve_surrogate(surrogate)
    exact_seconds = time.perf_counter() - t0

    t0 = time.perf_counter()
    reference = optimize.minimize(lambda p: -surrogate.value(p), start.params,
                                  jac=lambda p: -surrogate.gradient(p),
                                  hess=lambda p: -surrogate.hessian(p), method="trust-exact",
                                  options={"gtol": 1e-10})
    scipy_seconds = time.perf_counter() - t0
    gap = np.linalg.norm(solution.params - reference.x) / np.linalg.norm(reference.x)
    return {"family": family, "rows": n, "actions": k, "params": start.n_params,
            "exp_terms": int((surrogate.coef < 0).sum()), "exact_s": exact_seconds,
            "scipy_s": scipy_seconds, "ratio": exact_seconds / scipy_seconds,
            "attempts": solution.attempts, "status": solution.status, "rel_gap": float(gap),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] in ("logistic", "softmax"):
        print(json.dumps(run_case(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))))
        return
    print(f"{'family':>9} {'rows':>8} {'K':>3} {'params':>6} {'exp':>6} {'exact s':>8} "
          f"{'scipy s':>8} {'ratio':>7} {'tries':>5} {'rel gap':>8} {'peak MiB':>8}")
    for family, n, k in CASES:
        out = subprocess.run([sys.executable, __file__, family, str(n), str(k)], check=True,
                             capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"{r['family']:>9} {r['rows']:>8} {r['actions']:>3} {r['params']:>6} "
              f"{r['exp_terms']:>6} {r['exact_s']:>8.2f} {r['scipy_s']:>8.3f} {r['ratio']:>7.1f} "
              f"{r['attempts']:>5} {r['rel_gap']:>8.1e} {r['peak_rss_mib']:>8.0f}", flush=True)


if __name__ == "__main__":
    main()
