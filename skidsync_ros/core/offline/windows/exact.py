"""
The exact window of one piece pair: two SOCPs over its convex conflict set (paper-notes 3).

This replaces the paper's alpha grid (eqs. 20-31) and its timing (34)-(35): with the times
``t_i = t0_i + alpha T_i`` and ``t_j = t0_j + beta T_j`` as decision variables, the conflict
set of eqs. 24-26 (exact shapes, corrected eq. 26 ``||p_i - p_j|| <= 2 gamma``, margins as
balls) is convex, and the min and max of ``Delta = t_i - t_j`` over it are two
second-order cone programs, stacked into one cvxpy problem (DPP, one parameter vector,
built once per process) and solved with Clarabel; every offset in between is forbidden.
:class:`StackedProblem` carries the near-tangent rescue that the paper method's slice
problem reuses (docs/windows.md, "The exact window" and "Solving").

cvxpy compiles each problem once; :class:`ConicForm` then applies a new parameter vector
to the compiled conic data with the same sparse products cvxpy uses and calls Clarabel
directly (``solver='direct'``, the default), which gives bit for bit the data, and so the
solution, of ``problem.solve(solver=cp.CLARABEL)`` (``solver='cvxpy'``, kept as the
reference) without cvxpy's per-solve overhead (docs/windows.md, "Solving").
"""

from __future__ import annotations

import contextlib
import functools
from typing import Callable, Iterator, Optional, Sequence
import warnings

import clarabel
import cvxpy as cp
from cvxpy.lin_ops.lin_op import CONSTANT_ID
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
import numpy as np
import scipy.sparse as sp
try:    # scipy's CSR kernel (private module): ConicForm's products without the dispatch
    from scipy.sparse._sparsetools import csr_matvec as _CSR_MATVEC
except ImportError:     # pragma: no cover - another scipy: the products go through '@'
    _CSR_MATVEC = None

from skidsync_ros.core.common.errors import InputError

from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.offline.windows.pieces import (conflict_threshold, prepare_piece,
                                                      PreparedPiece, window_of_times)

#: Enlargement of the threshold (metres) used only when Clarabel fails on a nearly tangent
#: conflict set: the problem is re-solved with ``max(threshold, distance + RESCUE_SLACK)``.
#: It can only forbid more (the safe side).
RESCUE_SLACK = 1e-6

#: How the SOCPs are solved: ``'direct'`` (:class:`ConicForm`, the default) or
#: ``'cvxpy'`` (``problem.solve``, the reference). Both give the same bits.
SOLVERS = ('direct', 'cvxpy')
_DEFAULT_SOLVER = ['direct']


def check_solver(solver: Optional[str]) -> str:
    """Return ``solver`` (None: the current default of :func:`windows_solver`) or refuse it."""
    chosen = _DEFAULT_SOLVER[0] if solver is None else solver
    if chosen not in SOLVERS:
        raise InputError(f'unknown SOCP solver path {chosen!r}; expected one of {SOLVERS}',
                         key='solver')
    return chosen


@contextlib.contextmanager
def windows_solver(solver: str) -> Iterator[None]:
    """
    Make ``solver`` the default path of every SOCP in this process within the block.

    For benchmarks and tests that run whole computations (``fleet_windows`` with
    ``jobs = 1``, ``certify_route``) on the cvxpy reference path; worker processes
    started by a spawn pool do not inherit it.
    """
    previous = _DEFAULT_SOLVER[0]
    _DEFAULT_SOLVER[0] = check_solver(solver)
    try:
        yield
    finally:
        _DEFAULT_SOLVER[0] = previous


#: Clarabel's status names, as cvxpy maps them for these problems (anything else,
#: including ``AlmostSolved``, is unreliable: the rescue path decides).
_SOLVED, _INFEASIBLE = 'Solved', 'PrimalInfeasible'


def _matvec(matrix: sp.csr_matrix | sp.csr_array, vector: np.ndarray) -> np.ndarray:
    """
    Return ``matrix @ vector`` for a CSR matrix with scipy's own kernel, called directly.

    ``csr_matvec`` is the routine scipy's ``@`` runs for a CSR matrix and a vector (the
    same loop, the same floats) without its dispatch, which costs more than the product at
    these sizes; another format, or a scipy without the kernel, takes ``@``.
    """
    if _CSR_MATVEC is None or matrix.format != 'csr' or matrix.dtype != np.float64:
        return np.asarray(matrix @ vector)
    rows, columns = matrix.shape
    result = np.zeros(rows)
    _CSR_MATVEC(rows, columns, matrix.indptr, matrix.indices, matrix.data, vector, result)
    return result


@functools.cache
def _settings() -> clarabel.DefaultSettings:
    """
    Return Clarabel's default settings, quiet, built once (cvxpy's defaults for Clarabel).

    The solver copies them when it is built and never changes them, so one object serves
    every solve.
    """
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    return settings


class ConicForm:
    """
    A DPP problem's conic data for Clarabel, with new parameters applied without cvxpy.

    Built once from cvxpy's own compilation (``problem.get_problem_data``): the sparse
    tensors that map the parameter vector to the objective ``q`` and the constraint data
    ``(A, b)`` of ``A x + s = b, s in K``, their sparsity pattern and the cones. Each
    :meth:`solve` repeats the products cvxpy's ``ParamConeProg.apply_parameters`` does
    (the same scipy calls on the same arrays, so the same floating-point operations) and
    passes the result to ``clarabel.DefaultSolver`` with cvxpy's default settings, as
    cvxpy's Clarabel interface does with ``warm_start=False``; ``test_conic_form.py``
    checks the data and the solutions bit for bit against cvxpy.
    """

    def __init__(self, problem: cp.Problem, parameter: cp.Parameter,
                 probe: np.ndarray) -> None:
        parameter.value = probe
        data, _, _ = problem.get_problem_data(cp.CLARABEL)
        program = data[cp.settings.PARAM_PROB]
        if program.P is not None or getattr(program, 'lb_tensor', None) is not None \
                or getattr(program, 'ub_tensor', None) is not None \
                or set(program.param_id_to_col) != {parameter.id, CONSTANT_ID}:
            raise ValueError('ConicForm expects a linear conic problem of one parameter')
        program.reduced_A.cache(False)
        if program.reduced_A.mapping_nonzero is not None:
            raise ValueError('ConicForm expects no explicit zeros kept in A')
        indices, indptr, shape = program.reduced_A.problem_data_index
        self._size = int(program.total_param_size) + 1
        self._column = int(program.param_id_to_col[parameter.id])
        self._constant = int(program.param_id_to_col[CONSTANT_ID])
        self._length = int(parameter.size)
        self._tensor = program.reduced_A.reduced_mat
        self._cost = program.q.tocsr()
        self._rows, variables = int(shape[0]), int(shape[1]) - 1
        # Columns of the CSC data in order: the variables', then the offset's (b).
        self._split = int(indptr[-2])
        self._a_indices, self._a_indptr = indices[:self._split].copy(), indptr[:-1].copy()
        self._b_rows = indices[self._split:].copy()
        self._a_shape = (self._rows, variables)
        # One CSC array whose values are overwritten for every solve (Clarabel copies them).
        self._matrix = sp.csc_array((np.zeros(self._split), self._a_indices, self._a_indptr),
                                    shape=self._a_shape)
        self._quadratic = sp.triu(sp.csc_array((variables, variables))).tocsc()
        self._cones = dims_to_solver_cones(program.cone_dims)
        self._offsets = dict(program.var_id_to_col)

    def data(self, values: np.ndarray) -> tuple[np.ndarray, float, sp.csc_array, np.ndarray]:
        """
        Return ``(q, d, A, b)`` for the parameter ``values``, as cvxpy passes them.

        ``A`` is this form's own array, overwritten by the next call.
        """
        vector = np.zeros(self._size)
        vector[self._column:self._column + self._length] = values
        vector[self._constant] = 1
        flat = _matvec(self._tensor, vector)
        # cvxpy negates A after slicing it from the CSC array (ConicSolver.apply).
        np.negative(flat[:self._split], out=self._matrix.data)
        offset = np.zeros(self._rows)
        offset[self._b_rows] = flat[self._split:]
        cost = _matvec(self._cost, vector)
        return cost[:-1], float(cost[-1]), self._matrix, offset

    def solve(self, values: np.ndarray) -> tuple[str, Optional[np.ndarray], float]:
        """Return Clarabel's status, its primal solution and cvxpy's objective value."""
        cost, constant, matrix, offset = self.data(values)
        solution = clarabel.DefaultSolver(self._quadratic, cost, matrix, offset, self._cones,
                                          _settings()).solve()
        status = str(solution.status)
        if status != _SOLVED:
            return status, None, float('nan')
        return status, np.asarray(solution.x), float(solution.obj_val + constant)

    def load(self, variables: Sequence[cp.Variable], solution: np.ndarray) -> None:
        """Store the solution's values in scalar ``variables``, as cvxpy would."""
        for variable in variables:
            column = self._offsets[variable.id]
            variable.save_value(np.asarray(solution[column:column + variable.size]).reshape(
                variable.shape, order='F'))


class StackedProblem:
    """
    A DPP conflict-set problem with one parameter vector, plus its distance problem.

    ``problem`` is the stacked min/max SOCP; ``distance`` (same parameters, always
    feasible) minimises ``||gap||`` over the same variables. When Clarabel fails or is
    inaccurate on ``problem`` (near-tangent sets), :meth:`run` decides with ``distance``:
    farther than the threshold means no conflict; otherwise ``problem`` is re-solved with
    the threshold raised to ``distance + RESCUE_SLACK`` so that the set has an interior
    (when the set has one already and Clarabel still fails, to ``threshold +
    RESCUE_SLACK``).
    Subclasses build both problems, then call :meth:`_compile`; after a successful
    :meth:`run` the variables of ``problem`` hold the solution on either solver path (on
    the direct path, those of :meth:`loaded_variables`).
    """

    RADIUS = 0      # index of the threshold in the parameter vector (set by subclasses)

    def __init__(self, size: int) -> None:
        self.values = cp.Parameter(size)
        self.problem: cp.Problem
        self.distance: cp.Problem
        self._forms: Optional[tuple[ConicForm, ConicForm]] = None
        self._variables: list[cp.Variable] = []
        self._direct_unavailable = False

    def _build_distance(self, gap: cp.Expression, bounds: list[cp.Constraint]) -> None:
        level = cp.Variable()
        self.distance = cp.Problem(cp.Minimize(level), bounds + [cp.norm(gap, 2) <= level])
        assert self.distance.is_dpp()

    def _conic_forms(self) -> Optional[tuple[ConicForm, ConicForm]]:
        """
        Compile ``problem`` and ``distance`` once for the direct path (on first use).

        None if this cvxpy's compiled form is not the one :class:`ConicForm` knows (other
        internals in another cvxpy version): the direct path then solves through cvxpy,
        the same answers, and says so once in a warning.
        """
        if self._forms is None and not self._direct_unavailable:
            probe = np.ones(self.values.size)
            try:
                self._forms = (ConicForm(self.problem, self.values, probe),
                               ConicForm(self.distance, self.values, probe))
            except (AttributeError, KeyError, TypeError, ValueError) as error:
                self._direct_unavailable = True
                warnings.warn(f'forbidden windows: the direct SOCP path is not available with '
                              f'cvxpy {cp.__version__} ({error}); solving through cvxpy',
                              RuntimeWarning, stacklevel=2)
            self._variables = self.loaded_variables()
        return self._forms

    def loaded_variables(self) -> list[cp.Variable]:
        """
        Return the variables of ``problem`` whose values :meth:`run` stores (the direct path).

        All of them by default; a subclass that reads only some returns those (the values
        are the same, fewer are copied).
        """
        return self.problem.variables()

    def run(self, values: np.ndarray, solver: Optional[str] = None) -> bool:
        """
        Solve for ``values``; True if the conflict set is non-empty (solution loaded).

        ``solver``: ``'direct'`` (:class:`ConicForm`) or ``'cvxpy'``; None takes the
        default of :func:`windows_solver`. Both paths give the same bits.
        """
        if check_solver(solver) == 'cvxpy':
            return self._run(values, self._solve_cvxpy)
        return self._run(values, self._solve_direct)

    def _run(self, values: np.ndarray,
             solve: Callable[[np.ndarray, bool], tuple[Optional[bool], float]]) -> bool:
        status, _ = solve(values, False)
        if status is not None:
            return status
        found, closest = solve(values, True)
        if not found:
            raise RuntimeError('forbidden-window distance problem failed')
        radius = float(values[self.RADIUS])
        if closest > radius + RESCUE_SLACK:
            return False
        widened = values.copy()
        widened[self.RADIUS] = max(radius, closest + RESCUE_SLACK)
        status, _ = solve(widened, False)
        if status is None and widened[self.RADIUS] == radius:
            # The set has an interior and Clarabel still stalls on it (AlmostSolved: seen
            # with a stationary piece, whose fraction is free and costs nothing): once more
            # with the threshold RESCUE_SLACK larger, which can only forbid more.
            widened[self.RADIUS] = radius + RESCUE_SLACK
            status, _ = solve(widened, False)
        if status is None:
            raise RuntimeError('forbidden-window SOCP failed even with a widened threshold')
        return status

    def _solve_cvxpy(self, values: np.ndarray, distance: bool) -> tuple[Optional[bool], float]:
        """Solve by the reference path, ``problem.solve`` (:func:`_solve`): status, value."""
        self.values.value = values
        problem = self.distance if distance else self.problem
        status = _solve(problem)
        return status, float(problem.value) if status else float('nan')

    def _solve_direct(self, values: np.ndarray, distance: bool) -> tuple[Optional[bool], float]:
        """Solve by the direct path (:class:`ConicForm`): the same status, solution, value."""
        forms = self._conic_forms()
        if forms is None:
            return self._solve_cvxpy(values, distance)
        form = forms[1 if distance else 0]
        status, solution, value = form.solve(values)
        if status == _INFEASIBLE:
            return False, float('nan')
        if solution is None:
            return None, float('nan')
        if not distance:
            form.load(self._variables, solution)
        return True, value


class _PairProblem(StackedProblem):
    """
    Min and max of ``cost_alpha alpha + cost_beta beta`` over a piece pair's conflict set.

    The exact method (paper-notes 3) in DPP form. One parameter vector holds the relative
    start ``start_i - start_j`` (2), the displacements ``end_i - start_i`` and
    ``end_j - start_j`` (2 + 2), the shape roots L_i and L_j (4 + 4, row-major), the
    threshold (1) and the two costs (2). The conflict constraint is eqs. 24-26 with the
    exact shapes and the corrected (26).

    The two SOCPs (min and max) are stacked into one problem with two independent copies
    of the variables, the objective being ``cost(copy 1) - cost(copy 2)``: it is separable,
    so its optimum is the minimum in copy 1 and the maximum in copy 2, and both sets are
    empty together. One solver call instead of two halves the modelling-layer overhead.
    """

    RADIUS = 14

    def __init__(self) -> None:
        super().__init__(17)
        p = self.values
        offset, dir_i, dir_j = p[0:2], p[2:4], p[4:6]
        root_i = cp.reshape(p[6:10], (2, 2), order='C')
        root_j = cp.reshape(p[10:14], (2, 2), order='C')
        radius, cost_alpha, cost_beta = p[14], p[15], p[16]
        self.alphas = [cp.Variable(), cp.Variable(), cp.Variable()]
        self.betas = [cp.Variable(), cp.Variable(), cp.Variable()]
        gaps, bounds = [], []
        for alpha, beta in zip(self.alphas, self.betas):
            u_i, u_j = cp.Variable(2), cp.Variable(2)
            gaps.append(offset + alpha * dir_i - beta * dir_j + root_i @ u_i - root_j @ u_j)
            bounds.append([alpha >= 0, alpha <= 1, beta >= 0, beta <= 1,
                           cp.norm(u_i, 2) <= 1, cp.norm(u_j, 2) <= 1])
        cost = [cost_alpha * a + cost_beta * b for a, b in zip(self.alphas, self.betas)]
        self.problem = cp.Problem(
            cp.Minimize(cost[0] - cost[1]),
            bounds[0] + bounds[1] + [cp.norm(gaps[0], 2) <= radius,
                                     cp.norm(gaps[1], 2) <= radius])
        assert self.problem.is_dpp()
        self._build_distance(gaps[2], bounds[2])

    def loaded_variables(self) -> list[cp.Variable]:
        """Return the fractions :meth:`extremes` reads: alpha and beta of both copies."""
        return [self.alphas[0], self.betas[0], self.alphas[1], self.betas[1]]

    def extremes(self, piece_i: PreparedPiece, piece_j: PreparedPiece, radius: float,
                 cost_alpha: float, cost_beta: float, solver: Optional[str] = None
                 ) -> Optional[tuple[tuple[float, float], tuple[float, float]]]:
        """
        Return ((alpha, beta) at the min, (alpha, beta) at the max), None if no conflict.

        An unbounded (stationary) piece sits at its start: its displacement is zero.
        ``solver`` as in :meth:`StackedProblem.run`.
        """
        values = np.concatenate([piece_i.start - piece_j.start, piece_i.displacement,
                                 piece_j.displacement, piece_i.root.ravel(),
                                 piece_j.root.ravel(), [radius, cost_alpha, cost_beta]])
        if not self.run(values, solver):
            return None
        return ((unit_fraction(self.alphas[0].value), unit_fraction(self.betas[0].value)),
                (unit_fraction(self.alphas[1].value), unit_fraction(self.betas[1].value)))


@functools.cache
def _pair_problem() -> _PairProblem:
    """Return the process's :class:`_PairProblem`, built on first use (one per process)."""
    return _PairProblem()


def _solve(problem: cp.Problem) -> Optional[bool]:
    """
    Solve with Clarabel: True if optimal, False if infeasible, None if unreliable.

    ``warm_start=False``: cvxpy would otherwise reuse the previous Clarabel solver object
    through ``update``, which makes the last digits depend on the order of the solves (and
    so differ between ``jobs = 1`` and ``jobs > 1``). Solver failures and inaccurate
    statuses return None (the caller's rescue path decides).
    """
    try:
        problem.solve(solver=cp.CLARABEL, warm_start=False)
    except cp.error.SolverError:
        return None
    if problem.status == cp.OPTIMAL:
        return True
    if problem.status == cp.INFEASIBLE:
        return False
    return None


def unit_fraction(value: object) -> float:
    """Clip a solver's alpha or beta to [0, 1] (it may overshoot by the tolerance)."""
    return min(max(float(np.asarray(value)), 0.0), 1.0)


def piece_pair_window(piece_i: TubePiece, piece_j: TubePiece, safety_distance: float,
                      solver: Optional[str] = None) -> Optional[Interval]:
    """
    Exact forbidden interval of ``Delta = start_j - start_i`` for one piece pair.

    Replaces the alpha grid of eqs. 20-31 and the timing (34)-(35) by two SOCPs over the
    convex conflict set (docs/windows.md, paper-notes 3): min and max of ``t_i - t_j``.
    Returns the open interval ``(min, max)`` or None when the pieces never conflict. No
    pre-check is applied here (:func:`~skidsync_ros.core.offline.windows.fleet.pair_windows`
    applies it).

    Dwell pieces with an infinite time bound do not move, so their time is free within its
    bound and only the other piece's time matters:

    - one unbounded (stationary) piece, say i, and a bounded piece j: the SOCPs give the
      range ``[tj_lo, tj_hi]`` of j's conflicting times (alpha irrelevant, its cost 0), and
      the window is ``(t_start_i - tj_hi, t_end_i - tj_lo)``, half-infinite;
    - two unbounded pieces: a static distance check (costs 0, a feasibility problem); the
      window is ``(t_start_i - t_end_j, t_end_i - t_start_j)``.

    A dwell piece with finite times (start == end) needs no special case. ``solver``:
    ``'direct'`` or ``'cvxpy'`` (:data:`SOLVERS`; None: the default of
    :func:`windows_solver`), the same window to the bit.
    """
    return exact_window(prepare_piece(piece_i), prepare_piece(piece_j), safety_distance,
                        solver)


def exact_window(piece_i: PreparedPiece, piece_j: PreparedPiece, safety_distance: float,
                 solver: Optional[str] = None) -> Optional[Interval]:
    """:func:`piece_pair_window` on prepared pieces."""
    radius = conflict_threshold(piece_i, piece_j, safety_distance)
    problem = _pair_problem()
    solver = check_solver(solver)

    def extremes(cost_alpha: float, cost_beta: float) -> Optional[tuple[float, float]]:
        found = problem.extremes(piece_i, piece_j, radius, cost_alpha, cost_beta, solver)
        if found is None:
            return None
        (alpha_lo, beta_lo), (alpha_hi, beta_hi) = found
        return (alpha_lo * cost_alpha + beta_lo * cost_beta,
                alpha_hi * cost_alpha + beta_hi * cost_beta)

    return window_of_times(piece_i, piece_j, extremes)
