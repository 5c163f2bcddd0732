"""The real Open Bandit Dataset sample (80 items, 10,000 rounds, uniform random logging policy),
as Open Bandit Pipeline ships it: ipower_cvx's default fit beside Vowpal Wabbit's contextual
bandit learner and Open Bandit Pipeline's IPWLearner on the same rows, in one process.

Run:  python benchmarks/open_bandit.py [--skip-load]

Needs the peers, which are benchmark-only dependencies, never the package's::

    pip install vowpalwabbit==9.11.9 torch
    pip install --no-deps --ignore-requires-python obp==0.5.7   # it declares Python < 3.11

Open Bandit Pipeline's own ``OpenBanditDataset.pre_process`` calls ``drop(columns=..., axis=1)``,
which pandas 3 refuses; :class:`OpenBandit` overrides it with the same feature engineering (the
user features one-hot encoded, first level dropped). Context: those 20 columns plus the slate
position (3 positions, one-hot, first dropped) = 22 features, an intercept, and 80 actions: a
softmax of 1,840 parameters.

What is timed, each from the same logged rows:

* ``ipower_cvx fit``: ``IPower(policy="softmax", iterations=5)`` with every other setting at its
  default (cap 20, cv 0.99, l2 1e-4, strategy auto), from the Parquet file (read and validation
  included); and ``ipower-cvx fit FILE --policy softmax --iterations 5`` as a subprocess (Python
  start-up and imports included);
* ``vw --cb_explore_adf``: one pass over the rounds in action-dependent-features format (the
  shared context, one line per item with its item id), epsilon-greedy exploration at VW's
  default, labels ``chosen:cost:probability`` with cost = -click; building the example strings
  and VW's learning, both timed;
* ``obp IPWLearner``: scikit-learn's ``LogisticRegression`` as the base classifier (OBP's
  example), fit on the rounds with a click, its own reduction of the policy learning problem.

Beside the times: each learned policy's in-sample IPS estimate (the same rows it was learned on:
optimistic for all three alike). Then the time split (the first 70% of the rounds by timestamp
to learn on, the last 30% to estimate on, IPS uncapped): ipower_cvx's default fit per feature
route, and the preprocessed route's fit beside VW's on the same training rounds, quiet, with one
core busy (a plain Python loop in another process) and with a second default fit running in
another process, each against its own quiet time and against VW in the same load.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def open_bandit_feedback() -> dict:
    from obp.dataset import OpenBanditDataset
    from sklearn.preprocessing import LabelEncoder

    class OpenBandit(OpenBanditDataset):
        def pre_process(self) -> None:
            user = self.data.loc[:, self.data.columns.str.contains("user_feature")]
            self.context = pd.get_dummies(user, drop_first=True).to_numpy(dtype=float)
            item = self.item_context
            categorical = item.drop(columns=["item_id", "item_feature_0"]).apply(
                LabelEncoder().fit_transform)
            self.action_context = pd.concat([categorical, item[["item_feature_0"]]],
                                            axis=1).to_numpy()

    return OpenBandit(behavior_policy="random", campaign="all").obtain_batch_bandit_feedback()


def to_frame(feedback: dict) -> pd.DataFrame:
    position = pd.get_dummies(feedback["position"], prefix="position", drop_first=True)
    context = np.column_stack([feedback["context"], position.to_numpy(dtype=float)])
    frame = pd.DataFrame(context, columns=[f"x_{j}" for j in range(context.shape[1])])
    frame["action"] = feedback["action"].astype(np.int64)
    frame["propensity"] = feedback["pscore"]
    frame["reward"] = feedback["reward"].astype(np.float64)
    return frame


def ips(frame: pd.DataFrame, proba: np.ndarray) -> float:
    """IPS of a policy with action probabilities ``proba`` (n, K) on the logged rows."""
    chosen = proba[np.arange(len(frame)), frame["action"].to_numpy()]
    return float(np.mean(frame["reward"].to_numpy() * chosen / frame["propensity"].to_numpy()))


def run_ipower(path: Path, frame: pd.DataFrame) -> dict:
    from ipower_cvx import IPower, LoggedData

    t0 = time.perf_counter()
    fit = IPower(policy="softmax", iterations=5).fit(LoggedData.from_parquet(path))
    seconds = time.perf_counter() - t0
    proba = fit.policy_.predict_proba(frame.filter(like="x_").to_numpy())
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "ipower_cvx", "fit", str(path), "--policy",
                           "softmax", "--iterations", "5"], capture_output=True, text=True)
    cli = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return {"learner": "ipower_cvx IPower(softmax, T=5)", "seconds": seconds, "cli_seconds": cli,
            "ips_in_sample": ips(frame, proba), "strategy": fit.strategy_,
            "passes": int(fit.history_["passes"].sum())}


def run_vw(frame: pd.DataFrame, n_actions: int, scored: pd.DataFrame | None = None) -> dict:
    """VW learns on ``frame``; its IPS on ``scored`` (by default the same rows)."""
    from vowpalwabbit import Workspace

    def shared(x: np.ndarray) -> str:
        return "shared |s " + " ".join(f"f{j}:{v:g}" for j, v in enumerate(x) if v)

    X = frame.filter(like="x_").to_numpy()
    t0 = time.perf_counter()
    vw = Workspace("--cb_explore_adf --quiet")
    actions, cost, prob = frame["action"].to_numpy(), -frame["reward"].to_numpy(), frame["propensity"].to_numpy()
    for i in range(len(frame)):
        lines = [shared(X[i])] + [(f"0:{cost[i]:g}:{prob[i]:g} " if k == actions[i] else "")
                                  + f"|a item{k}" for k in range(n_actions)]
        vw.learn(lines)
    seconds = time.perf_counter() - t0
    scored = frame if scored is None else scored
    Z = scored.filter(like="x_").to_numpy()
    proba = np.array([vw.predict([shared(z)] + [f"|a item{k}" for k in range(n_actions)])
                      for z in Z])
    vw.finish()
    return {"learner": "vw --cb_explore_adf", "seconds": seconds, "ips_in_sample": ips(scored, proba)}


def run_obp(feedback: dict, frame: pd.DataFrame) -> dict:
    from obp.policy import IPWLearner
    from sklearn.linear_model import LogisticRegression

    context = frame.filter(like="x_").to_numpy()
    t0 = time.perf_counter()
    learner = IPWLearner(n_actions=feedback["n_actions"],
                         base_classifier=LogisticRegression(C=100, max_iter=10_000))
    learner.fit(context=context, action=feedback["action"], reward=feedback["reward"],
                pscore=feedback["pscore"])
    seconds = time.perf_counter() - t0
    proba = learner.predict(context=context)[:, :, 0]  # deterministic: one-hot of its choice
    return {"learner": "obp IPWLearner(LogisticRegression)", "seconds": seconds,
            "ips_in_sample": ips(frame, proba)}


USER_FEATURES = [f"user_feature_{j}" for j in range(4)]


def raw_frame() -> pd.DataFrame:
    """The sample's rows as the CSV ships them: the four user features as their raw strings
    (hashes), the slate position as an integer, no preprocessing; ``held`` marks the last 30%
    of the rounds by timestamp."""
    import obp

    csv = Path(obp.__file__).parent / "dataset" / "obd" / "random" / "all" / "all.csv"
    data = pd.read_csv(csv, index_col=0)
    frame = data[USER_FEATURES + ["position"]].copy()
    frame["action"] = data["item_id"].astype(np.int64)
    frame["propensity"] = data["propensity_score"]
    frame["reward"] = data["click"].astype(np.float64)
    later = pd.to_datetime(data["timestamp"]).rank(method="first")
    frame["held"] = (later > 0.7 * len(frame)).to_numpy()
    return frame.reset_index(drop=True)


def time_split(preprocessed: pd.DataFrame, raw: pd.DataFrame, tmp: Path) -> pd.DataFrame:
    """Each route's default T = 5 fit on the first 70% of the rounds by time, its value
    estimated on the last 30% (IPS, uncapped), and the seconds of the fit from the file."""
    from ipower_cvx import IPower

    routes = [("preprocessed (OBP's one-hot, 22 features)", preprocessed, {}),
              ("raw strings, --categorical (one-hot, every level)", raw,
               {"categorical": USER_FEATURES + ["position"]}),
              ("raw strings, --categorical --hash-bits 6", raw,
               {"categorical": USER_FEATURES + ["position"], "hash_bits": 6})]
    rows = []
    for name, frame, how in routes:
        path = tmp / f"route{len(rows)}.parquet"
        frame.to_parquet(path, index=False)
        t0 = time.perf_counter()
        fit = IPower(policy="softmax", iterations=5, holdout_column="held", **how).fit(path)
        rows.append({"route": name, "seconds": time.perf_counter() - t0,
                     "design columns": len(fit.policy_.features),
                     "held-out IPS": fit.holdout_estimate_.ips,
                     "its 95% CI low": fit.holdout_estimate_.ci_low,
                     "logging, held-out": fit.logging_holdout_estimate_.ips})
    return pd.DataFrame(rows).set_index("route")


def vw_time_split(frame: pd.DataFrame, n_actions: int) -> dict:
    """Vowpal Wabbit's --cb_explore_adf on the training rounds (``held`` False), as
    :func:`run_vw`; its held-out IPS on the others."""
    train, held = frame[~frame["held"]], frame[frame["held"]]
    fitted = run_vw(train, n_actions, held)
    return {"seconds": fitted["seconds"], "held-out IPS": fitted["ips_in_sample"]}


def ipower_time_split(path: Path) -> dict:
    from ipower_cvx import IPower

    t0 = time.perf_counter()
    fit = IPower(policy="softmax", iterations=5, holdout_column="held").fit(path)
    return {"seconds": time.perf_counter() - t0, "held-out IPS": fit.holdout_estimate_.ips,
            "passes": int(fit.history_["passes"].sum())}


#: what runs beside the timed fits: nothing, a plain Python loop (one core busy), or the same
#: default fit over and over in another process (two fits on a shared server)
LOADS = {"quiet": None, "one core busy": "while True: pass",
         "a second fit beside": ("from ipower_cvx import IPower\nwhile True:\n"
                                 "    IPower(policy='softmax', iterations=5, "
                                 "holdout_column='held').fit({path!r})")}


def under_load(frame: pd.DataFrame, path: Path, n_actions: int, repeats: int = 3
               ) -> pd.DataFrame:
    """The time-split fits, ipower_cvx's default T = 5 and VW's, under each of :data:`LOADS`
    (the median of ``repeats`` runs each); each one's seconds against its quiet time and
    ipower_cvx's against VW's in the same load."""
    rows = []
    for load, code in LOADS.items():
        beside = None if code is None else subprocess.Popen(
            [sys.executable, "-c", code.format(path=str(path))])
        try:
            time.sleep(0 if beside is None else 3)  # its imports done, its work under way
            ours = [ipower_time_split(path) for _ in range(repeats)]
            theirs = [vw_time_split(frame, n_actions) for _ in range(repeats)]
        finally:
            if beside is not None:
                beside.kill()
                beside.wait()
        rows.append({"load": load,
                     "ipower_cvx seconds": float(np.median([r["seconds"] for r in ours])),
                     "vw seconds": float(np.median([r["seconds"] for r in theirs])),
                     "ipower_cvx held-out IPS": ours[0]["held-out IPS"],
                     "vw held-out IPS": theirs[0]["held-out IPS"],
                     "passes": ours[0]["passes"]})
    table = pd.DataFrame(rows).set_index("load")
    table["ipower_cvx / vw"] = table["ipower_cvx seconds"] / table["vw seconds"]
    for who in ("ipower_cvx", "vw"):
        table[f"{who} / its quiet"] = table[f"{who} seconds"] / table.loc["quiet",
                                                                         f"{who} seconds"]
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-load", action="store_true",
                        help="leave out the time-split fits under load")
    args = parser.parse_args()
    feedback = open_bandit_feedback()
    frame = to_frame(feedback)
    raw = raw_frame()
    # the same rounds in the same order: the preprocessed route takes the raw one's split
    assert np.array_equal(raw["action"], frame["action"])
    frame["held"] = raw["held"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "open_bandit.parquet"
        frame.drop(columns="held").to_parquet(path, index=False)
        rows = [run_ipower(path, frame), run_vw(frame, feedback["n_actions"]),
                run_obp(feedback, frame)]
        split = time_split(frame, raw, Path(tmp))
        loads = None
        if not args.skip_load:
            held_path = Path(tmp) / "open_bandit_held.parquet"
            frame.to_parquet(held_path, index=False)
            loads = under_load(frame, held_path, feedback["n_actions"])
    table = pd.DataFrame(rows).set_index("learner")
    reference = table.loc["vw --cb_explore_adf", "seconds"]
    table["seconds / vw"] = table["seconds"] / reference
    print(f"Open Bandit Dataset sample: {len(frame):,} rounds, {feedback['n_actions']} actions, "
          f"{frame.filter(like='x_').shape[1]} features + intercept; logging policy's IPS "
          f"{frame['reward'].mean():.5f}")
    with pd.option_context("display.width", 200, "display.max_columns", 20,
                           "display.float_format", "{:.4g}".format):
        print(table)
        print(f"\nTime split: the last 30% of the rounds by timestamp held out "
              f"({int(raw['held'].sum()):,} rounds); ipower_cvx's default fit per route:")
        print(split)
        if loads is not None:
            print("\nThe preprocessed route's time split, ipower_cvx's default T = 5 fit from the "
                  "file beside VW's on the same training rounds (medians of 3), under load:")
            print(loads)


if __name__ == "__main__":
    main()
