"""A longer fuzz of the loader and the command line than CI runs (tests/test_fuzz.py).

Run:  python benchmarks/fuzz.py [--examples 2000] [--seed S]

Runs the same hypothesis tests with a larger budget (and, with --seed, other draws than CI's
fixed ones), then prints how the runs ended: exit status and the rule each message was about.
Any outcome other than success or one typed line fails, as in CI, with the falsifying example.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000)
    parser.add_argument("--seed", type=int, help="draw other examples than CI's (random by default)")
    args = parser.parse_args()
    os.environ["IPOWER_FUZZ_EXAMPLES"] = str(args.examples)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    import test_fuzz
    from hypothesis import seed

    started = time.perf_counter()
    for test in (test_fuzz.test_fit_succeeds_or_fails_with_one_typed_line,
                 test_fuzz.test_the_loader_accepts_or_raises_a_typed_error,
                 test_fuzz.test_act_succeeds_or_fails_with_one_typed_line):
        (seed(args.seed)(test) if args.seed is not None else test)()
    seconds = time.perf_counter() - started
    runs = sum(test_fuzz.OUTCOMES.values())
    print(f"{runs} command-line runs ({args.examples} examples per test) in {seconds:.0f} s; "
          "none broke the promise")
    for (code, kind), count in sorted(test_fuzz.OUTCOMES.items(), key=lambda kv: -kv[1]):
        print(f"{count:6d}  exit {code}  {kind}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
