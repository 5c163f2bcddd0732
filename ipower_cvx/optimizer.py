"""Iterative PoWER (Algorithm 1): re-anchor the bound at each new policy.

    theta_t = argmax_theta L_{theta_{t-1}}(theta),   t = 1..T

starting from ``init`` (theta = 0 by default). T = 1 is PoWER. Without a cap and with a fixed
baseline, J_hat(theta_t) - l2 ||theta_t||^2 never decreases (the MM property).

The loop stops after ``iterations`` steps; earlier when the regularised estimate improves by less
than ``tol`` (relative); or when the effective sample size of a new iterate falls under
``min_ess`` -- the paper's caution that many iterations walk to where the estimator's variance is
high. An iterate under the floor is kept in the history (``accepted`` False) but not returned.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Callable

import cvxpy as cp
import numpy as np
import pandas as pd

from . import _memory
from .bounds import OffPolicyObjective, RowwiseObjective
from .datapass import DataSource, InMemory, compress
from .errors import BudgetError, LogValidationError, MemoryLimitError, NotFittedError, SolverError
from .estimators import Estimate
from .logs import LoggedData
from .objectives import OBJECTIVES, Objective, doubly_robust, make_objective, with_dr
from .policies import FAMILIES, GreedyPolicy, Policy
from .reward_models import (REWARD_MODELS, VIRTUAL_ACTIONS, QTable, QValues, RewardModel,
                            reward_values)
from .program import model_memory_bytes, solve_model, solve_surrogate
from .trust import (BOUNDS, SAFETY, SELECTION, TRAIN, GateResult, Split, choose, gate,
                    part_of, stalled)

#: ``strategy="auto"`` takes the exact program up to this many logged steps and parameters,
#: the model beyond (docs/scaling.md): the exact program's canonicalisation grows as p^2
AUTO_EXACT_MAX_STEPS = 200
AUTO_EXACT_MAX_PARAMS = 256
#: peak bytes of the exact program per squared parameter (CVXPY's canonicalisation; measured on
#: a 3-row softmax log: 0.6 GiB at p = 4,000, 1.7 GiB at p = 8,000)
EXACT_BYTES_PER_PARAM_SQUARED = 32
STRATEGIES = ("exact", "model", "auto")
SELECT = ("last", "holdout")
DEPLOY = ("stochastic", "greedy", "auto")
#: the held-out part when only a deploy gate is asked for: half for selection, half for safety
SAFETY_HOLDOUT = 0.5
#: held-out estimates are uncapped (unbiased); this only keeps e^700 weights from overflowing
HOLDOUT_CAP = 1e300
#: the weight cap of the gate's lower bound when the fit has none (the bound needs one)
GATE_CAP = 20.0
CONSTRAINTS = ("linearised", "conservative")


#: a feature or return magnitude past which a failed solve is most likely one of scale: the
#: program's data then span more orders of magnitude than the solver's tolerances (~1e-8)
BADLY_SCALED = 1e6


def _scale_cause(source: DataSource) -> str | None:
    """What to rescale, when the data are scaled badly enough to explain a failed solve."""
    scale = source.feature_scale()
    j = int(np.argmax(scale))
    if scale[j] > BADLY_SCALED:
        return (f"feature '{source.feature_names[j]}' reaches {scale[j]:.3g}, too large for "
                "the solver's tolerances: standardise the features (subtract the mean, divide "
                "by the standard deviation)")
    top = max(abs(r) for r in source.return_range)
    if top > BADLY_SCALED:
        return (f"returns reach {top:.3g}, too large for the solver's tolerances: rescale the "
                "rewards (a positive factor does not change the best policy)")
    return None


#: peak float64 temporaries per step and policy output (softmax: per action) of one pass:
#: the scores, probabilities and weighted-gradient factors (measured with tracemalloc on
#: softmax passes, K = 40 to 1,000: 3 for a log-likelihood, 6 for the Hessian's blocks)
PASS_FLOATS_PER_OUTPUT = 6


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


def _same(a, b) -> bool:
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # arrays, policies: compared by identity
        return a is b


def _check_number(name: str, value, low: float | None = None, *, strict: bool = False,
                  integer: bool = False, allow_none: bool = False, high: float | None = None):
    """scikit-learn's check_scalar, small: the argument, its value, the rule."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} = {value!r}: must be a number")
    if integer and int(value) != value:
        raise ValueError(f"{name} = {value!r}: must be a whole number")
    if not isinstance(value, (int, np.integer)) and not np.isfinite(value):
        raise ValueError(f"{name} = {value!r}: must be finite")
    if low is not None and (value <= low if strict else value < low):
        raise ValueError(f"{name} = {value!r}: must be {'>' if strict else '>='} {low}")
    if high is not None and value > high:
        raise ValueError(f"{name} = {value!r}: must be at most {high:g}")
    return int(value) if integer else float(value)


#: more outer iterations than this is a mistake, not a plan (each re-reads the data ~9 times)
MAX_ITERATIONS = 100_000
#: a fixed sigma outside this range makes (a - theta . x)^2 / sigma^2 overflow or vanish
SIGMA_RANGE = (1e-150, 1e150)


class IPower:
    """Iterative PoWER, in the scikit-learn manner: ``IPower(...).fit(data)``.

    Parameters
    ----------
    policy : {"logistic", "softmax", "gaussian"}
        The family to learn.
    iterations : int
        T, the number of outer iterations (bound re-anchorings).
    cap : float or None
        Cap on the importance weights in the coefficients (a heuristic; None for the exact bound).
    cv : float in [0, 1]
        Control variate as a fraction of b* (recomputed at each anchor). Ignored when
        ``baseline`` is given.
    baseline : float, optional
        A fixed control variate b.
    l2 : float
        Ridge penalty l2 ||params||^2, on every parameter, the intercept included.
    min_ess : float, optional
        Stop when an iterate's effective sample size falls under this floor.
    tol : float
        Stop when the regularised estimate improves by less than ``tol`` relative.
    init : Policy, optional
        The starting policy; by default theta = 0 (for a learned Gaussian sigma, the standard
        deviation of the logged actions).
    sigma : float, optional
        Gaussian only: a fixed standard deviation; omitted, sigma is learned.
    n_actions : int, optional
        Softmax only: number of actions; inferred from the data by default.
    intercept : bool
        Append a constant feature.
    solver : str
        A CVXPY conic solver for the inner programs (Clarabel by default).
    strategy : {"exact", "model", "auto"}
        How each inner step is solved (same optimum, see :mod:`ipower_cvx.program`): one
        program holding every logged step ("exact"), or a trust-region sequence of programs over
        the parameters alone ("model"), each fed by one pass over the data. "auto" takes the
        exact program for in-memory logs of at most ``AUTO_EXACT_MAX_STEPS`` steps and
        ``AUTO_EXACT_MAX_PARAMS`` parameters, and falls back on the model strategy for a step
        the exact program fails to solve.
    compress : bool
        Merge identical bandit rows before the loop (exact; see
        :func:`ipower_cvx.datapass.compress`).
    budget, budget_ratio : float, optional
        Keep the estimated cost per rollout at (or under) B = ``budget``, or B = ``budget_ratio``
        x the logging policy's mean cost (paper, Extensions; needs a cost column).
    constraint : {"linearised", "conservative"}
        The budget's form (:class:`~ipower_cvx.bounds.CostBound`): affine and exact at the
        anchor, so met at convergence (either strategy); or a convex upper bound, met at every
        iterate (exact strategy only).
    equality : bool
        Linearised only: hold the cost at B rather than under it.
    holdout : float in (0, 1), optional
        Hold out this fraction of the rollouts (a seeded split by rollout, see
        :class:`~ipower_cvx.trust.Split`): the loop never sees them, and every history row
        gains their estimates (``holdout_*``: uncapped IPS, SNIPS, ESS, 95% interval).
    seed : int
        The split's seed.
    holdout_column : str, optional
        Hold out the rollouts this boolean or 0/1 column marks instead (a LoggedData must be
        read with the same ``holdout_column``).
    select : {"last", "holdout"}
        The iterate returned: the last accepted one, or the one whose held-out lower
        confidence bound is highest.
    stop_on_holdout : int, optional
        Stop when the held-out lower bound has not improved for this many iterations.
    safety : float in (0, 1), optional
        delta of the deploy gate (:func:`~ipower_cvx.trust.gate`): half of the held-out part
        (holdout 0.5 when not given) is kept apart, and the returned policy is tested once on
        it; ``gate_.passed`` says whether it is better than the logging policy with
        probability at least 1 - delta (and, with a budget, within it).
    deploy : {"stochastic", "greedy", "auto"}
        Discrete families: return the iterate itself, its argmax form
        (:class:`~ipower_cvx.policies.GreedyPolicy`), or whichever has the higher held-out
        lower bound ("auto"; the stochastic form without held-out data).
    safety_bound : {"t", "bernstein"}
        The gate's bounds: Student-t (approximate) or empirical Bernstein (conservative); see
        :mod:`ipower_cvx.trust`.
    objective : {"ips", "snips", "dr", "crm"}
        The estimator maximised (:mod:`ipower_cvx.objectives`): importance sampling with the
        control variate (the paper's), self-normalised, doubly robust (one-step logs,
        needs ``reward_model``) or variance-penalised.
    variance_penalty : float
        crm's lambda: maximise mu - lambda sqrt(V / N).
    reward_model : {"ridge", "logistic", "hgb"} or QTable, optional
        q(x, a) for the doubly robust objective and estimates (:mod:`ipower_cvx.reward_models`):
        a scikit-learn model cross-fitted on the training part, or precomputed columns. With
        one, every history row gains ``dr``, ``dr_ci_low``, ``dr_ci_high`` (and held out,
        ``holdout_dr...``), whatever the objective, and so do ``estimate_`` and
        ``holdout_estimate_`` (fields ``dr``, ``dr_ci_low``, ``dr_ci_high``).
    callback : callable, optional
        Called with each history row (a dict) as soon as it exists.

    Attributes
    ----------
    policy_ : Policy
        The learned policy.
    history_ : DataFrame
        One row per iterate, row 0 being the starting policy; ``passes`` counts the passes
        over the data each iterate took (row 0: those before the loop).
    path_ : ndarray (n_rows, n_params)
        The parameters of each history row.
    stop_reason_ : str
    strategy_ : str
        The strategy used ("exact" or "model").
    n_rows_ : int
        Rollouts the loop ran over (after merging identical rows).
    budget_level_ : float or None
        B.
    logging_cost_estimate_, cost_estimate_ : Estimate
        With a cost column: the estimated cost per rollout of the logging policy and of
        ``policy_``. With a budget each history row also has ``cost`` and ``dual`` (the
        Lagrange multiplier: surrogate value gained per unit of extra budget).
    logging_estimate_, estimate_ : Estimate
        Estimates of the logging policy and of ``policy_`` on the training part (with ``cap``).
    holdout_estimate_, logging_holdout_estimate_ : Estimate or None
        With a held-out part: the uncapped estimates of ``policy_`` and of the logging policy
        (its mean return) on it.
    selected_iteration_ : int
        The history row ``policy_`` comes from; ``deployed_`` is its form ("stochastic" or
        "greedy") and ``selection_`` says why.
    gate_ : GateResult or None
        With ``safety``: the deploy gate's verdict and bounds (on the safety part).
    """

    def __init__(self, policy: str = "softmax", iterations: int = 10, cap: float | None = 20.0,
                 cv: float = 0.99, baseline: float | None = None, l2: float = 1e-4,
                 min_ess: float | None = None, tol: float = 1e-9, init: Policy | None = None,
                 sigma: float | None = None, n_actions: int | None = None, intercept: bool = True,
                 solver: str = "CLARABEL", strategy: str = "auto", compress: bool = True,
                 budget: float | None = None, budget_ratio: float | None = None,
                 constraint: str = "linearised", equality: bool = False,
                 holdout: float | None = None, seed: int = 0, holdout_column: str | None = None,
                 select: str = "last", stop_on_holdout: int | None = None,
                 safety: float | None = None, safety_bound: str = "t",
                 deploy: str = "stochastic", objective: str = "ips",
                 variance_penalty: float = 1.0, reward_model=None,
                 callback: Callable[[dict], None] | None = None):
        self.policy, self.iterations, self.cap, self.cv = policy, iterations, cap, cv
        self.baseline, self.l2, self.min_ess, self.tol, self.init = baseline, l2, min_ess, tol, init
        self.sigma, self.n_actions, self.intercept = sigma, n_actions, intercept
        self.solver, self.strategy, self.compress, self.callback = solver, strategy, compress, callback
        self.budget, self.budget_ratio, self.constraint, self.equality = (budget, budget_ratio,
                                                                          constraint, equality)
        self.holdout, self.seed, self.holdout_column = holdout, seed, holdout_column
        self.select, self.stop_on_holdout, self.safety = select, stop_on_holdout, safety
        self.safety_bound, self.deploy = safety_bound, deploy
        self.objective, self.variance_penalty = objective, variance_penalty
        self.reward_model = reward_model

    # ---------------------------------------------------------------- scikit-learn protocol
    @classmethod
    def _param_names(cls) -> list[str]:
        import inspect

        return [name for name in inspect.signature(cls.__init__).parameters if name != "self"]

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's arguments, as scikit-learn's estimators give them (``clone`` works)."""
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params) -> "IPower":
        """Set constructor arguments by name; returns ``self``."""
        known = self._param_names()
        for name, value in params.items():
            if name not in known:
                raise ValueError(f"IPower has no parameter {name!r}; known: {', '.join(known)}")
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        defaults = type(self)().get_params()
        changed = {k: v for k, v in self.get_params().items()
                   if k != "callback" and not _same(v, defaults[k])}
        return f"IPower({', '.join(f'{k}={v!r}' for k, v in changed.items())})"

    # ---------------------------------------------------------------- set-up
    def _validate(self) -> SimpleNamespace:
        """Check every argument; the checked values (whole numbers as int, the others as
        float) are the ones fit uses, kept as ``_args`` and returned."""
        checked: dict = {}
        if self.policy not in FAMILIES:
            raise ValueError(f"policy = {self.policy!r}: must be one of {', '.join(FAMILIES)}")
        checked["iterations"] = _check_number("iterations", self.iterations, 1, integer=True,
                                              high=MAX_ITERATIONS)
        checked["cap"] = _check_number("cap", self.cap, 0, strict=True, allow_none=True)
        cv = checked["cv"] = _check_number("cv", self.cv, 0)
        if cv > 1:
            raise ValueError(f"cv = {cv!r}: must be in [0, 1]")
        checked["baseline"] = _check_number("baseline", self.baseline, allow_none=True)
        checked["l2"] = _check_number("l2", self.l2, 0)
        checked["min_ess"] = _check_number("min_ess", self.min_ess, 0, allow_none=True)
        checked["tol"] = _check_number("tol", self.tol, 0)
        sigma = checked["sigma"] = _check_number("sigma", self.sigma, 0, strict=True,
                                                 allow_none=True)
        if sigma is not None and not SIGMA_RANGE[0] <= sigma <= SIGMA_RANGE[1]:
            raise ValueError(f"sigma = {sigma!r}: must be between {SIGMA_RANGE[0]:g} and "
                             f"{SIGMA_RANGE[1]:g} (its square must be a float64 number)")
        checked["n_actions"] = _check_number("n_actions", self.n_actions, 2, integer=True,
                                             allow_none=True)
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy = {self.strategy!r}: must be one of {', '.join(STRATEGIES)}")
        checked["budget"] = _check_number("budget", self.budget, allow_none=True)
        checked["budget_ratio"] = _check_number("budget_ratio", self.budget_ratio,
                                                allow_none=True)
        if self.budget is not None and self.budget_ratio is not None:
            raise ValueError("give budget or budget_ratio, not both")
        if self.constraint not in CONSTRAINTS:
            raise ValueError(f"constraint = {self.constraint!r}: must be one of {', '.join(CONSTRAINTS)}")
        if self.equality and self.constraint != "linearised":
            raise ValueError("equality = True needs constraint = 'linearised' (the conservative "
                             "bound is convex: only '<=' keeps the program convex)")
        if self.holdout is not None:
            fraction = checked["holdout"] = _check_number("holdout", self.holdout, 0, strict=True)
            if fraction >= 1:
                raise ValueError(f"holdout = {fraction!r}: must be in (0, 1)")
            if self.holdout_column is not None:
                raise ValueError("give holdout or holdout_column, not both")
        checked["seed"] = _check_number("seed", self.seed, integer=True)
        if self.select not in SELECT:
            raise ValueError(f"select = {self.select!r}: must be one of {', '.join(SELECT)}")
        checked["stop_on_holdout"] = _check_number("stop_on_holdout", self.stop_on_holdout, 1,
                                                   integer=True, allow_none=True)
        if self.safety is not None:
            delta = checked["safety"] = _check_number("safety", self.safety, 0, strict=True)
            if delta >= 1:
                raise ValueError(f"safety = {delta!r}: must be in (0, 1)")
        if self.deploy not in DEPLOY:
            raise ValueError(f"deploy = {self.deploy!r}: must be one of {', '.join(DEPLOY)}")
        if self.deploy != "stochastic" and not FAMILIES[self.policy].discrete:
            raise ValueError(f"deploy = {self.deploy!r}: only a discrete policy (logistic, "
                             "softmax) has a greedy form")
        if self.safety_bound not in BOUNDS:
            raise ValueError(f"safety_bound = {self.safety_bound!r}: must be one of "
                             f"{', '.join(BOUNDS)}")
        checked["variance_penalty"] = _check_number("variance_penalty", self.variance_penalty, 0)
        self._args = SimpleNamespace(**(self.get_params() | checked))
        if self._split() is None and (self.select == "holdout" or self.stop_on_holdout):
            raise ValueError("select = 'holdout' and stop_on_holdout need held-out data: set "
                             "holdout (or holdout_column)")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective = {self.objective!r}: must be one of "
                             f"{', '.join(OBJECTIVES)}")
        if self.reward_model is not None or self.objective == "dr":
            if isinstance(self.reward_model, QTable) and not FAMILIES[self.policy].discrete:
                raise ValueError("precomputed q columns give q at each discrete action: a "
                                 f"{self.policy} policy needs a fitted reward model ("
                                 f"{', '.join(REWARD_MODELS)})")
            if self.reward_model is None:
                raise ValueError("objective = 'dr' needs reward_model: one of "
                                 f"{', '.join(REWARD_MODELS)}, or a QTable of precomputed q "
                                 "columns")
            if not isinstance(self.reward_model, QTable):
                RewardModel(self.reward_model)  # checks the name and that scikit-learn is there
        installed = cp.installed_solvers()
        if not isinstance(self.solver, str) or self.solver.upper() not in installed:
            raise ValueError(f"solver = {self.solver!r}: not an installed CVXPY solver; "
                             f"installed: {', '.join(installed)}")
        return self._args

    def _start(self, source: DataSource) -> Policy:
        init = self.init
        if init is None:
            return FAMILIES[self.policy].starting(source.feature_names, self.intercept, source,
                                                  n_actions=self._args.n_actions,
                                                  sigma=self._args.sigma)
        if init.family != self.policy:
            raise ValueError(f"init is a {init.family} policy, policy = {self.policy!r}")
        if init.features != source.feature_names:
            raise ValueError(f"init takes features {list(init.features)}, the data have "
                             f"{list(source.feature_names)}")
        init.check_actions(source)
        return init

    def _split(self) -> Split | None:
        if self._args.holdout is None and self.holdout_column is None and self._args.safety is None:
            return None
        fraction = self._args.holdout
        if fraction is None and self.holdout_column is None:
            fraction = SAFETY_HOLDOUT
        return Split(holdout=fraction or 0.0, seed=int(self._args.seed),
                     column=self.holdout_column, safety=self._args.safety is not None)

    def _source(self, data, split: Split | None
                ) -> tuple[DataSource, DataSource, DataSource, dict[int, DataSource]]:
        """The data as the loop's pass back end (the training part; in memory, bandit rows
        repeated merged), the training part as logged, the whole log as logged (for checks and
        messages that count rows), and the held-out parts by code."""
        if isinstance(data, LoggedData):
            if split is not None and split.column is not None and data.marked is None:
                raise ValueError(f"holdout_column = {split.column!r}: read the log with "
                                 f"LoggedData.from_parquet(..., holdout_column={split.column!r})")
            whole: DataSource = InMemory(data)
        elif isinstance(data, DataSource):
            whole = data
        else:
            raise TypeError(f"fit takes a LoggedData or a DataSource, not {type(data).__name__}")
        train, held = whole, {}
        if split is not None:
            codes = (SELECTION, SAFETY) if split.safety else (SELECTION,)
            train = part_of(whole, split, TRAIN)
            held = {code: part_of(whole, split, code) for code in codes}
        # precomputed q columns belong to input rows: identical rows may carry different q
        merge = self.compress and not isinstance(self.reward_model, QTable)
        merged = compress(train.data) if train.in_memory and merge else None
        return (InMemory(*merged) if merged is not None else train), train, whole, held

    def _resolve_strategy(self, source: DataSource, start: Policy) -> str:
        conservative = self._has_budget and self.constraint == "conservative"
        if self.strategy == "exact" and not source.in_memory:
            raise ValueError("strategy = 'exact' needs the log in memory: use 'model' (or "
                             "'auto') for a streamed or distributed log")
        if conservative and (self.strategy == "model" or not source.in_memory):
            raise ValueError("the conservative budget constraint needs strategy = 'exact' on an "
                             "in-memory log: its bound is curved, and the model strategy keeps "
                             "only affine constraints exact (use constraint = 'linearised')")
        if self.strategy != "auto":
            return self.strategy
        if conservative:
            return "exact"
        rows = source.n_steps
        if self.objective == "dr":  # and the virtual rows (x_i, a), one per action
            rows *= 1 + getattr(start, "n_actions", VIRTUAL_ACTIONS)
        small = rows <= AUTO_EXACT_MAX_STEPS and start.n_params <= AUTO_EXACT_MAX_PARAMS
        return "exact" if source.in_memory and small else "model"

    @property
    def _has_budget(self) -> bool:
        return self._args.budget is not None or self._args.budget_ratio is not None

    def _budget_level(self, objective: OffPolicyObjective) -> float | None:
        """B: the budget, or budget_ratio x the logged mean cost per rollout."""
        if not self._has_budget:
            return None
        if objective.costs is None:
            raise LogValidationError("cost", "a budget needs a cost column (name it with "
                                     "cost_column / --cost-column)")
        costs = objective.costs
        level = (float(self._args.budget) if self._args.budget is not None else
                 float(self._args.budget_ratio * (objective.counts @ costs) / objective.n_logged))
        # a policy's mean cost is a mixture of the logged rollouts' costs: it cannot leave their range
        if level < costs.min() or (self.equality and level > costs.max()):
            raise self._infeasible(level, objective, None)
        return level

    # ---------------------------------------------------------------- the loop
    def fit(self, data: "LoggedData | DataSource") -> "IPower":
        """Run Algorithm 1 on ``data`` (a LoggedData, or any back end of
        :mod:`ipower_cvx.datapass`); returns ``self``."""
        self._validate()
        split = self._split()
        source, train, whole, held = self._source(data, split)
        start = self._start(whole)  # its checks count the rows as logged, before merging
        _check_pass_memory(start, source)
        objective = self._objective(source, start)
        goal, q, held_q = self._goal(source, start, held)
        self.strategy_ = self._resolve_strategy(source, start)
        self._check_memory(start, objective)
        self.n_rows_ = source.n_rollouts
        self.logging_estimate_: Estimate = objective.logging_estimate(self._args.cap)
        budget = self.budget_level_ = self._budget_level(objective)
        self.logging_cost_estimate_ = self.cost_estimate_ = None  # without a cost column
        if source.has_costs:
            self.logging_cost_estimate_ = objective.logging_estimate(self._args.cap, costs=True)
        selection = self._objective(held[SELECTION], start) if held else None
        self.logging_holdout_estimate_ = (None if selection is None else
                                          selection.logging_estimate(HOLDOUT_CAP))

        def regularised(state, b: float) -> float:
            """The objective at the iterate minus l2 ||theta||^2 (ips: with baseline b)."""
            return goal.penalised(objective, state, self._args.cap, b, self._args.l2)

        def add_estimates(row: dict, state, b: float) -> None:
            """The objective's value, and with a reward model the DR estimate, of an iterate."""
            row["objective"] = goal.value(objective, state, self._args.cap, b)
            if q is not None:
                row["dr"], row["dr_ci_low"], row["dr_ci_high"] = doubly_robust(
                    objective, start.with_params(state.params), q, self._args.cap,
                    state.log_weights)

        held_estimates: dict[tuple[int, str], Estimate] = {}  # (iteration, form): kept for
        # the returned policy, so that its held-out estimate takes no pass of its own

        def held_out(row: dict, params: np.ndarray) -> None:
            """The iterate's held-out estimates (uncapped), beside the training ones."""
            if selection is None:
                return
            t = row["iteration"]
            held_state = selection.at(params, HOLDOUT_CAP)
            est = held_state.estimate
            if SELECTION in held_q:
                est = with_dr(est, doubly_robust(selection, start.with_params(params),
                                                 held_q[SELECTION], HOLDOUT_CAP,
                                                 held_state.log_weights))
                row.update(holdout_dr=est.dr, holdout_dr_ci_low=est.dr_ci_low,
                           holdout_dr_ci_high=est.dr_ci_high)
            held_estimates[t, "stochastic"] = est
            row.update(holdout_ips=est.ips, holdout_snips=est.snips, holdout_ess=est.ess,
                       holdout_ci_low=est.ci_low, holdout_ci_high=est.ci_high)
            if self.deploy != "stochastic":  # the iterate's argmax form, a candidate too
                form = GreedyPolicy(start.with_params(params))
                greedy = selection.estimate_of(form, HOLDOUT_CAP)
                if SELECTION in held_q:
                    greedy = with_dr(greedy, doubly_robust(selection, form, held_q[SELECTION],
                                                           HOLDOUT_CAP))
                held_estimates[t, "greedy"] = greedy
                row.update(holdout_greedy_ips=greedy.ips, holdout_greedy_ci_low=greedy.ci_low)

        # one pass over the data per iterate: its estimates feed the history and the stop test
        state = objective.at(start.params, self._args.cap)
        rows = [self._row(0, "start", state, float("nan"), None)]
        first_b = (float(self._args.baseline) if self._args.baseline is not None
                   else self._args.cv * state.estimate.baseline)
        add_estimates(rows[0], state, first_b)
        held_out(rows[0], state.params)
        rows[0]["passes"], counted = source.passes, source.passes
        path = [state.params]
        kept = state
        self._emit(rows[-1])
        reason = f"reached iterations = {self._args.iterations}"
        for t in range(1, self._args.iterations + 1):
            params = state.params
            surrogate = goal.surrogate(objective, state, cap=self._args.cap, cv=self._args.cv,
                                       baseline=self._args.baseline, l2=self._args.l2)
            constraint = None
            if budget is not None:
                bound = objective.cost_bound(params, budget, cap=self._args.cap,
                                             anchor_log_weights=state.log_weights,
                                             conservative=self.constraint == "conservative")
                constraint = (bound if self.constraint == "conservative"
                              else bound.linearised(self.equality))
            try:
                solution = self._solve(surrogate, constraint)
            except SolverError as exc:
                if budget is not None and "infeasible" in exc.status:
                    raise self._infeasible(budget, objective, t) from None
                cause = _scale_cause(source)
                if cause is None:
                    raise
                raise SolverError(exc.message, exc.status, f"Likely cause: {cause}") from None
            new_state = objective.at(solution.params, self._args.cap)
            row = self._row(t, solution.status, new_state, solution.value, solution)
            row["baseline"] = surrogate.baseline
            add_estimates(row, new_state, surrogate.baseline)
            row["passes"], counted = source.passes - counted, source.passes
            if budget is not None:
                row["cost"] = objective.cost_estimate(new_state, self._args.cap).ips
                row["dual"] = solution.dual
            held_out(row, solution.params)
            rows.append(row)
            path.append(solution.params)
            if self._args.min_ess is not None and row["ess"] < self._args.min_ess:
                row["accepted"] = False
                self._emit(row)
                reason = (f"ESS {row['ess']:.1f} fell under min_ess = {self._args.min_ess:g} at "
                          f"iteration {t}")
                break
            self._emit(row)
            before, after = regularised(state, surrogate.baseline), regularised(new_state, surrogate.baseline)
            state = kept = new_state
            if abs(after - before) <= self._args.tol * max(1.0, abs(before)):
                reason = f"relative improvement under tol = {self._args.tol:g} at iteration {t}"
                break
            if self._args.stop_on_holdout and stalled(rows, self._args.stop_on_holdout):
                reason = (f"the held-out lower bound has not improved for "
                          f"{self._args.stop_on_holdout} "
                          f"iterations (at iteration {t})")
                break
        self.history_ = pd.DataFrame(rows)
        self.path_ = np.array(path)
        self.stop_reason_ = reason
        self.n_iter_ = int(self.history_["accepted"].sum()) - 1
        self.selected_iteration_, self.deployed_, self.selection_ = choose(
            rows, self.select, self.deploy)
        self.history_["selected"] = self.history_["iteration"] == self.selected_iteration_
        params = path[self.selected_iteration_]
        stochastic = start.with_params(params)
        self.policy_ = stochastic if self.deployed_ == "stochastic" else GreedyPolicy(stochastic)
        if self.deployed_ == "stochastic" and np.array_equal(params, kept.params):
            # the returned policy's estimates on the train part, from the pass already made
            self.estimate_: Estimate = kept.estimate
            if source.has_costs:
                self.cost_estimate_ = objective.cost_estimate(kept, self._args.cap)
        else:
            self.estimate_ = objective.estimate_of(self.policy_, self._args.cap)
            if source.has_costs:
                self.cost_estimate_ = objective.estimate_of(self.policy_, self._args.cap, True)
        self.holdout_estimate_ = held_estimates.get((self.selected_iteration_, self.deployed_))
        if q is not None:
            self.estimate_ = with_dr(self.estimate_, doubly_robust(objective, self.policy_,
                                                                   q, self._args.cap))
        self.gate_ = None
        if SAFETY in held:
            self.gate_ = self._gate(self._objective(held[SAFETY], start), self.policy_, budget,
                                    (train, *held.values()))
        return self

    def _objective(self, source: DataSource, start: Policy):
        # a streamed or distributed one-step log is kept row by row: nothing of its length on
        # the driver (a budget needs the per-rollout costs, crm the rollouts' gradients, and
        # so the per-rollout objective)
        rowwise = (source.one_step and not source.in_memory and not self._has_budget
                   and self.objective in ("ips", "snips"))
        return (RowwiseObjective if rowwise else OffPolicyObjective)(source, start)

    def _goal(self, source: DataSource, start: Policy, held: dict[int, DataSource]
              ) -> tuple[Objective, QValues | None, dict[int, QValues]]:
        """The objective maximised; with a reward model, q on the training rows (cross-fitted)
        and on each held-out part (from the model fitted on the training rows, which never
        saw them)."""
        penalty = float(self._args.variance_penalty)
        if self.reward_model is None:
            return make_objective(self.objective, penalty), None, {}
        if not (source.in_memory and source.one_step):
            raise ValueError("a reward model (objective = 'dr' or the DR estimates) needs a "
                             "one-step (bandit) log in memory")
        q, held_q = reward_values(self.reward_model, start, source.data,
                                  [part.data for part in held.values()], source.totals.counts,
                                  int(self._args.seed))
        return make_objective(self.objective, penalty, q), q, dict(zip(held, held_q))

    def _gate(self, safety, policy: Policy, budget: float | None,
              parts: tuple[DataSource, ...]) -> GateResult:
        """The deploy gate: the one candidate tested once on the safety part."""
        assert self._args.safety is not None  # a safety part exists only with it
        low = min(p.return_range[0] for p in parts)
        high = max(p.return_range[1] for p in parts)
        cap = self._args.cap if self._args.cap is not None else GATE_CAP
        cost = None if budget is None else safety.estimate_of(policy, HOLDOUT_CAP, True)
        return gate(safety.estimate_of(policy, cap), safety.logging_estimate(HOLDOUT_CAP),
                    (low, high), cap, self._args.safety, cost, budget, self.safety_bound)

    def _solve(self, surrogate, constraint):
        """One inner step by the chosen strategy; under "auto", a step the exact program fails
        (an inaccurate or unverified optimum) is taken by the model strategy instead, which
        reaches the same optimum by other means (an infeasible budget stays an error)."""
        if self.strategy_ == "model":
            return solve_model(surrogate, self.solver, constraint)
        # the model keeps only affine constraints exact: a conservative budget has no fallback
        fallback = self.strategy == "auto" and (constraint is None or constraint.affine)
        try:
            return solve_surrogate(surrogate, self.solver, constraint, fallback=not fallback)
        except SolverError as exc:
            if not fallback or "infeasible" in exc.status:
                raise
            return solve_model(surrogate, self.solver, constraint)

    def _check_memory(self, start: Policy, objective) -> None:
        """Refuse, before the first pass, a parameter count whose inner steps cannot be held."""
        available = _memory.available_bytes()
        if self.strategy_ == "exact":
            needed = EXACT_BYTES_PER_PARAM_SQUARED * start.n_params ** 2
            if needed > available:
                raise MemoryLimitError(
                    f"the exact strategy for a {start.family} policy of {start.n_params:,} "
                    "parameters", needed, available, "use the model strategy (--strategy "
                    "model), whose program does not grow with the parameters")
            return
        # b = cv b* lies within cv x [min R, max R]; rollouts under it can be exp-affine terms,
        # whose gradients the per-rollout bound keeps (the row-wise one recomputes them)
        high = objective.return_range[1]
        b = self._args.baseline
        top = float(b) if b is not None else max(self._args.cv * high, 0.0)
        n_exp = (0 if isinstance(objective, RowwiseObjective)
                 else objective.n_rollouts if self.objective in ("crm", "dr")
                 else int((objective.returns < top).sum()))
        needed = model_memory_bytes(start.param_blocks, n_exp)
        if needed > available:
            raise MemoryLimitError(
                f"the model strategy for a {start.family} policy of {start.n_params:,} "
                f"parameters with up to {n_exp:,} exp-affine rollouts", needed, available,
                "use fewer features or actions, or cv = 0 with nonnegative rewards (no "
                "exp-affine terms)")

    def _infeasible(self, budget: float, objective: OffPolicyObjective, t: int | None) -> BudgetError:
        costs, m = objective.costs, objective.counts
        assert costs is not None  # a budget level exists only with a cost column
        mean = float(m @ costs / objective.n_logged)
        where = (f"the {self.constraint} constraint is infeasible at iteration {t}" if t
                 else "it lies outside the logged costs")
        return BudgetError(
            f"budget {budget:g}: no policy near the data meets it ({where}); the data support "
            f"mean costs per rollout between {costs.min():g} and {costs.max():g}, the logging "
            f"policy's is {mean:g}", budget, float(costs.min()), float(costs.max()))

    def _row(self, t: int, status: str, state, surrogate_value: float, solution) -> dict:
        """The history row of an iterate."""
        est, params = state.estimate, state.params
        row = {"iteration": t, "status": status, "accepted": True, "surrogate": surrogate_value,
                "ips": est.ips, "ci_low": est.ci_low, "ci_high": est.ci_high,
                "snips": est.snips, "cv_estimate": est.cv, "ess": est.ess,
                "max_weight": est.max_weight, "baseline": float("nan"),
                "solve_seconds": solution.solve_seconds if solution else 0.0,
                "solver_attempts": solution.attempts if solution else 0,
                "newton_decrement": solution.newton_decrement if solution else float("nan"),
                "param_norm": float(np.linalg.norm(params))}
        if self._has_budget:
            row.update(cost=float("nan"), dual=float("nan"))
        return row

    def _emit(self, row: dict) -> None:
        if self.callback is not None:
            self.callback(row)

    # ---------------------------------------------------------------- after fit
    def __getattr__(self, name: str):
        if name.endswith("_") and not name.startswith("__"):
            raise NotFittedError(f"this IPower is not fitted yet: call fit(data) before reading {name}")
        raise AttributeError(name)

