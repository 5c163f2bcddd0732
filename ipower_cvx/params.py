"""Every parameter of :class:`~ipower_cvx.optimizer.IPower`, declared once: its type, range,
default and help.

The estimator's constructor signature, its validation, ``get_params`` and its docstring's
parameter list are read from :data:`PARAMS`, and so are the ``ipower-cvx fit`` flags (in the
manner of scikit-learn's ``_parameter_constraints``): a new parameter is one entry here. The
rules that tie two parameters together live in :func:`check_together`.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass, field, make_dataclass
from functools import lru_cache
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any
from collections.abc import Callable, Iterator, Mapping

from .errors import ParameterError
from .features import HASH_BITS_RULE, MAX_HASH_BITS, MAX_LEVELS

if TYPE_CHECKING:
    from .estimators import BoundSettings

#: more outer iterations than this is a mistake, not a plan (each re-reads the data ~9 times)
MAX_ITERATIONS = 100_000
STRATEGIES = ("exact", "model", "auto")
SELECT = ("last", "holdout")
DEPLOY = ("stochastic", "greedy", "auto")


def _families() -> tuple[str, ...]:
    from .policies import FAMILIES

    return tuple(sorted(FAMILIES))


def _objectives() -> tuple[str, ...]:
    from .objectives import OBJECTIVES

    return tuple(OBJECTIVES)


def _reward_models() -> tuple[str, ...]:
    from .reward_models import REWARD_MODELS

    return tuple(REWARD_MODELS)


def _bounds() -> tuple[str, ...]:
    from .trust import BOUNDS

    return BOUNDS


@dataclass(frozen=True)
class Param:
    """One parameter: what it holds, its rule and its command-line flag.

    ``kind`` is "number", "integer", "choice", "bool" or "object" (checked where it is used).
    A number lies in [low, high], with ``open_low``/``open_high`` excluding an end; ``optional``
    admits None. ``flag`` is the ``fit`` flag (None: not on the command line, or a flag the CLI
    builds itself), ``required_flag`` whether the command line needs it; ``group`` names a set
    of mutually exclusive flags.
    """

    name: str
    default: Any
    help: str
    kind: str = "number"
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    optional: bool = False
    choices: Callable[[], tuple[str, ...]] | tuple[str, ...] = ()
    flag: str | None = ""
    group: str | None = None
    metavar: str | None = None
    #: the whole range in words, where one end alone would mislead ("in [0, 1]")
    rule: str | None = None
    parse: Callable[[str], Any] | None = field(default=None, compare=False)
    #: the flag must be given on the command line (the estimator keeps its default)
    required_flag: bool = False

    @property
    def options(self) -> tuple[str, ...]:
        return self.choices() if callable(self.choices) else self.choices

    @property
    def text(self) -> str:
        """The help, its ``{choices}`` the options of now (a family registered since)."""
        return self.help.replace("{choices}", ", ".join(self.options))

    @property
    def cli_flag(self) -> str | None:
        """``--name-with-dashes`` unless the entry names another flag (or none)."""
        if self.flag is None:
            return None
        return self.flag or "--" + self.name.replace("_", "-")

    def check(self, value: Any) -> Any:
        """The value as fit uses it (whole numbers as int, numbers as float), or a
        :class:`ParameterError` naming the parameter, the value and the rule."""
        if value is None and (self.optional or self.kind == "object"):
            return None
        if self.kind == "object":
            return value
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise ParameterError(f"{self.name} = {value!r}: must be True or False")
            return value
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.options:
                raise ParameterError(f"{self.name} = {value!r}: must be one of "
                                     f"{', '.join(self.options)}")
            return value
        return self._check_number(value)

    def _check_number(self, value: Any) -> int | float:
        name = self.name
        if isinstance(value, bool) or not (isinstance(value, (int, float))
                                           or _is_numpy_number(value)):
            raise ParameterError(f"{name} = {value!r}: must be a number")
        if not math.isfinite(float(value)):
            raise ParameterError(f"{name} = {value!r}: must be finite")
        if self.kind == "integer" and int(value) != value:
            raise ParameterError(f"{name} = {value!r}: must be a whole number")
        low, high = self.low, self.high
        too_low = low is not None and (value <= low if self.open_low else value < low)
        too_high = high is not None and (value >= high if self.open_high else value > high)
        if too_low or too_high:
            raise ParameterError(f"{name} = {value!r}: must be {self.rule or self._side(too_low)}")
        return int(value) if self.kind == "integer" else float(value)

    def _side(self, too_low: bool) -> str:
        """The broken end of a number's range, in words."""
        if too_low:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        return f"{'<' if self.open_high else 'at most'} {self.high:g}"

    def add_flag(self, parser: argparse.ArgumentParser | argparse._ActionsContainer) -> None:
        """The parameter's ``fit`` flag on ``parser`` (or on one of its groups)."""
        flag = self.cli_flag
        assert flag is not None
        text = self.text.split(". ")[0].rstrip(".")
        if self.kind == "bool":
            negated = self.default is True  # --no-intercept sets intercept = False
            parser.add_argument(flag, dest=self.name, action="store_false" if negated
                                else "store_true", help=text)
            return
        shown = "none" if self.default is None else (
            f"{self.default:,}" if isinstance(self.default, int) else self.default)
        default_note = (" (required)" if self.required_flag else "" if self.default == ()
                        else f" (default {shown})" if self.default is not None or self.parse
                        else "")
        kwargs: dict[str, Any] = dict(dest=self.name, default=self.default,
                                      help=text + default_note, metavar=self.metavar,
                                      required=self.required_flag)
        if self.options:
            kwargs["choices"] = self.options
        if self.kind != "choice":
            kwargs["type"] = self.parse or {"integer": int, "number": float}.get(self.kind, str)
        parser.add_argument(flag, **kwargs)


def _is_numpy_number(value: Any) -> bool:
    import numpy as np

    return isinstance(value, (np.integer, np.floating))


def parse_names(text: str) -> list[str]:
    """Column names on the command line: comma-separated (spaces around them dropped), or a
    JSON list, which can name any column: ``--features '[" x", "a,b"]'``."""
    import json

    if text.lstrip().startswith("["):
        try:
            names = json.loads(text)
        except json.JSONDecodeError as exc:
            raise argparse.ArgumentTypeError(f"{text!r}: not a JSON list ({exc.msg})") from None
        if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
            raise argparse.ArgumentTypeError(f"{text!r}: a JSON list of column names")
    else:
        names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected at least one column name")
    return names


def parse_threads(text: str) -> int | str:
    """``--threads``: a whole number >= 1 or 'auto'."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"--threads {text}: must be a whole number >= 1 or "
                                         "'auto'")
    return value


def parse_cap(text: str) -> float | None:
    """A weight cap on the command line: a positive number or 'none'."""
    if text.lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"--cap {text}: must be a positive number or 'none'")
    return value


#: the estimator's own parameters; each family's (``Policy.hyperparameters``) follow ``init``
_CORE = (
    Param("policy", "softmax", "The family to learn: {choices}.",
          kind="choice", choices=_families, required_flag=True),
    Param("iterations", 10, "T, the number of outer iterations (bound re-anchorings).",
          kind="integer", low=1, high=MAX_ITERATIONS),
    Param("cap", 20.0, "Cap on the importance weights in the coefficients, or None (the "
          "exact bound). A cap is a heuristic: the bound then no longer lies below the "
          "uncapped estimator.", low=0, open_low=True, optional=True, parse=parse_cap),
    Param("cv", 0.99, "Control variate as a fraction of b* (recomputed at each anchor). "
          "Ignored when baseline is given.", low=0, high=1, rule="in [0, 1]"),
    Param("baseline", None, "A fixed control variate b (overrides cv).", optional=True),
    Param("l2", 1e-4, "Ridge penalty l2 ||params||^2, on every parameter, the intercept "
          "included.", low=0),
    Param("min_ess", None, "Stop when an iterate's effective sample size falls under this "
          "floor.", low=0, optional=True),
    Param("tol", 1e-9, "Stop when the regularised estimate improves by less than tol, "
          "relative.", low=0),
    Param("init", None, "The starting policy (a Policy, or a saved policy file). By default "
          "theta = 0 (for a learned Gaussian sigma, the standard deviation of the logged "
          "actions).", kind="object", metavar="POLICY.json"),
    Param("intercept", True, "Append a constant feature.", kind="bool", flag="--no-intercept"),
    Param("offset_column", None, "A logged column added to the linear predictor (the logit; "
          "the mean, of log a for lognormal; for softmax a list column of one logit per "
          "action): the production policy's score, so that theta = 0 is the production policy "
          "and the fit learns a modifier of it. The policy file names it, and evaluate, act "
          "and init read it from their input.", kind="object",
          metavar="COL"),
    Param("base_policy", None, "A fitted policy (a Policy; on the command line its file) "
          "whose predictor, its own offset included, is the offset of this fit: theta = 0 is "
          "the base, the ridge pulls towards it, and the new policy file embeds it.",
          kind="object", metavar="POLICY.json"),
    Param("solver", "CLARABEL", "A CVXPY conic solver for the inner programs.",
          kind="object"),
    Param("strategy", "auto", "How each inner step is solved (same optimum): one program "
          "over every logged step (exact), a trust-region sequence of programs over the "
          "parameters fed by data passes (model), or by size (auto).", kind="choice",
          choices=STRATEGIES),
    Param("inner_steps", None, "Take this many Newton steps on the bound from its anchor at "
          "each outer iteration instead of its maximum (the paper's protocol: 5), each halved "
          "until the bound does not decrease; without budgets.", kind="integer", low=1,
          optional=True, metavar="N"),
    Param("compress", True, "Merge identical bandit rows before the loop (exact).",
          kind="bool", flag=None),
    Param("constraints", (), "Budgets, each an ipower_cvx.Budget(column, level or ratio, "
          "equality, form): keep the estimated cost per rollout of each cost column at or "
          "under (or at) its B. The linearised form is affine and exact at the anchor, so met "
          "at convergence; the conservative one is a convex upper bound met at every iterate "
          "(exact strategy, in memory). On the command line: --budget.", kind="object",
          flag=None),
    Param("categorical", (), "Categorical columns (strings, booleans or integers), read "
          "from a path, a DataFrame or a Table: one-hot encoded with every level kept, or "
          "hashed (hash_bits). The encoding travels in the policy file.", kind="object",
          metavar="COLS", parse=lambda text: parse_names(text)),
    Param("hash_bits", None, "With categorical columns: hash them into 2^B signed buckets "
          "(blake2b) instead of one-hot levels.", kind="integer", low=1, high=MAX_HASH_BITS,
          optional=True, metavar="B", rule=HASH_BITS_RULE),
    Param("max_levels", MAX_LEVELS, "The most levels a one-hot column may have (beyond: "
          "hash it).", kind="integer", low=1, metavar="N"),
    Param("holdout", None, "Hold out this fraction of the rollouts (a seeded split by "
          "rollout): the loop never sees them, and every history row gains their estimates.",
          low=0, high=1, open_low=True, open_high=True, optional=True, group="held",
          metavar="F", rule="in (0, 1)"),
    Param("seed", 0, "The split's seed (and the reward model's folds).", kind="integer",
          low=0, high=2 ** 64, open_high=True, rule="a whole number in [0, 2^64)"),
    Param("holdout_column", None, "Hold out the rollouts this boolean or 0/1 column marks "
          "(a split by time, say).", kind="object", group="held", metavar="COL"),
    Param("select", "last", "The iterate returned: the last accepted one, or the one whose "
          "held-out lower confidence bound is highest.", kind="choice", choices=SELECT),
    Param("stop_on_holdout", None, "Stop when the held-out lower bound has not improved for "
          "this many iterations.", kind="integer", low=1, optional=True, metavar="K"),
    Param("safety", None, "The deploy gate's delta: half of the held-out part (holdout 0.5 "
          "when not given) is kept apart and the returned policy tested once on it. It "
          "passes when the policy beats the logging policy with probability at least "
          "1 - delta (and, with a budget, stays within it); the command line then exits 3 "
          "and writes nothing.", low=0, high=1, open_low=True, open_high=True,
          optional=True, metavar="DELTA", rule="in (0, 1)"),
    Param("safety_bound", "t", "The gate's bounds: Student-t (approximate) or empirical "
          "Bernstein (conservative).", kind="choice", choices=_bounds),
    Param("deploy", "stochastic", "Discrete families: return the iterate itself, its argmax "
          "form, or whichever has the higher held-out lower bound (auto).", kind="choice",
          choices=DEPLOY),
    Param("objective", "ips", "The estimator maximised: importance sampling with the "
          "control variate (ips), self-normalised (snips), doubly robust (dr: needs a reward "
          "model) or variance-penalised (crm); in Python also an Objective instance "
          "(VariancePenalised(2.0), or one of your own).", kind="object", choices=_objectives),
    Param("reward_model", None, "q(x, a) for the doubly robust objective and estimates: "
          "{choices} (cross-fitted on the training part; scikit-learn, the 'reward' extra), "
          "or a QTable of precomputed columns (on the command line --q-columns).",
          kind="object", choices=_reward_models, group="reward"),
    Param("n_threads", None, "BLAS threads for the fit's linear algebra: a whole number, or "
          "'auto' to resize the pool at each outer iteration to the cores that other work "
          "leaves free (faster beside other work; the last bits of the result then depend on "
          "the load). Default: the cores this process may use (its affinity and its cgroup's "
          "CPU quota), or one for a fit whose passes are small (rows x parameters under "
          "2^28, where a second thread gains nothing).", kind="object", flag="--threads", metavar="N|auto",
          parse=lambda text: parse_threads(text)),
    Param("callback", None, "Called with each history row as soon as it exists.",
          kind="object", flag=None),
    Param("checkpoint", None, "A local file the fit's state is written to after every outer "
          "iteration (atomically: an interrupted fit leaves the last complete one). A fit "
          "started with the checkpoint of the same data and settings (iterations aside) "
          "resumes from it; any other checkpoint is refused.", kind="object", metavar="FILE"),
)

#: the names a family's or an objective's own setting may not take (ipower_cvx.extend)
CORE_NAMES = frozenset(p.name for p in _CORE)


def _family_params() -> list[Param]:
    from .policies import FAMILIES

    return [Param(**spec) for cls in FAMILIES.values() for spec in cls.hyperparameters]


def _objective_params() -> list[Param]:
    from .objectives import OBJECTIVES

    return [Param(**spec) for cls in OBJECTIVES.values() for spec in cls.parameters]


class _Table(Mapping[str, Param]):
    """The parameters in the constructor's order: the core ones, with every registered
    family's own (:func:`~ipower_cvx.extend.register_family`) after ``init`` and every
    named objective's (:func:`~ipower_cvx.extend.register_objective`) after
    ``objective``. Made again when a registry changes, so that a family or an objective
    registered at any time brings its parameters to ``IPower`` and to the ``fit`` flags."""

    def __init__(self) -> None:
        self._key: tuple = ()
        self._table: dict[str, Param] = {}
        self._settings_key: tuple | None = None  # the table's key the Settings class is of
        self._settings: Any = None

    def _current(self) -> dict[str, Param]:
        from .policies import FAMILIES

        from .objectives import OBJECTIVES

        key = (tuple(FAMILIES.items()), tuple(OBJECTIVES.items()))
        if key != self._key:
            at = next(i for i, p in enumerate(_CORE) if p.name == "objective") + 1
            self._table = {p.name: p for p in (*_CORE[:9], *_family_params(), *_CORE[9:at],
                                               *_objective_params(), *_CORE[at:])}
            self._key = key
        return self._table

    def __getitem__(self, name: str) -> Param:
        return self._current()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._current())

    def __len__(self) -> int:
        return len(self._current())

    def settings(self, values: dict[str, Any]) -> Settings:
        """The checked values as one frozen :class:`Settings` object of the table's current
        fields (a registered family's or objective's among them)."""
        table = self._current()
        if self._settings_key != self._key:
            self._settings = make_dataclass(
                "Settings", [(name, Any, field(default=p.default)) for name, p in table.items()],
                bases=(Settings,), frozen=True)
            self._settings_key = self._key
        return self._settings(**values)


class Settings:
    """The base of every generated settings class: the core fields' types, for readers and
    type checkers (the values are the generated dataclass's fields; a registered family's or
    objective's own settings are fields too, read by name), and the bound's four."""

    policy: str
    iterations: int
    cap: float | None
    cv: float
    baseline: float | None
    l2: float
    min_ess: float | None
    tol: float
    init: Any
    intercept: bool
    offset_column: str | None
    base_policy: Any
    solver: Any
    strategy: str
    inner_steps: int | None
    compress: bool
    constraints: tuple
    categorical: tuple
    hash_bits: int | None
    max_levels: int
    holdout: float | None
    seed: int
    holdout_column: str | None
    select: str
    stop_on_holdout: int | None
    safety: float | None
    safety_bound: str
    deploy: str
    objective: Any
    reward_model: Any
    n_threads: int | str | None
    callback: Callable[[Any], None] | None
    checkpoint: str | os.PathLike | None

    @property
    def bound(self) -> BoundSettings:
        """The bound's four settings (:class:`~ipower_cvx.estimators.BoundSettings`)."""
        from .estimators import BoundSettings

        return BoundSettings(self.cap, self.cv, self.baseline, self.l2)


#: the parameters, in the constructor's order
PARAMS = _Table()


def check_all(values: dict[str, Any]) -> dict[str, Any]:
    """Every parameter checked alone, then together: the values fit uses."""
    checked = {name: PARAMS[name].check(value) for name, value in values.items()}
    check_together(checked)
    return checked


def check_together(p: dict[str, Any]) -> None:
    """The rules that tie parameters together: conflicting or useless combinations are
    refused, as the command line refuses them."""
    from .constraints import check_constraints
    from .objectives import resolve_objective
    from .policies import FAMILIES
    from .reward_models import REWARD_MODELS, QTable, RewardModel

    p["constraints"] = check_constraints(p["constraints"])
    if isinstance(p["categorical"], str):  # one column, named alone (as scikit-learn takes it)
        p["categorical"] = (p["categorical"],)
    if not (isinstance(p["categorical"], (list, tuple)) and all(
            isinstance(c, str) for c in p["categorical"])):
        raise ParameterError(f"categorical = {p['categorical']!r}: a column name or a list of "
                             "column names")
    threads = p["n_threads"]
    if threads not in (None, "auto") and (isinstance(threads, bool) or not isinstance(
            threads, int) or threads < 1):
        raise ParameterError(f"n_threads = {threads!r}: must be a whole number >= 1 or 'auto'")
    if p["hash_bits"] is not None and not p["categorical"]:
        raise ParameterError("hash_bits hashes the categorical columns: name them "
                             "(categorical=[...])")
    if p["holdout"] is not None and p["holdout_column"] is not None:
        raise ParameterError("give holdout or holdout_column, not both")
    split = p["holdout"] is not None or p["holdout_column"] is not None or p["safety"] is not None
    if not split and (p["select"] == "holdout" or p["stop_on_holdout"]):
        raise ParameterError("select = 'holdout' and stop_on_holdout need held-out data: set "
                             "holdout (or holdout_column)")
    family = FAMILIES[p["policy"]]
    _check_start(p, family)
    own = {spec["name"] for spec in family.hyperparameters}
    for other in _family_params():
        if other.name not in own and p.get(other.name) is not None:
            raise ParameterError(f"{other.name} = {p[other.name]!r}: not a setting of the "
                                 f"{p['policy']} family ({other.text.split(':')[0]})")
    if p["deploy"] != "stochastic" and not family.discrete:
        discrete = ", ".join(name for name, cls in FAMILIES.items() if cls.discrete)
        raise ParameterError(f"deploy = {p['deploy']!r}: only a discrete policy ({discrete}) "
                             "has a greedy form")
    objective = p["objective"] = resolve_objective(p["objective"], SimpleNamespace(**p))
    model = p["reward_model"]
    if model is None and objective.needs_reward_model:
        raise ParameterError(f"objective = {objective.name!r} needs reward_model: one of "
                             f"{', '.join(REWARD_MODELS)}, or a QTable of precomputed q columns")
    if isinstance(model, QTable) and not family.discrete:
        raise ParameterError("precomputed q columns give q at each discrete action: a "
                             f"{p['policy']} policy needs a fitted reward model ("
                             f"{', '.join(REWARD_MODELS)})")
    if model is not None and not isinstance(model, QTable):
        RewardModel(model)  # checks the name and that scikit-learn is there
    _check_solver(p["solver"])
    if p["inner_steps"] is not None and p["constraints"]:
        raise ParameterError("inner_steps takes unconstrained Newton steps: a budget needs the "
                             "bound's maximum under it (leave inner_steps out)")
    checkpoint = p["checkpoint"]
    if checkpoint is not None:
        from .storage import is_uri

        if not isinstance(checkpoint, (str, os.PathLike)) or is_uri(checkpoint):
            raise ParameterError(f"checkpoint = {checkpoint!r}: must be a local file path")


def _check_start(p: dict[str, Any], family: Any) -> None:
    """Where the fit starts: an init, or an offset column or a base policy (see
    :mod:`~ipower_cvx.policies.modified`), one or the other; a policy named by its file is
    read from it."""
    offset, base = p["offset_column"], p["base_policy"]
    if offset is not None:
        if not isinstance(offset, str) or not offset:
            raise ParameterError(f"offset_column = {offset!r}: must be a column name")
        if base is not None:
            raise ParameterError("give offset_column or base_policy, not both: a base policy "
                                 "brings its own offset column")
    from .policies import Policy, load_policy

    if isinstance(p["init"], (str, os.PathLike)):
        p["init"] = load_policy(p["init"])
    if p["init"] is not None and not isinstance(p["init"], Policy):
        raise ParameterError(f"init = {p['init']!r}: must be a Policy or a policy file")
    if base is None:
        return

    if isinstance(base, (str, os.PathLike)):
        base = p["base_policy"] = load_policy(base)
    if not isinstance(base, Policy):
        raise ParameterError(f"base_policy = {base!r}: must be a Policy or a policy file")
    if base.family != p["policy"]:
        raise ParameterError(f"base_policy is a {base.family} policy, policy = {p['policy']!r}")
    if p["init"] is not None:
        raise ParameterError("give init or base_policy, not both: the fit starts at the base")
    for spec in family.hyperparameters:
        if p.get(spec["name"]) is not None:
            raise ParameterError(f"{spec['name']} = {p[spec['name']]!r}: with base_policy the "
                                 "family's settings are the base's")


@lru_cache(maxsize=1)
def _installed_solvers() -> tuple[str, ...]:
    import cvxpy as cp

    return tuple(cp.installed_solvers())


def _check_solver(solver: Any) -> None:
    # CVXPY lists its solvers by trying to import each it knows (9 ms, 4% of a T = 5 fit on
    # 10^6 logistic rows with rare rewards): the list is kept, and made again only for a
    # solver that is not on it (one installed since)
    installed = _installed_solvers()
    if isinstance(solver, str) and solver.upper() not in installed:
        _installed_solvers.cache_clear()
        installed = _installed_solvers()
    if not isinstance(solver, str) or solver.upper() not in installed:
        raise ParameterError(f"solver = {solver!r}: not an installed CVXPY solver; installed: "
                             f"{', '.join(installed)}")


def numpydoc() -> str:
    """The "Parameters" section of IPower's docstring, from the table."""
    import textwrap

    lines = ["Parameters", "----------"]
    for p in PARAMS.values():
        kind = {"choice": "{" + ", ".join(repr(o) for o in p.options) + "}",
                "integer": "int", "number": "float", "bool": "bool"}.get(p.kind, "object")
        lines.append(f"{p.name} : {kind}{', optional' if p.optional else ''}"
                     f" (default {p.default!r})")
        lines += textwrap.wrap(p.text, 88, initial_indent="    ", subsequent_indent="    ")
    return "\n".join(lines)
