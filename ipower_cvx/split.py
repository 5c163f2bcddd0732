"""The parts of a log: everything :class:`~ipower_cvx.optimizer.IPower` fits is measured on the
data it was fitted to, which overstates it, so the logged rollouts are split into parts that
play one role each:

* **train**: the bound is built and maximised on it;
* **selection** (the held-out part): every iterate is estimated on it (uncapped IPS, unbiased),
  and ``select="holdout"`` returns the iterate whose lower confidence bound is highest there;
* **safety** (half of the held-out part, with ``safety=delta``): used once, by the deploy gate
  (:mod:`ipower_cvx.trust`).

The split (:class:`Split`) is a pure function of a rollout's id and the seed (or of a column the
user marks), so every back end applies it piece by piece without materialising it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import LogValidationError

#: the parts of a split
TRAIN, SELECTION, SAFETY = 0, 1, 2
PART_NAMES = {TRAIN: "train", SELECTION: "holdout", SAFETY: "safety"}

_MASK64 = (1 << 64) - 1


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """A 64-bit mixing function (Steele, Lea and Flood's SplitMix64 finaliser), vectorised."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


@dataclass(frozen=True)
class Split:
    """Which part each rollout belongs to.

    Parameters
    ----------
    holdout : float
        Fraction of rollouts held out (0 < holdout < 1), unless ``column`` marks them.
    seed : int
        The split's seed: the same seed gives the same parts, in every back end.
    column : str, optional
        A boolean or 0/1 column marking the held-out rollouts (a split by time, chosen by the
        user); it must be constant within a rollout.
    safety : bool
        Split the held-out part once more, in halves: selection and safety.
    """

    holdout: float = 0.0
    seed: int = 0
    column: str | None = None
    safety: bool = False

    def uniform(self, rollout_ids: np.ndarray) -> np.ndarray:
        """A uniform draw in [0, 1) per rollout, a pure function of (id, seed)."""
        ids = np.asarray(rollout_ids).astype(np.int64).view(np.uint64)
        salt = _splitmix64(np.array([self.seed & _MASK64], dtype=np.uint64))[0]
        return (_splitmix64(ids ^ salt) >> np.uint64(11)).astype(np.float64) / float(1 << 53)

    def parts(self, rollout_ids: np.ndarray, marked: np.ndarray | None = None) -> np.ndarray:
        """The part (TRAIN, SELECTION or SAFETY) of each rollout; ``marked`` is the holdout
        column's value per rollout when the split follows a column."""
        u = self.uniform(rollout_ids)
        if self.column is not None:
            held = np.asarray(marked, dtype=bool)
            half = u < 0.5  # within the marked rollouts: which half is the safety part
        else:
            held = u < self.holdout
            half = u < self.holdout / 2
        out = np.where(held, SELECTION, TRAIN).astype(np.int8)
        if self.safety:
            out[held & half] = SAFETY
        return out


@dataclass(frozen=True)
class Part:
    """One or more parts of a split: what a back end keeps of each piece."""

    split: Split
    codes: tuple[int, ...]

    def keep(self, rollout_ids: np.ndarray, marked: np.ndarray | None = None) -> np.ndarray:
        return np.isin(self.split.parts(rollout_ids, marked), self.codes)


def part_of(whole, split: Split, code: int):
    """One part of a log (a :class:`~ipower_cvx.datapass.DataSource`); an empty one is an
    error that says which and what to change."""
    try:
        return whole.restricted(Part(split, (code,)))
    except LogValidationError as exc:
        if exc.column != "*":
            raise
        raise LogValidationError("*", f"the {PART_NAMES[code]} part of the split is empty: "
                                 "hold out another fraction (holdout) or mark other rollouts "
                                 "(holdout_column)") from None
