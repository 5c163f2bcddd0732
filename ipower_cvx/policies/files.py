"""Reading policy files: a policy as plain JSON (never pickle; :meth:`Policy.save` writes it)
read back with every field checked, any family of the registry. A malformed file is one
:class:`~ipower_cvx.errors.PolicyFileError` that says what is wrong."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from ..errors import ParameterError, PolicyFileError, first_line
from ..features import Features
from .base import FORMAT, VERSION, Policy
from .greedy import GreedyPolicy
from .modified import ModifiedPolicy, offset_columns
from .registry import FAMILIES

#: a policy file larger than this is refused unread (a 10^6-parameter policy takes ~25 MB)
MAX_POLICY_BYTES = 256 << 20


def _numbers_only(value: Any) -> bool:
    """Whether a JSON value is a number, or a list whose every leaf is one."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, bool) or not isinstance(item, (int, float)):
            return False
    return True


def policy_from_dict(spec: Any) -> Policy:
    """Rebuild any family of the registry from :meth:`~ipower_cvx.policies.Policy.to_dict`'s
    form; a malformed spec is a PolicyFileError."""
    if not isinstance(spec, dict):
        raise PolicyFileError("a policy must be a JSON object")
    # written by hand, a policy may leave out format and version; present, they must match
    if spec.get("format", FORMAT) != FORMAT:
        raise PolicyFileError(f"'format' is {spec['format']!r}: not {FORMAT!r}")
    if spec.get("version", VERSION) != VERSION or isinstance(spec.get("version"), bool):
        raise PolicyFileError(f"'version' is {spec['version']!r}: this ipower_cvx reads "
                              f"version {VERSION}")
    family = spec.get("family")
    if not isinstance(family, str) or family not in FAMILIES:
        raise PolicyFileError(f"unknown policy family {family!r}; known: {', '.join(FAMILIES)}")
    for key in ("theta", "features", "intercept"):
        if key not in spec:
            raise PolicyFileError(f"policy of family {family!r} has no {key!r}")
    features = spec["features"]
    if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
        raise PolicyFileError("'features' must be a list of column names")
    if "encoding" in spec:
        features = Features.from_dict(spec["encoding"], features)
    if not isinstance(spec["intercept"], bool):
        raise PolicyFileError("'intercept' must be true or false")
    if not _numbers_only(spec["theta"]):
        raise PolicyFileError("'theta' must be a (nested) list of JSON numbers (no strings, "
                              "no true/false)")
    try:
        theta = np.asarray(spec["theta"], dtype=np.float64)
    except (TypeError, ValueError):
        raise PolicyFileError("'theta' must be a (nested) list of numbers") from None
    if not np.all(np.isfinite(theta)):
        raise PolicyFileError("'theta' holds a NaN or infinite value")
    policy = FAMILIES[family]._from_spec(theta, features, spec["intercept"], spec)
    deploy = spec.get("deploy", "stochastic")
    if deploy not in ("stochastic", "greedy"):
        raise PolicyFileError(f"'deploy' is {deploy!r}: 'stochastic' or 'greedy'")
    if spec.get("offset") is not None or spec.get("base") is not None:
        policy = _modified(policy, spec)
    return GreedyPolicy(policy) if deploy == "greedy" else policy


def _modified(policy: Policy, spec: dict) -> Policy:
    """A policy file's ``offset`` column and ``base`` policy around its family's policy."""
    offset, base = spec.get("offset"), spec.get("base")
    if offset is not None and (not isinstance(offset, str)
                               or not offset_columns(policy.features, offset)):
        raise PolicyFileError(f"'offset' is {offset!r}: it must name one of the 'features', "
                              "or the list column C of the features C[0], C[1], ...")
    if base is not None:
        if not isinstance(base, dict) or "base" in base:
            raise PolicyFileError("'base' must be a policy object without a base of its own")
        try:
            base = policy_from_dict(base)
        except PolicyFileError as exc:
            raise PolicyFileError(f"'base': {exc}") from None
    try:
        return ModifiedPolicy.of(policy, offset, base)
    except ParameterError as exc:
        raise PolicyFileError(f"'offset' or 'base': {exc}") from None


def load_policy(path: str | os.PathLike) -> Policy:
    """Read a policy file of any family, at most :data:`MAX_POLICY_BYTES` long."""
    if os.path.isdir(path):
        raise PolicyFileError(f"{path}: is a folder, not a policy file")
    try:
        size = os.path.getsize(path)
        if size > MAX_POLICY_BYTES:
            raise PolicyFileError(f"{path}: {size:,} bytes, more than a policy file holds "
                                  f"(at most {MAX_POLICY_BYTES:,})")
        with open(path) as handle:
            spec = json.load(handle)
    except FileNotFoundError:
        raise PolicyFileError(f"{path}: no such policy file") from None
    except RecursionError:
        raise PolicyFileError(f"{path}: not a policy file (JSON nested too deeply)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PolicyFileError(f"{path}: not a JSON policy file ({first_line(exc)})") from None
    return policy_from_dict(spec)
