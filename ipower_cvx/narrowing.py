"""A sparse design fitted on the columns its training rows touch, exactly.

A design column that is zero in every training row enters the surrogate through the ridge
alone, -l2 theta_j^2: separable from every other term (the log and exp-affine terms, the
direct term, a budget's row, the held-out estimates all see theta_j x_j = 0), and maximised
at theta_j = 0. So when the start is 0 there, each inner step keeps it 0, and the fit is the
same fit on the touched columns alone, with the parameters of the others 0. Hashing into
2^B buckets leaves most of them untouched: the Open Bandit sample's 27 user-feature and
position levels, hashed into 4,096 buckets, touch 26, and a softmax over its 80 items has
2,160 parameters to fit, not 327,760 (docs/design.md, "The columns the training rows touch").

A design narrowed to at most :data:`~ipower_cvx.features.SPARSE_WIDTH` columns is held
dense, as the encoding would hold a design that narrow; a wider one stays CSR, narrowed when
that at least halves it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .datapass import DataSource, InMemory
from .features import SPARSE_WIDTH, Features
from .policies import GreedyPolicy, Policy


@dataclass(frozen=True)
class Narrowing:
    """The touched columns of a sparse in-memory log, and the start policy on them."""

    touched: np.ndarray  # the design's feature columns some training row holds a non-zero of
    names: tuple[str, ...] | Features  # their names: a Features marks the design sparse
    wide: Policy  # the start as given: the fit's policy is this family on every column
    narrow: Policy  # the start on the touched columns (and the intercept)
    keep: np.ndarray  # which of the wide policy's parameters the narrow one holds, in order

    @classmethod
    def of(cls, train: DataSource, start: Policy) -> Narrowing | None:
        """The narrowing of ``train``'s sparse design, or None: not in memory, not sparse,
        every column touched (or, the narrow design still sparse, more than half), or a start
        (``init``) with a weight on an untouched one."""
        if not (train.in_memory and train.data.sparse):
            return None
        design = train.data.design(True)  # its last column the intercept's 1
        width = design.shape[1] - 1
        held = np.bincount(design.indices[design.data != 0], minlength=width + 1)
        touched = np.union1d(np.flatnonzero(held[:width]), start.fixed_inputs)  # an offset's kept
        dense = touched.size <= SPARSE_WIDTH
        if touched.size == width or not dense and 2 * touched.size > width:
            return None
        inputs = np.append(touched, width) if start.intercept else touched
        if inputs.size == 0:  # no column at all: nothing to fit either way
            return None
        owner = start.param_inputs
        keep = np.isin(owner, inputs) | (owner < 0)
        if np.any(start.params[~keep] != 0):
            return None
        chosen = tuple(start.features[j] for j in touched)
        names = chosen if dense else Features(chosen, sparse=True)
        return cls(touched=touched, names=names, wide=start,
                   narrow=start.restricted(inputs, names), keep=keep)

    @property
    def dense(self) -> bool:
        return not isinstance(self.names, Features)

    def part(self, part: DataSource) -> DataSource:
        """A part of the log (the training one, a held-out one) on the touched columns."""
        assert isinstance(part, InMemory)  # (as the training part, see of)
        data = part.data
        whole = data.design(True)  # its last column the intercept's 1, as in of
        design = whole[:, np.append(self.touched, whole.shape[1] - 1)]
        features = None
        if self.dense:
            design = design.toarray()
            features = design[:, :-1]
        narrowed = dataclasses.replace(data, features=features, feature_names=self.names,
                                       design_with_intercept=design)
        counts = part.totals.counts if part.totals.merged else None
        return InMemory(narrowed, counts, part.batch_rows)

    def widened_params(self, params: np.ndarray) -> np.ndarray:
        """Narrow parameter vectors (..., n_narrow) as the wide policy's, 0 elsewhere."""
        params = np.asarray(params, dtype=np.float64)
        wide = np.zeros(params.shape[:-1] + (self.keep.size,))
        wide[..., self.keep] = params
        return wide

    def widened(self, policy: Policy) -> Policy:
        """A fitted narrow policy (or its greedy form) on every column of the design."""
        if policy.greedy:
            return GreedyPolicy(self.widened(policy.stochastic))
        return self.wide.with_params(self.widened_params(policy.params))
