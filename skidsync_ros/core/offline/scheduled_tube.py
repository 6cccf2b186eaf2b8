"""
Forms of a tube certificate for the nonlinear sampled plant (issue 10), and their verdicts.

The tube LMIs of :mod:`skidsync_ros.core.offline.tube` (paper eqs. 9-15) certify the
linearised error model of eq. 8. :func:`skidsync_ros.core.common.model.nonlinear_terms`
writes what eq. 8 drops as quasi-LPV blocks and disturbances whose coefficients hold
while the signals stay within bounds (:class:`~skidsync_ros.core.common.model.SignalBounds`:
the largest ``|dv|``, ``|dw|`` of any command in the channel and ``|e_theta|``). This
module tries the forms listed in issue 10 and returns verdicts, not only tubes:

- **self-consistent caps** (forms (c) and (d)): the bounds are not read off a tube and
  iterated; they are imposed as constraints of the same LMI problem on the level being
  certified (:func:`capped_synthesizer`): ``|(K xi)_v| <= speed``, ``|(K xi)_w| <= yaw``
  (the input-box LMI), every stored command of xi capped likewise plus the noise command
  (``level_cap Q_jj <= (cap + noise)^2``, so the certified set holds no history that
  breaks the bound: the adversarial verifier searches the whole level set, history
  included) and ``|e_theta| <= heading``. The bounds handed to ``nonlinear_terms`` are
  the caps themselves, so a feasible solution is self-consistent by construction;
- **a gain scheduled on the applied speed** (form (a)), in an idealised version that
  any implementable scheduling is a restriction of (:func:`scheduled_relaxation`), with
  optionally one Q per grid speed (form (b), necessary conditions only);
- every problem is solved as a margin problem (:class:`MarginSynthesizer`), which
  returns a verdict where Clarabel fails numerically on the problem of ``tube.py``.

What was found (docs/paper-deviations.md, "Nonlinear certificate: forms tried (session
5)"): at zero slip the linear capped LMIs are feasible, the same LMIs with the nonlinear
terms are not for any caps or lambda tried; the idealised scheduled gain (applied speed
``vD -+ 0.1`` m/s known exactly, common Q, remainders in) is feasible at caps 25 deg,
0.1 m/s, 0.5 rad/s and lambda 0.98, and fails at tighter caps, where a Q per grid speed
(form (b)) helps only while the speed stays frozen. The idealisation is not a
certificate (the tracker does not know which command is applied), so no form here
certifies the nonlinear plant and nothing here is wired into the synthesis.

Departure from the shipped tube: the departure is consistent with the delay. With the
stop commands (``du = -vD``) in the history at the start, ``|dv| = vD`` is in the
certified set and the coupling ``ey' = v sinc(e_theta) e_theta`` may vanish for a whole
period. The tracker would send the feed-forward ``[vD, 0]`` for ``Nbar`` periods before
its reference starts (half a delay range later), so the first closed-loop history holds
zero deviations and the error lies in the box of :func:`delay_consistent_departure`. That
is a change of the tracker and of the windows (widened by the earliness) that this module
does not make.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import time
from typing import Callable, Optional, Sequence

import numpy as np

import cvxpy as cp

from skidsync_ros.core.common.model import (AugmentedErrorModel, DisturbanceGroup,
                                            SignalBounds, slip_vertex_models,
                                            with_nonlinear_terms)
from skidsync_ros.core.offline.lmi import Certificate, inverse_root
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.offline import tube as tube_module
from skidsync_ros.core.offline.tube import Tube

Progress = Callable[[str], None]


@dataclass(frozen=True)
class SignalCaps:
    """
    Caps on the feedback over the certified level (form (c) of issue 10).

    Attributes
    ----------
    heading
        largest ``|e_theta|`` on the level cap, rad.
    speed
        largest ``|(K xi)_v|`` on the level cap (noise excluded), m/s.
    yaw
        largest ``|(K xi)_w|`` on the level cap (noise excluded), rad/s.

    """

    heading: float
    speed: float
    yaw: float

    def signal_bounds(self, noise: Sequence[float]) -> SignalBounds:
        """Return the bounds of every command in the channel: the caps plus the noise command."""
        return SignalBounds(speed_deviation=self.speed + float(noise[0]),
                            yaw_deviation=self.yaw + float(noise[1]), heading=self.heading)


def delay_consistent_departure(model: AugmentedErrorModel, initial_error: Sequence[float],
                               slip_band: float) -> list[np.ndarray]:
    """
    Vertices of the error box at the first closed-loop step of a delay-consistent start.

    The tracker sends the feed-forward ``[vD, 0]`` for ``Nbar`` periods before its
    reference starts moving, half a delay range later; whichever order the identical go
    commands arrive in, the robot has moved at most ``(1 + beta) vD Nbar Ts`` and at least
    ``(1 - beta)`` of the same when the reference starts, so (exact kinematics)
    ``|ex| <= ex0 + vD Nbar Ts / 2 + beta vD Nbar Ts``,
    ``|e_theta| <= theta0 + 2 beta vD / G Nbar Ts`` (eq. 5, differential slip) and
    ``|ey| <= ey0 + vD (1 + beta) sin(theta) Nbar Ts``; the history is zero.
    """
    speed, gauge = model.speed, model.track_gauge
    span = model.delay_steps * model.sampling_time
    ex = initial_error[0] + speed * span / 2.0 + slip_band * speed * span
    theta = initial_error[2] + 2.0 * slip_band * speed / gauge * span
    ey = initial_error[1] + speed * (1.0 + slip_band) * math.sin(theta) * span
    vertices = []
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            for st in (1.0, -1.0):
                xi = np.zeros(model.state_dim)
                xi[:3] = [sx * ex, sy * ey, st * theta]
                vertices.append(xi)
    return vertices


def playback_model(model: AugmentedErrorModel) -> AugmentedErrorModel:
    """
    Return the model with a constant delay: each command applied ``tau_max`` after it was sent.

    A playback buffer on the robot (each command stamped when sent and applied exactly
    ``Nbar Ts = tau_max`` later; a network delay ``<= tau_max`` always arrives in time) turns
    the paper's random delay in ``[0, tau_max]`` into a known one: over period k the
    applied command is ``u_{k-Nbar}`` for the whole period. So ``xi+`` gets
    ``F(Ts) S u_{k-Nbar}`` (the telescoped nominal part of :func:`build_error_model` plus
    its ``F(h_c) S u_k``, for the corner's slip map S), none of the delay blocks, and,
    since one command is held over the period, no within-period slip-variation blocks on
    ex and e_theta (the mean slip over the period is what a corner model stands for; the
    ey part, a disturbance, stays). A norm-bounded slip block (``slip_r``, ``slip_l``)
    keeps only its part on ``u_{k-Nbar}``. The odometry-noise command enters with the sent
    command, which now reaches the error only through the history. Research (issue 10):
    neither the tracker nor the simulator has such a buffer.
    """
    n, nbar = model.state_dim, model.delay_steps
    if nbar == 0:
        return model
    last = slice(3 + 2 * (nbar - 1), n)
    phi = model.phi_xi.copy()
    b_xi = model.b_xi.copy()
    phi[:3, last] = phi[:3, last] + b_xi[:3]
    b_xi[:3] = 0.0
    blocks = []
    for block in model.blocks:
        if block.name.startswith(('delay_', 'slip_variation_')):
            continue
        if block.name in ('slip_r', 'slip_l'):
            block = replace(block, b_p=block.b_p[:, :2], c_xi=block.c_xi[:2],
                            c_u=np.zeros((2, 2)))
        blocks.append(block)
    groups = tuple(replace(group, h=b_xi[:, [group.input_channel]])
                   if group.input_channel >= 0 else group for group in model.disturbances)
    return replace(model, phi_xi=phi, b_xi=b_xi, blocks=tuple(blocks), disturbances=groups)


def playback_departure(model: AugmentedErrorModel,
                       initial_error: Sequence[float]) -> list[np.ndarray]:
    """
    Return the departure box's vertices with a playback buffer: the initial error box itself.

    The tracker sends the feed-forward ``[vD, 0]`` from ``tau_max`` before the granted
    start; the buffer applies the first of them exactly at the start, when the reference
    starts moving, so the history holds zero deviations and the error is the initial one.
    (Its mirror images give the same level: ``initial_corner_states`` keeps one of each pair.)
    """
    return tube_module.initial_corner_states(model, initial_error)


def ellipsoid_signal_bounds(tube: Tube, level: float) -> SignalBounds:
    """
    Exact bounds of the signals over ``{xi' P xi <= level}`` (not the caps: a check).

    ``|(K xi)_j| <= sqrt(c K_j Q K_j')`` plus the noise command bound for the current
    command, ``sqrt(c Q_ii)`` for every stored command component and for ``e_theta``; the
    speed and yaw bounds are the larger of the current and the stored ones.
    """
    q = tube.q_matrix
    c = float(level)
    spread = tube.gain @ q @ tube.gain.T
    noise = tube.model.input_noise
    speed = math.sqrt(c * spread[0, 0]) + noise[0]
    yaw = math.sqrt(c * spread[1, 1]) + noise[1]
    for lag in range(1, tube.model.delay_steps + 1):
        index = tube.model.history_index(lag)
        speed = max(speed, math.sqrt(c * q[index.start, index.start]))
        yaw = max(yaw, math.sqrt(c * q[index.start + 1, index.start + 1]))
    return SignalBounds(speed_deviation=speed, yaw_deviation=yaw,
                        heading=math.sqrt(c * q[2, 2]))


def with_slip_band(scenario: Scenario, slip_band: float) -> Scenario:
    """Return the scenario with another slip band (the certificate's only scenario change)."""
    return replace(scenario, control=replace(scenario.control, slip_band=float(slip_band)))


def fold_excursions(model: AugmentedErrorModel) -> AugmentedErrorModel:
    """
    Fold the small position disturbances into one disc (better conditioned, sound).

    ``nonlinear_excursion_x`` and ``_y`` (``|w| <= 1`` each, on ex and ey) and the
    ``reference_blend`` disc are replaced by one disc on (ex, ey) whose radius is the
    blend's plus the length of the excursion box's half-diagonal: the Minkowski sum of a
    disc and a box lies in that disc. Clarabel fails numerically (``NumericalError``) with
    the three separate tiny groups; with one it returns a verdict.
    """
    groups = {group.name: group for group in model.disturbances}
    names = ('nonlinear_excursion_x', 'nonlinear_excursion_y', 'reference_blend')
    if not any(name in groups for name in names):
        return model
    n = model.state_dim
    excursion = [0.0, 0.0]
    for axis, name in enumerate(names[:2]):
        if name in groups:
            excursion[axis] = float(np.abs(groups[name].h[axis]).max()
                                    / math.sqrt(groups[name].m[0, 0]))
    blend = 0.0
    if 'reference_blend' in groups:
        blend = 1.0 / math.sqrt(float(groups['reference_blend'].m[0, 0]))
    radius = blend + math.hypot(*excursion)
    disc = np.zeros((n, 2))
    disc[:2] = np.eye(2)
    kept = tuple(group for group in model.disturbances if group.name not in names)
    folded = DisturbanceGroup('position_disc', disc, np.eye(2) / radius ** 2)
    return replace(model, disturbances=kept + (folded,))


def capped_synthesizer(scenario: Scenario, caps: SignalCaps, level_cap: float,
                       noise: Sequence[float], nonlinear: bool = True,
                       objective: str = 'margin',
                       fixed_gain: Optional[np.ndarray] = None,
                       playback: bool = False) -> 'MarginSynthesizer':
    """
    Build the tube LMIs with the caps as constraints and (``nonlinear``) the nonlinear terms.

    The error box is Table I's for ``ex``, ``ey`` and ``min(Table I, heading cap)`` for
    ``e_theta``; the stored commands get the caps plus ``noise`` (module docstring).
    ``playback``: the delay made constant (:func:`playback_model`,
    :func:`playback_departure`).
    """
    noise = (float(noise[0]), float(noise[1]))
    model = tube_module.scenario_model(scenario, noise)
    models = tube_module.scenario_lmi_models(scenario, noise)
    if nonlinear:
        models = tuple(fold_excursions(m) for m in
                       with_nonlinear_terms(models, caps.signal_bounds(noise)))
    if playback:
        model = playback_model(model)
        models = tuple(playback_model(m) for m in models)
    limits = scenario.limits.error_box
    box = [limits[0], limits[1], min(limits[2], caps.heading)]
    for _ in range(model.delay_steps):
        box += [caps.speed + noise[0], caps.yaw + noise[1]]
    table_inputs = tube_module._input_box(scenario)
    inputs = [min(table_inputs[0], caps.speed), min(table_inputs[1], caps.yaw)]
    departure = (playback_departure(model, scenario.initial_error) if playback else
                 delay_consistent_departure(model, scenario.initial_error,
                                            scenario.control.slip_band))
    return MarginSynthesizer(
        model, box, inputs, tube_module.initial_corner_states(model, scenario.initial_error),
        level_cap, departure, models, objective, fixed_gain)


@dataclass(frozen=True)
class CappedResult:
    """
    The outcome of :func:`certify_capped`.

    Attributes
    ----------
    tube
        the best tube over the lambdas (smallest trace of the xy shadow), or None.
    statuses
        the solver status for each lambda tried, in order.
    lambdas
        the lambdas tried.
    noise
        the odometry-noise command bound assumed (covers the tube's K when feasible).
    seconds
        wall time of the solves.
    margins
        the smallest ``s`` of ``lam + sum mu <= 1 + s`` per lambda (None: solver failed).

    """

    tube: Optional[Tube]
    statuses: tuple[str, ...]
    lambdas: tuple[float, ...]
    noise: tuple[float, float]
    seconds: float
    margins: tuple[Optional[float], ...] = ()


def certify_capped(scenario: Scenario, caps: SignalCaps, level_cap: float,
                   lambdas: Optional[Sequence[float]] = None, nonlinear: bool = True,
                   noise: Sequence[float] = (0.002, 0.01), noise_rounds: int = 4,
                   progress: Optional[Progress] = None) -> CappedResult:
    """
    Solve the capped LMIs for each lambda; enlarge the noise bound until the K covers it.

    Each lambda is first solved for the margin (:class:`MarginSynthesizer`); where the
    margin is <= 0 the problem is solved again for the tube's objective (the trace of the
    xy shadow). The odometry noise reaches the plant as the command disturbance ``K N n``
    whose bound depends on K (:func:`skidsync_ros.core.offline.tube.noise_input_bound`);
    when the chosen tube's K needs more than ``noise``, the solve is repeated with 1.15
    times what it needs.
    """
    say = progress or (lambda message: None)
    grid = tuple(float(lam) for lam in (lambdas or scenario.tube.lambda_grid))
    assumed = (float(noise[0]), float(noise[1]))
    control = scenario.control
    started = time.monotonic()
    statuses: list[str] = []
    margins: list[Optional[float]] = []
    for _ in range(noise_rounds):
        probe = capped_synthesizer(scenario, caps, level_cap, assumed, nonlinear, 'margin')
        found, statuses, margins = [], [], []
        for lam in grid:
            status, margin, tube = probe.solve(lam)
            if margin is not None and margin <= 0.0:
                shaped = capped_synthesizer(scenario, caps, level_cap, assumed, nonlinear,
                                            'trace')
                status_trace, _, tube_trace = shaped.solve(lam)
                if tube_trace is not None:
                    tube, status = tube_trace, status_trace
            statuses.append(status)
            margins.append(margin)
            say(f'capped tube, slip {control.slip_band:.3f}, lambda {lam:.3f}: {status}, '
                f'margin {margin}')
            if tube is not None:
                found.append(tube)
        if not found:
            return CappedResult(None, tuple(statuses), grid, assumed,
                                time.monotonic() - started, tuple(margins))
        best = min(found, key=lambda candidate: candidate.objective)
        needed = tube_module.noise_input_bound(best.gain, control.noise_xy,
                                               control.noise_theta)
        if all(n <= a + 1e-12 for n, a in zip(needed, assumed)):
            return CappedResult(best, tuple(statuses), grid, assumed,
                                time.monotonic() - started, tuple(margins))
        assumed = tuple(1.15 * max(n, a) for n, a in zip(needed, assumed))  # type: ignore
    return CappedResult(None, tuple(statuses) + ('noise bound did not settle',), grid,
                        assumed, time.monotonic() - started, tuple(margins))


def _sym(matrix: cp.Expression) -> cp.Expression:
    return 0.5 * (matrix + matrix.T)


class MarginSynthesizer:
    """
    The tube LMIs of :class:`~skidsync_ros.core.offline.tube.TubeSynthesizer`, with a margin.

    The same conditions (one S-procedure LMI per model with its own multipliers, shared
    Q and Y, ``lam + sum_g mu_g <= 1``, boxes on the level cap, initial and departure
    states), except that each invariance matrix is required to be ``>= -t I`` with a free
    ``t >= -1``, which is minimised (``objective='margin'``). That problem is strictly
    feasible whenever the boxes are, so the solver returns a verdict instead of failing:
    Clarabel stops with ``NumericalError`` on the original problem once the nonlinear
    blocks are in it (at slip 0 and caps 20 deg, 0.1 m/s, 0.3 rad/s, for every lambda
    tried), which is why the earlier probe's "infeasible" was a solver failure, not a
    verdict. ``t* < 0``: a tube whose every invariance matrix has the smallest eigenvalue
    ``-t*`` (checked by :func:`skidsync_ros.core.offline.lmi.lmi_certificate`);
    ``t* > 0``: no Q, Y and multipliers satisfy the LMIs (up to the solver's accuracy,
    1e-8). ``objective='trace'`` keeps ``t <= 0`` and minimises the tube's objective.
    """

    def __init__(self, model: AugmentedErrorModel, error_box: Sequence[float],
                 input_box: Sequence[float], initial_states: Sequence[np.ndarray],
                 level_max: float, departure_states: Sequence[np.ndarray],
                 lmi_models: Sequence[AugmentedErrorModel], objective: str = 'margin',
                 fixed_gain: Optional[np.ndarray] = None,
                 gain_of_model: Optional[Sequence[int]] = None,
                 shape_of_model: Optional[Sequence[tuple[int, int]]] = None) -> None:
        """
        Build the problem (lambda is a Parameter).

        ``fixed_gain``: K given, ``Y = K Q``. ``gain_of_model``: for a gain scheduled on a
        parameter (form (a) of issue 10), the index of the vertex gain ``Y_i = K_i Q`` each
        LMI model uses (default: one gain for all); the input box holds for every ``K_i``.
        ``shape_of_model``: for a parameter-dependent Lyapunov function (form (b)), the
        indices ``(i, j)`` of the shapes ``Q_i`` (now) and ``Q_j`` (next period) of each
        LMI model: ``V = xi' Q_i^-1 xi`` at the parameter's vertex i must contract into
        ``xi' Q_j^-1 xi`` (default: one Q). Then ``Y_g = K_g Q_i`` with g the model's
        gain, so a gain index must always be used with the same shape; the boxes, the
        initial and the departure states hold for every ``Q_i``.
        """
        self.model = model
        self.lmi_models = tuple(lmi_models)
        self.level_max = float(level_max)
        n = model.state_dim
        self.lam = cp.Parameter(nonneg=True, value=0.95)
        groups = tuple(gain_of_model) if gain_of_model is not None else (0,) * len(lmi_models)
        shapes = (tuple(shape_of_model) if shape_of_model is not None
                  else ((0, 0),) * len(lmi_models))
        self.qs = [cp.Variable((n, n), symmetric=True)
                   for _ in range(1 + max(max(pair) for pair in shapes))]
        self.q = self.qs[0]
        shape_of_gain = {group: now for group, (now, _) in zip(groups, shapes)}
        if len(shape_of_gain) != len(set(groups)) or any(
                shape_of_gain[group] != now for group, (now, _) in zip(groups, shapes)):
            raise ValueError('every gain must be used with one shape')
        self.ys = [cp.Variable((2, n)) if fixed_gain is None
                   else np.asarray(fixed_gain, dtype=float) @ self.qs[shape_of_gain[group]]
                   for group in range(max(groups) + 1)]
        self.y = self.ys[0]
        self.gain_of_model = groups
        self.shape_of_model = shapes
        self.margin = cp.Variable()
        self.mus: list[list[cp.Variable]] = []
        self.scalings: list[list[cp.Variable]] = []
        constraints = [q >> 1e-9 * np.eye(n) for q in self.qs]
        for lmi_model, group, (now, later) in zip(self.lmi_models, groups, shapes):
            constraints += self._invariance(lmi_model, self.ys[group], self.qs[now],
                                            self.qs[later])
        for q in self.qs:
            constraints += self._set_constraints(q, shape_of_gain, error_box, input_box,
                                                 initial_states, departure_states)
        if objective == 'margin':
            # Bounded below so that the problem has a finite optimum.
            constraints.append(self.margin >= -1.0)
            goal = cp.Minimize(self.margin)
        else:
            constraints.append(self.margin <= 0.0)
            goal = cp.Minimize(sum(cp.trace(q[:2, :2]) for q in self.qs))
        self.problem = cp.Problem(goal, constraints)

    def _set_constraints(self, q: cp.Variable, shape_of_gain: dict[int, int],
                         error_box: Sequence[float], input_box: Sequence[float],
                         initial_states: Sequence[np.ndarray],
                         departure_states: Sequence[np.ndarray]) -> list[cp.Constraint]:
        """Return the boxes, initial and departure states on one shape (module docstring)."""
        index = next(i for i, candidate in enumerate(self.qs) if candidate is q)
        ys = [y for group, y in enumerate(self.ys) if shape_of_gain.get(group) == index]
        constraints: list[cp.Constraint] = []
        for axis, bound in enumerate(error_box):
            constraints.append(self.level_max * q[axis, axis] <= bound ** 2)
        for y in ys:
            for row, bound in enumerate(input_box):
                constraints.append(_sym(cp.bmat([[np.array([[bound ** 2 / self.level_max]]),
                                                  y[row:row + 1, :]],
                                                 [y[row:row + 1, :].T, q]])) >> 0)
        for xi0 in initial_states:
            column = np.asarray(xi0, dtype=float).reshape(-1, 1)
            constraints.append(_sym(cp.bmat([[np.ones((1, 1)), column.T],
                                             [column, q]])) >> 0)
        for xi0 in departure_states:
            column = np.asarray(xi0, dtype=float).reshape(-1, 1)
            cap = self.level_max * (1.0 - tube_module.DEPARTURE_MARGIN)
            constraints.append(_sym(cp.bmat([[cap * np.ones((1, 1)), column.T],
                                             [column, q]])) >> 0)
        return constraints

    def _invariance(self, model: AugmentedErrorModel, y: cp.Expression, q: cp.Variable,
                    q_next: cp.Variable) -> list[cp.Constraint]:
        n = model.state_dim
        mus = [cp.Variable(nonneg=True) for _ in model.disturbances]
        scalings = [cp.Variable((blk.c_xi.shape[0], blk.c_xi.shape[0]), PSD=True)
                    for blk in model.blocks]
        self.mus.append(mus)
        self.scalings.append(scalings)
        sizes = ([n] + [g.h.shape[1] for g in model.disturbances] + [n]
                 + [blk.c_xi.shape[0] for blk in model.blocks])
        grid: list[list[object]] = [[np.zeros((r, c)) for c in sizes] for r in sizes]
        nxt = 1 + len(model.disturbances)

        def put(row: int, col: int, value: object) -> None:
            grid[row][col] = value
            if row != col:
                grid[col][row] = value.T  # type: ignore[attr-defined]

        put(0, 0, self.lam * q)
        put(nxt, 0, model.phi_xi @ q + model.b_xi @ y)
        roots = [inverse_root(group.m) for group in model.disturbances]
        for index, (mu, group, root) in enumerate(zip(mus, model.disturbances, roots), 1):
            put(index, index, mu * np.eye(group.m.shape[0]))
            put(nxt, index, group.h @ root)
        spread: object = np.zeros((n, n))
        for index, (scaling, blk) in enumerate(zip(scalings, model.blocks), nxt + 1):
            put(index, 0, blk.c_xi @ q + blk.c_u @ y)
            for g_index, (group, root) in enumerate(zip(model.disturbances, roots), 1):
                if group.input_channel >= 0:
                    put(index, g_index, blk.c_u[:, [group.input_channel]] @ root)
            put(index, index, scaling)
            spread = spread + blk.b_p @ scaling @ blk.b_p.T
        put(nxt, nxt, q_next - spread)
        size = sum(sizes)
        return [_sym(cp.bmat(grid)) + self.margin * np.eye(size) >> 0,
                self.lam + sum(mus) <= 1.0]

    def vertex_certificates(
            self, lam: float) -> list[tuple[np.ndarray, np.ndarray, Certificate]]:
        """
        Return ``(K_g, P_i, certificate)`` per gain of the last solve, for a numerical check.

        Each certificate holds the LMI models of that gain and their multipliers, so
        :func:`skidsync_ros.core.offline.lmi.lmi_certificate` checks them with ``K_g`` and
        ``P_i = Q_i^-1`` (one shape per gain, common next shape only: the check of
        ``tube.lmi`` has one P).
        """
        out = []
        for group, y in enumerate(self.ys):
            members = [index for index, g in enumerate(self.gain_of_model) if g == group]
            now = self.shape_of_model[members[0]][0]
            if any(self.shape_of_model[index] != (now, now) for index in members):
                raise ValueError('the numerical check needs V_i -> V_i pairs only')
            q = np.asarray(self.qs[now].value)
            p = np.linalg.inv(0.5 * (q + q.T))
            certificate = Certificate(
                lmi_models=tuple(self.lmi_models[index] for index in members),
                disturbance_multipliers=tuple(tuple(float(mu.value) for mu in self.mus[index])
                                              for index in members),
                block_scalings=tuple(tuple(np.array(0.5 * (s.value + s.value.T))
                                           for s in self.scalings[index])
                                     for index in members),
                status=str(self.problem.status))
            out.append((np.asarray(y.value) @ p, 0.5 * (p + p.T), certificate))
        return out

    def solve(self, lam: float) -> tuple[str, Optional[float], Optional[Tube]]:
        """
        Solve for one lambda: ``(status, margin s*, tube)``; the tube only when s* <= 0.

        A margin problem whose solver fails returns ``(status, None, None)``.
        """
        self.lam.value = float(lam)
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            return 'solver_error', None, None
        status = str(self.problem.status)
        if self.q.value is None or status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return status, None, None
        margin = float(self.margin.value)
        q = 0.5 * (self.q.value + self.q.value.T)
        if margin > 0.0 or np.linalg.eigvalsh(q).min() <= 0.0:
            return status, margin, None
        p = np.linalg.inv(q)
        certificate = Certificate(
            lmi_models=self.lmi_models,
            disturbance_multipliers=tuple(tuple(float(mu.value) for mu in mus)
                                          for mus in self.mus),
            block_scalings=tuple(tuple(np.array(0.5 * (s.value + s.value.T)) for s in group)
                                 for group in self.scalings),
            status=status)
        tube = Tube(model=self.model, gain=np.asarray(self.y.value) @ p,
                    shape_matrix=0.5 * (p + p.T),
                    contraction=float(lam), level_max=self.level_max,
                    objective=float(np.trace(q[:2, :2])), certificate=certificate)
        return status, margin, tube


def scheduled_relaxation(scenario: Scenario, caps: SignalCaps, level_cap: float,
                         noise: Sequence[float] = (0.002, 0.01),
                         speed_spread: Optional[float] = None,
                         remainders: bool = True, vertices: int = 2,
                         lyapunov: str = 'common') -> MarginSynthesizer:
    """
    Build the LMIs of an *idealised* speed-scheduled gain (form (a) of issue 10), zero slip.

    Idealised: the tracker knows the speed ``v`` applied over the coming period exactly
    and it is constant within the period. Then the error dynamics linearised at ``v``
    (eq. 8 with ``vD`` replaced by ``v`` in the coupling ``ey' = v e_theta``) are affine in
    ``v``; with ``K(v)`` affine in ``v`` too (``B`` does not depend on ``v``), the LMIs at
    the two vertices ``v = vD -+ caps.speed``, each with its gain ``Y_i = K_i Q`` and a
    common Q, certify every ``v`` in between. Only the remainders that knowing ``v`` does
    not remove stay (:func:`~skidsync_ros.core.common.model.nonlinear_terms` with no speed
    deviation: ``v (cos e - 1)`` and ``v (sin e - e)``). Every implementable scheduling
    knows less (the delay hides which command is applied), so an infeasible relaxation
    rules the form out; a feasible one is only a reason to build the real one.
    ``speed_spread`` (default ``caps.speed``) sets the vertices ``vD -+ spread`` and
    ``remainders=False`` drops the remainders (both for cross-checks: with no spread and
    no remainders this is the linear capped problem).

    ``lyapunov`` (form (b)): ``'common'`` one Q; ``'switched'`` one ``Q_i`` per vertex of
    a grid of ``vertices`` speeds and the LMI for every pair (the speed may jump between
    any two grid speeds from one period to the next); ``'neighbours'`` the pairs at most
    one grid step apart (a rate bound of one step per period); ``'frozen'`` only the pairs
    ``(i, i)`` (each speed constant for ever: every grid speed on its own). The grid versions are
    necessary conditions for a parameter-dependent V over the interval (the grid speeds are
    admissible), not sufficient ones: a verdict of infeasibility rules the form out for
    that rate bound, feasibility does not certify between grid points.
    """
    if scenario.control.slip_band != 0.0:
        raise ValueError('the scheduled relaxation is written for zero slip')
    noise = (float(noise[0]), float(noise[1]))
    control, tube_cfg = scenario.control, scenario.tube
    inputs = tube_module._input_box(scenario)
    base = tube_module.scenario_model(scenario, noise)
    models, groups = [], []
    spread = caps.speed if speed_spread is None else float(speed_spread)
    speeds = scenario.nominal_speed + spread * np.linspace(-1.0, 1.0, max(2, int(vertices)))
    vertex_models = []
    for speed in speeds:
        vertex = slip_vertex_models(control.sampling_time, float(speed),
                                    scenario.geometry.track_gauge, control.max_delay, 0.0,
                                    noise, turn_rate=tube_cfg.max_turn_rate,
                                    input_bound_v=inputs[0], input_bound_w=inputs[1])
        residual = SignalBounds(speed_deviation=0.0, yaw_deviation=caps.yaw + noise[1],
                                heading=caps.heading)
        vertex_models.append([fold_excursions(model) for model in
                              (with_nonlinear_terms(vertex, residual) if remainders
                               else vertex)])
    count = len(speeds)
    if lyapunov == 'common':
        pairs = [(i, 0) for i in range(count)]
    elif lyapunov == 'switched':
        pairs = [(i, j) for i in range(count) for j in range(count)]
    elif lyapunov == 'neighbours':
        pairs = [(i, j) for i in range(count) for j in range(count) if abs(i - j) <= 1]
    elif lyapunov == 'frozen':
        pairs = [(i, i) for i in range(count)]
    else:
        raise ValueError('expected lyapunov common, switched, neighbours or frozen, got '
                         f'{lyapunov!r}')
    models, groups, shapes = [], [], []
    for i, j in pairs:
        for model in vertex_models[i]:
            models.append(model)
            groups.append(i)
            shapes.append((0, 0) if lyapunov == 'common' else (i, j))
    limits = scenario.limits.error_box
    box = [limits[0], limits[1], min(limits[2], caps.heading)]
    for _ in range(base.delay_steps):
        box += [caps.speed + noise[0], caps.yaw + noise[1]]
    return MarginSynthesizer(
        base, box, [min(inputs[0], caps.speed), min(inputs[1], caps.yaw)],
        tube_module.initial_corner_states(base, scenario.initial_error), level_cap,
        delay_consistent_departure(base, scenario.initial_error, 0.0), models, 'margin',
        gain_of_model=groups, shape_of_model=shapes)
