"""A longer fuzz of the loader and the command line than CI runs (tests/test_fuzz.py and
tests/test_fuzz_rounds.py: the third and fourth hostile rounds' categories).

Run:  python benchmarks/fuzz.py [--examples 2000] [--seed S] [--only CATEGORY ...]

Runs the same hypothesis tests with a larger budget (and, with --seed, other draws than CI's
fixed ones), then prints how the runs ended: per category the share that got through to a fit
(or a written report), and over all, each exit status with the rule its message was about.
Any outcome other than success or one typed line fails, as in CI, with the falsifying example;
so does a category whose share of fits falls under the test's.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data_samples" / "bandit_logs.parquet"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000)
    parser.add_argument("--seed", type=int, help="draw other examples than CI's (random by default)")
    parser.add_argument("--only", nargs="+", metavar="CATEGORY", help="run these categories")
    args = parser.parse_args()
    os.environ["IPOWER_FUZZ_EXAMPLES"] = str(args.examples)
    sys.path.insert(0, str(ROOT / "tests"))
    import test_fuzz
    import test_fuzz_rounds as rounds
    from hypothesis import seed
    from stores import moto_server

    def seeded(test):
        return seed(args.seed)(test) if args.seed is not None else test

    folder = Path(tempfile.mkdtemp())
    rounds._clean_log(300, 0).to_parquet(folder / "train.parquet")
    code, err = test_fuzz._cli(["fit", str(folder / "train.parquet"), "--policy", "softmax",
                                "--iterations", "2", "--out", str(folder / "p.json")])
    assert code == 0, err
    process, url = moto_server()
    #: category: (its runs, what getting through is; the share asked is the test's AT_LEAST)
    categories = {
        "fit": (lambda: seeded(test_fuzz.fit_case)(), "fit"),
        "loader": (lambda: seeded(test_fuzz.test_the_loader_accepts_or_raises_a_typed_error)(),
                   None),
        "act": (lambda: seeded(test_fuzz.test_act_succeeds_or_fails_with_one_typed_line)(),
                None),
        "categorical": (rounds.categorical_case, "fit"),
        "pooling": (rounds.pooling_case, "fit"),
        "report": (lambda: rounds.report_case(folder), "written"),
        "policy files": (rounds.policy_file_case, "fit"),
        "memory": (lambda: rounds.memory_case(SAMPLE), "fit"),
        "python": (lambda: rounds.python_api_case(*rounds.api_inputs()), "fit"),
        "store": (lambda: rounds.store_case(url, SAMPLE), "fit"),
    }
    started, failed = time.perf_counter(), []
    try:
        for name, (run, what) in categories.items():
            if args.only and name not in args.only:
                continue
            began = time.perf_counter()
            run()
            seconds = time.perf_counter() - began
            if what is None:
                print(f"{name:>13}: {args.examples} examples in {seconds:.0f} s")
                continue
            counts, at_least = test_fuzz.REACHED.get(name), test_fuzz.AT_LEAST[name]
            share = test_fuzz._share(name, what)
            runs = sum(counts.values()) if counts else 0
            print(f"{name:>13}: {runs} runs in {seconds:.0f} s, {100 * share:.1f}% {what} "
                  f"(the test asks {100 * at_least:.0f}%)")
            if share < at_least:
                failed.append(name)
    finally:
        process.terminate()
    print(f"{sum(test_fuzz.OUTCOMES.values())} command-line runs in "
          f"{time.perf_counter() - started:.0f} s; none broke the promise")
    for (code, kind), count in sorted(test_fuzz.OUTCOMES.items(), key=lambda kv: -kv[1]):
        print(f"{count:6d}  exit {code}  {kind}")
    if failed:
        print(f"too few runs got through in: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
