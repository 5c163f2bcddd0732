"""The paper's Cartpole experiment (Section 6.1), repeatable and resumable.

Protocol: a repetition starts from theta = 0 and runs ``batches`` batches of ``rollouts``
rollouts of at most ``horizon`` steps (paper: 10 x 25, 400). After each batch but the last the
policy is retrained with T iterations of iPoWER (weights capped at 20, control variate
``cv x b*``), starting from the current policy; the next batch runs the new policy. The score of
a batch is its mean return. The grid is T x cv, each cell averaged over the repetitions
(paper: 350) with +-3 standard errors.

Which data a retraining uses (``data``):

* ``"all"`` (the default): every batch so far, each rollout with the propensities it was logged
  with. Each of them is a valid importance-sampling draw, whichever policy logged it, and a
  single batch of 25 rollouts is a very noisy estimate of a policy's value: the paper's figures
  count all rollouts seen so far on their x axis.
* ``"last"``: the last batch only (pure on-policy-then-offline steps).

The paper's footnote says each PoWER iteration was 5 Newton steps; here each inner step is
solved to its optimum (the model strategy), so T counts exact bound maximisations.

Repetition r uses the same seeds in every cell of the grid (common random numbers), so cells
differ by T and cv only. Each finished repetition is written at once to its own file under
``DIR/runs/`` (atomically); a run started again with the same settings skips them.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from collections.abc import Sequence

import numpy as np
import pandas as pd

from .._atomic import atomic_path, write_text
from ..adapters.cartpole import STATE_FEATURES, linear_policy, roll_out
from ..policies import Policy
from ..errors import MissingExtraError, ParameterError, SolverError, install_hint
from ..logs import LoggedData
from ..optimizer import IPower

#: columns of the tidy CSV, one row per (cell, repetition, batch)
COLUMNS = ("iterations", "cv", "repetition", "batch", "rollouts", "mean_return")


@dataclass(frozen=True)
class Protocol:
    """Everything but the grid: a resumed run must have the same."""

    batches: int = 10
    rollouts: int = 25
    horizon: int = 400
    cap: float = 20.0
    l2: float = 1e-4
    data: str = "all"
    seed: int = 2016
    #: Newton steps per outer iteration in place of the bound's maximum (the paper's: 5)
    inner_steps: int | None = None

    def __post_init__(self):
        for name in ("batches", "rollouts", "horizon"):
            if getattr(self, name) < 1:
                raise ParameterError(f"{name} = {getattr(self, name)}: must be >= 1")
        if self.data not in ("all", "last"):
            raise ParameterError(f"data = {self.data!r}: must be 'all' or 'last'")
        if self.inner_steps is not None and self.inner_steps < 1:
            raise ParameterError(f"inner_steps = {self.inner_steps}: must be >= 1")


def _seed(protocol: Protocol, repetition: int, batch: int) -> int:
    return int(np.random.SeedSequence([protocol.seed, repetition, batch]).generate_state(1)[0])


def run_repetition(iterations: int, cv: float, repetition: int, protocol: Protocol) -> pd.DataFrame:
    """One repetition of one grid cell: the mean return of each batch."""
    policy: Policy = linear_policy(np.zeros(4))
    frames: list[pd.DataFrame] = []
    scores: list[float] = []
    for batch in range(protocol.batches):
        logged = roll_out(policy, protocol.rollouts, protocol.horizon, _seed(protocol, repetition, batch))
        scores.append(float(logged.returns.mean()))
        if batch == protocol.batches - 1:
            break
        steps = logged.steps.assign(rollout=logged.steps["rollout"] + batch * protocol.rollouts)
        frames = [*frames, steps] if protocol.data == "all" else [steps]
        data = LoggedData.from_frame(pd.concat(frames, ignore_index=True),
                                     features=list(STATE_FEATURES))
        policy = IPower("logistic", iterations=iterations, cap=protocol.cap, cv=cv,
                        l2=protocol.l2, intercept=False, init=policy, strategy="model",
                        inner_steps=protocol.inner_steps).fit(data).policy_
    return pd.DataFrame({"iterations": iterations, "cv": cv, "repetition": repetition,
                         "batch": np.arange(len(scores)),
                         "rollouts": protocol.rollouts * (np.arange(len(scores)) + 1),
                         "mean_return": scores})


def _run_file(out: Path, iterations: int, cv: float, repetition: int) -> Path:
    return out / "runs" / f"T{iterations}_cv{cv:g}" / f"rep{repetition:04d}.csv"


def _task(out: Path, iterations: int, cv: float, repetition: int, protocol: Protocol) -> Path:
    """In a worker: run one repetition and write it atomically."""
    try:
        frame = run_repetition(iterations, cv, repetition, protocol)
    except SolverError as exc:  # say which cell, so that it can be rerun alone
        raise SolverError(f"Cartpole T = {iterations}, cv = {cv:g}, repetition {repetition}: "
                          f"{exc.message}", exc.status, exc.advice) from None
    path = _run_file(out, iterations, cv, repetition)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, index=False)
    return path


def _check_protocol(out: Path, protocol: Protocol) -> None:
    """Resume only what was run with the same protocol; record it on a first run."""
    path = out / "protocol.json"
    if path.exists():
        before = json.loads(path.read_text())
        for key, value in asdict(protocol).items():
            if before.get(key) != value:
                raise ParameterError(f"{out} holds a run with {key} = {before.get(key)!r}, not "
                                 f"{value!r}: use another --out, or the same settings to resume")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_text(path, json.dumps(asdict(protocol), indent=1) + "\n")


#: the figures :func:`plot` writes
FIGURES = ("by_cv.png", "by_T.png")


def reproduce(out: str | Path, iterations: Sequence[int] = (1, 2, 5, 20),
              cvs: Sequence[float] = (0.0, 0.25, 0.5, 0.99), repetitions: int = 350,
              protocol: Protocol = Protocol(), jobs: int = 1, progress: bool = False
              ) -> pd.DataFrame:
    """Run the grid (skipping repetitions already on disk) and return the tidy frame.

    Writes ``DIR/cartpole.csv`` (tidy), ``DIR/summary.csv`` (mean and standard error per cell
    and batch) and, when matplotlib is installed, the two figures.
    """
    out = Path(out)
    if repetitions < 1 or jobs < 1:
        raise ParameterError(f"repetitions = {repetitions}, jobs = {jobs}: both must be >= 1")
    for cv in cvs:
        if not 0 <= cv <= 1:
            raise ParameterError(f"cv = {cv}: must be in [0, 1]")
    for t in iterations:
        if int(t) != t or t < 1:
            raise ParameterError(f"iterations = {t}: must be a whole number >= 1")
    _check_protocol(out, protocol)
    todo = [(int(t), float(cv), r) for r in range(repetitions) for t in iterations for cv in cvs
            if not _run_file(out, int(t), float(cv), r).exists()]
    _run(out, todo, protocol, jobs, progress)
    frame = pd.concat([pd.read_csv(_run_file(out, int(t), float(cv), r))
                       for t in iterations for cv in cvs for r in range(repetitions)],
                      ignore_index=True)
    with atomic_path(out / "cartpole.csv") as tmp:
        frame.to_csv(tmp, index=False)
    table = summarise(frame)
    with atomic_path(out / "summary.csv") as tmp:
        table.to_csv(tmp, index=False)
    try:
        plot(table, out)
    except ImportError:  # the CSVs are complete without the figures; the caller says so
        for name in FIGURES:
            (out / name).unlink(missing_ok=True)  # never a stale figure beside new results
    return frame


def _run(out: Path, todo: list, protocol: Protocol, jobs: int, progress: bool) -> None:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(todo), desc="repetitions", unit="rep", disable=None if progress else True)
    if jobs == 1:
        for t, cv, r in todo:
            _task(out, t, cv, r, protocol)
            bar.update()
        bar.close()
        return
    # each job's BLAS pool gets its share of the cores: jobs side by side never oversubscribe
    with ProcessPoolExecutor(max_workers=jobs, initializer=_share_cores, initargs=(jobs,)) as pool:
        futures = [pool.submit(_task, out, t, cv, r, protocol) for t, cv, r in todo]
        try:
            for future in as_completed(futures):
                future.result()
                bar.update()
        except BaseException:
            for future in futures:
                future.cancel()
            raise
        finally:
            bar.close()


def _share_cores(jobs: int) -> None:
    """In a job's process: its BLAS pool limited to its share of the cores, for good."""
    from threadpoolctl import threadpool_limits

    from .._threads import share

    threadpool_limits(limits=share(jobs), user_api="blas")


def summarise(frame: pd.DataFrame) -> pd.DataFrame:
    """Mean return per (iterations, cv, batch) over the repetitions, with its standard error."""
    grouped = frame.groupby(["iterations", "cv", "batch", "rollouts"])["mean_return"]
    table = grouped.agg(mean="mean", std="std", repetitions="count").reset_index()
    table["stderr"] = table["std"] / np.sqrt(table["repetitions"])
    return table.drop(columns="std")


def plot(table: pd.DataFrame, out: Path) -> list[Path]:
    """The paper's two figures: return against rollouts with +-3 standard errors, one panel per
    cv with a line per T (``by_cv.png``), and one panel per T with a line per cv (``by_T.png``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError("the figures need matplotlib: "
                                f"{install_hint('plot', 'matplotlib')}") from None
    paths = []
    for (panel, line), name in zip((("cv", "iterations"), ("iterations", "cv")), FIGURES):
        panels = sorted(table[panel].unique())
        fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3), sharey=True,
                                 squeeze=False)
        for ax, value in zip(axes[0], panels):
            cell = table[table[panel] == value]
            for key, curve in cell.groupby(line):
                curve = curve.sort_values("rollouts")
                label = f"T={key}" if line == "iterations" else f"cv={key:g}"
                ax.plot(curve["rollouts"], curve["mean"], label=label)
                ax.fill_between(curve["rollouts"], curve["mean"] - 3 * curve["stderr"],
                                curve["mean"] + 3 * curve["stderr"], alpha=0.2)
            ax.set_title(f"cv = {value:g}" if panel == "cv" else f"T = {value}")
            ax.set_xlabel("rollouts")
        axes[0][0].set_ylabel("mean return")
        axes[0][-1].legend(fontsize=8)
        fig.tight_layout()
        path = out / name
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
        paths.append(path)
    return paths
