"""ipower_cvx: offline policy optimisation with Iterative PoWER, as convex programs.

From logged decisions (context or state, action, logged propensity, reward) it learns a better
stochastic policy without deploying one: each inner step maximises a concave lower bound of the
importance-sampled expected return as a CVXPY program solved by Clarabel, and an outer loop
re-anchors the bound at the new policy (N. Le Roux, *Efficient iterative policy optimization*,
2016).
"""

from .errors import (BudgetError, IPowerError, LogReadError, LogValidationError,
                     NotFittedError, PolicyFileError, SolverError)
from .estimators import Estimate, estimate
from .logs import LoggedData
from .optimizer import IPower
from .policies import GaussianPolicy, LogisticPolicy, Policy, SoftmaxPolicy

__all__ = [
    "BudgetError", "Estimate", "GaussianPolicy", "IPower", "IPowerError", "LogReadError", "LogValidationError",
    "LoggedData", "LogisticPolicy", "NotFittedError", "Policy", "PolicyFileError", "SoftmaxPolicy",
    "SolverError", "estimate",
]
__version__ = "0.1.0"
