"""ipower_cvx: offline policy optimisation with Iterative PoWER, as convex programs.

From logged decisions (context or state, action, logged propensity, reward) it learns a better
stochastic policy without deploying one: each inner step maximises a concave lower bound of the
importance-sampled expected return as a CVXPY program solved by Clarabel, and an outer loop
re-anchors the bound at the new policy (N. Le Roux, *Efficient iterative policy optimization*,
2016).
"""

from importlib import import_module

from .errors import (BudgetError, ClusterError, IPowerError, LogReadError, LogValidationError,
                     MemoryLimitError, MissingExtraError, NotFittedError, OutputError,
                     ParameterError, PolicyFileError, SolverError)

#: the public names of the heavy modules, imported on first use: importing the package (and so
#: starting the command line, which handles Ctrl-C from its first line) does not load CVXPY
_LAZY = {"Budget": "constraints", "Estimate": "estimates", "estimate": "estimates",
         "LoggedData": "logs",         "IPower": "optimizer", "GaussianPolicy": "policies", "GreedyPolicy": "policies",
         "LogisticPolicy": "policies", "Policy": "policies", "SoftmaxPolicy": "policies",
         "evaluate": "evaluation", "ParquetStream": "datapass", "DaskSource": "datapass",
         "open_source": "datapass", "plot_history": "plot", "QTable": "reward_models",
         "DiscretePolicy": "policies", "decide": "act", "register_family": "extend", "register_objective": "extend",
         "load_policy": "policies", "policy_from_dict": "policies"}

__all__ = [
    "Budget", "BudgetError", "ClusterError", "DaskSource", "DiscretePolicy", "Estimate",
    "GaussianPolicy", "GreedyPolicy", "IPower", "IPowerError", "LogReadError",
    "LogValidationError", "LoggedData", "LogisticPolicy", "MemoryLimitError",
    "MissingExtraError", "NotFittedError", "OutputError", "ParameterError", "ParquetStream",
    "Policy", "PolicyFileError", "QTable", "SoftmaxPolicy", "SolverError", "decide", "estimate",
    "evaluate", "load_policy", "open_source", "plot_history", "policy_from_dict",
    "register_family", "register_objective",
]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # once: later lookups do not come here
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
