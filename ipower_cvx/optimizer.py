"""The estimator: :class:`IPower`, Iterative PoWER in the scikit-learn manner.

``fit`` checks the arguments against their table (:mod:`ipower_cvx.params`), prepares what the
loop runs on (:func:`prepare`: the parts of the split, the merged rows, the starting policy,
the objective and its reward model, the strategy, the memory guards, the budget's level), runs
the outer loop (:mod:`ipower_cvx.loop`), then chooses the iterate and gates it
(:mod:`ipower_cvx.trust`).
"""

from __future__ import annotations

import inspect
import logging
import os
from dataclasses import dataclass
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from . import _memory, history
from ._threads import Adaptive, blas_threads, fit_threads
from .checkpoint import Checkpoint
from .constraints import Budget, Constraint, column_names
from .datapass import DataSource, InMemory, compress
from .errors import (LogValidationError, MemoryLimitError, NotFittedError, ParameterError,
                     SolverError, gib)
from .estimates import UNCAPPED, Estimate
from .estimators import OffPolicyEstimator, RowwiseEstimator
from .features import Features, feature_spec
from .logs import LoggedData
from .loop import HOLDOUT_CAP, HeldOut, LoopResult, OuterLoop, stopping_rules
from .narrowing import Narrowing
from .objectives import Objective, doubly_robust, with_dr
from .params import PARAMS, Settings, check_all, numpydoc
from .policies import FAMILIES, MAX_POLICY_BYTES, GreedyPolicy, ModifiedPolicy, Policy
from .policies.modified import offset_columns
from .program import model_memory_bytes, solve_model, solve_surrogate
from .program.newton import newton_steps
from .reward_models import QTable, QValues, reward_values
from .selection import choose
from .split import SAFETY, SELECTION, TRAIN, Split, part_of
from .trust import deploy_gate

_log = logging.getLogger("ipower_cvx.optimizer")

#: ``strategy="auto"`` takes the exact program up to this many logged steps and parameters,
#: the model beyond (docs/scaling.md): the exact program's canonicalisation grows as p^2
AUTO_EXACT_MAX_STEPS = 200
AUTO_EXACT_MAX_PARAMS = 256
#: peak bytes of the exact program per squared parameter (CVXPY's canonicalisation; measured on
#: a 3-row softmax log: 0.6 GiB at p = 4,000, 1.7 GiB at p = 8,000)
EXACT_BYTES_PER_PARAM_SQUARED = 32
#: the held-out part when only a deploy gate is asked for: half for selection, half for safety
SAFETY_HOLDOUT = 0.5
#: peak float64 temporaries per step and policy output (softmax: per action) of one pass:
#: the scores, probabilities and weighted-gradient factors (measured with tracemalloc on
#: softmax passes, K = 40 to 1,000: 3 for a log-likelihood, 6 for the Hessian's blocks)
PASS_FLOATS_PER_OUTPUT = 6


def _same(a, b) -> bool:
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # arrays, policies: compared by identity
        return a is b


_ATTRS = '''    Attributes
    ----------
    policy_ : Policy
        The learned policy.
    history_ : DataFrame
        One row per iterate, row 0 being the starting policy; ``passes`` counts the passes
        over the data each iterate took (row 0: those before the loop). ``logging_ips`` (and
        with a held-out part ``holdout_logging_ips``) repeat the logging policy's estimate on
        every row: the line each iterate is compared with.
    path_ : ndarray (n_rows, n_params)
        The parameters of each history row.
    stop_reason_ : str
    strategy_ : str
        The strategy used ("exact" or "model").
    n_rows_ : int
        Rollouts the loop ran over (after merging identical rows).
    constraints_ : tuple of Budget
        The budgets of ``constraints``, with their levels B set (a ratio resolved on the
        training part).
    budget_level_ : float or None
        The first budget's B.
    logging_cost_estimate_, cost_estimate_ : Estimate
        With a cost column: the estimated cost per rollout of the logging policy and of
        ``policy_`` (the first budget's cost column). With budgets each history row also
        has ``cost`` and ``dual`` (the first budget's estimated cost and Lagrange multiplier:
        surrogate value gained per unit of extra budget), and with several, ``cost_COL`` and
        ``dual_COL`` for each.
    logging_estimate_, estimate_ : Estimate
        Estimates of the logging policy and of ``policy_`` on the training part (with ``cap``).
    holdout_estimate_, logging_holdout_estimate_ : Estimate or None
        With a held-out part: the uncapped estimates of ``policy_`` and of the logging policy
        (its mean return) on it.
    greedy_estimate_, greedy_holdout_estimate_ : Estimate or None
        Discrete families: the estimates of the chosen iterate's argmax form, on the training
        part (with ``cap``) and on the held-out part (uncapped; None without one), beside
        ``estimate_`` and ``holdout_estimate_``: what deploying greedily would be worth, at the
        price of a next log that says nothing of the other actions.
    selected_iteration_ : int
        The history row ``policy_`` comes from; ``deployed_`` is its form ("stochastic" or
        "greedy") and ``selection_`` says why.
    gate_ : GateResult or None
        With ``safety``: the deploy gate's verdict and bounds (on the safety part).
    split_ : Split or None
        The split of the log into parts (None when nothing is held out): ``split_.parts``
        tells which part each rollout of the log is in.
'''


class IPower:
    """Iterative PoWER, in the scikit-learn manner: ``IPower(...).fit(data)``.

    {params}

    {attrs}"""

    def __init__(self, policy: str = PARAMS["policy"].default, **params: Any):
        params["policy"] = policy
        unknown = sorted(set(params) - set(PARAMS))
        if unknown:
            raise ParameterError(f"IPower has no parameter {unknown[0]!r}; known: "
                                 f"{', '.join(PARAMS)}")
        for name, p in PARAMS.items():
            setattr(self, name, params.get(name, p.default))

    # ---------------------------------------------------------------- scikit-learn protocol
    def get_params(self, deep: bool = True) -> dict:
        """The constructor's arguments, as scikit-learn's estimators give them (``clone`` works);
        a family's registered after this estimator was made, at its default."""
        return {name: vars(self).get(name, p.default) for name, p in PARAMS.items()}

    def set_params(self, **params) -> IPower:
        """Set constructor arguments by name; returns ``self``."""
        for name, value in params.items():
            if name not in PARAMS:
                raise ParameterError(f"IPower has no parameter {name!r}; known: "
                                     f"{', '.join(PARAMS)}")
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.get_params().items()
                   if k != "callback" and not _same(v, PARAMS[k].default)}
        return f"IPower({', '.join(f'{k}={v!r}' for k, v in changed.items())})"

    def check_params(self) -> Settings:
        """Check every argument alone and together (:mod:`ipower_cvx.params`): the checked
        values (whole numbers as int, the others as float) that fit uses, as one frozen
        ``Settings`` object of the table's fields (``.bound``: the bound's four)."""
        return PARAMS.settings(check_all(self.get_params()))

    # ---------------------------------------------------------------- the fit
    def fit(self, data: LoggedData | DataSource) -> IPower:
        """Run Algorithm 1 on ``data`` (a LoggedData, or any back end of
        :mod:`ipower_cvx.datapass`); returns ``self``."""
        args = self.check_params()
        auto = args.n_threads == "auto"
        asked = None if args.n_threads in (None, "auto") else int(args.n_threads)
        with blas_threads(asked):  # the read and a reward model's fit within what was asked
            fit = prepare(args, data)
        if asked is None and not auto:  # the cores, or one for small passes
            asked = fit_threads(fit.source.n_steps, fit.start.n_params)
        with blas_threads(asked) as limit:  # never above the cores
            # "auto": resized at each iteration to the cores other work leaves free
            self._fit(args, fit, Adaptive(limit) if auto else None)
        return self

    def _fit(self, args: Settings, fit: Prepared, adaptive: Adaptive | None) -> None:
        self.strategy_, self.n_rows_ = fit.strategy, fit.source.n_rollouts
        self.split_ = _split(args)
        self.constraints_ = fit.constraints
        self.budget_level_ = fit.constraints[0].level if fit.constraints else None
        self.logging_estimate_: Estimate = fit.estimator.logging_estimate(args.cap)
        self.logging_cost_estimate_ = self.cost_estimate_ = None  # without a cost column
        if fit.source.has_costs:
            # a cost is estimated uncapped: what a budget holds (constraints.Budget)
            self.logging_cost_estimate_ = fit.estimator.logging_estimate(UNCAPPED, fit.cost)
        held_out = fit.held_out()
        self.logging_holdout_estimate_ = None if held_out is None else held_out.logging_estimate()
        rules = stopping_rules(args.tol, args.min_ess, args.stop_on_holdout)
        callback = self.callback
        if adaptive is not None:
            def callback(row: Any, user=self.callback) -> None:
                adaptive.adjust()
                if user is not None:
                    user(row)
        checkpoint = None if args.checkpoint is None else Checkpoint(
            args.checkpoint, args, fit.source.n_steps, tuple(fit.source.feature_names))
        result = OuterLoop(fit, rules, held_out, callback, checkpoint).run()
        self._keep(fit, result, held_out)

    def _keep(self, fit: Prepared, result: LoopResult, held_out: HeldOut | None) -> None:
        """The learned attributes: the history, the chosen iterate and form, its estimates,
        the gate's verdict."""
        args, rows = fit.args, result.rows
        self.history_ = history.frame(rows)
        self.path_, self.stop_reason_ = np.array(result.path), result.reason
        self.n_iter_ = sum(row.accepted for row in rows) - 1
        self.selected_iteration_, self.deployed_, self.selection_ = choose(
            rows, args.select, args.deploy, held_out is not None)
        self.history_["selected"] = self.history_["iteration"] == self.selected_iteration_
        # which form of the selected iterate: what plot and report mark
        self.history_["selected_form"] = np.where(self.history_["selected"], self.deployed_, "")
        self.history_["logging_ips"] = self.logging_estimate_.ips
        if self.logging_holdout_estimate_ is not None:
            self.history_["holdout_logging_ips"] = self.logging_holdout_estimate_.ips
        params = result.path[self.selected_iteration_]
        stochastic = fit.start.with_params(params)
        self.policy_ = stochastic if self.deployed_ == "stochastic" else GreedyPolicy(stochastic)
        kept = self.deployed_ == "stochastic" and np.array_equal(params, result.kept.params)
        # the returned policy's training estimates, from the pass already made where it can
        self.estimate_: Estimate = (result.kept.estimate if kept else
                                    fit.estimator.estimate_of(self.policy_, args.cap))
        if fit.source.has_costs:
            self.cost_estimate_ = (fit.estimator.cost_estimate(result.kept, UNCAPPED, fit.cost)
                                   if kept else
                                   fit.estimator.estimate_of(self.policy_, UNCAPPED, fit.cost))
        self.holdout_estimate_ = (None if held_out is None else
                                  held_out.estimates.get((self.selected_iteration_,
                                                          self.deployed_)))
        self.greedy_estimate_, self.greedy_holdout_estimate_ = self._greedy_estimates(
            fit, stochastic, held_out)
        if fit.q is not None:
            self.estimate_ = with_dr(self.estimate_, doubly_robust(fit.estimator, self.policy_,
                                                                   fit.q, args.cap))
        self.gate_ = None
        if SAFETY in fit.held:
            self.gate_ = deploy_gate(estimator_of(args, fit.held[SAFETY], fit.start),
                                     self.policy_, args, fit.constraints,
                                     (fit.train, *fit.held.values()))
        if fit.narrowing is not None:  # the estimates above are the narrow policy's: the same
            self.policy_ = fit.narrowing.widened(self.policy_)
            self.path_ = fit.narrowing.widened_params(self.path_)

    def _greedy_estimates(self, fit: Prepared, stochastic: Policy, held_out: HeldOut | None
                          ) -> tuple[Estimate | None, Estimate | None]:
        """The argmax form of the chosen iterate, estimated beside the deployed form (training
        part with ``cap``, held-out part uncapped), so that the deployment choice is visible;
        (None, None) for a continuous family."""
        if not FAMILIES[stochastic.family].discrete:
            return None, None
        greedy = GreedyPolicy(stochastic)
        on_train = (self.estimate_ if self.deployed_ == "greedy"
                    else fit.estimator.estimate_of(greedy, fit.args.cap))
        if held_out is None:
            return on_train, None
        known = held_out.estimates.get((self.selected_iteration_, "greedy"))
        return on_train, known if known is not None else held_out.estimator.estimate_of(
            greedy, HOLDOUT_CAP)

    # ---------------------------------------------------------------- after fit
    def __getattr__(self, name: str):
        if name.endswith("_") and not name.startswith("__"):
            raise NotFittedError(f"this IPower is not fitted yet: call fit(data) before reading {name}")
        raise AttributeError(name)


IPower.__doc__ = (IPower.__doc__ or "").format(
    params=numpydoc().replace("\n", "\n    "), attrs=_ATTRS)
# the constructor's signature is the table's: inspect, scikit-learn's clone and IDEs read it
IPower.__init__.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
    [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    + [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD if name == "policy"
                         else inspect.Parameter.KEYWORD_ONLY, default=p.default)
       for name, p in PARAMS.items()])


@dataclass
class Prepared:
    """A fit ready for the outer loop: the checked arguments and everything built from them
    and the data, once."""

    args: Settings
    source: DataSource  # the loop's pass back end: the training part, identical rows merged
    train: DataSource  # the training part as logged
    held: dict[int, DataSource]  # the held-out parts by code (SELECTION, SAFETY)
    start: Policy
    estimator: Any  # OffPolicyEstimator or RowwiseEstimator of ``source``
    goal: Objective
    q: QValues | None  # the reward model's values on the loop's rows
    held_q: dict[int, QValues]
    strategy: str
    constraints: tuple[Constraint, ...]  # resolved: their levels set
    narrowing: Narrowing | None = None  # a sparse design's untouched columns, set aside

    @property
    def cost(self) -> int:
        """The cost column ``cost_estimate_`` follows: the first budget's, else the first."""
        for c in self.constraints:
            if isinstance(c, Budget):
                return c.index(self.estimator)
        return 0

    def solve(self, surrogate, constraint, start: np.ndarray | None = None):
        return _solve(self.strategy, self.args, surrogate, constraint, start)

    def held_out(self) -> HeldOut | None:
        """The held-out evaluator, when there is a selection part."""
        if SELECTION not in self.held:
            return None
        return HeldOut(estimator_of(self.args, self.held[SELECTION], self.start), self.start,
                       greedy=self.args.deploy != "stochastic", q=self.held_q.get(SELECTION))

    def history_groups(self, held_out: HeldOut | None) -> frozenset[str]:
        """The history's optional columns that this fit has."""
        groups = {history.BUDGET: "cost" in column_names(self.constraints),  # a budget's
                  history.REWARD_MODEL: self.q is not None,
                  history.HELD_OUT: held_out is not None,
                  history.HELD_OUT_DR: SELECTION in self.held_q,
                  history.GREEDY: held_out is not None and held_out.greedy}
        return frozenset(name for name, present in groups.items() if present)


def prepare(args: Settings, data: LoggedData | DataSource) -> Prepared:
    """Everything the loop needs, checked before its first pass."""
    split = _split(args)
    train, whole, held = _parts(args, data, split)
    start = _start(args, whole, train)
    narrowing = Narrowing.of(train, start)
    if narrowing is not None:  # the same fit, on the columns the training rows touch
        train, start = narrowing.part(train), narrowing.narrow
        held = {code: narrowing.part(part) for code, part in held.items()}
    source = _merged(args, train)
    _check_pass_memory(start, source)
    strategy = _resolve_strategy(args, source, start)
    estimator = estimator_of(args, source, start, strategy)
    goal, q, held_q = _goal(args, source, start, held)
    _check_memory(args, strategy, start, estimator)
    return Prepared(args=args, source=source, train=train, held=held, start=start,
                    estimator=estimator, goal=goal, q=q, held_q=held_q, strategy=strategy,
                    constraints=tuple(b.resolved(estimator) for b in args.constraints),
                    narrowing=narrowing)


#: in memory, the per-rollout bound holds each exp-affine row's log-likelihood gradient; past
#: this many floats of them the row-wise bound, which recomputes them from the rows, is faster
ROWWISE_FLOATS = 1 << 22


def estimator_of(args: Settings, source: DataSource, start: Policy,
                 strategy: str | None = None):
    """The importance-sampled estimator of ``source``: a streamed or distributed one-step log
    is kept row by row, nothing of its length on the driver (a budget needs the per-rollout
    costs, crm the rollouts' gradients, and so the per-rollout estimator). So is a sparse
    design's in memory under the model strategy, and a dense one's past ROWWISE_FLOATS: the
    per-rollout bound would hold each exp-affine row's gradient densely (n_exp x n_params);
    the exact strategy's program needs the per-rollout one (``strategy`` None: estimates only,
    as for a held-out part)."""
    wide = source.n_rollouts * start.n_params > ROWWISE_FLOATS
    rowwise = (source.one_step and not args.constraints and args.objective.streams
               and (not source.in_memory or strategy == "model" and (_sparse(start) or wide)))
    return (RowwiseEstimator if rowwise else OffPolicyEstimator)(source, start)


def _sparse(policy: Policy) -> bool:
    """Whether the policy's design is sparse (categorical columns held as CSR)."""
    return isinstance(policy.features, Features) and policy.features.sparse


def _split(args: Settings) -> Split | None:
    if args.holdout is None and args.holdout_column is None and args.safety is None:
        return None
    fraction = args.holdout
    if fraction is None and args.holdout_column is None:
        fraction = SAFETY_HOLDOUT
    return Split(holdout=fraction or 0.0, seed=int(args.seed), column=args.holdout_column,
                 safety=args.safety is not None)


def _parts(args: Settings, data: LoggedData | DataSource, split: Split | None
           ) -> tuple[DataSource, DataSource, dict[int, DataSource]]:
    """The training part as logged, the whole log as logged (for checks and messages that
    count rows), and the held-out parts by code."""
    whole = open_logs(data, args)
    if (split is not None and split.column is not None and isinstance(whole, InMemory)
            and whole.data.marked is None):
        raise ParameterError(f"holdout_column = {split.column!r}: read the log with "
                             f"LoggedData.from_parquet(..., holdout_column={split.column!r})")
    train, held = whole, {}
    if split is not None:
        codes = (SELECTION, SAFETY) if split.safety else (SELECTION,)
        train = part_of(whole, split, TRAIN)
        held = {code: part_of(whole, split, code) for code in codes}
    return train, whole, held


def _merged(args: Settings, train: DataSource) -> DataSource:
    """The loop's pass back end: the training part, in memory its bandit rows repeated
    merged."""
    # precomputed q columns belong to input rows: identical rows may carry different q
    merge = args.compress and not isinstance(args.reward_model, QTable)
    merged = compress(train.data) if train.in_memory and merge else None
    return InMemory(*merged) if merged is not None else train


def open_logs(data: Any, args: Settings, *, features: Sequence[str] | None = None,
              stream: bool = False, notify: Callable[[str], None] | None = None,
              cost_column: str = "cost", **where: Any) -> DataSource:
    """fit's front door, and the command line's: a LoggedData or any DataSource as they are; a
    pandas DataFrame or a pyarrow Table validated into a LoggedData; a path or URI read as
    ``LoggedData.from_parquet`` does, streamed with ``stream``, or streamed when the memory
    guard says it would not fit (``notify`` is told, else a logged warning). ``args`` are the
    checked parameters (:meth:`IPower.check_params`): the features their categorical columns
    and an ``init``'s encoding make of ``features`` (:func:`~ipower_cvx.features.feature_spec`),
    the budgets' cost columns (``cost_column`` without one), the split's holdout column.
    ``where``: :func:`~ipower_cvx.datapass.open_source`'s other arguments (Dask, batches,
    a cache, a pool)."""
    import pyarrow as pa

    from .datapass import open_source

    read_already = isinstance(data, (DataSource, LoggedData))
    if read_already and (features or (args.categorical and not isinstance(
            data.feature_names, Features))):  # an encoding read with it is this one's
        raise ParameterError("categorical: this log is already read; read it with "
                             "features=Encoding([...]) (ipower_cvx.features), or pass a path, "
                             "a DataFrame or a Table")
    if isinstance(data, DataSource):
        return data
    if isinstance(data, LoggedData):
        return InMemory(data)
    columns = [c.column for c in args.constraints if isinstance(c, Budget)] or [cost_column]
    features, init = _modified_features(data, args, features)
    read: dict[str, Any] = dict(features=feature_spec(features, args.categorical, args.hash_bits,
                                      args.max_levels, init),
                cost_column=columns, holdout_column=args.holdout_column)
    if isinstance(data, pd.DataFrame):
        return InMemory(LoggedData.from_frame(data, **read))
    if isinstance(data, pa.Table):
        return InMemory(LoggedData.from_arrow(data, **read))
    if isinstance(data, (str, os.PathLike)):
        try:
            return open_source(data, stream=stream, **read, **where)
        except MemoryLimitError as exc:
            if args.strategy == "exact" or any(c.conservative for c in args.constraints):
                raise  # both need every step in memory
            text = (f"{exc.what} needs about {gib(exc.needed)}, {gib(exc.available)} "
                    "available: streaming it instead")
            (notify or _log.warning)(text)
            return open_source(data, stream=True, **read, **where)
    raise ParameterError(f"fit takes a LoggedData, a DataSource, a pandas DataFrame, a pyarrow "
                         f"Table or a path to Parquet logs, not {type(data).__name__}")


def _modified_features(data: Any, args: Settings, features: Sequence[str] | None
                       ) -> tuple[Sequence[str] | None, Policy | None]:
    """The features a log is read with, and the policy whose encoding it takes: a base
    policy's own (or an init's that has an offset), or the features (the x_* columns by
    default) with the offset column added."""
    given = args.base_policy if args.base_policy is not None else args.init
    if given is not None and (args.base_policy is not None or given.offset is not None):
        own = list(given.features.columns if isinstance(given.features, Features)
                   else given.features)
        if features is not None and list(features) != own:
            raise ParameterError(f"features: this fit reads the features of its "
                                 f"{'base policy' if given is args.base_policy else 'init'} "
                                 f"({', '.join(own)})")
        return own, given
    if args.offset_column is None or given is not None:
        return features, given
    if features is None:
        import pyarrow as pa

        from .storage import parquet_parts

        names = (list(data.columns) if isinstance(data, pd.DataFrame) else data.schema.names
                 if isinstance(data, pa.Table) else parquet_parts(data).schema.names)
        features = [c for c in names if isinstance(c, str) and c.startswith("x_")]
    offset = _offset_names(data, args)
    return [*(f for f in features if f not in offset), *offset], None


def _offset_names(data: Any, args: Settings) -> list[str]:
    """The design columns of the offset: its column, or for a family with a logit per action
    the elements C[0], ..., C[K-1] of its list column C (K = n_actions, or the first row's
    list length)."""
    offset, family = str(args.offset_column), FAMILIES[args.policy]
    if family.n_logits == 1:  # (softmax's is a property: K)
        return [offset]
    width = getattr(args, "n_actions", None) or _list_width(data, offset)
    return [f"{offset}[{k}]" for k in range(width)]


def _list_width(data: Any, column: str) -> int:
    """The length of a list column's first value (a DataFrame, a Table or a Parquet log)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from .storage import parquet_parts

    if isinstance(data, pd.DataFrame):
        values = pa.array(data[column].iloc[:1]) if column in data.columns else None
    elif isinstance(data, pa.Table):
        values = data.column(column).slice(0, 1) if column in data.column_names else None
    else:
        parts = parquet_parts(data)
        values = (parts.open(parts.files[0]).read_row_group(0, columns=[column]).column(0)
                  if column in parts.schema.names else None)
    if values is None:
        raise LogValidationError(column, "the offset column is missing")
    if not (pa.types.is_list(values.type) or pa.types.is_large_list(values.type)
            or pa.types.is_fixed_size_list(values.type)):
        raise LogValidationError(column, f"a softmax offset must be a list column (one logit "
                                 f"per action), found {values.type}")
    return max(int(pc.list_value_length(values)[0].as_py() or 0), 1)


def _start(args: Settings, source: DataSource, train: DataSource) -> Policy:
    """The starting policy: ``init``, or the family's default, checked on the whole log as
    logged (messages count its rows, before merging), with starting values from ``train``."""
    init = args.init
    if init is not None and init.greedy:  # its log-probabilities are 0 or -inf: no anchor
        _log.warning("init is the greedy (argmax) form of a policy: starting from its "
                     "stochastic base")
        init = init.stochastic
    if args.base_policy is not None:
        on_base: Policy = ModifiedPolicy.on(args.base_policy)
        on_base.check_actions(source)
        return on_base
    if init is None:
        family = FAMILIES[args.policy]
        own = {spec["name"]: getattr(args, spec["name"]) for spec in family.hyperparameters}
        start = family.starting(source.feature_names, args.intercept, source, train, **own)
        if args.offset_column is not None:
            if not offset_columns(source.feature_names, args.offset_column):
                raise ParameterError(f"offset_column {args.offset_column!r} is not among the "
                                     "features of this log, read already: read it with the "
                                     "offset column among its features, or pass a path, a "
                                     "DataFrame or a Table")
            start = ModifiedPolicy.around(start, args.offset_column, None)
        if start.file_bytes_bound() > MAX_POLICY_BYTES:  # a fit must write what evaluate reads
            raise ParameterError(
                f"the policy would have {start.n_params:,} parameters over "
                f"{len(start.features):,} design columns, a file of up to "
                f"{gib(start.file_bytes_bound())}: more than a policy file may hold "
                f"({gib(MAX_POLICY_BYTES)}), so evaluate and act could not read it; use fewer "
                "hash bits (--hash-bits) or fewer levels")
        return start
    if init.family != args.policy:
        raise ParameterError(f"init is a {init.family} policy, policy = {args.policy!r}")
    if args.offset_column is not None and init.offset != args.offset_column:
        raise ParameterError(f"init's offset column is {init.offset!r}, offset_column = "
                             f"{args.offset_column!r}")
    if init.features != source.feature_names:
        raise ParameterError(f"init takes features {list(init.features)}, the data have "
                             f"{list(source.feature_names)}")
    init.check_actions(source)
    return init


def _goal(args: Settings, source: DataSource, start: Policy,
          held: dict[int, DataSource]) -> tuple[Objective, QValues | None, dict[int, QValues]]:
    """The objective maximised; with a reward model, q on the training rows (cross-fitted)
    and on each held-out part (from the model fitted on the training rows, which never
    saw them)."""
    if args.reward_model is None:
        return args.objective, None, {}
    if not (source.in_memory and source.one_step):
        raise ParameterError("a reward model (objective = 'dr' or the DR estimates) needs a "
                             "one-step (bandit) log in memory")
    q, held_q = reward_values(args.reward_model, start, source.data,
                              [part.data for part in held.values()], source.totals.counts,
                              int(args.seed))
    return args.objective.with_reward_model(q), q, dict(zip(held, held_q))


def _resolve_strategy(args: Settings, source: DataSource, start: Policy) -> str:
    conservative = any(b.conservative for b in args.constraints)
    if args.strategy == "exact" and not source.in_memory:
        raise ParameterError("strategy = 'exact' needs the log in memory: use 'model' (or "
                             "'auto') for a streamed or distributed log")
    if conservative and (args.strategy == "model" or not source.in_memory):
        raise ParameterError("the conservative budget constraint needs strategy = 'exact' on "
                             "an in-memory log: its bound is curved, and the model strategy "
                             "keeps only affine constraints exact (use constraint = "
                             "'linearised')")
    if args.strategy != "auto":
        return args.strategy
    if conservative:
        return "exact"
    if _sparse(start):  # (its row-wise estimator, see estimator_of, is the model's)
        return "model"
    rows = source.n_steps * args.objective.rows_per_step(start)
    small = rows <= AUTO_EXACT_MAX_STEPS and start.n_params <= AUTO_EXACT_MAX_PARAMS
    return "exact" if source.in_memory and small else "model"


def _solve(strategy: str, args: Settings, surrogate, constraint,
           start: np.ndarray | None = None):
    """One inner step by the chosen strategy; under "auto", a step the exact program fails
    (an inaccurate or unverified optimum) is taken by the model strategy instead, which
    reaches the same optimum by other means (an infeasible budget stays an error). ``start``:
    where the model strategy's iteration begins (default the anchor)."""
    if args.inner_steps is not None:  # the paper's protocol: N Newton steps, no maximum
        return newton_steps(surrogate, args.inner_steps)
    if strategy == "model":
        return solve_model(surrogate, args.solver, constraint, start=start)
    # the model keeps only affine constraints exact: a conservative budget has no fallback
    fallback = args.strategy == "auto" and (constraint is None or constraint.affine)
    try:
        return solve_surrogate(surrogate, args.solver, constraint, fallback=not fallback)
    except SolverError as exc:
        if not fallback or "infeasible" in exc.status:
            raise
        return solve_model(surrogate, args.solver, constraint)


def _check_pass_memory(policy: Policy, source: DataSource) -> None:
    """Refuse, before the first pass, a policy whose pass temporaries cannot be held: a softmax
    over a number of actions read from an action column that holds ids, not 0..K-1."""
    outputs = policy.n_logits
    needed = 8 * PASS_FLOATS_PER_OUTPUT * (source.piece_rows * outputs + 2 * policy.n_params)
    available = _memory.available_bytes()
    if needed > available:
        many = f" over {outputs:,} actions" if outputs > 1 else ""
        raise MemoryLimitError(
            f"a pass for a {policy.family} policy{many} ({policy.n_params:,} parameters) over "
            f"pieces of {source.piece_rows:,} rows", needed, available,
            "number the actions 0..K-1 (K = --n-actions), or use smaller pieces (--batch-rows)")


def _check_memory(args: Settings, strategy: str, start: Policy, estimator) -> None:
    """Refuse, before the first pass, a parameter count whose inner steps cannot be held."""
    available = _memory.available_bytes()
    if strategy == "exact":
        needed = EXACT_BYTES_PER_PARAM_SQUARED * start.n_params ** 2
        if needed > available:
            raise MemoryLimitError(
                f"the exact strategy for a {start.family} policy of {start.n_params:,} "
                "parameters", needed, available, "use the model strategy (--strategy "
                "model), whose program does not grow with the parameters")
        return
    # b = cv b* lies within cv x [min R, max R]; rollouts under it can be exp-affine terms,
    # whose gradients the per-rollout bound keeps (the row-wise one recomputes them)
    high = estimator.return_range[1]
    b = args.baseline
    top = float(b) if b is not None else max(args.cv * high, 0.0)
    n_exp = (0 if isinstance(estimator, RowwiseEstimator)
             else estimator.n_rollouts if args.objective.every_rollout
             else int((estimator.returns < top).sum()))
    needed = model_memory_bytes(start.param_blocks, n_exp)
    if needed > available:
        raise MemoryLimitError(
            f"the model strategy for a {start.family} policy of {start.n_params:,} "
            f"parameters with up to {n_exp:,} exp-affine rollouts", needed, available,
            "use fewer features or actions, or cv = 0 with nonnegative rewards (no "
            "exp-affine terms)")
