"""Adding a family or an objective at any time, from any module: the registries take it, and
its own settings become ``IPower`` arguments and ``fit`` flags (the parameter table reads the
registries, :mod:`ipower_cvx.params`). Each is checked here first, so that a clash is refused
at once and never reaches the table."""

from __future__ import annotations

from typing import Any

from .errors import ParameterError
from .objectives import OBJECTIVES, Objective
from .params import CORE_NAMES, Param
from .policies import FAMILIES, Policy


def register_family(cls: type[Policy]) -> type[Policy]:
    """Add a family to :data:`~ipower_cvx.policies.FAMILIES` (usable as a class decorator):
    from then on ``IPower(policy=cls.family)`` and ``fit --policy`` take it, its
    :attr:`~ipower_cvx.policies.Policy.hyperparameters` are ``IPower`` arguments and ``fit``
    flags, and policy files of its family load."""
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise ParameterError(f"register_family takes a Policy subclass, not {cls!r}")
    name = getattr(cls, "family", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise ParameterError(f"{cls.__name__}.family = {name!r}: a family is named by a "
                             "Python identifier")
    if FAMILIES.get(name, cls) is not cls:
        raise ParameterError(f"family {name!r} is taken by {FAMILIES[name].__name__}")
    _check_settings(cls, cls.hyperparameters, "hyperparameter")
    FAMILIES[name] = cls
    return cls


def register_objective(cls: type[Objective]) -> type[Objective]:
    """Name an objective for ``IPower(objective=name)`` and ``--objective`` (usable as a class
    decorator): its :attr:`~ipower_cvx.objectives.Objective.parameters` become ``IPower``
    arguments and ``fit`` flags from then on."""
    if not (isinstance(cls, type) and issubclass(cls, Objective)) or not cls.name:
        raise ParameterError(f"register_objective takes an Objective subclass with a name, "
                             f"not {cls!r}")
    if OBJECTIVES.get(cls.name, cls) is not cls:
        raise ParameterError(f"objective {cls.name!r} is taken by "
                             f"{OBJECTIVES[cls.name].__name__}")
    _check_settings(cls, cls.parameters, "parameter")
    OBJECTIVES[cls.name] = cls
    return cls


def _check_settings(cls: type, specs: tuple[dict[str, Any], ...], kind: str) -> None:
    """Each a :class:`~ipower_cvx.params.Param`'s fields, named as no other setting is."""
    others = {spec["name"]: owner.__name__
              for owner, declared in [*((c, c.hyperparameters) for c in FAMILIES.values()),
                                      *((c, c.parameters) for c in OBJECTIVES.values())]
              if owner is not cls for spec in declared}
    for spec in specs:
        try:
            Param(**spec)
        except TypeError:
            raise ParameterError(f"{cls.__name__}: each {kind} is a dict of name, default, "
                                 f"help and Param's other fields, not {spec!r}") from None
        if spec["name"] in CORE_NAMES:
            raise ParameterError(f"{cls.__name__}: {kind} {spec['name']!r} is already a "
                                 "parameter of IPower")
        if spec["name"] in others:
            raise ParameterError(f"{cls.__name__}: {kind} {spec['name']!r} is already "
                                 f"{others[spec['name']]}'s")
