"""The registry of policy families: what ``IPower(policy=...)``, ``fit --policy`` and policy
files name (a family defined anywhere joins it through
:func:`ipower_cvx.extend.register_family`)."""

from __future__ import annotations

from .base import Policy
from .gaussian import GaussianPolicy
from .lognormal import LognormalPolicy
from .logistic import LogisticPolicy
from .softmax import SoftmaxPolicy

#: the families by name: what ``IPower(policy=...)``, ``--policy`` and policy files name
FAMILIES: dict[str, type[Policy]] = {
    "logistic": LogisticPolicy, "softmax": SoftmaxPolicy, "gaussian": GaussianPolicy,
    "lognormal": LognormalPolicy}
