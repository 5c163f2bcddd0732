"""Simulated environments that know the true value of a policy.

A simulator's draws for a caller's seed (fresh contexts, the world's answer to decisions) each
come from a stream of their own, a child of ``SeedSequence(seed)`` (:func:`stream`). ``act``
draws from ``numpy.random.default_rng(seed)``, the root: so for any pair of seeds, the same one
included, the contexts, the decisions and the rewards are independent draws. (With one stream
for all, ``act --seed 1`` and ``--answer --seed 1`` read the same uniforms, and the rewards of
a round come out correlated with its actions: its estimates are then biased.)
"""

from __future__ import annotations

import numpy as np

#: the children of ``SeedSequence(seed)`` a simulator draws from, one per purpose
CONTEXTS, ANSWER = 0, 1


def stream(seed: int, purpose: int) -> np.random.Generator:
    """The generator of ``purpose`` (:data:`CONTEXTS` or :data:`ANSWER`) for ``seed``:
    ``SeedSequence(seed).spawn(2)[purpose]``, independent of ``default_rng(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(purpose,)))
