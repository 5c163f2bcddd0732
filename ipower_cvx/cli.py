"""The ``ipower-cvx`` command.

Exit codes: 0 on success, 2 on bad input or usage (every deliberate refusal is an
:class:`~ipower_cvx.errors.IPowerError`), 1 when the inner program cannot be solved, the Dask
cluster fails or a store fails (denied, unreachable, lost mid-read), 3 when the deploy gate
(--safety) refuses the policy, 130 on SIGINT and 143 on SIGTERM. Any other exception is a bug: its traceback, a line asking for a report, and exit 1.
Every error is one readable line on stderr; with ``--json`` stdout carries exactly one JSON
object and everything else (the per-iteration table, the summary) goes to stderr.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import os
import shlex
import signal
import sys
import threading
import traceback
import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import NoReturn
from collections.abc import Sequence

# Only the standard library and the error types at import time: NumPy, pandas and CVXPY are
# imported inside main(), after the signal handlers are set, so that Ctrl-C or SIGTERM during
# start-up is the same one line as later.
from ._atomic import atomic_path, output_target
from .errors import (ClusterError, IPowerError, OutputError, SolverError,
                     StoreError)

class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2 (argparse adds usage)
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


class _Terminated(BaseException):
    """SIGTERM, raised where the process is, so that it unwinds as an interrupt does: the
    temporary output files are removed and nothing half-written is left."""


#: the subcommand being run, for the interrupt message
_command: str | None = None


def _on_sigterm(signum, frame):
    raise _Terminated()


def _features(text: str) -> list[str]:
    """Column names: comma-separated, or a JSON list (see :func:`~ipower_cvx.params.parse_names`)."""
    from .params import parse_names

    return parse_names(text)


def _reward_flags(parser: argparse.ArgumentParser) -> None:
    """--reward-model (the parameter table's) or --q-columns, one or the other."""
    from .params import PARAMS

    model = parser.add_mutually_exclusive_group()
    PARAMS["reward_model"].add_flag(model)
    _q_columns_flag(model)


def _q_columns_flag(group: argparse._MutuallyExclusiveGroup) -> None:
    group.add_argument("--q-columns", type=_features, metavar="COLS", help="precomputed "
                       "q(x, a) columns, one per action in action order (q_0,q_1,...)")


def _parser(command: str | None = None) -> _Parser:
    """The command line; with ``command``, only that command's flags are built (see
    :data:`_COMMANDS`)."""
    parser = _Parser(prog="ipower-cvx", description="Offline policy optimisation with Iterative "
                     "PoWER: concave lower bounds solved as convex programs.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"ipower-cvx {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (text, flags) in _COMMANDS.items():
        command_parser = sub.add_parser(name, help=text)
        if flags is not None and command in (None, name):
            flags(command_parser)
    return parser


def _plot_flags(plot: argparse.ArgumentParser) -> None:
    plot.add_argument("history", help="the history CSV that fit wrote")
    plot.add_argument("--out", required=True, help="the figure to write (PNG, PDF, SVG)")


def _report_flags(report: argparse.ArgumentParser) -> None:
    from .params import parse_cap

    report.add_argument("policy", help="a policy file that fit wrote")
    report.add_argument("logs", help="Parquet file (or directory) of logged steps")
    report.add_argument("--out", required=True, help="the HTML file to write")
    report.add_argument("--cap", type=parse_cap, default=None, help="cap the weights of the "
                        "estimates at this (default: uncapped)")
    report.add_argument("--history", help="a history CSV that fit wrote, to draw")
    held = report.add_mutually_exclusive_group()
    held.add_argument("--holdout", type=float, metavar="F", help="estimate on the held-out "
                      "part of the split fit --holdout F --seed S made (rollouts it never saw)")
    held.add_argument("--holdout-column", metavar="COL", help="estimate on the rollouts this "
                      "column marks only")
    report.add_argument("--seed", type=_seed, default=0, help="seed of --holdout's split "
                        "(default 0)")
    _storage_flag(report)


def _fit_flags(fit: argparse.ArgumentParser) -> None:
    """``fit``'s flags: the estimator's from its parameter table, then the data's and the
    outputs'."""
    from .constraints import FORMS
    from .datapass import BATCH_ROWS, WAIT_WORKERS
    from .params import PARAMS

    fit.add_argument("logs", help="Parquet file (or directory) of logged steps")
    fit.add_argument("--features", type=_features, help="feature columns (default: the x_* "
                     "columns); --categorical names those among them read as levels")
    groups: dict[str, argparse._MutuallyExclusiveGroup] = {}
    for param in PARAMS.values():  # every estimator parameter that has a flag, from its table
        if param.cli_flag is None:
            continue
        if param.group is not None and param.group not in groups:
            # created once: an empty group (setdefault would make one per call) breaks --help
            groups[param.group] = fit.add_mutually_exclusive_group()
        param.add_flag(fit if param.group is None else groups[param.group])
    _q_columns_flag(groups["reward"])
    fit.add_argument("--stream", action="store_true", help="read the log batch by batch on "
                     "every pass (memory bounded by --batch-rows, not by the file)")
    fit.add_argument("--cache-dir", metavar="DIR", help="--stream, one-step logs: keep the "
                     "decoded pieces in a file in DIR between passes (8 bytes per value; "
                     "removed at the end) instead of decoding the Parquet file every pass")
    fit.add_argument("--batch-rows", type=_rows, default=BATCH_ROWS,
                     help=f"rows per batch of a streamed or Dask pass (default {BATCH_ROWS})")
    fit.add_argument("--scheduler", help="run the passes on Dask: 'local' starts a LocalCluster, "
                     "or the address of a running scheduler (tcp://HOST:PORT)")
    fit.add_argument("--workers", type=int, default=2, help="workers of --scheduler local (default 2)")
    fit.add_argument("--wait-workers", type=float, default=WAIT_WORKERS, metavar="SECONDS",
                     help="a running --scheduler with no worker: wait this long for one, then "
                     f"give up (default {WAIT_WORKERS:g})")
    fit.add_argument("--out", help="write the learned policy here (JSON)")
    fit.add_argument("--history", help="write the per-iteration history here (CSV; default: "
                     "next to --out as NAME.history.csv)")
    fit.add_argument("--report", metavar="HTML", help="write a self-contained HTML review of "
                     "the fit here (settings, estimates, history, actions, weights; needs "
                     "matplotlib)")
    budget = fit.add_mutually_exclusive_group()
    budget.add_argument("--budget", action="append", metavar="B|COL<=B|COL==B",
                        help="keep the estimated cost per rollout at or under B (on "
                        "--cost-column), or of the column COL at or under (<=) or at (==) B; "
                        "repeat it for several budgets")
    budget.add_argument("--budget-ratio", type=float, metavar="R", help="one budget: B = R x "
                        "the logging policy's mean cost per rollout")
    fit.add_argument("--cost-column", default="cost", help="the cost column of a plain "
                     "--budget B or --budget-ratio (default cost)")
    fit.add_argument("--constraint", choices=FORMS, default="linearised", help="the form of "
                     "every budget: affine, met at convergence (linearised, the default), or an "
                     "upper bound met at every iterate (conservative; exact strategy)")
    fit.add_argument("--equality", action="store_true", help="linearised: hold the cost of a "
                     "plain --budget B or --budget-ratio at B")
    _logger_flags(fit)
    fit.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    _storage_flag(fit)


def _evaluate_flags(ev: argparse.ArgumentParser) -> None:
    from .params import parse_cap

    ev.add_argument("policy", help="saved policy (JSON)")
    ev.add_argument("logs", help="Parquet file (or directory) of logged steps")
    ev.add_argument("--cap", type=parse_cap, default=None, help="weight cap, or 'none' (default none)")
    ev_held = ev.add_mutually_exclusive_group()
    ev_held.add_argument("--holdout", type=float, metavar="F", help="estimate on the held-out "
                         "part of the split fit --holdout F --seed S made (rollouts it never saw)")
    ev_held.add_argument("--holdout-column", metavar="COL", help="estimate on the rollouts COL "
                         "marks")
    ev.add_argument("--seed", type=int, default=0, help="seed of the split (default 0)")
    _reward_flags(ev)
    _logger_flags(ev)
    ev.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    _storage_flag(ev)


def _cartpole_flags(cart: argparse.ArgumentParser) -> None:
    csub = cart.add_subparsers(dest="cartpole_command", required=True, parser_class=_Parser)
    log = csub.add_parser("log", help="roll a policy out and write its steps to Parquet")
    who = log.add_mutually_exclusive_group(required=True)
    who.add_argument("--theta", type=_floats, help="the linear policy sigmoid(s . theta): A,B,C,D")
    who.add_argument("--policy", help="a saved logistic policy over x_0..x_3 (JSON)")
    log.add_argument("--rollouts", type=int, required=True)
    log.add_argument("--horizon", type=int, required=True)
    log.add_argument("--seed", type=_seed, required=True)
    log.add_argument("--out", required=True, help="Parquet file to write")
    cev = csub.add_parser("evaluate", help="mean return of a saved policy over fresh rollouts")
    cev.add_argument("policy", help="a saved logistic policy over x_0..x_3 (JSON)")
    cev.add_argument("--rollouts", type=int, required=True)
    cev.add_argument("--seed", type=_seed, required=True)
    cev.add_argument("--horizon", type=int, default=400, help="steps per rollout (default 400)")
    cev.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    rep = csub.add_parser("reproduce", help="the paper's Cartpole grid (resumable)")
    rep.add_argument("--iterations", type=lambda t: _floats(t, int), default=[1, 2, 5, 20],
                     help="values of T (default 1,2,5,20)")
    rep.add_argument("--cv", type=_floats, default=[0.0, 0.25, 0.5, 0.99],
                     help="control-variate fractions (default 0,0.25,0.5,0.99)")
    rep.add_argument("--repetitions", type=int, default=350, help="default 350")
    rep.add_argument("--batches", type=int, default=10, help="default 10")
    rep.add_argument("--rollouts", type=int, default=25, help="rollouts per batch (default 25)")
    rep.add_argument("--horizon", type=int, default=400, help="default 400")
    rep.add_argument("--data", choices=("all", "last"), default="all",
                     help="retrain on every batch so far (default) or on the last one")
    rep.add_argument("--inner-steps", type=int, metavar="N", help="N Newton steps on the bound "
                     "per outer iteration instead of its maximum (the paper's protocol: 5)")
    rep.add_argument("--seed", type=_seed, default=2016)
    rep.add_argument("--jobs", type=int, default=1, help="processes (default 1)")
    rep.add_argument("--out", required=True, help="directory for the runs, CSVs and figures")


def _act_flags(act: argparse.ArgumentParser) -> None:
    from .act import BATCH_ROWS

    act.add_argument("policy", help="saved policy (JSON)")
    act.add_argument("contexts", help="Parquet file (or directory) of contexts: the policy's "
                     "feature columns, and any other column (passed through)")
    act.add_argument("--out", required=True, help="the decisions to write (Parquet): every "
                     "input column, then action, propensity, log_propensity")
    act.add_argument("--seed", type=_seed, default=0, help="seed of the draws (default 0)")
    act.add_argument("--epsilon", type=float, default=0.0, metavar="E", help="discrete "
                     "families: with probability E the action is uniform, so every action keeps "
                     "a propensity of at least E/K (default 0)")
    act.add_argument("--greedy", action="store_true", help="take the most probable action "
                     "(mixed with the uniform one by --epsilon) instead of sampling")
    act.add_argument("--probabilities", action="store_true", help="add probability_k, the "
                     "deployed probability of each action k")
    act.add_argument("--batch-rows", type=_rows, default=BATCH_ROWS,
                     help=f"contexts scored at once (default {BATCH_ROWS})")
    _storage_flag(act)


def _logger_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--logger-column", metavar="COL", help="the round (0, 1, ...) that "
                        "logged each row: the summary reports each round's rows and ESS (in "
                        "memory)")
    parser.add_argument("--logger-policies", type=_features, metavar="P0.json,P1.json,...",
                        help="with --logger-column: the policy each "
                        "round deployed (FILE, FILE@epsilon=E, FILE@greedy, as act ran it); "
                        "every row is weighed against their mixture (the balance heuristic)")


def _storage_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--storage-option", type=_key_value, action="append", default=[],
                        metavar="KEY=VALUE", help="an argument of the store's pyarrow filesystem "
                        "for logs and outputs at a URI (s3://...: endpoint_override, region, "
                        "access_key, ...); repeatable. Default: the environment's (AWS_...)")


def _key_value(text: str) -> tuple[str, str]:
    key, equals, value = text.partition("=")
    if not equals or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: KEY=VALUE")
    return key.strip(), value


#: the most rows of one batch (pyarrow's batch size is a 32-bit count in places)
MAX_BATCH_ROWS = 2 ** 31 - 1


def _rows(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a whole number of rows") from None
    if not 1 <= value <= MAX_BATCH_ROWS:
        raise argparse.ArgumentTypeError(f"{text}: from 1 to {MAX_BATCH_ROWS:,} rows")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a whole number in [0, 2^64)") from None
    if not 0 <= value < 2 ** 64:
        raise argparse.ArgumentTypeError(f"{text!r}: a whole number in [0, 2^64)")
    return value


#: each command: its help, and what adds its flags. Only the command being run gets its flags:
#: fit's come from the estimator's parameter table, whose import loads pandas and SciPy, and
#: act starts without them
_COMMANDS = {
    "schema": ("print the logged-data schema", None),
    "fit": ("learn a policy from logs", _fit_flags),
    "evaluate": ("estimate a saved policy's value on logs", _evaluate_flags),
    "act": ("apply a saved policy to new contexts: the sampled actions and the propensities "
            "the next round's log needs", _act_flags),
    "plot": ("a figure of a fit's history (needs matplotlib)", _plot_flags),
    "report": ("one self-contained HTML review of a saved policy on logs (needs matplotlib)",
               _report_flags),
    "cartpole": ("Cartpole through gymnasium: log, evaluate, reproduce the paper's experiment "
                 "(needs the 'cartpole' extra)", _cartpole_flags),
}


def _floats(text: str, kind=float) -> list:
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def _cartpole(args: argparse.Namespace) -> int:
    from .adapters import cartpole
    from .logs import write_parquet
    from .policies import load_policy

    if args.cartpole_command == "log":
        _check_outputs("cartpole log", [args.policy], [("--out", args.out)])
        policy = (cartpole.linear_policy(args.theta) if args.theta is not None
                  else load_policy(args.policy))
        logged = cartpole.roll_out(policy, args.rollouts, args.horizon, args.seed)
        write_parquet(logged.steps, args.out)
        print(f"{len(logged.steps)} steps of {args.rollouts} rollouts (mean return "
              f"{logged.returns.mean():.4g}) written to {args.out}", file=sys.stderr)
        return 0
    if args.cartpole_command == "evaluate":
        result = cartpole.evaluate(load_policy(args.policy), args.rollouts, args.seed, args.horizon)
        if args.json:
            print(json.dumps(_finite(result)))
        else:
            print(f"mean return {result['mean_return']:.4g} +- {result['stderr']:.3g} (standard "
                  f"error) over {args.rollouts} rollouts of at most {args.horizon} steps")
        return 0
    from .experiments.cartpole import FIGURES, Protocol, reproduce

    protocol = Protocol(batches=args.batches, rollouts=args.rollouts, horizon=args.horizon,
                        data=args.data, seed=args.seed, inner_steps=args.inner_steps)
    frame = reproduce(args.out, args.iterations, args.cv, args.repetitions, protocol,
                      jobs=args.jobs, progress=True)
    figures = [name for name in FIGURES if (Path(args.out) / name).exists()]
    skipped = ("" if figures else "; figures skipped: they need matplotlib "
               "(pip install matplotlib; from a checkout: pip install '.[plot]')")
    print(f"{frame['repetition'].nunique()} repetitions x {len(args.iterations) * len(args.cv)} "
          f"cells: {args.out}/cartpole.csv, summary.csv{''.join(', ' + f for f in figures)}"
          f"{skipped}", file=sys.stderr)
    return 0


def _iteration_bar(total: int):
    """A bar over the outer iterations (only when stderr is a terminal)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="iterations", unit="it", leave=False, disable=None,
                file=sys.stderr)


def _err(line: str) -> None:
    """One line on stderr that does not tear a progress bar."""
    from tqdm.auto import tqdm

    tqdm.write(line, file=sys.stderr)


def _summary(label: str, est) -> str:
    from .estimates import LEVEL

    pct = round(LEVEL * 100)
    dr = ("" if math.isnan(est.dr) else
          f"  DR {est.dr:.5g} [{est.dr_ci_low:.5g}, {est.dr_ci_high:.5g}]")
    return (f"{label}: IPS {est.ips:.5g} [{pct}% CI {est.ci_low:.5g}, {est.ci_high:.5g}]  "
            f"SNIPS {est.snips:.5g} [{est.snips_ci_low:.5g}, {est.snips_ci_high:.5g}]{dr}  "
            f"ESS {est.ess:.1f} of {est.n_rollouts}")


def _finite(obj):
    """JSON has no NaN: map NaN and inf to null, recursively."""
    import numpy as np

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return _finite(obj.item())
    return obj


def _check_outputs(command: str, inputs: Sequence[str | None],
                   outputs: Sequence[tuple[str, str | None]]) -> None:
    """Refuse, before any work, an output that could not be written or would destroy data: a
    missing or unwritable folder, a path that is a folder, an output that is an input or lies
    inside one, two outputs that are one file. ``outputs`` are (flag, path) pairs. Paths and
    URIs are compared as :func:`~ipower_cvx.storage.canonical` puts them (``file://``, the
    scheme's case and a trailing slash do not hide an input)."""
    from .storage import canonical, is_uri, local_path

    def refuse(flag: str, path: str, why: str) -> NoReturn:
        raise _UsageError(f"ipower-cvx {command}: {flag} {path}: {why}")

    sources = {canonical(p): p for p in inputs if p}
    seen: dict[Path | str, str] = {}
    for flag, path in outputs:
        if path is None:
            continue
        if path == "":
            raise _UsageError(f"ipower-cvx {command}: {flag} '': an empty path: name a file")
        place = canonical(path)
        for source, given in sources.items():
            inside = (source in place.parents if isinstance(place, Path) else
                      isinstance(source, str) and place.startswith(source + "/"))
            if place == source or inside:
                refuse(flag, path, f"would overwrite the input {given}")
        if place in seen:
            refuse(flag, path, f"the same file as {seen[place]}")
        seen[place] = flag
        target = local_path(path)
        if is_uri(target):
            _check_store_output(str(target), lambda why: refuse(flag, path, why))
        else:
            _check_local_output(Path(target), lambda why: refuse(flag, path, why))


def _check_local_output(target: Path, refuse) -> None:
    """A local output: a file (or a link to a regular file) in a writable folder."""
    folder = target.parent
    if target.is_dir():
        refuse("is a folder, not a file")
    if not folder.is_dir():
        refuse(f"folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        refuse(f"folder {folder} is not writable")
    try:
        output_target(target)  # a device, a FIFO, a symlink to one: refused
    except OutputError as exc:
        refuse(str(exc).removeprefix(f"{target}: "))


def _check_store_output(uri: str, refuse) -> None:
    """An output at a URI names an object, in a bucket that exists, where no folder is: the
    object would shadow the folder (a later read of the folder reads the object)."""
    from pyarrow import fs

    from .storage import check_bucket, open_store, store_call

    if uri.endswith("/"):
        refuse("ends with '/', a folder: name the object to write")
    store = open_store(uri)
    check_bucket(store, uri)
    info = store_call(uri, lambda: store.filesystem.get_file_info(store.path))
    if info.type == fs.FileType.Directory:
        refuse("is a folder in the store: name an object inside it or beside it")


def _quiet_dask() -> None:
    """Keep Dask's own logging off the terminal: its client logs a lost connection as pages of
    tracebacks, where the CLI says it in one line. (Set after the import: importing
    ``distributed`` configures its loggers.)"""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return  # the Dask back end says which extra to install
    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name.split(".")[0] == "distributed":  # its config sets some children's levels too
            logging.getLogger(name).setLevel(logging.CRITICAL)
    # and its warnings: a second cluster on the machine gets "Port 8787 is already in use",
    # four lines about a port the fit does not use
    warnings.filterwarnings("ignore", module=r"distributed(\..*)?$")


def _budgets(args: argparse.Namespace) -> list:
    """The budgets the flags state: each --budget (a number on --cost-column, or COL<=B,
    COL==B), or --budget-ratio; --constraint is the form of all of them."""
    from .constraints import parse_budget

    texts = args.budget or ([] if args.budget_ratio is None else [repr(args.budget_ratio)])
    if not texts and (args.equality or args.constraint != "linearised"):
        raise _UsageError("ipower-cvx fit: --constraint and --equality need --budget or "
                          "--budget-ratio")
    return [parse_budget(text, args.cost_column, args.equality, args.constraint,
                         ratio=args.budget_ratio is not None) for text in texts]


def _history_path(args: argparse.Namespace) -> str | None:
    """--history, or NAME.history.csv beside --out."""
    if args.history is not None or not args.out:
        return args.history
    folder, slash, name = args.out.rpartition("/")  # a path or a URI alike
    stem = name.rsplit(".", 1)[0] if "." in name.lstrip(".") else name
    return f"{folder}{slash}{stem}.history.csv"


def _reward_model(args: argparse.Namespace):
    """--reward-model's name, or --q-columns read from the log (a QTable), or None."""
    if args.q_columns is None:
        return args.reward_model
    from .reward_models import QTable

    return QTable.from_parquet(args.logs, args.q_columns)


def _fit(args: argparse.Namespace) -> int:
    """``fit``: the estimator from the flags, the log, the loop, then the summary and the
    outputs (both files or neither)."""
    history_path = _history_path(args)
    args.notices = []  # lines to print once the fit is under way (see _open_logs)
    opt, budgets = _estimator(args, history_path)
    source = _open_logs(opt, args)
    try:
        _run(opt, source, args)
        _print_summary(opt, args)
        rounds = _round_summary(source, opt.policy_, args)
    finally:
        source.close()
    if args.report:  # the review, also of a policy the gate refused
        _fit_report(opt, source, args)
    if opt.gate_ is not None and not opt.gate_.passed:
        print(f"ipower-cvx: safety gate failed, no policy written: {opt.gate_.describe()}",
              file=sys.stderr)
        if args.json:
            print(json.dumps(_finite({"gate": opt.gate_.to_dict(),
                                      "stop_reason": opt.stop_reason_})))
        return 3
    if opt.gate_ is not None:
        print(f"safety gate passed: {opt.gate_.describe()}", file=sys.stderr)
    # both files or neither: write to temporaries first, rename together at the end
    with (atomic_path(args.out) if args.out else nullcontext()) as policy_tmp, \
            (atomic_path(history_path) if history_path else nullcontext()) as history_tmp:
        if policy_tmp:  # already a temporary: its errors name --out, not a second one
            try:
                policy_tmp.write_text(opt.policy_.to_json())
            except OSError as exc:
                raise OutputError(f"{args.out}: cannot be written: {exc.strerror or exc}"
                                  ) from None
        if history_tmp:
            opt.history_.to_csv(history_tmp, index=False)
    if args.out:
        print(f"policy written to {args.out}; history to {history_path}", file=sys.stderr)
    elif history_path:
        print(f"history written to {history_path}", file=sys.stderr)
    if args.json:
        from .report import fit_payload

        print(json.dumps(_finite({**fit_payload(opt), "rounds": rounds})))
    return 0


def _fit_report(opt, source, args: argparse.Namespace) -> None:
    """fit --report: the decision, the estimates (fit --json's), the settings, the history,
    and the figures of the log it fitted (in memory, or read again when it fits)."""
    from .params import PARAMS
    from .report import fit_review, review_data, write_report

    data, note = ((source.data, None) if source.in_memory
                  else review_data(args.logs, opt.policy_, args.holdout_column))
    command = shlex.join(["ipower-cvx", *args.argv])
    # how the command line read the log, which the estimator's parameters do not hold
    read = dict(features=args.features, stream=args.stream)
    flags = {name: p.cli_flag for name, p in PARAMS.items() if p.cli_flag}
    flags.update((name, "--" + name.replace("_", "-")) for name in read)
    typed = {name for name, flag in flags.items()
             if any(a == flag or a.startswith(flag + "=") for a in args.argv)}
    if args.budget or args.budget_ratio is not None:
        typed.add("constraints")
    write_report(args.report, fit_review(opt, args.logs, data, note, command, read, typed))
    print(f"report written to {args.report}", file=sys.stderr)


def _report(args: argparse.Namespace) -> int:
    """``report``: a saved policy's review on a log (in memory), beside the logging policy
    on the same rollouts."""
    from .logs import LoggedData
    from .plot import read_history, require_matplotlib
    from .policies import load_policy
    from .report import policy_review, write_report

    _check_outputs("report", [args.policy, args.logs, args.history], [("--out", args.out)])
    require_matplotlib("the report")
    policy = load_policy(args.policy)
    history = read_history(args.history) if args.history else None
    if args.holdout is not None and not 0 < args.holdout < 1:
        raise _UsageError(f"ipower-cvx report: --holdout {args.holdout:g}: must be in (0, 1)")
    data = LoggedData.from_parquet(args.logs, features=policy.features,
                                   holdout_column=args.holdout_column)
    policy.check_actions(data)
    review = policy_review(policy, args.logs, data, args.cap, args.holdout, args.seed,
                           args.holdout_column, history, policy_name=args.policy)
    write_report(args.out, review)
    print(f"report written to {args.out}", file=sys.stderr)
    return 0


def _pool(args: argparse.Namespace):
    """--logger-column with its --logger-policies as a Pool (no policies: the rounds alone);
    None without --logger-column."""
    if args.logger_column is None:
        if args.logger_policies:
            raise _UsageError(f"ipower-cvx {args.command}: --logger-policies needs "
                              "--logger-column (the round each row was logged in)")
        return None
    from .pooling import Pool, load_loggers

    specs = tuple(args.logger_policies or ())
    return Pool(args.logger_column, load_loggers(specs), specs)


def _pooled_logs(args: argparse.Namespace, features, cost_column):
    """The log in memory with its rounds (--logger-column) and, with --logger-policies, every
    row's propensity the loggers' mixture; None without --logger-column."""
    pool = _pool(args)
    if pool is None:
        return None
    from .logs import LoggedData
    from .pooling import pooled

    data = LoggedData.from_parquet(args.logs, features=features, cost_column=cost_column,
                                   holdout_column=args.holdout_column,
                                   logger_column=pool.column)
    return pooled(data, pool.loggers, pool.column, pool.names)


def _round_summary(source, policy, args: argparse.Namespace) -> list | None:
    """Each round's rollouts and ESS, printed (with --logger-column), in one pass."""
    if args.logger_column is None:
        return None
    rows = source.round_table(policy)
    weighed = "the loggers' mixture" if args.logger_policies else "its own propensities"
    unit = "rows" if source.one_step else "rollouts"
    for row in rows:
        print(f"round {row['round']}: {row['rows']} {unit}, ESS {row['ess']:.1f} (weighed "
              f"against {weighed})", file=sys.stderr)
    return rows


def _estimator(args: argparse.Namespace, history_path: str | None):
    """The IPower the flags state, checked before a cluster starts or a file is read, and the
    budgets it holds."""
    from .optimizer import IPower
    from .params import PARAMS

    if args.workers < 1:
        raise _UsageError("ipower-cvx fit: --workers must be >= 1")
    if not (math.isfinite(args.wait_workers) and args.wait_workers >= 0):
        raise _UsageError(f"ipower-cvx fit: --wait-workers {args.wait_workers:g}: must be a "
                          "finite number of seconds >= 0")
    from .storage import is_uri

    # (a checkpoint at a URI is refused with the parameters, below, without reaching the store)
    checkpoint = None if args.checkpoint is None or is_uri(args.checkpoint) else args.checkpoint
    _check_outputs("fit", [args.logs, args.init, args.base_policy],
                   [("--out", args.out), ("--history", history_path), ("--report", args.report),
                    ("--checkpoint", checkpoint)])
    if args.report:  # before the fit, not after it
        from .plot import require_matplotlib

        require_matplotlib("--report")
    budgets = _budgets(args)
    flags = {name: getattr(args, name) for name, p in PARAMS.items() if p.cli_flag}
    opt = IPower(**{**flags, "reward_model": _reward_model(args)}, constraints=budgets)
    checked = opt.check_params()
    # the policy files named by path, read once: every later check takes the policies
    opt.set_params(init=checked.init, base_policy=checked.base_policy)
    if args.cache_dir is not None and (not args.stream or args.scheduler is not None):
        raise _UsageError("ipower-cvx fit: --cache-dir needs --stream (in memory the pieces "
                          "are decoded once; on Dask each worker reads its own)")
    return opt, budgets


def _open_logs(opt, args: argparse.Namespace):
    """The log as a data source, through fit's own front door
    (:func:`~ipower_cvx.optimizer.open_logs`): in memory, streamed (asked, or when memory is
    short and nothing needs every step in memory) or on Dask."""
    from .optimizer import open_logs

    if args.scheduler is not None:
        _quiet_dask()
    # said once the fit runs: if it fails before (too little memory for anything), its error
    # is the one line
    notice = lambda text: args.notices.append(f"ipower-cvx: {text} (--stream)")  # noqa: E731
    return open_logs(args.logs, opt.check_params(), features=args.features, stream=args.stream,
                     notify=notice, cost_column=args.cost_column, scheduler=args.scheduler,
                     workers=args.workers, batch_rows=args.batch_rows, progress=True,
                     wait_workers=args.wait_workers, cache_dir=args.cache_dir, pool=_pool(args))


def _run(opt, source, args: argparse.Namespace) -> None:
    """The fit, printing the history's table as it goes, under a bar over the iterations."""
    from .history import HistoryRow, table_lines

    with _iteration_bar(args.iterations) as bar:
        def progress(row: HistoryRow) -> None:
            while args.notices:
                _err(args.notices.pop(0))
            for line in table_lines(row, args.objective):
                _err(line)
            bar.update(row.iteration > 0)

        opt.set_params(callback=progress)
        opt.fit(source)


def _print_summary(opt, args: argparse.Namespace) -> None:
    """Why the loop stopped, and the estimates of the logging and the new policy."""
    print(f"stopped: {opt.stop_reason_}", file=sys.stderr)
    cap_note = "uncapped" if args.cap is None else f"weights capped at {args.cap:g}"
    train = "train, " if opt.holdout_estimate_ is not None else ""  # else: all the data
    print(_summary("logging policy" + (" (train)" if train else ""), opt.logging_estimate_),
          file=sys.stderr)
    print(_summary(f"new policy ({train}{cap_note})", opt.estimate_), file=sys.stderr)
    if opt.holdout_estimate_ is not None:
        print(_summary("logging policy (holdout)", opt.logging_holdout_estimate_), file=sys.stderr)
        print(_summary("new policy (holdout, uncapped)", opt.holdout_estimate_), file=sys.stderr)
        print(f"selected iterate {opt.selected_iteration_} ({opt.deployed_}): {opt.selection_}",
              file=sys.stderr)
    if opt.greedy_estimate_ is not None and opt.deployed_ == "stochastic":
        # the other form of the same iterate: see the README's "Which form to deploy"
        print(_summary(f"its argmax form ({train}{cap_note})", opt.greedy_estimate_),
              file=sys.stderr)
        if opt.greedy_holdout_estimate_ is not None:
            print(_summary("its argmax form (holdout, uncapped)", opt.greedy_holdout_estimate_),
                  file=sys.stderr)
    for i, b in enumerate(opt.constraints_):  # the flags state budgets only
        print(f"budget {b.describe()} per rollout ({b.form})", file=sys.stderr)
        if i == 0:
            print(_summary("  cost, logging policy (uncapped)", opt.logging_cost_estimate_),
                  file=sys.stderr)
            print(_summary("  cost, new policy (uncapped)", opt.cost_estimate_), file=sys.stderr)


def _act(args: argparse.Namespace) -> int:
    from .act import act
    from .scoring import Scorer

    _check_outputs("act", [args.policy, args.contexts], [("--out", args.out)])
    scorer = Scorer.load(args.policy, args.epsilon, args.greedy)
    rows = act(scorer, args.contexts, args.out, seed=args.seed,
               probabilities=args.probabilities, batch_rows=args.batch_rows)
    print(f"{rows} decisions written to {args.out}", file=sys.stderr)
    if scorer.greedy and scorer.epsilon == 0:  # said once it is done: a failure is one line
        print("ipower-cvx: greedy without --epsilon: every propensity is 1, and a log of these "
              "decisions cannot teach the next round anything about the other actions",
              file=sys.stderr)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate
    from .policies import load_policy

    policy = load_policy(args.policy)
    data = _pooled_logs(args, policy.features, "cost")
    est, part = evaluate(policy, args.logs if data is None else data, args.cap, args.holdout,
                         args.seed, args.holdout_column, _reward_model(args))
    if args.json:
        print(json.dumps(_finite({**est.to_dict(), "data": part})))
    else:
        print(_summary(f"policy ({part} rollouts of {args.logs})", est))
    return 0


def _plot(args: argparse.Namespace) -> int:
    from .plot import check_figure_path, save_history_plot

    _check_outputs("plot", [args.history], [("--out", args.out)])
    check_figure_path(args.out)
    if not Path(args.history).is_file():
        raise _UsageError(f"ipower-cvx plot: {args.history}: no such history file")
    save_history_plot(args.history, args.out)
    print(f"figure written to {args.out}", file=sys.stderr)
    return 0


def _schema() -> int:
    from .logs import SCHEMA

    width = max(len(c) for c, *_ in SCHEMA)
    print(f"{'column':<{width}}  {'type':<16}  {'required':<8}  meaning")
    for column, kind, required, meaning in SCHEMA:
        print(f"{column:<{width}}  {kind:<16}  {required:<8}  {meaning}")
    print("* exactly one of propensity and log_propensity")
    return 0


def _unexpected(exc: Exception) -> int:
    """Exit 1: one line for what the machine did to the output (a full disk on stdout, an
    encoding the terminal cannot show), else the traceback of a bug and a request to report it."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EIO):
        _silence_stdout()
        print(f"ipower-cvx: output: cannot write to standard output: {exc.strerror}",
              file=sys.stderr)
    elif isinstance(exc, UnicodeEncodeError):
        print(f"ipower-cvx: output: the terminal's encoding ({exc.encoding}) cannot show it: "
              "set PYTHONIOENCODING=utf-8", file=sys.stderr)
    else:
        traceback.print_exc()
        print(f"ipower-cvx: internal error ({_command or 'start-up'}): this is a bug; please "
              "report it with the traceback above", file=sys.stderr)
    return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


class _Lines(logging.Handler):
    """The library's notices (``logging`` at WARNING and above) as ``ipower-cvx:`` lines."""

    def emit(self, record: logging.LogRecord) -> None:
        _err(f"ipower-cvx: {record.getMessage()}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ipower-cvx``; returns (and, as a script, exits with) the exit code."""
    global _command
    # signal handlers can only be set from the main thread (main() may be called from others)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
    if main_thread and hasattr(signal, "SIGXFSZ"):
        # a file-size limit (ulimit -f) makes a write fail with EFBIG, reported in one line,
        # instead of killing the process with a core dump
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    notices = _Lines(logging.WARNING)
    logging.getLogger("ipower_cvx").addHandler(notices)
    try:
        given = sys.argv[1:] if argv is None else list(argv)
        args = _parser(next((a for a in given if not a.startswith("-")), None)).parse_args(argv)
        args.argv = given  # as typed, for the report's settings
        _command = args.command
        if hasattr(args, "storage_option"):  # this run's, none left from an earlier one
            from .storage import set_storage_options

            set_storage_options(dict(args.storage_option))
        if args.command == "fit":
            code = _fit(args)
        elif args.command == "evaluate":
            code = _evaluate(args)
        elif args.command == "cartpole":
            code = _cartpole(args)
        elif args.command == "act":
            code = _act(args)
        elif args.command == "plot":
            code = _plot(args)
        elif args.command == "report":
            code = _report(args)
        else:
            code = _schema()
    except _UsageError as exc:
        print(exc, file=sys.stderr)
        code = 2
    except SolverError as exc:
        print(f"ipower-cvx: solver: {exc}", file=sys.stderr)
        code = 1
    except ClusterError as exc:
        print(f"ipower-cvx: dask: {exc}", file=sys.stderr)
        code = 1
    except StoreError as exc:  # the store failed (denied, unreachable, lost), not the input
        print(f"ipower-cvx: store: {exc}", file=sys.stderr)
        code = 1
    except OutputError as exc:  # the machine, not the input: no space, a size limit
        print(f"ipower-cvx: output: {exc}", file=sys.stderr)
        code = 1
    except BrokenPipeError:  # stdout closed early (| head): stop quietly, as head expects
        _silence_stdout()
        code = 141
    except IPowerError as exc:  # a deliberate refusal: bad input, or an extra not installed
        print(f"ipower-cvx: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, _Terminated) as exc:
        terminated = isinstance(exc, _Terminated)
        resumable = " (finished Cartpole repetitions are kept: run the same command to resume)"
        print(f"ipower-cvx: {'terminated (SIGTERM)' if terminated else 'interrupted'}; no "
              f"partial output written{resumable if _command == 'cartpole' else ''}",
              file=sys.stderr)
        code = 143 if terminated else 130
    except Exception as exc:  # anything untyped is a bug of ours, not the user's mistake...
        code = _unexpected(exc)
    finally:
        logging.getLogger("ipower_cvx").removeHandler(notices)
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    if argv is None:
        from .storage import calls_in_flight

        if calls_in_flight():  # an abandoned store request would hold the exit in pyarrow
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        sys.exit(code)
    return code
