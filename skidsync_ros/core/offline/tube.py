"""
Robust tube: LMI co-design of the gain K and the invariant ellipsoid (eqs. 9-15).

We look for ``Q = P^-1 > 0`` and ``Y = K Q`` such that the ellipsoid
``Gamma_0 = {xi : xi' P xi <= 1}`` (eq. 15) of the measured augmented state is robustly
invariant for the model of :mod:`skidsync_ros.core.common.model`, for every admissible delay,
slip and noise. With the S-procedure (one multiplier per disturbance group, ``mu_g``),
a Schur complement and Petersen's lemma with repeated scalars (a PSD D-scaling ``S_b`` per
norm-bounded block ``p_b = delta_b q_b``, since ``delta_b I`` commutes with any matrix)
the condition ``xi+' P xi+ <= lam xi' P xi + sum_g mu_g w_g' M_g w_g`` reads
(Kothare, Balakrishnan & Morari 1996; Boyd et al. 1994; paper-notes 2)::

    [[lam Q,       0,          (Phi Q + B Y)',              (C Q + D Y)'],
     [0,           mu I,       (H M^-1/2)',                 D_w'        ],
     [Phi Q + B Y, H M^-1/2,   Q - sum_b B_p,b S_b B_p,b',  0           ],
     [C Q + D Y,   D_w,        0,                           diag(S_b)   ]]  >= 0

where each disturbance is normalised (``w_g = M_g^-1/2 v_g``, ``|v_g| <= 1``: a congruence,
which the solver handles far better than the raw ``M_g`` of up to 1e8), ``mu = diag(mu_g I)``,
and ``D_w`` routes the command disturbances (odometry noise, which enters every block's
``q`` through ``C_u``) into the block rows. The same matrix is assembled in numpy by
:func:`skidsync_ros.core.offline.lmi.lmi_matrix` to check a solution without the solver. This
holds with ``lam + sum_g mu_g <= 1``, written once for each corner of the slip box
(:func:`skidsync_ros.core.common.model.slip_vertex_models`; each corner has its own multipliers,
all share Q and Y). Then every level set ``{xi' P xi <= c}``, c >= 1, is
invariant too, and ``V_k <= 1 + lam^k (V_0 - 1)``: a contracting tube. That is how the
heading jump at a waypoint is absorbed (paper-notes 2, corners): the jump throws the
state to a level ``c <= corner_level_max`` from which it contracts back. The state box
(Table I) and the input box hold on the largest level ``corner_level_max``.

lambda is scanned on a grid (the LMIs are linear for fixed lambda). The objective is the
trace of the xy block of Q: the exact projection of the ellipsoid onto (ex, ey) is
``E Q E'`` (ref. [21], paper-notes 2; never the slice of P), and that is what sets the
width of the forbidden windows. ``[[1, xi0'], [xi0, Q]] >= 0`` for the corners of the
initial-error box makes every admissible start lie in Gamma_0. The tube is a set of the
true augmented state; odometry noise enters as the bounded command disturbance K N n,
whose bound depends on K, so the synthesis iterates until the assumed bound covers it.
"""

from __future__ import annotations

import contextlib
import functools
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
import math
import threading
import time
from typing import Any, Callable, Iterator, Optional, Sequence
import warnings

import cvxpy as cp
import numpy as np

from skidsync_ros.core.common.errors import SynthesisError
from skidsync_ros.core.offline.pools import pool_context
from skidsync_ros.core.offline.lmi import (Certificate, CERTIFICATE_TOLERANCE, inverse_root,
                                           lmi_certificate, lmi_matrix)
from skidsync_ros.core.common.model import (AugmentedErrorModel, build_error_model, SignalBounds,
                                            slip_vertex_models, with_nonlinear_terms)
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory


@dataclass(frozen=True)
class Tube:
    """
    A synthesised controller and its robust invariant ellipsoid.

    Attributes
    ----------
    model
        the uncertain model it was designed for (the norm-bounded form of
            :func:`~skidsync_ros.core.common.model.build_error_model`; the LMI itself may be
            written for its slip corners, see ``certificate.lmi_models``).
    gain
        K, (2, n): ``du_k = K xi_hat_k``.
    shape_matrix
        P, (n, n): ``Gamma_0 = {xi' P xi <= 1}``.
    contraction
        lambda: ``V+ <= lam V + (1 - lam)`` under all admissible uncertainty.
    level_max
        the largest level on which the state and input boxes still hold.
    objective
        trace of the projected xy block (m^2), the synthesis objective.
    certificate
        the multipliers of the LMI solution, when synthesised here.

    """

    model: AugmentedErrorModel
    gain: np.ndarray
    shape_matrix: np.ndarray
    contraction: float
    level_max: float
    objective: float
    certificate: Optional[Certificate] = field(default=None, compare=False, repr=False)

    @functools.cached_property
    def q_matrix(self) -> np.ndarray:
        """``Q = P^-1``: the shape of Gamma_0 (inverted once, returned read-only)."""
        q = np.linalg.inv(self.shape_matrix)
        q.setflags(write=False)
        return q

    def projection(self, indices: Sequence[int]) -> np.ndarray:
        """Exact shape of the shadow of Gamma_0 on the given components: ``E Q E'``."""
        index = np.asarray(indices)
        return self.q_matrix[np.ix_(index, index)]

    @functools.cached_property
    def xy_shape(self) -> np.ndarray:
        """Segment-frame shape of the (ex, ey) shadow at level 1, m^2 (once, read-only)."""
        shape = self.projection([0, 1])
        shape.setflags(write=False)
        return shape

    def level(self, xi: np.ndarray) -> float:
        """``xi' P xi`` (eq. 15): at most 1 inside Gamma_0."""
        return float(xi @ self.shape_matrix @ xi)


#: Relative margin of the departure states below the level cap (see TubeSynthesizer).
DEPARTURE_MARGIN = 1e-6


def _sym(matrix: cp.Expression) -> cp.Expression:
    return 0.5 * (matrix + matrix.T)


#: :attr:`TubeSynthesizer.outcome` values. Only ``INFEASIBLE`` is a verdict that no tube
#: exists (Clarabel's certificate of primal infeasibility); the others leave it open.
SOLVED = 'solved'
INFEASIBLE = 'infeasible'
SOLVER_FAILED = 'solver failed (no verdict: Clarabel stopped on a numerical error)'
NO_VERDICT = 'no verdict'
OUTCOMES = (SOLVED, INFEASIBLE, SOLVER_FAILED, NO_VERDICT)


@dataclass(frozen=True)
class FullSolve:
    """One lambda solved in full: the tube (None if none) and the solver's outcome."""

    tube: Optional[Tube]
    outcome: str


class TubeSynthesizer:
    """
    The LMI problem of the module docstring, built once with lambda as a Parameter.

    One LMI per model of ``lmi_models`` (default: ``model`` alone), each with its own
    multipliers, all sharing Q and Y: with the four slip corners of
    :func:`skidsync_ros.core.common.model.slip_vertex_models` this certifies every slip of the
    box (polytopic treatment).
    """

    def __init__(self, model: AugmentedErrorModel, error_box: Sequence[float],
                 input_box: Sequence[float], initial_states: Sequence[np.ndarray],
                 level_max: float,
                 departure_states: Sequence[np.ndarray] = (),
                 lmi_models: Optional[Sequence[AugmentedErrorModel]] = None) -> None:
        """Build the cvxpy problem (DPP: lambda is the only Parameter)."""
        self.model = model
        self.lmi_models = tuple(lmi_models) if lmi_models is not None else (model,)
        self.level_max = float(level_max)
        n = model.state_dim
        if any(m.state_dim != n for m in self.lmi_models):
            raise ValueError('every LMI model must have the state dimension of the model')
        q, y = self._variables(n)
        self.q, self.y = q, y
        self.mus: list[list[cp.Variable]] = []
        self.scalings: list[list[cp.Variable]] = []
        constraints = self._positivity(n)
        for lmi_model in self._constrained_models():
            constraints += self._invariance(lmi_model)
        for axis, bound in enumerate(error_box):
            constraints.append(self.level_max * q[axis, axis] <= bound ** 2)
        for row, bound in enumerate(input_box):
            constraints.append(_sym(cp.bmat([[np.array([[bound ** 2 / self.level_max]]),
                                              y[row:row + 1, :]],
                                             [y[row:row + 1, :].T, q]])) >> 0)
        for xi0 in initial_states:
            column = np.asarray(xi0, dtype=float).reshape(-1, 1)
            constraints.append(_sym(cp.bmat([[np.ones((1, 1)), column.T],
                                             [column, q]])) >> 0)
        for xi0 in departure_states:
            # Departure: xi0' P xi0 <= level_max, from where V contracts back to 1 (with
            # a relative margin of DEPARTURE_MARGIN, so that the solver's tolerance never
            # puts a departure state just above the cap).
            column = np.asarray(xi0, dtype=float).reshape(-1, 1)
            cap = self.level_max * (1.0 - DEPARTURE_MARGIN)
            constraints.append(_sym(cp.bmat([[cap * np.ones((1, 1)), column.T],
                                             [column, q]])) >> 0)
        self.objective = cp.trace(q[:2, :2])
        self.problem = cp.Problem(cp.Minimize(self.objective), constraints)
        #: Extra Clarabel settings of :meth:`solve` (none: the solver's defaults).
        self.solver_options: dict[str, Any] = {}
        #: What the last :meth:`solve` ended with (:data:`OUTCOMES`): a verdict or not.
        self.outcome = 'not solved'

    def _variables(self, n: int) -> tuple[cp.Expression, cp.Expression]:
        """Create lambda (one Parameter) and the unknowns Q, Y (in this order)."""
        self.lam = cp.Parameter(nonneg=True, value=0.9)
        self.lam_sum = self.lam
        return cp.Variable((n, n), symmetric=True), cp.Variable((2, n))

    def _set_lambda(self, lam: float) -> None:
        self.lam.value = lam

    def _positivity(self, n: int) -> list[cp.Constraint]:
        """Return ``Q > 0`` (to 1e-9)."""
        return [self.q >> 1e-9 * np.eye(n)]

    def _constrained_models(self) -> tuple[AugmentedErrorModel, ...]:
        """Return the models that get an invariance LMI here (all of ``lmi_models``)."""
        return self.lmi_models

    def _invariance(self, model: AugmentedErrorModel) -> list[cp.Constraint]:
        """Return the invariance LMI of the module docstring for one model (own multipliers)."""
        q, y, n = self.q, self.y, model.state_dim
        mus = [cp.Variable(nonneg=True) for _ in model.disturbances]
        # Every block is a repeated scalar (delta I), so its multiplier may be any PSD
        # matrix that commutes with it: a full symmetric matrix (D-scaling).
        scalings = [cp.Variable((blk.c_xi.shape[0], blk.c_xi.shape[0]), PSD=True)
                    for blk in model.blocks]
        self.mus.append(mus)
        self.scalings.append(scalings)
        a_cl = model.phi_xi @ q + model.b_xi @ y
        # Block rows/columns: xi, each disturbance group, xi+, each uncertainty block.
        sizes = ([n] + [g.h.shape[1] for g in model.disturbances] + [n]
                 + [blk.c_xi.shape[0] for blk in model.blocks])
        count = len(sizes)
        grid: list[list[object]] = [[np.zeros((sizes[r], sizes[c])) for c in range(count)]
                                    for r in range(count)]
        nxt = 1 + len(model.disturbances)

        def put(row: int, col: int, value: object) -> None:
            grid[row][col] = value
            if row != col:
                grid[col][row] = value.T  # type: ignore[attr-defined]

        put(0, 0, self.lam * q)
        put(nxt, 0, a_cl)
        bp_term = np.zeros((n, n))
        # Each disturbance is normalised, w = M^-1/2 v with |v| <= 1 (a congruence of the
        # LMI, so the same multipliers; the solver is far better conditioned with it).
        roots = [inverse_root(group.m) for group in model.disturbances]
        for g_index, (mu, group, root) in enumerate(
                zip(mus, model.disturbances, roots), start=1):
            put(g_index, g_index, mu * np.eye(group.m.shape[0]))
            put(nxt, g_index, group.h @ root)
        for b_index, (scaling, blk) in enumerate(zip(scalings, model.blocks), start=nxt + 1):
            put(b_index, 0, blk.c_xi @ q + blk.c_u @ y)
            for g_index, (group, root) in enumerate(zip(model.disturbances, roots), start=1):
                if group.input_channel >= 0:
                    put(b_index, g_index, blk.c_u[:, [group.input_channel]] @ root)
            put(b_index, b_index, scaling)
            bp_term = bp_term + blk.b_p @ scaling @ blk.b_p.T
        put(nxt, nxt, q - bp_term)
        return [_sym(cp.bmat(grid)) >> 0, self.lam_sum + sum(mus) <= 1.0]

    def solve(self, lam: float) -> Optional[Tube]:
        """
        Solve for one lambda; None when infeasible or the solver fails.

        The two are not the same: :attr:`outcome` says which (:data:`OUTCOMES`), so that a
        refusal never calls a solver failure a proof of infeasibility.
        cvxpy's warning on ``optimal_inaccurate`` is silenced: such a solution is kept only
        if its LMI checks numerically (:func:`_certificate_holds`), so the warning would
        only alarm the user of the command-line tools.
        """
        self._set_lambda(float(lam))
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings('ignore', message='Solution may be inaccurate',
                                        category=UserWarning)
                self.problem.solve(solver=cp.CLARABEL, **self.solver_options)
        except cp.error.SolverError:
            # cvxpy raises for Clarabel's NumericalError, InsufficientProgress, Unsolved.
            self.outcome = SOLVER_FAILED
            return None
        status = self.problem.status
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.q.value is None:
            self.outcome = INFEASIBLE if status == cp.INFEASIBLE else f'{NO_VERDICT} ({status})'
            return None
        q = 0.5 * (self.q.value + self.q.value.T)
        if np.linalg.eigvalsh(q).min() <= 0:
            self.outcome = f'{NO_VERDICT} (Q is not positive definite)'
            return None
        gain = self.y.value @ np.linalg.inv(q)
        p = np.linalg.inv(q)
        multipliers, scalings = self._multipliers()
        certificate = Certificate(lmi_models=self.lmi_models,
                                  disturbance_multipliers=multipliers,
                                  block_scalings=scalings, status=str(self.problem.status))
        tube = Tube(model=self.model, gain=gain, shape_matrix=0.5 * (p + p.T),
                    contraction=float(lam), level_max=self.level_max,
                    objective=float(np.trace(q[:2, :2])), certificate=certificate)
        if self.problem.status == cp.OPTIMAL_INACCURATE and not _certificate_holds(tube):
            self.outcome = f'{NO_VERDICT} (optimal_inaccurate, its LMIs do not check)'
            return None
        self.outcome = SOLVED
        return tube

    def _multipliers(self) -> tuple[tuple[tuple[float, ...], ...],
                                    tuple[tuple[np.ndarray, ...], ...]]:
        """Return the solved mu_g and D-scalings, per model of ``lmi_models``."""
        return (tuple(tuple(float(mu.value) for mu in mus) for mus in self.mus),
                tuple(tuple(np.array(0.5 * (s.value + s.value.T)) for s in scalings)
                      for scalings in self.scalings))


def mirror_signs(model: AugmentedErrorModel) -> tuple[np.ndarray, np.ndarray]:
    """
    Signs of the left-right mirror on xi and on the command: ``(T, T_u)``.

    Mirroring the plant (left and right tracks swapped) flips ey, e_theta and every
    stored dw and keeps ex and every stored dv: ``T = diag(1, -1, -1, 1, -1, ...)``,
    ``T_u = diag(1, -1)``.
    """
    state = np.array([1.0, -1.0, -1.0] + [1.0, -1.0] * model.delay_steps)
    return state, np.array([1.0, -1.0])


@dataclass(frozen=True)
class MirrorImage:
    """
    LMI model ``target`` is the mirror image of LMI model ``source`` (same lmi_models).

    With ``J = diag(T, G, T, R)`` (``G``: a sign per disturbance column, ``R``: a sign per
    block row), the LMI matrix of ``target`` at an invariant ``Q = T Q T``,
    ``Y = T_u Y T`` with the multipliers ``mu`` and ``R S R`` is ``J M J`` where ``M`` is
    that of ``source`` with ``mu`` and ``S``: one holds if and only if the other does.
    """

    source: int
    target: int
    block_signs: tuple[np.ndarray, ...]
    group_signs: tuple[np.ndarray, ...]


def _close(first: np.ndarray, second: np.ndarray) -> bool:
    scale = max(1.0, float(np.abs(first).max(initial=0.0)), float(np.abs(second).max(initial=0.0)))
    return first.shape == second.shape and bool(np.all(np.abs(first - second) <= 1e-12 * scale))


def _mirror_image(source: AugmentedErrorModel, target: AugmentedErrorModel
                  ) -> Optional[tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]]:
    """Return the signs ``(R, G)`` that map ``source`` to ``target`` (MirrorImage), or None."""
    t, tu = mirror_signs(source)
    if (source.state_dim != target.state_dim or len(source.blocks) != len(target.blocks)
            or len(source.disturbances) != len(target.disturbances)
            or not _close(t[:, None] * source.phi_xi * t, target.phi_xi)
            or not _close(t[:, None] * source.b_xi * tu, target.b_xi)):
        return None
    block_signs = []
    for first, second in zip(source.blocks, target.blocks):
        if first.c_xi.shape != second.c_xi.shape or first.c_u.shape != second.c_u.shape:
            return None
        rows = np.hstack([first.c_xi * t, first.c_u * tu])
        image = np.hstack([second.c_xi, second.c_u])
        signs = np.array([1.0 if _close(row, other) else -1.0
                          for row, other in zip(rows, image)])
        if not _close(signs[:, None] * rows, image):
            return None
        spread = t[:, None] * first.b_p * signs
        if not (_close(spread, second.b_p) or _close(-spread, second.b_p)):
            return None
        block_signs.append(signs)
    group_signs = []
    for first, second in zip(source.disturbances, target.disturbances):
        if first.input_channel != second.input_channel or first.h.shape != second.h.shape:
            return None
        columns = t[:, None] * first.h
        signs = np.array([1.0 if _close(column, other) else -1.0
                          for column, other in zip(columns.T, second.h.T)])
        if (not _close(columns * signs, second.h)
                or not _close(signs[:, None] * first.m * signs, second.m)):
            return None
        group_signs.append(signs)
    return tuple(block_signs), tuple(group_signs)


def _images_check(models: Sequence[AugmentedErrorModel], image: MirrorImage,
                  seed: int = 0) -> bool:
    """Check the identity of :class:`MirrorImage` numerically at random invariant points."""
    source, target = models[image.source], models[image.target]
    t, tu = mirror_signs(source)
    rng = np.random.default_rng(seed)
    n = source.state_dim
    for _ in range(2):
        root = rng.normal(size=(n, n))
        q = root @ root.T + n * np.eye(n)
        q = 0.5 * (q + t[:, None] * q * t)
        y = rng.normal(size=(2, n))
        y = 0.5 * (y + tu[:, None] * y * t)
        mus = tuple(float(v) for v in rng.uniform(0.01, 0.1, len(source.disturbances)))
        scalings = []
        for blk in source.blocks:
            factor = rng.normal(size=(blk.c_xi.shape[0],) * 2)
            scalings.append(factor @ factor.T)
        mirrored = [sign[:, None] * scaling * sign
                    for sign, scaling in zip(image.block_signs, scalings)]
        certificate = Certificate(lmi_models=(source, target),
                                  disturbance_multipliers=(mus, mus),
                                  block_scalings=(tuple(scalings), tuple(mirrored)),
                                  status='check')
        p = np.linalg.inv(q)
        gain = y @ p
        first = lmi_matrix(certificate, p, gain, 0.9, 0)
        second = lmi_matrix(certificate, p, gain, 0.9, 1)
        sign = np.concatenate([t] + list(image.group_signs) + [t] + list(image.block_signs))
        if not _close(sign[:, None] * first * sign, second):
            return False
    return True


def mirror_reduction(models: Sequence[AugmentedErrorModel],
                     states: Sequence[np.ndarray]) -> Optional[tuple[MirrorImage, ...]]:
    """
    Pair every LMI model with its mirror image among ``models``, or None.

    None when some model's mirror image is not in the list, or when some state of
    ``states`` (the initial and departure vertices) has neither ``T xi`` nor ``-T xi``
    among them: then the problem is not mirror-symmetric and cannot be reduced. The
    pairs are checked numerically (:func:`_images_check`).
    """
    if not models:
        return None
    t, _ = mirror_signs(models[0])
    vertices = [np.asarray(xi, dtype=float) for xi in states]
    for xi in vertices:
        if not any(_close(t * xi, other) or _close(-t * xi, other) for other in vertices):
            return None
    images: list[MirrorImage] = []
    for index, model in enumerate(models):
        found = None
        for other in range(len(models)):
            signs = _mirror_image(model, models[other])
            if signs is not None:
                found = MirrorImage(index, other, signs[0], signs[1])
                break
        if found is None or not _images_check(models, found):
            return None
        images.append(found)
    return tuple(images)


#: Phase-one margin above which the tube LMIs count as infeasible (their matrices are of
#: order 1: a relaxation by 1e-6 is far above the solver's 1e-8 tolerances).
PHASE_ONE_MARGIN = 1e-6

#: The objective cutoff of the phase-one problem when none is asked for (m^2: inactive).
NO_CUTOFF = 1e3


class MirroredSynthesizer(TubeSynthesizer):
    """
    The same LMI problem, reduced by the left-right mirror symmetry of the plant.

    The problem of :class:`TubeSynthesizer` is invariant under the mirror
    (:func:`mirror_reduction`): if (Q, Y, multipliers) is feasible, so is its mirror image
    ``(T Q T, T_u Y T)`` with the multipliers of the mirrored slip corners, and so is the
    average of the two, with the same objective (the trace of the xy block is invariant).
    Hence the optimum is attained at a mirror-invariant Q, Y (``Q`` block-diagonal in
    (ex, dv...) and (ey, e_theta, dw...), ``Y`` likewise), and at such a point the LMI of a
    corner holds exactly when that of its mirror corner does: one LMI per pair of mirror
    corners is enough (3 of the 4 slip corners), and the unknowns shrink (36 + 11 instead
    of 66 + 22). Same optimal value and feasibility as the full problem; the iterates
    differ, so the last digits of a solution differ from :class:`TubeSynthesizer`'s.

    :meth:`interval_infeasible` decides the relaxation that holds for every lambda of an
    interval ``[low, high]``: ``high Q`` in the first block and ``low`` in the multiplier
    sum (since ``Q > 0`` the matrix only grows with the first block, so a solution at any
    lambda of the interval solves it), by its phase-one problem
    (:meth:`infeasibility_margin`). Infeasible relaxation: no lambda of the interval is
    feasible.

    Raises ValueError when the problem is not mirror-symmetric.
    """

    def __init__(self, model: AugmentedErrorModel, error_box: Sequence[float],
                 input_box: Sequence[float], initial_states: Sequence[np.ndarray],
                 level_max: float,
                 departure_states: Sequence[np.ndarray] = (),
                 lmi_models: Optional[Sequence[AugmentedErrorModel]] = None) -> None:
        """Build the reduced cvxpy problem (lambda and its upper end are Parameters)."""
        models = tuple(lmi_models) if lmi_models is not None else (model,)
        images = mirror_reduction(models, list(initial_states) + list(departure_states))
        if images is None:
            raise ValueError('the tube LMI problem is not mirror-symmetric')
        self.images = images
        self.phase_one: Optional[cp.Problem] = None
        self.cutoff: Optional[cp.Parameter] = None
        self.representatives = tuple(sorted({min(image.source, image.target)
                                             for image in images}))
        super().__init__(model, error_box, input_box, initial_states, level_max,
                         departure_states, lmi_models=models)

    def _variables(self, n: int) -> tuple[cp.Expression, cp.Expression]:
        t, tu = mirror_signs(self.model)
        self.lam = cp.Parameter(nonneg=True, value=0.9)
        self.lam_sum = cp.Parameter(nonneg=True, value=0.9)
        self.parts = [np.eye(n)[:, t == sign] for sign in (1.0, -1.0)]
        self.blocks_q = [cp.Variable((part.shape[1],) * 2, symmetric=True)
                         for part in self.parts]
        q = sum(part @ block @ part.T for part, block in zip(self.parts, self.blocks_q))
        rows = [cp.Variable((1, self.parts[0 if sign > 0 else 1].shape[1])) for sign in tu]
        y = cp.vstack([row @ self.parts[0 if sign > 0 else 1].T for row, sign in zip(rows, tu)])
        return q, y

    def _positivity(self, n: int) -> list[cp.Constraint]:
        return [block >> 1e-9 * np.eye(block.shape[0]) for block in self.blocks_q]

    def _constrained_models(self) -> tuple[AugmentedErrorModel, ...]:
        return tuple(self.lmi_models[index] for index in self.representatives)

    def _set_lambda(self, lam: float) -> None:
        self.lam.value = lam
        self.lam_sum.value = lam

    def infeasibility_margin(self, low: float, high: float,
                             cutoff: Optional[float] = None) -> Optional[float]:
        """
        Least ``s`` for which every constraint, relaxed by ``s``, holds over ``[low, high]``.

        With ``cutoff`` the constraint ``trace(Q_xy) <= cutoff`` is added (relaxed alike):
        a margin above :data:`PHASE_ONE_MARGIN` then proves that no lambda of the interval
        reaches that objective.

        The phase-one problem: ``s I`` added to every LMI, ``s`` to every scalar inequality,
        minimise ``s >= -1``. Always strictly feasible, so the solver answers where the
        problem itself makes it stall (Clarabel stops with a numerical error on most
        infeasible tube LMIs instead of certifying them). A margin above
        :data:`PHASE_ONE_MARGIN` proves every lambda of the interval infeasible (the
        relaxation of the class docstring); None when the solver does not reach ``optimal``
        (tried twice, the second time with :data:`SCREEN_RETRY_OPTIONS`).
        """
        if self.phase_one is None:
            slack = cp.Variable()
            relaxed: list[cp.Constraint] = [slack >= -1.0]
            for constraint in self.problem.constraints:
                if isinstance(constraint, cp.constraints.PSD):
                    matrix = constraint.args[0]
                    relaxed.append(matrix + slack * np.eye(matrix.shape[0]) >> 0)
                elif isinstance(constraint, cp.constraints.Inequality):
                    relaxed.append(constraint.args[0] <= constraint.args[1] + slack)
                else:
                    relaxed.append(constraint)
            self.cutoff = cp.Parameter(nonneg=True, value=NO_CUTOFF)
            relaxed.append(self.objective <= self.cutoff + slack)
            self.slack = slack
            self.phase_one = cp.Problem(cp.Minimize(slack), relaxed)
        assert self.cutoff is not None
        self.cutoff.value = NO_CUTOFF if cutoff is None else float(cutoff)
        self.lam.value = float(high)
        self.lam_sum.value = float(low)
        for options in ({}, SCREEN_RETRY_OPTIONS):
            try:
                with warnings.catch_warnings():
                    warnings.filterwarnings('ignore', message='Solution may be inaccurate',
                                            category=UserWarning)
                    self.phase_one.solve(solver=cp.CLARABEL, **options)
            except cp.error.SolverError:
                continue
            if self.phase_one.status == cp.OPTIMAL and self.slack.value is not None:
                return float(self.slack.value)
        return None

    def interval_infeasible(self, low: float, high: float,
                            cutoff: Optional[float] = None) -> bool:
        """Return True when no lambda of ``[low, high]`` is feasible (with the cutoff)."""
        margin = self.infeasibility_margin(low, high, cutoff)
        return margin is not None and margin > PHASE_ONE_MARGIN

    def _multipliers(self) -> tuple[tuple[tuple[float, ...], ...],
                                    tuple[tuple[np.ndarray, ...], ...]]:
        solved_mus, solved_scalings = super()._multipliers()
        by_model = dict(zip(self.representatives, zip(solved_mus, solved_scalings)))
        multipliers, scalings = [], []
        for index in range(len(self.lmi_models)):
            if index in by_model:
                mus, blocks = by_model[index]
            else:
                image = next(image for image in self.images if image.target == index
                             and image.source in by_model)
                mus, source = by_model[image.source]
                blocks = tuple(sign[:, None] * scaling * sign
                               for sign, scaling in zip(image.block_signs, source))
            multipliers.append(mus)
            scalings.append(blocks)
        return tuple(multipliers), tuple(scalings)


def _certificate_holds(tube: Tube) -> bool:
    """
    Check an inaccurate solution's LMI numerically, without the solver.

    Clarabel sometimes stops at ``optimal_inaccurate``; such a solution is kept only if
    the LMI matrix assembled in numpy from the returned K, P and multipliers
    (:func:`skidsync_ros.core.offline.lmi.lmi_certificate`) is PSD to
    :data:`~skidsync_ros.core.offline.lmi.CERTIFICATE_TOLERANCE` relative.
    """
    if tube.certificate is None:
        return False
    return lmi_certificate(tube.certificate, tube.shape_matrix, tube.gain,
                           tube.contraction).holds(CERTIFICATE_TOLERANCE)


#: The synthesizers of the current round in this process, by (round, kind).
_WORKER_SYNTHESIZER: dict[tuple[str, str], TubeSynthesizer] = {}


def _synthesizer(round_key: str, arguments: tuple[Any, ...], kind: str,
                 cache: dict[tuple[str, str], TubeSynthesizer]) -> TubeSynthesizer:
    """
    Return the round's synthesizer of a kind, built once per round (kept in ``cache``).

    Kinds: ``full`` (:class:`TubeSynthesizer`), ``screen`` (:class:`MirroredSynthesizer`).
    """
    synthesizer = cache.get((round_key, kind))
    if synthesizer is None:
        for key in [key for key in cache if key[0] != round_key]:
            del cache[key]
        model, box, inputs, initial, level_max, departure, lmi_models = arguments
        if kind == 'full':
            synthesizer = TubeSynthesizer(model, box, inputs, initial, level_max, departure,
                                          lmi_models=lmi_models)
        else:
            synthesizer = MirroredSynthesizer(model, box, inputs, initial, level_max,
                                              departure, lmi_models=lmi_models)
        cache[(round_key, kind)] = synthesizer
    return synthesizer


@dataclass(frozen=True)
class Screen:
    """
    One lambda solved on the mirror-reduced problem (:class:`MirroredSynthesizer`).

    ``status``: ``optimal`` (``objective`` is the optimal trace), ``infeasible`` (the
    solver's certificate of infeasibility), or ``unknown`` (anything else).
    """

    status: str
    objective: Optional[float] = None


#: Clarabel options of the second try of a screen that stopped ``optimal_inaccurate``.
SCREEN_RETRY_OPTIONS: dict[str, Any] = {'equilibrate_enable': False}


def _screen(synthesizer: TubeSynthesizer, lam: float) -> Screen:
    """
    Screen one lambda: only an ``optimal`` status gives an objective to rank by.

    A solve that stops ``optimal_inaccurate`` (its objective can be off by 1e-3) is tried
    once more without Clarabel's equilibration (:data:`SCREEN_RETRY_OPTIONS`), which
    reaches ``optimal`` on such cases; otherwise the screen is ``unknown``.
    """
    for options in ({}, SCREEN_RETRY_OPTIONS):
        synthesizer.solver_options = options
        try:
            tube = synthesizer.solve(lam)
        finally:
            synthesizer.solver_options = {}
        status = synthesizer.problem.status
        if tube is not None and status == cp.OPTIMAL:
            return Screen('optimal', tube.objective)
        if status == cp.INFEASIBLE:
            return Screen('infeasible')
        if status != cp.OPTIMAL_INACCURATE:
            break
    return Screen('unknown')


def _solve_one(round_key: str, arguments: tuple[Any, ...], lam: Any, kind: str,
               cache: dict[tuple[str, str], TubeSynthesizer]) -> Any:
    """
    Solve (``full``: a :class:`FullSolve`) or screen (``screen``: a Screen) one lambda.

    ``proof``: ``lam`` is an interval ``(low, high)`` or ``(low, high, cutoff)``; True when
    no lambda of it is feasible (below the cutoff):
    :meth:`MirroredSynthesizer.interval_infeasible`.
    """
    if kind == 'proof':
        synthesizer = _synthesizer(round_key, arguments, 'screen', cache)
        assert isinstance(synthesizer, MirroredSynthesizer)
        return synthesizer.interval_infeasible(float(lam[0]), float(lam[1]),
                                               lam[2] if len(lam) > 2 else None)
    synthesizer = _synthesizer(round_key, arguments, kind, cache)
    if kind == 'screen':
        return _screen(synthesizer, lam)
    tube = synthesizer.solve(lam)
    return FullSolve(tube, synthesizer.outcome)


def _solve_in_worker(round_key: str, arguments: tuple[Any, ...], lam: Any,
                     kind: str = 'full') -> Any:
    """:func:`_solve_one` in a pool worker (module level, so every start method can call it)."""
    return _solve_one(round_key, arguments, lam, kind, _WORKER_SYNTHESIZER)


def solve_lambdas(arguments: tuple[Any, ...], lambdas: Sequence[float],
                  pool: Optional[ProcessPoolExecutor], round_key: str,
                  say: Callable[[str], None], label: str, workers: int = 1,
                  kind: str = 'full',
                  cache: Optional[dict[tuple[str, str], TubeSynthesizer]] = None,
                  outcomes: Optional[dict[float, str]] = None) -> list[Any]:
    """
    Solve the LMIs for each lambda, in ``pool`` when given, in this process otherwise.

    ``arguments`` are :class:`TubeSynthesizer`'s. The answers do not depend on the pool
    (each solve starts from scratch); the progress lines say what is being solved at least
    every :data:`HEARTBEAT_PERIOD` seconds and report each lambda in grid order. ``kind``
    (:func:`_synthesizer`): ``full`` gives a Tube or None per lambda, ``screen`` a
    :class:`Screen`.
    ``cache`` keeps the in-process synthesizers between calls of one round. ``outcomes``
    receives, for ``full``, each lambda's :attr:`TubeSynthesizer.outcome`.
    """
    results: list[Any] = []

    def keep(lam: Any, result: Any) -> None:
        if isinstance(result, FullSolve):
            if outcomes is not None:
                outcomes[float(lam)] = result.outcome
            say(f'{label}: lambda = {_lambda_text(lam)}: {_status(result)}')
            results.append(result.tube)
        else:
            say(f'{label}: lambda = {_lambda_text(lam)}: {_status(result)}')
            results.append(result)
    what = {'full': 'solving the LMIs', 'screen': 'screening the mirror-reduced LMIs',
            'proof': 'phase-one infeasibility proof (mirror-reduced)'}[kind]
    if pool is None:
        local = {} if cache is None else cache
        corners = len(_synthesizer(round_key, arguments, 'full' if kind == 'full' else
                                   'screen', local)._constrained_models())
        for lam in lambdas:
            with heartbeat(say, f'{label}: lambda = {_lambda_text(lam)}: {what} ({corners} '
                           'slip corners)'):
                result = _solve_one(round_key, arguments, lam, kind, local)
            keep(lam, result)
        return results
    futures = [pool.submit(_solve_in_worker, round_key, arguments, lam, kind)
               for lam in lambdas]
    grid = ', '.join(_lambda_text(lam) for lam in lambdas)
    for lam, future in zip(lambdas, futures):
        with heartbeat(say, f'{label}: lambda = {grid}: {what} in {workers} processes'):
            result = future.result()
        keep(lam, result)
    return results


def _lambda_text(lam: Any) -> str:
    if isinstance(lam, tuple):
        below = (f' with trace(Q_xy) <= {lam[2]:.4f} m^2'
                 if len(lam) > 2 and lam[2] is not None else '')
        return f'{lam[0]:.3f}..{lam[1]:.3f}{below}'
    return f'{lam:.3f}'


#: Relative gap below which two screened objectives count as a tie (both solved in full).
SCREEN_MARGIN = 1e-3


def screened_lambdas(arguments: tuple[Any, ...], lambdas: Sequence[float],
                     pool: Optional[ProcessPoolExecutor], round_key: str,
                     say: Callable[[str], None], label: str, workers: int = 1,
                     accept: Optional[Callable[[Tube], bool]] = None,
                     outcomes: Optional[dict[float, str]] = None
                     ) -> list[Optional[Tube]]:
    """
    Return the tubes :func:`solve_lambdas` would, for every lambda that can be chosen.

    The rule of :func:`synthesize_tube` keeps the feasible tube of least objective that
    ``accept`` approves. Each lambda is first screened on the mirror-reduced problem
    (:class:`MirroredSynthesizer`: the same optimal value and feasibility, about six times
    cheaper); then the full problem of :class:`TubeSynthesizer` (the tube returned, to the
    last digit the same as without screening) is solved only for the lambdas that can
    still be chosen: in the order of their screened objectives, until the best accepted
    tube solved is below every unsolved screened objective by :data:`SCREEN_MARGIN`
    (relative). A lambda screened ``infeasible`` (the solver's certificate) is not solved;
    one whose screen is ``unknown`` is solved, with the first candidates, unless its
    phase-one problem proves it infeasible, or (without ``accept``) unable to go below the
    best screened objective plus the margin
    (:meth:`MirroredSynthesizer.interval_infeasible`; when no screen found a solution,
    first over the whole grid at once). The entries of
    the lambdas not solved are None. If a solved objective differs from its screen by
    more than half the margin, the screen is not trusted and every lambda is solved, as
    without screening.
    When the problem is not mirror-symmetric (:func:`mirror_reduction`), every lambda is
    solved. ``outcomes`` receives each lambda's verdict (:func:`solve_lambdas`; a screen's
    or a proof's ``infeasible`` too).
    """
    verdicts: dict[float, str] = {} if outcomes is None else outcomes
    model, box, inputs, initial, level_max, departure, lmi_models = arguments
    cache: dict[tuple[str, str], TubeSynthesizer] = {}

    def full(indices: Sequence[int]) -> None:
        todo = [index for index in indices if index not in solved]
        tubes = solve_lambdas(arguments, [lambdas[i] for i in todo], pool, round_key, say,
                              label, workers, cache=cache, outcomes=verdicts)
        solved.update(zip(todo, tubes))

    solved: dict[int, Optional[Tube]] = {}
    if mirror_reduction(lmi_models, list(initial) + list(departure)) is None:
        full(range(len(lambdas)))
        return [solved[i] for i in range(len(lambdas))]
    # The first ``workers`` lambdas first: when none of them has a solution, one phase-one
    # proof over the whole grid may settle the round at once.
    screens: list[Screen] = solve_lambdas(arguments, list(lambdas[:workers]), pool, round_key,
                                          say, f'{label} (screen)', workers, kind='screen',
                                          cache=cache)
    if all(screen.status != 'optimal' for screen in screens) and _grid_proven_infeasible(
            arguments, lambdas, pool, round_key, say, label, workers, cache):
        verdicts.update((float(lam), INFEASIBLE) for lam in lambdas)
        return [None] * len(lambdas)
    if len(lambdas) > workers:
        screens += solve_lambdas(arguments, list(lambdas[workers:]), pool, round_key, say,
                                 f'{label} (screen)', workers, kind='screen', cache=cache)
    verdicts.update((float(lambdas[i]), INFEASIBLE) for i, screen in enumerate(screens)
                    if screen.status == 'infeasible')
    ranked = sorted((i for i, screen in enumerate(screens) if screen.status == 'optimal'),
                    key=lambda i: screens[i].objective)   # type: ignore[arg-type,return-value]
    unknown = [i for i, screen in enumerate(screens) if screen.status == 'unknown']
    if unknown:
        # Without ``accept`` the best screen (within half the margin of its full solve, or
        # every lambda is solved) bounds the chosen objective: an unknown lambda that
        # cannot go below it cannot be chosen.
        cutoff = (screens[ranked[0]].objective * (1.0 + SCREEN_MARGIN)  # type: ignore
                  if ranked and accept is None else None)
        proofs = solve_lambdas(arguments, [(lambdas[i], lambdas[i], cutoff) for i in unknown],
                               pool, round_key, say, f'{label} (proof)', workers, kind='proof',
                               cache=cache)
        verdicts.update((float(lambdas[i]), INFEASIBLE if cutoff is None else
                         'not better than the best screened lambda')
                        for i, proven in zip(unknown, proofs) if proven)
        unknown = [i for i, proven in zip(unknown, proofs) if not proven]
    while True:
        pending = [i for i in ranked if i not in solved]
        best = _best(solved, accept)
        bound = (best.objective if best is not None else
                 screens[pending[0]].objective if pending else None)
        batch = [i for i in pending if bound is not None
                 and screens[i].objective <= bound * (1.0 + SCREEN_MARGIN)]  # type: ignore
        if best is None and pending and not batch:
            batch = pending[:1]
        # A lambda whose screen gave no answer is solved with the first candidates.
        batch, unknown = unknown + batch, []
        if not batch:
            break
        full(batch)
        if any(solved[i] is not None and screens[i].objective is not None
               and abs(solved[i].objective - screens[i].objective)  # type: ignore[union-attr]
               > 0.5 * SCREEN_MARGIN * screens[i].objective for i in batch):
            say(f'{label}: a full solve disagrees with its screen; solving every lambda')
            full(range(len(lambdas)))
            break
    return [solved.get(i) for i in range(len(lambdas))]


def _grid_proven_infeasible(arguments: tuple[Any, ...], lambdas: Sequence[float],
                            pool: Optional[ProcessPoolExecutor], round_key: str,
                            say: Callable[[str], None], label: str, workers: int,
                            cache: dict[tuple[str, str], TubeSynthesizer]) -> bool:
    """One phase-one proof that no lambda of the grid is feasible (interval relaxation)."""
    proof = solve_lambdas(arguments, [(min(lambdas), max(lambdas))], pool, round_key, say,
                          f'{label} (proof)', workers, kind='proof', cache=cache)
    return bool(proof[0])


def _best(tubes: dict[int, Optional[Tube]],
          accept: Optional[Callable[[Tube], bool]]) -> Optional[Tube]:
    """Return the tube that :func:`synthesize_tube` would choose among ``tubes``."""
    feasible = sorted((index, tube) for index, tube in tubes.items() if tube is not None)
    feasible.sort(key=lambda pair: pair[1].objective)
    return next((tube for _, tube in feasible if accept is None or accept(tube)), None)


def _status(result: Optional[Tube] | Screen | FullSolve | bool) -> str:
    if result is True or result is False:
        return 'proven infeasible' if result else 'not proven infeasible'
    if isinstance(result, FullSolve):
        return result.outcome if result.tube is None else _status(result.tube)
    if isinstance(result, Screen):
        return (f'screened trace(Q_xy) = {result.objective:.4f} m^2'
                if result.objective is not None else f'screened {result.status}')
    return 'infeasible' if result is None else f'trace(Q_xy) = {result.objective:.4f} m^2'


def initial_corner_states(model: AugmentedErrorModel,
                          initial_error: Sequence[float]) -> list[np.ndarray]:
    """Corners of the admissible initial error box, with an empty command history."""
    corners = []
    for sy in (1.0, -1.0):
        for st in (1.0, -1.0):
            xi0 = np.zeros(model.state_dim)
            xi0[:3] = [initial_error[0], sy * initial_error[1], st * initial_error[2]]
            corners.append(xi0)
    return corners


def departure_states(model: AugmentedErrorModel,
                     initial_error: Sequence[float]) -> list[np.ndarray]:
    """
    Vertices of the set of augmented states at departure.

    Before its start a robot is commanded to stand still, ``u_hat = 0``, i.e.
    ``du = [-vD, 0]``; those commands may still be in the channel for tau_max after the
    start, so they are the history of the first xi (the tracker starts from it too).
    """
    states = []
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            for st in (1.0, -1.0):
                xi0 = np.zeros(model.state_dim)
                xi0[:3] = [sx * initial_error[0], sy * initial_error[1], st * initial_error[2]]
                for lag in range(1, model.delay_steps + 1):
                    xi0[model.history_index(lag)] = [-model.speed, 0.0]
                states.append(xi0)
    return states


def departure_level(tube: Tube, initial_error: Sequence[float]) -> float:
    """Largest ``xi' P xi`` at departure (a vertex of the departure set maximises it)."""
    return max([1.0] + [tube.level(xi) for xi in departure_states(tube.model, initial_error)])


def noise_input_bound(gain: np.ndarray, noise_xy: float,
                      noise_theta: float) -> tuple[float, float]:
    """
    Bound of ``|K N n|`` per command component for the odometry noise box.

    The world-axis box ``|n_x|, |n_y| <= noise_xy`` lies in the disc of radius
    ``sqrt(2) noise_xy`` in any segment frame.
    """
    radius = math.sqrt(2.0) * noise_xy
    return tuple(float(np.linalg.norm(gain[row, :2]) * radius
                       + abs(gain[row, 2]) * noise_theta) for row in range(2))


def _input_box(scenario: Scenario) -> list[float]:
    """
    Admissible |dv| and |dw| around ``[vD, w_D]`` (Table I input box, eq. 13).

    The feed-forward yaw rate of filleted corners uses up to ``tube.max_turn_rate`` of
    the yaw-rate limit; the feedback keeps the rest.
    """
    limits = scenario.limits
    feedback_yaw = limits.yaw_rate_max - scenario.tube.max_turn_rate
    if feedback_yaw <= 0.0:
        raise SynthesisError('expected tube.max_turn_rate_degps below '
                             'limits.yaw_rate_max_degps (feedback needs a margin)',
                             file=scenario.source, key='tube.max_turn_rate_degps')
    return [min(scenario.nominal_speed - limits.speed_min,
                limits.speed_max - scenario.nominal_speed), feedback_yaw]


def scenario_model(scenario: Scenario,
                   input_noise: tuple[float, float] = (0.0, 0.0),
                   **overrides: float) -> AugmentedErrorModel:
    """Return the uncertain error model of a scenario (overrides: max_delay, slip_band)."""
    control = scenario.control
    return build_error_model(control.sampling_time, scenario.nominal_speed,
                             scenario.geometry.track_gauge,
                             overrides.get('max_delay', control.max_delay),
                             overrides.get('slip_band', control.slip_band), input_noise,
                             turn_rate=scenario.tube.max_turn_rate,
                             input_bound_v=_input_box(scenario)[0])


def scenario_lmi_models(scenario: Scenario,
                        input_noise: tuple[float, float] = (0.0, 0.0),
                        **overrides: float) -> tuple[AugmentedErrorModel, ...]:
    """
    Return the models the tube LMI is written for: the slip corners of the scenario.

    :func:`skidsync_ros.core.common.model.slip_vertex_models` with the scenario's values
    (overrides as in :func:`scenario_model`).
    """
    control = scenario.control
    inputs = _input_box(scenario)
    return slip_vertex_models(control.sampling_time, scenario.nominal_speed,
                              scenario.geometry.track_gauge,
                              overrides.get('max_delay', control.max_delay),
                              overrides.get('slip_band', control.slip_band), input_noise,
                              turn_rate=scenario.tube.max_turn_rate,
                              input_bound_v=inputs[0], input_bound_w=inputs[1])


#: Seconds between two progress lines while a solver runs (the tools promise <= 5 s).
HEARTBEAT_PERIOD = 4.0


@contextlib.contextmanager
def heartbeat(say: Callable[[str], None], what: str,
              period: float = HEARTBEAT_PERIOD,
              clock: Callable[[], float] = time.monotonic,
              done: Optional[threading.Event] = None) -> Iterator[None]:
    """
    Call ``say`` every ``period`` seconds with what is being done, until the block ends.

    ``clock`` and ``done`` (the event the beat waits on, set when the block ends) are for
    the tests, which drive the beat with a fake clock.
    """
    done = threading.Event() if done is None else done
    started = clock()

    def beat() -> None:
        while not done.wait(period):
            say(f'{what}, {clock() - started:.0f} s')

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def signal_bounds(tube: Tube, level: Optional[float] = None) -> SignalBounds:
    """
    Bounds of the command deviations and the heading error over a level of the tube.

    On ``{xi' P xi <= c}`` (default ``c = level_max``): ``|(K xi)_j| <= sqrt(c K_j Q K_j')``
    plus the noise bound the model assumed. Every stored command was sent from a state of
    the tube, so it obeys the same bound, except the stop commands ``du = [-vD, 0]`` held at
    departure (``|dv| = vD``). ``|e_theta| <= sqrt(c Q_33)``.
    """
    c = tube.level_max if level is None else float(level)
    q = tube.q_matrix
    spread = tube.gain @ q @ tube.gain.T
    noise = tube.model.input_noise
    return SignalBounds(
        speed_deviation=max(math.sqrt(c * spread[0, 0]) + noise[0], tube.model.speed),
        yaw_deviation=math.sqrt(c * spread[1, 1]) + noise[1],
        heading=math.sqrt(c * q[2, 2]))


def synthesize_tube(scenario: Scenario,
                    accept: Optional[Callable[[Tube], bool]] = None,
                    progress: Optional[Callable[[str], None]] = None,
                    max_noise_rounds: int = 6,
                    nonlinear: bool = False,
                    diagnosis_budget: Optional[float] = None,
                    jobs: int = 1, screen: bool = True) -> Tube:
    """
    Co-design K and P for a scenario (eqs. 9-15), scanning lambda.

    Every lambda of ``scenario.tube.lambda_grid`` is tried; feasible tubes are ranked by
    their objective and the best one that ``accept`` approves (for example: every corner
    of every trajectory can be absorbed) is kept. The odometry-noise command bound is
    then recomputed from its K; while it exceeds the bound assumed, the synthesis is
    repeated with the larger bound (every round scans the whole grid: the noise bound can
    change which lambda is best). With ``jobs`` > 1 the lambdas of a round are solved in
    that many processes (:func:`solve_lambdas`); the result is the same as with one.
    With ``screen`` (the default) the lambdas are screened on the mirror-reduced problem
    first and only those that can be chosen are solved in full
    (:func:`screened_lambdas`): the same tube, to the last digit, as ``screen=False``,
    which solves every lambda in full.

    The input box bounds ``K xi`` of the true state, not the command ``K (xi + N n)``: the
    tracker saturates the command to Table I, and since ``K xi`` lies inside the box,
    each saturated component lies between ``(K xi)_j`` and ``(K xi + nu)_j``. The applied
    command is ``K xi + theta nu`` with ``0 <= theta_j <= 1``, inside the same noise box
    ``|nu_j| <= bound_j``, so saturation inside the tube is covered by the LMIs.

    With ``nonlinear`` the LMIs also carry the terms of
    :func:`skidsync_ros.core.common.model.nonlinear_terms` (what the linear corner models drop:
    ``v (cos e - 1)``, ``(v - vD) e + v (sin e - e)``, slip varying within a period), for
    signal bounds read off a first, linear synthesis (:func:`signal_bounds`, 15 % margin)
    and, like the noise bound, checked on the tube found and enlarged until they cover it.
    ``diagnosis_budget`` bounds the search for the bound to name when no lambda is
    feasible (:func:`_diagnose_infeasible`).

    Raises
    ------
    SynthesisError
        no lambda is feasible (naming the bound most likely too tight), or
            none is accepted.

    """
    control = scenario.control
    box = list(scenario.limits.error_box)
    inputs = _input_box(scenario)
    assumed = (0.0, 0.0)
    say = progress or (lambda message: None)
    signals: Optional[SignalBounds] = None
    if nonlinear:
        first = synthesize_tube(scenario, accept, progress, max_noise_rounds,
                                diagnosis_budget=diagnosis_budget, jobs=jobs, screen=screen)
        assumed = first.model.input_noise
        signals = _enlarged(signal_bounds(first), signal_bounds(first))
        say(f'tube synthesis with the nonlinear terms: assumed |dv| <= '
            f'{signals.speed_deviation:.4f} m/s, |dw| <= {signals.yaw_deviation:.4f} rad/s, '
            f'|e_theta| <= {math.degrees(signals.heading):.2f} deg')
    grid = [float(lam) for lam in scenario.tube.lambda_grid]
    workers = max(1, min(int(jobs), len(grid)))
    with contextlib.ExitStack() as stack:
        pool = (stack.enter_context(ProcessPoolExecutor(workers, mp_context=pool_context()))
                if workers > 1 else None)
        for round_index in range(max_noise_rounds):
            model = scenario_model(scenario, assumed)
            lmi_models = scenario_lmi_models(scenario, assumed)
            if signals is not None:
                lmi_models = with_nonlinear_terms(lmi_models, signals)
            arguments = (model, box, inputs, initial_corner_states(model, scenario.initial_error),
                         scenario.tube.corner_level_max,
                         departure_states(model, scenario.initial_error), lmi_models)
            label = f'tube synthesis round {round_index + 1}'
            outcomes: dict[float, str] = {}
            if screen:
                tubes = screened_lambdas(arguments, grid, pool, label, say, label, workers,
                                         accept, outcomes)
            else:
                tubes = solve_lambdas(arguments, grid, pool, label, say, label, workers,
                                      outcomes=outcomes)
            feasible = [tube for tube in tubes if tube is not None]
            open_lambdas = no_verdict_text(outcomes)
            if not feasible and signals is not None:
                raise SynthesisError(
                    'the tube LMIs with the nonlinear terms are infeasible (assumed |dv| <= '
                    f'{signals.speed_deviation:.4f} m/s, |dw| <= {signals.yaw_deviation:.4f} '
                    f'rad/s, |e_theta| <= {math.degrees(signals.heading):.2f} deg over the '
                    f'tube){open_lambdas}', file=scenario.source, key='control.slip_band')
            if not feasible:
                if round_index == 0:
                    key, message = _diagnose_infeasible(scenario, say, diagnosis_budget)
                    raise SynthesisError(message + open_lambdas, file=scenario.source,
                                         key=key)
                raise SynthesisError(
                    'the tube LMIs become infeasible once the odometry noise is accounted for '
                    f'(command disturbance {assumed[0]:.4f} m/s, {assumed[1]:.4f} rad/s)'
                    f'{open_lambdas}', file=scenario.source, key='control.odometry_noise_xy_m')
            feasible.sort(key=lambda candidate: candidate.objective)
            chosen = next((tube for tube in feasible if accept is None or accept(tube)), None)
            if chosen is None:
                raise SynthesisError('no feasible tube absorbs every corner',
                                     file=scenario.source)
            needed = noise_input_bound(chosen.gain, control.noise_xy, control.noise_theta)
            covered = signals is None or _covers(signals, signal_bounds(chosen))
            if all(n <= a + 1e-12 for n, a in zip(needed, assumed)) and covered:
                say(f'tube synthesis: lambda = {chosen.contraction:.3f} accepted; noise '
                    f'command bound {needed[0]:.4f} m/s, {needed[1]:.4f} rad/s is covered')
                return chosen
            assumed = tuple(max(n, a) * 1.15 for n, a in zip(needed, assumed))
            if signals is not None:
                signals = _enlarged(signals, signal_bounds(chosen))
    raise SynthesisError('the odometry-noise command bound did not settle; reduce the '
                         'odometry noise bound',
                         file=scenario.source, key='control.odometry_noise_xy_m')


def no_verdict_text(outcomes: dict[float, str]) -> str:
    """
    Return the refusal's note on the lambdas the solver gave no verdict for ('' if none).

    A refusal must not present a solver failure as a proof that no tube exists: the note
    names each such lambda and what the solver ended with.
    """
    failed = [(lam, outcome) for lam, outcome in sorted(outcomes.items())
              if outcome == SOLVER_FAILED or outcome.startswith(NO_VERDICT)]
    if not failed:
        return ''
    named = '; '.join(f'lambda = {lam:.3f}: {outcome}' for lam, outcome in failed)
    return (f' (not proven for every lambda: {named}; the LMIs may be feasible there, '
            'a tighter lambda_grid or other bounds may get a verdict)')


def _covers(assumed: SignalBounds, needed: SignalBounds) -> bool:
    return (needed.speed_deviation <= assumed.speed_deviation + 1e-12
            and needed.yaw_deviation <= assumed.yaw_deviation + 1e-12
            and needed.heading <= assumed.heading + 1e-12)


def _enlarged(assumed: SignalBounds, needed: SignalBounds) -> SignalBounds:
    """Return the larger of two signal bounds, with a 15 % margin."""
    return SignalBounds(
        speed_deviation=1.15 * max(assumed.speed_deviation, needed.speed_deviation),
        yaw_deviation=1.15 * max(assumed.yaw_deviation, needed.yaw_deviation),
        heading=1.15 * max(assumed.heading, needed.heading))


#: How far the second pass of :func:`_diagnose_infeasible` relaxes a box bound.
STRONG_RELAXATION = 100.0


def _diagnose_infeasible(scenario: Scenario, say: Callable[[str], None] = lambda m: None,
                         budget: Optional[float] = None) -> tuple[Optional[str], str]:
    """
    Find which bound, relaxed alone, restores feasibility (most likely too tight).

    Two passes, each in the order below, stopping at the first bound whose relaxation
    alone makes some lambda of the grid feasible: first mild relaxations (twice the
    input and error boxes and the level cap, half or 0.4 times the slip band, no delay,
    no initial error), then strong ones (the input and error boxes
    :data:`STRONG_RELAXATION` times wider, no slip). A bound far too tight (a yaw-rate
    limit barely above the feed-forward turn rate) is only found by the second pass.
    Progress goes to ``say`` (at least every few seconds, :func:`heartbeat`). With a
    ``budget`` (seconds; None: none) the search gives up when it is spent, between two
    solves, and says so: the answer then depends on the machine's speed, which is why the
    default has no budget and only the command line sets one. The search runs in this
    process, solve after solve, so that the budget can stop it between two solves; each
    candidate is tried on the mirror-reduced problem, first over the whole lambda grid at
    once (:func:`_some_lambda_feasible`).

    Returns
    -------
        ``(key, message)``; key is None when no single bound is found.

    """
    box = list(scenario.limits.error_box)
    inputs = _input_box(scenario)
    band = scenario.control.slip_band
    strong = STRONG_RELAXATION
    passes: list[tuple[str, list[tuple[str, dict[str, object]]]]] = [
        ('', [
            ('limits.yaw_rate_max_degps', {'inputs': [inputs[0], 2.0 * inputs[1]]}),
            ('control.slip_band', {'slip_band': band * 0.5}),
            ('control.slip_band', {'slip_band': band * 0.4}),
            ('control.max_delay_s', {'max_delay': 0.0}),
            ('limits.speed_max_mps', {'inputs': [2.0 * inputs[0], inputs[1]]}),
            ('limits (error box)', {'box': [2.0 * value for value in box]}),
            ('tube.corner_level_max', {'level': 2.0 * scenario.tube.corner_level_max}),
            ('initial_error', {'initial': (0.0, 0.0, 0.0)}),
        ]),
        (' (far beyond twice its value)', [
            ('limits.yaw_rate_max_degps', {'inputs': [inputs[0], strong * inputs[1]]}),
            ('control.slip_band', {'slip_band': 0.0}),
            ('limits.speed_max_mps', {'inputs': [strong * inputs[0], inputs[1]]}),
            ('limits (error box)', {'box': [strong * value for value in box]}),
        ]),
    ]
    deadline = None if budget is None else time.monotonic() + budget
    grid = [float(lam) for lam in scenario.tube.lambda_grid]

    def out_of_time() -> bool:
        return deadline is not None and time.monotonic() > deadline

    for how, candidates in passes:
        for key, change in candidates:
            if out_of_time():
                return None, ('the tube LMIs are infeasible for the given bounds; the search '
                              f'for the bound to relax stopped after its {budget:g} s budget '
                              '(offline --diagnosis-budget): check the delay, slip band, '
                              'limits and noise together')
            say(f'tube synthesis infeasible: trying {key} relaxed{how}')
            overrides = {name: float(change[name]) for name in ('max_delay', 'slip_band')
                         if name in change}
            model = scenario_model(scenario, (0.0, 0.0), **overrides)
            initial = change.get('initial', scenario.initial_error)
            arguments = (
                model, change.get('box', box), change.get('inputs', inputs),
                initial_corner_states(model, initial),  # type: ignore
                float(change.get('level', scenario.tube.corner_level_max)),  # type: ignore
                departure_states(model, initial),  # type: ignore
                scenario_lmi_models(scenario, (0.0, 0.0), **overrides))
            with heartbeat(say, f'tube synthesis infeasible: trying {key} relaxed{how}'):
                found = _some_lambda_feasible(arguments, grid, out_of_time)
            if found:
                message = (f'the tube LMIs are infeasible for the given bounds; relaxing '
                           f'{key} alone{how} makes them feasible, so that bound is most '
                           'likely too tight')
                return key.split(' ')[0], message
    return None, ('the tube LMIs are infeasible for the given bounds, and relaxing any '
                  'single bound does not help: check the delay, slip band, limits and noise '
                  'together')


def _some_lambda_feasible(arguments: tuple[Any, ...], grid: Sequence[float],
                          out_of_time: Callable[[], bool]) -> bool:
    """
    Return True when the LMIs of ``arguments`` are feasible for some lambda of ``grid``.

    On the mirror-reduced problem (:class:`MirroredSynthesizer`, the same feasibility)
    when the problem is symmetric: first the relaxation over the whole grid
    (:meth:`MirroredSynthesizer.interval_infeasible`; infeasible: no lambda is), then
    lambda after lambda until one is feasible. Otherwise the full problem, lambda after
    lambda. Stops (False) when ``out_of_time``.
    """
    model, box, inputs, initial, level_max, departure, lmi_models = arguments
    try:
        synthesizer: TubeSynthesizer = MirroredSynthesizer(
            model, box, inputs, initial, level_max, departure, lmi_models=lmi_models)
    except ValueError:
        synthesizer = TubeSynthesizer(model, box, inputs, initial, level_max, departure,
                                      lmi_models=lmi_models)
    if (isinstance(synthesizer, MirroredSynthesizer) and len(grid) > 1
            and synthesizer.interval_infeasible(min(grid), max(grid))):
        return False
    return any(not out_of_time() and synthesizer.solve(lam) is not None for lam in grid)


def curvature_injection(tube: Tube, rate_change: float) -> float:
    """
    Bound of ``sqrt(V)`` injected when the reference yaw rate w_D jumps by ``rate_change``.

    The commands already in the channel carry the old feed-forward for up to tau_max:
    the applied yaw rate differs by at most ``(1 + beta) |dw_D|`` (and the speed by
    ``G |mu_r - mu_l| / 4 |dw_D| <= beta G / 2 |dw_D|``, eq. 5) for tau_max, after which the
    history is consistent.
    """
    model = tube.model
    p = tube.shape_matrix
    tau = model.delay_steps * model.sampling_time
    beta = model.slip_band
    change = abs(rate_change) * tau
    return change * ((1.0 + beta) * math.sqrt(p[2, 2])
                     + beta * model.track_gauge / 2.0 * math.sqrt(p[0, 0])
                     + model.speed * (1.0 + beta) * tau / 2.0 * math.sqrt(p[1, 1]))


def level_profile(tube: Tube, trajectory: TimedTrajectory, initial_error: Sequence[float],
                  excess_ratio: float, tolerance: float = 1e-3) -> np.ndarray:
    """
    Guaranteed bound ``c(t)`` of ``xi' P xi`` after departure, rows ``(t, c)``.

    At departure ``V_0 <= c_0`` (:func:`departure_level`, at most ``level_max`` by the
    synthesis), and ``V_k <= 1 + lam^k (c_0 - 1)``. By linearity, for any realisation of
    the norm-bounded uncertainty, the state is that trajectory plus the responses to the
    injections of :func:`curvature_injection` (where w_D changes), which contract without
    disturbance as ``V+ <= lam V``. Hence
    ``sqrt(c_k) <= sqrt(1 + lam^k (c_0 - 1)) + sum_e iota_e lam^((k - k_e - Nbar)/2)``,
    with the full iota_e during the Nbar periods in which an injection is spread. A row
    holds from its time to the next; each row is the maximum of the per-period bound over
    its interval and one period either side (the sampling phase is unknown).
    """
    model = tube.model
    ts = model.sampling_time
    lam = tube.contraction
    steps = int(math.ceil(trajectory.duration / ts)) + 2
    events: list[tuple[float, float]] = []
    previous_rate = 0.0
    change_times = sorted({0.0, trajectory.duration}
                          | {float(trajectory.times[k] + sign * trajectory.blend_half_width(k))
                             for k in range(1, trajectory.segment_count) for sign in (-1, 1)})
    for t in change_times:
        _, rate = trajectory.heading_and_rate_at(t + 1e-9)
        if abs(rate - previous_rate) > 1e-9:
            events.append((t, curvature_injection(tube, rate - previous_rate)))
        previous_rate = rate
    start_level = departure_level(tube, initial_error)
    roots = np.sqrt(1.0 + np.power(lam, np.arange(steps + 1)) * (start_level - 1.0))
    for event_time, iota in events:
        first = int(math.floor(event_time / ts))
        k = np.arange(first, steps + 1)
        decay = np.power(lam, 0.5 * np.maximum(0, k - first - model.delay_steps - 1))
        roots[first:] += iota * decay
    levels = roots ** 2
    padded = np.maximum(levels, np.maximum(np.roll(levels, 1), np.roll(levels, -1)))
    padded[0] = max(levels[0], levels[1])
    padded[-1] = levels[-1]
    # Rows: a new one where the excess over 1 falls below excess_ratio of the row's, or
    # rises above the row's by more than 1 / excess_ratio; otherwise the row's level is
    # raised to cover the value (a row's level is the maximum over its interval).
    rows: list[list[float]] = []
    for k, value in enumerate(padded):
        excess = float(value) - 1.0
        if rows:
            row_excess = rows[-1][1] - 1.0
            falls = excess < excess_ratio * row_excess and row_excess > tolerance
            rises = excess > max(row_excess, tolerance) / excess_ratio
        if not rows or falls or rises:
            rows.append([k * ts, float(value)])
        else:
            rows[-1][1] = max(rows[-1][1], float(value))
    return np.asarray(rows, dtype=float)
