"""The model strategy: a trust-region sequence of small convex programs over the parameters
(:class:`ModelProgram`, of a size that does not grow with them), each fed by one pass over the
data for the bound's value, gradient and curvature (docs/scaling.md). The steps are judged on
the exact surrogate, so the optimum is the exact strategy's."""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import cvxpy as cp
import numpy as np

from ..bounds import Surrogate
from ..constraints import AffineConstraint
from ..errors import ParameterError, SolverError
from .solves import INFEASIBLE_ADVICE, InnerSolution, attempts, failure, solve_in_turn
from .verify import (NEWTON_REGION, NOISE_FLOOR, active, at_noise_floor, violation)

#: relative predicted increase (of L / scale) under which the trust-region iteration has converged
MODEL_TOL = 1e-20
_MAX_MODEL_STEPS = 200
_FAR = 1e6
#: up to this many parameters (or for a family whose parameters form one block) a model step
#: forms the exact Hessian; beyond, it works from Hessian-vector products (docs/scaling.md)
DENSE_MAX_PARAMS = 256
#: the most Krylov directions of one Hessian-free step
KRYLOV_MAX = 80
#: a Hessian-free step that needed more directions than this refreshes the preconditioner,
#: once the iterate has moved this far (in the preconditioner's norm) since it was formed
KRYLOV_REFRESH = 8
REFRESH_DISTANCE = 0.1


def uses_dense_hessian(n_params: int, n_blocks: int) -> bool:
    """Whether ``hessian="auto"`` forms the exact Hessian (else Hessian-vector products)."""
    return n_params <= DENSE_MAX_PARAMS or n_blocks == 1


def model_memory_bytes(param_blocks: np.ndarray, n_exp_rollouts: int) -> int:
    """Peak bytes of the model strategy's own arrays for a family with these parameter blocks
    (shape (n_blocks, size)) and at most ``n_exp_rollouts`` exp-affine rollouts, whose
    gradients g_i (one row of n_params each) the bound keeps: the dense Hessian and its
    factors, or the Krylov basis, its images and the block preconditioner."""
    n_blocks, size = param_blocks.shape
    p = n_blocks * size
    own = 6 * p * p if uses_dense_hessian(p, n_blocks) else 4 * KRYLOV_MAX * p + 3 * p * size
    return 8 * (own + n_exp_rollouts * p)


def _cholesky(block: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric positive (semi)definite block; a semidefinite one
    (l2 = 0 along a direction the family ignores) gets the smallest diagonal shift that works."""
    block = (block + block.T) / 2
    size = max(float(np.abs(np.diag(block)).max()), 1e-300)
    shift = 0.0
    for _ in range(30):
        try:
            return np.linalg.cholesky(block + shift * np.eye(block.shape[0]))
        except np.linalg.LinAlgError:
            shift = max(10 * shift, 1e-14 * size)
    raise SolverError("the surrogate's curvature is not negative semidefinite (no Cholesky "
                      "factor)", "not_concave", "This is a bug in the family's Hessian")


class Curvature:
    r"""-H at the inner iterate (H the Hessian of L_nu, the l2 penalty included) with a block
    Cholesky factor C of a preconditioner P = C C^T of -H.

    Dense (``matvec`` None): P = -H itself, so that in the coordinates e = C^T d the model's
    curvature is the identity. Hessian-free: P is the block diagonal of -H along the family's
    parameter blocks, and ``matvec(v)`` = -H v is a data pass (:meth:`Surrogate.hvp`).
    """

    def __init__(self, index: np.ndarray, blocks: np.ndarray, matvec=None):
        self.index, self.matvec = index, matvec
        blocks = np.asarray(blocks)
        try:  # every block at once (a softmax's K blocks of d x d)
            factors = np.linalg.cholesky((blocks + blocks.transpose(0, 2, 1)) / 2)
        except np.linalg.LinAlgError:
            factors = np.stack([_cholesky(b) for b in blocks])
        # small blocks: their inverses are applied as one batched product
        self._inverse = np.linalg.inv(factors)

    def at(self, matvec) -> Curvature:
        """The same preconditioner with the products of another point."""
        other = object.__new__(Curvature)
        other.index, other._inverse, other.matvec = self.index, self._inverse, matvec
        return other

    def whiten(self, v: np.ndarray) -> np.ndarray:
        """C^{-1} v (a gradient into e-coordinates)."""
        out = np.empty_like(v)
        out[self.index] = (self._inverse @ v[self.index][:, :, None])[:, :, 0]
        return out

    def unwhiten(self, v: np.ndarray) -> np.ndarray:
        """C^{-T} v (an e-coordinate step back to theta)."""
        out = np.empty_like(v)
        out[self.index] = (v[self.index][:, None, :] @ self._inverse)[:, 0, :]
        return out

    def tilde(self, v: np.ndarray) -> np.ndarray:
        """C^{-1} (-H) C^{-T} v: the curvature in e-coordinates (the identity when dense)."""
        return v if self.matvec is None else self.whiten(self.matvec(self.unwhiten(v)))


def _orthonormal_extension(basis: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """The parts of the columns of ``vectors`` orthogonal to the orthonormal columns of
    ``basis`` (and to each other), normalised, as columns; parts under 1e-10 of their vector's
    length are dropped (already in the span). Classical Gram-Schmidt twice (Giraud et al.
    2005: as accurate as modified Gram-Schmidt twice), in matrix products."""
    added: list[np.ndarray] = []
    for v in vectors.T:
        w = v.copy()
        for _ in range(2):
            w -= basis @ (basis.T @ w)
            for q in added:
                w -= (q @ w) * q
        norm = float(np.linalg.norm(w))
        if norm > 1e-10 * float(np.linalg.norm(v)):
            added.append(w / norm)
    return np.column_stack(added) if added else np.zeros((vectors.shape[0], 0))


def _subspace(curvature: Curvature, gradient: np.ndarray, normals: np.ndarray | None,
              rtol: float) -> tuple[np.ndarray, np.ndarray]:
    r"""An orthonormal basis Q (p, k) of the directions a step may take, in e-coordinates, and
    T = Q^T M Q for M = C^{-1}(-H)C^{-T}.

    The exact step (KKT) lies in the span of M^{-1} g and M^{-1} a_i for the constraint normals
    a_i: the block Krylov space of M from g and the a_i, grown until each of those systems
    restricted to it is solved to ``rtol`` (full reorthogonalisation). Dense, M is the identity
    and the space is the starting block itself.

    Block Arnoldi: only the newest block's images reach outside the span, by the next block's
    directions Q' (M Q_new = Q (Q^T M Q_new) + Q' R), so the residual of y is
    ||T y - Q^T S||^2 + ||R y_new||^2 with no product of the size of Q; T grows by its new
    rows and columns. Q and M Q fill preallocated columns."""
    starts = np.column_stack([gradient] + ([] if normals is None else list(normals)))
    p = gradient.size
    limit = min(KRYLOV_MAX, p)
    first = _orthonormal_extension(np.zeros((p, 0)), starts)
    k = first.shape[1]
    # columns for the directions, doubled as they fill (most steps take a few)
    q = np.empty((p, min(max(8, 2 * k), limit + starts.shape[1])))
    mq = np.empty_like(q)
    q[:, :k] = first
    for j in range(k):
        mq[:, j] = curvature.tilde(q[:, j])
    t = q[:, :k].T @ mq[:, :k]
    if curvature.matvec is None:
        return q[:, :k], t
    rhs = q[:, :k].T @ starts
    norms = np.linalg.norm(starts, axis=0)
    newest = slice(0, k)
    while True:
        y = np.linalg.lstsq((t + t.T) / 2, rhs, rcond=None)[0]
        beyond = _orthonormal_extension(q[:, :k], mq[:, newest])  # Q'
        outside = beyond.T @ mq[:, newest]  # R
        residual = np.sqrt(np.linalg.norm(t @ y - rhs, axis=0) ** 2
                           + np.linalg.norm(outside @ y[newest], axis=0) ** 2)
        added = beyond[:, :max(limit - k, 0)]
        if (residual <= rtol * norms).all() or not added.shape[1]:
            break  # solved, or an invariant subspace (or the cap): the Newton steps lie in it
        b = added.shape[1]
        if k + b > q.shape[1]:
            columns = min(max(2 * q.shape[1], k + b), limit + starts.shape[1])
            q, mq = (np.concatenate([m[:, :k], np.empty((p, columns - k))], axis=1)
                     for m in (q, mq))
        q[:, k:k + b] = added
        for j in range(k, k + b):
            mq[:, j] = curvature.tilde(q[:, j])
        grown = np.empty((k + b, k + b))
        grown[:k, :k] = t
        grown[:, k:] = q[:, :k + b].T @ mq[:, k:k + b]
        grown[k:, :k] = q[:, k:k + b].T @ mq[:, :k]
        t = grown
        rhs = np.vstack([rhs, added.T @ starts])
        newest = slice(k, k + b)
        k += b
    return q[:, :k], t


class ModelProgram:
    r"""The model strategy's step as a convex program over k directions (DPP, compiled once per
    shape and reused: only its parameter values change).

    At the inner iterate, with the exact gradient g and curvature -H of L_nu (data terms from
    one pass, the l2 penalty exact) and a Cholesky factor C of a preconditioner of -H, the step
    d = C^{-T} Q W s u solves

    .. math::

        \max_u\; \hat c^\top u - \tfrac12 \textstyle\sum_j \tau_j u_j^2
        \quad\text{s.t.}\quad \|u\|_2 \le \Delta / s,\;\; \hat A u \le \hat r

    where Q spans the step's subspace in e = C^T d coordinates (:func:`_subspace`), W diag(tau)
    W^T = Q^T C^{-1}(-H)C^{-T} Q, c = W^T Q^T C^{-1} g, s = ||c / tau|| the length of the Newton
    step (so the optimum is of order one at every iterate: Clarabel's tolerances are absolute
    as well as relative), and the rows of A, the affine constraints, are normalised. The trust
    region is ||C^T d|| <= Delta, the norm the preconditioner defines. The data are O(k) plus
    the constraint rows, whatever the number of parameters: k is 1 plus the constraint rows
    with the exact Hessian (where C^{-1}(-H)C^{-T} = I and the KKT conditions put the exact
    step in that span), at most ``KRYLOV_MAX`` plus them without.
    """

    def __init__(self, k: int, n_inequalities: int = 0, n_equalities: int = 0):
        self.u = cp.Variable(k, name="u")
        self.grad = cp.Parameter(k, name="grad")
        self.curv = cp.Parameter(k, nonneg=True, name="curv")
        self.radius = cp.Parameter(nonneg=True, name="radius")
        constraints = [cp.norm(self.u, 2) <= self.radius]
        #: (coefficients, right-hand sides) of the "<=" rows (False) and the "==" rows (True)
        self.rows: dict[bool, tuple[cp.Parameter, cp.Parameter]] = {}
        for equality, n in ((False, n_inequalities), (True, n_equalities)):
            if n:
                coef, rhs = cp.Parameter((n, k)), cp.Parameter(n)
                lhs = coef @ self.u
                constraints.append(lhs == rhs if equality else lhs <= rhs)
                self.rows[equality] = coef, rhs
        objective = self.grad @ self.u - 0.5 * cp.sum_squares(cp.multiply(self.curv, self.u))
        self.problem = cp.Problem(cp.Maximize(objective), constraints)
        assert self.problem.is_dcp(dpp=True)  # type: ignore[call-arg]  # (untyped in CVXPY)
        self.size = k

    def solve(self, grad: np.ndarray, curv: np.ndarray, radius: float, coef: np.ndarray,
              rhs: np.ndarray, equality: np.ndarray, solver: str
              ) -> tuple[np.ndarray | None, str, int]:
        """Set the values (padded to the program's size: no gradient, unit curvature; the
        constraint rows split by ``equality``) and solve; returns (u or None when infeasible,
        status, solves) or raises SolverError."""
        pad = self.size - grad.size
        self.grad.value = np.append(grad, np.zeros(pad))
        self.curv.value = np.append(curv, np.ones(pad))
        self.radius.value = radius
        for kind, (coef_param, rhs_param) in self.rows.items():
            rows = equality == kind
            coef_param.value = np.pad(coef[rows], ((0, 0), (0, pad)))
            rhs_param.value = rhs[rows]
        def accept(status: str):
            if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
                return (None, status)
            if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.u.value is not None:
                # an inaccurate step is fine here: the ratio test on the exact surrogate judges it
                return (self.u.value[:grad.size], status)
            return None

        result, statuses = solve_in_turn(self.problem, attempts(solver, first=False), accept)
        if result is None:
            raise failure("the model step failed", statuses, solver,
                          "Try --strategy exact, another --solver, or a larger l2")
        return result[0], result[1], len(statuses)

def _program_size(k: int) -> int:
    """Programs are compiled for sizes 1, 2, 4, 8, ...: few compilations, little padding."""
    return 1 << max(k - 1, 0).bit_length()


@lru_cache(maxsize=64)
def model_program(k: int, n_inequalities: int = 0, n_equalities: int = 0) -> ModelProgram:
    """One compiled :class:`ModelProgram` per shape and process, reused by every fit (only its
    parameter values change between steps). Not for concurrent use from several threads."""
    return ModelProgram(k, n_inequalities, n_equalities)


@dataclass
class _Step:
    d: np.ndarray | None  # None: infeasible within the radius
    predicted: float
    status: str
    solves: int
    radius: float  # in e-coordinates, as used
    length: float  # ||C^T d||
    newton_length: float = 0.0  # ||C^T d|| of the subspace's unconstrained Newton step
    directions: int = 0  # the subspace's dimension


def _model_step(grad: np.ndarray, curvature: Curvature, radius: float | None, point: np.ndarray,
                constraint: AffineConstraint | None, solver: str, rtol: float) -> _Step:
    """The model's argmax d within ``radius`` (e-coordinates; None: the Newton step's length,
    the ratio test then judges it) of ``point``."""
    gt = curvature.whiten(grad)
    if not np.any(gt):
        return _Step(np.zeros_like(point), 0.0, cp.OPTIMAL, 0, radius or 0.0, 0.0)
    normals = None
    if constraint is not None:
        normals = np.array([curvature.whiten(row) for row in constraint.coef])
    q, t = _subspace(curvature, gt, normals, rtol)
    tau, w = np.linalg.eigh((t + t.T) / 2)
    tau = np.maximum(tau, 1e-14 * max(float(tau.max()), 1e-300))
    c = w.T @ (q.T @ gt)
    newton = c / tau
    s = float(np.linalg.norm(newton))
    to_theta = lambda u: curvature.unwhiten(q @ (w @ u))  # noqa: E731
    if radius is None:
        radius = s
    coef = rhs = np.zeros(0)
    equality = np.zeros(0, dtype=bool)
    if constraint is not None:
        rows = s * (normals @ q @ w)
        norms = np.maximum(np.linalg.norm(rows, axis=1), 1e-300)
        rhs = (constraint.rhs - constraint.coef @ point) / norms
        coef = rows / norms[:, None]
        equality = np.asarray(constraint.equality, dtype=bool)
        rhs = np.where(equality, rhs, np.minimum(rhs, 2 * _FAR))
    if constraint is None:  # the ball alone: its program has a closed form
        eta, status, solves = trust_region_step(c, tau, min(radius, _FAR * s)), cp.OPTIMAL, 0
    else:
        program = model_program(_program_size(c.size), int((~equality).sum()),
                                int(equality.sum()))
        u, status, solves = program.solve(c / s, np.sqrt(tau), min(radius / s, _FAR), coef,
                                          rhs, equality, solver)
        if u is None:
            return _Step(None, 0.0, status, solves, radius, 0.0, s, c.size)
        eta = s * u
    predicted = float(c @ eta - 0.5 * tau @ eta ** 2)
    return _Step(to_theta(eta), predicted, status, solves, radius, float(np.linalg.norm(eta)), s,
                 c.size)


def trust_region_step(c: np.ndarray, tau: np.ndarray, radius: float) -> np.ndarray:
    r"""argmax_eta c . eta - sum_j tau_j eta_j^2 / 2 subject to ||eta|| <= radius, for
    tau > 0: the :class:`ModelProgram` without constraint rows, in closed form. Inside the
    ball it is the Newton step c / tau; otherwise eta = c / (tau + lambda) with lambda > 0 the
    root of 1 / radius - 1 / ||eta(lambda)||, which Newton's method reaches monotonically
    from 0 (Moré and Sorensen 1983; the model is diagonal, so each iterate is exact)."""
    eta = c / tau
    length = float(np.linalg.norm(eta))
    lam = 0.0
    for _ in range(200):
        if length <= radius * (1.0 + 1e-13) and (lam > 0.0 or length <= radius):
            break
        lam += (length / radius - 1.0) * length**2 / float(eta**2 @ (1.0 / (tau + lam)))
        eta = c / (tau + lam)
        length = float(np.linalg.norm(eta))
    return eta * min(1.0, radius / length) if length > 0 else eta


def ridge_bound(grad: np.ndarray, l2: float) -> float:
    """An upper bound of the model's largest increase g^T M^{-1} g / 2 from the ridge alone:
    M = -H is the data terms' curvature (positive semidefinite) plus 2 l2 I, so every
    eigenvalue of M is at least 2 l2."""
    return float(grad @ grad) / (4.0 * l2)


def solve_model(surrogate: Surrogate, solver: str = "CLARABEL",
                constraint: AffineConstraint | None = None,
                hessian: str = "auto", start: np.ndarray | None = None) -> InnerSolution:
    """Maximise the surrogate by a trust-region iteration of :class:`ModelProgram` steps.

    Each step is accepted when the exact surrogate rises by at least 1e-4 of what the model
    predicted (the ratio test); the radius grows after good steps and shrinks after poor ones.
    It stops when the predicted increase falls under ``MODEL_TOL`` (relative to the bound's
    scale): near the optimum the steps are (inexact, then exact) Newton steps, so this is the
    exact strategy's optimum. ``hessian``: "dense" forms the exact Hessian at every inner
    iterate (one pass), "free" only its diagonal blocks and Hessian-vector products (a pass
    each, in a Krylov subspace solved to a relative residual that shrinks with the gradient);
    "auto" is dense up to ``DENSE_MAX_PARAMS`` parameters or for a one-block family.
    ``start``: where the iteration starts (default the anchor), e.g. where another method
    stopped; the optimum and its verification are the same.
    """
    if constraint is not None and not constraint.affine:
        raise ParameterError("the model strategy keeps only affine constraints exact: take the "
                             "conservative budget with strategy = 'exact'")
    return _TrustRegion(surrogate, solver.upper(), constraint, hessian).run(start)


class _TrustRegion:
    """One model-strategy solve: the surrogate's passes, the trust region, the finish."""

    def __init__(self, surrogate: Surrogate, solver: str, constraint: AffineConstraint | None,
                 hessian: str):
        self.started = time.perf_counter()
        self.surrogate, self.solver, self.constraint = surrogate, solver, constraint
        self.n = surrogate.anchor.size
        self.blocks_index = surrogate.estimator.policy.param_blocks
        if hessian == "auto":
            hessian = "dense" if uses_dense_hessian(self.n, self.blocks_index.shape[0]) else "free"
        self.hessian, self.l2 = hessian, surrogate.l2
        self.ridge = 2 * self.l2 * np.eye(self.blocks_index.shape[1])
        self.basis_sizes: list[int] = []
        self.moved = 0.0  # the accepted steps' lengths since the preconditioner was formed
        self.scale = 1.0

    def evaluate(self, theta: np.ndarray):
        """(value, gradient, curvature) at theta: dense, the exact Hessian from the same pass;
        Hessian-free, the preconditioner is left for :meth:`precondition` to fill in."""
        l2, n = self.l2, self.n
        try:
            value, grad, hess = self.surrogate.model(theta, order=2 if self.hessian == "dense"
                                                     else 1)
        except ValueError:  # outside the family's domain
            return -np.inf, None, None
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(grad).all() and (hess is None or np.isfinite(hess).all())
        if not finite:  # at the edge of the domain (a zero precision): no step from here
            return -np.inf, None, None
        value, grad = value - l2 * float(theta @ theta), grad - 2 * l2 * theta
        if self.hessian == "dense":
            return value, grad, Curvature(np.arange(n)[None], (2 * l2 * np.eye(n) - hess)[None])
        return value, grad, None

    def precondition(self, theta: np.ndarray, previous: Curvature | None) -> Curvature:
        """Hessian-free: products with -H at theta, and the block preconditioner, refreshed
        (one pass) when there is none yet or the last subspace needed many directions: it
        only sets the trust region's norm and the Krylov speed, never the answer."""
        surrogate, l2 = self.surrogate, self.l2
        matvec = lambda v: 2 * l2 * v - surrogate.hvp(theta, v[:, None])[:, 0]  # noqa: E731
        sizes = self.basis_sizes
        # near the optimum the steps are short and the curvature barely changes: the Krylov
        # spaces grow there, and a new preconditioner would cost a pass of K d^2 per row
        if previous is None or (len(sizes) and sizes[-1] > KRYLOV_REFRESH
                                and self.moved > REFRESH_DISTANCE):
            self.moved = 0.0
            blocks = surrogate.model(theta, order=2, blocks=True)[2]
            return Curvature(self.blocks_index, self.ridge - blocks, matvec)
        return previous.at(matvec)

    def finish(self, params, value, grad, predicted, status, solves, steps) -> InnerSolution:
        """The solution; at a binding constraint, polished as the exact strategy does, with
        the multipliers from the KKT conditions."""
        surrogate, constraint = self.surrogate, self.constraint
        duals = None
        if constraint is not None:
            if active(constraint, params) is not None:
                # at a binding constraint the gradient does not vanish and the model's last
                # steps are at the solver's tolerance: finish as the exact strategy does, by
                # the constraint's own verification (Newton steps in its null space on the
                # exact surrogate, the multipliers from the KKT conditions)
                checked = constraint.verify(surrogate, params)
                if checked is None:
                    raise SolverError("the model strategy's constrained optimum could not be "
                                      "verified", status, "Try --strategy exact")
                params, value, duals = checked[0], checked[1] - surrogate.constant, checked[4]
            else:
                duals = constraint.duals(grad, params)
        return InnerSolution(params=params, value=surrogate.constant + value, status=status,
                             attempts=solves, newton_decrement=predicted / self.scale,
                             polish_steps=steps,
                             solve_seconds=time.perf_counter() - self.started,
                             dual=float("nan") if duals is None else float(duals[0]),
                             duals=duals)

    def run(self, start: np.ndarray | None = None) -> InnerSolution:
        surrogate, constraint, l2 = self.surrogate, self.constraint, self.l2
        params = (surrogate.anchor if start is None else np.asarray(start, dtype=float)).copy()
        value, grad, curvature = self.evaluate(params)
        scale = self.scale = surrogate.scale  # after the first pass, which a row-wise bound
        if grad is None:                      # sums it in
            raise SolverError("the surrogate is not finite at the anchor (outside the family's "
                              "domain, or a degenerate log)", "domain",
                              "Start from a valid policy (--init)")
        first_norm = float(np.linalg.norm(grad)) or 1.0
        radius = preconditioner = None
        solves, status, predicted, previous = 0, cp.OPTIMAL, np.inf, None
        for k in range(1, _MAX_MODEL_STEPS + 1):
            if constraint is None and l2 > 0 and ridge_bound(grad, l2) <= MODEL_TOL * scale:
                # converged, as certified without building a step (whose Krylov space, near
                # the optimum, takes the most products of the whole solve)
                return self.finish(params, value, grad, ridge_bound(grad, l2), status, solves,
                                   k - 1)
            # forcing term of the inexact Newton steps: the Krylov residual shrinks with the
            # gradient
            rtol = min(0.3, np.sqrt(float(np.linalg.norm(grad)) / first_norm))
            if self.hessian == "free":
                preconditioner = self.precondition(params, preconditioner)
                curvature = preconditioner
            step = _model_step(grad, curvature, radius, params, constraint, self.solver,
                               max(rtol, 1e-12))
            self.basis_sizes.append(step.directions)
            solves += step.solves
            predicted, status, radius = step.predicted, step.status, step.radius
            if step.d is None:  # infeasible within the radius: widen it, or give up
                if radius >= _FAR * step.newton_length:  # the program's radius is clipped there
                    raise SolverError("the inner program is infeasible", status,
                                      INFEASIBLE_ADVICE)
                radius *= 2.0
                continue
            d = step.d
            if violation(constraint, params) > 0:
                # the anchor breaks the (affine) constraint: take the step that restores it,
                # whatever it does to L; every later step keeps it
                params = params + d
                value, grad, curvature = self.evaluate(params)
                if grad is None:
                    raise SolverError("restoring the constraint leaves the family's domain",
                                      status, "Start from a policy that meets the constraint "
                                      "(--init), or stop before the weights spread this far "
                                      "(a cap, min_ess, fewer iterations)")
                continue
            if predicted <= MODEL_TOL * scale or at_noise_floor(predicted / scale, previous):
                return self.finish(params, value, grad, predicted, status, solves, k - 1)
            trial = params + d
            trial_value, trial_grad, trial_curvature = self.evaluate(trial)
            ratio = (trial_value - value) / predicted
            if (predicted <= NEWTON_REGION * scale
                    and trial_value >= value - surrogate.rounding(params)):
                ratio = 1.0  # the increase is below float resolution: judge it by not losing value
            if not ratio >= 0.25:  # also NaN: a trial outside the domain
                radius = 0.25 * step.length
            elif ratio > 0.75 and step.length >= 0.99 * radius:
                radius *= 2.0
            if ratio >= 1e-4:
                params, value, grad, curvature = trial, trial_value, trial_grad, trial_curvature
                self.moved += step.length
                previous = predicted / scale
            # theta-length of a step of the current radius: once under float resolution, stop
            theta_length = float(np.linalg.norm(d)) * radius / max(step.length, 1e-300)
            if theta_length < 1e-14 * (1.0 + float(np.linalg.norm(params))):
                if predicted <= max(NOISE_FLOOR * scale, surrogate.rounding(params)):
                    # no step can be resolved any more and the model predicts an increase the
                    # value cannot resolve: this is the optimum as far as float64 can tell
                    return self.finish(params, value, grad, predicted, status, solves, k)
                break
        raise SolverError(f"the model strategy did not converge in {k} steps (last predicted "
                          f"increase {predicted / scale:.2e} of the bound's scale)",
                          status, "Try --strategy exact, or a larger l2")
