"""The policy families: log-concave in their parameters, each in one class.

Each family carries, side by side (as a CVXPY atom carries its value, gradient and curvature):

* numpy log-probabilities ``log_prob``, their gradients ``grad_log_prob`` and the weighted sum of
  their Hessians ``weighted_hessian``, vectorised over steps;
* the concave CVXPY expression of the same log-probabilities (``log_prob_expr``) and of their
  nonnegatively weighted sum (``weighted_log_prob_expr``, the form the inner program uses);
* sampling, and a plain JSON form (never pickle).

The math methods take the *design matrix* ``phi = policy.design(X)``: the features with a constant
1 appended as the last column unless ``intercept=False``. The user-facing methods
(``predict_proba``, ``action_dist``, ``predict_mean``, ``sample``) take raw features ``X``.

Every family is optimised over a flat parameter vector ``params`` (``policy.params``,
``policy.with_params``). For the logistic, softmax and fixed-sigma Gaussian families it is theta
itself (softmax: the (K, d) matrix, row-major). For the Gaussian with learned sigma it is the
natural parametrisation ``(theta / sigma^2, 1 / sigma^2)``, in which the log-density is jointly
concave.
"""

from __future__ import annotations

from . import files
from .base import FORMAT, SIGMA_RANGE, VERSION, DiscretePolicy, Policy, discrete
from .files import MAX_POLICY_BYTES, load_policy, policy_from_dict
from .gaussian import GaussianPolicy
from .greedy import GreedyPolicy
from .logistic import LogisticPolicy
from .lognormal import LognormalPolicy
from .modified import DiscreteModifiedPolicy, ModifiedPolicy
from .registry import FAMILIES
from .softmax import SoftmaxPolicy

Policy._files = files  # Policy.load and Policy.from_dict read through it (see base.Policy)

__all__ = ["FAMILIES", "FORMAT", "MAX_POLICY_BYTES", "SIGMA_RANGE", "VERSION", "DiscretePolicy",
           "DiscreteModifiedPolicy", "GaussianPolicy", "GreedyPolicy", "LogisticPolicy",
           "LognormalPolicy", "ModifiedPolicy", "Policy",
           "SoftmaxPolicy",
           "discrete", "load_policy", "policy_from_dict"]
