"""
The offline phase (paper Sect. III.A): tube, timed references, tube pieces, windows.

Pipeline for a scenario:

1. synthesise the robust controller and tube (:mod:`skidsync_ros.core.offline.tube`);
2. fillet every corner that turns more than the reference may turn in one period into
   an arc of chords (one control period each), followed with feed-forward yaw rate;
   a corner that does not fit between its segments is rejected with the robot, the
   waypoint, the angle and the admissible angle;
3. time each reference at vD (eq. 34, paper-notes 3) and bound the tube level along it
   (:func:`skidsync_ros.core.offline.tube.level_profile`);
4. cut the references into :class:`~skidsync_ros.core.common.trajectory.TubePiece` (constant
   level, chords of arcs merged while the heading spread is small), plus the dwell at
   the start before departure and at the goal after arrival;
5. search the tube's levels on the exact nonlinear plant
   (:mod:`skidsync_ros.core.offline.nonlinear_check`; refuse, warn or skip);
6. compute the forbidden windows of every robot pair (:mod:`skidsync_ros.core.offline.windows`)
   and their hulls, the matrices of eq. 36.

A mixed fleet (a scenario with ``robot_types``) runs steps 1 and 5 once per robot type, on
the type's one-type view (:meth:`skidsync_ros.core.io.scenario.Scenario.type_view`), and
steps 2-4 for each robot with its own type; step 6 keeps each pair apart by
``gamma_i + gamma_j`` instead of the paper's 2 gamma (eq. 33 for two footprints: their
enclosing circles are disjoint exactly then). The functions below that take a scenario
read one type's sections, so they are given a one-type view (a single-type scenario is
its own).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from skidsync_ros.core.io.delays import DelaysData, RobotTypeData, TubeData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.offline.nonlinear_check import adversarial_check, LevelResult
from skidsync_ros.core.io.scenario import MixedFleetError, Scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory, TubePiece, wrap_angle, world_shape
from skidsync_ros.core.common import model as model_module
from skidsync_ros.core.offline import lmi, tube as tube_module
from skidsync_ros.core.offline.tube import level_profile, scenario_model, synthesize_tube, Tube
from skidsync_ros.core.offline.windows import (fleet_windows, MERGE_TOLERANCE,
                                               windows_matrices)

# Largest heading spread (rad) of the chords merged into one tube piece.
CHORD_GROUP_SPREAD = math.radians(6.0)
# Largest turn (rad) that a fillet may take; beyond it the corner is rejected.
MAX_CORNER_TURN = math.radians(170.0)
# Shortest straight rest of a segment next to a fillet, in chords (unless it is none).
MIN_REST = 0.5

Progress = Callable[[str], None]


def corner_turn_step(scenario: Scenario) -> float:
    """Largest heading change of the reference per control period (rad)."""
    return 0.999 * scenario.tube.max_turn_rate * scenario.control.sampling_time


def fillet_corner(corner: np.ndarray, heading_in: float, turn: float, chord: float,
                  step: float) -> tuple[np.ndarray, float]:
    """
    Chords of an arc replacing a corner; returns (points T1 .. T2, tangent distance).

    The arc turns by ``turn`` in ``n = ceil(|turn| / step)`` equal steps, each chord of
    length ``chord``: the inscribed polygon of a circle of radius
    ``chord / (2 sin(|turn| / 2n))``. It starts on the incoming segment at the tangent
    distance ``d`` before the corner and ends at ``d`` after it on the outgoing one.
    """
    count = max(1, int(math.ceil(abs(turn) / step - 1e-12)))
    increment = turn / count
    radius = chord / (2.0 * math.sin(abs(increment) / 2.0))
    tangent = radius * math.tan(abs(turn) / 2.0)
    direction_in = np.array([math.cos(heading_in), math.sin(heading_in)])
    points = [corner - tangent * direction_in]
    for index in range(count):
        angle = heading_in + (index + 0.5) * increment
        points.append(points[-1] + chord * np.array([math.cos(angle), math.sin(angle)]))
    return np.asarray(points), tangent


def filleted_waypoints(scenario: Scenario, robot: str, waypoints: np.ndarray) -> np.ndarray:
    """
    Return the reference polyline with every sharp corner replaced by an arc of chords.

    A corner whose turn is at most one period's admissible heading change is kept as it
    is. Larger turns become arcs whose chords take one control period each, so the
    blended heading turns at most at ``tube.max_turn_rate``.

    Raises
    ------
    InputError
        a corner whose arc does not fit on its segments, or a near U-turn.

    """
    step = corner_turn_step(scenario)
    chord = scenario.nominal_speed * scenario.control.sampling_time * 1.001
    deltas = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(deltas, axis=1)
    headings = np.arctan2(deltas[:, 1], deltas[:, 0])
    tangents = np.zeros(len(waypoints))
    arcs: dict[int, np.ndarray] = {}
    key = f'robots[{scenario.robot_index(robot)}].waypoints_m'
    for vertex in range(1, len(waypoints) - 1):
        turn = wrap_angle(headings[vertex] - headings[vertex - 1])
        if abs(turn) <= step:
            continue
        if abs(turn) > MAX_CORNER_TURN:
            raise InputError(f'turn of {math.degrees(turn):.1f} deg cannot be absorbed: '
                             f'expected at most {math.degrees(MAX_CORNER_TURN):.0f} deg',
                             file=scenario.source, key=key, robot=robot, waypoint=vertex)
        points, tangent = fillet_corner(waypoints[vertex], headings[vertex - 1], turn,
                                        chord, step)
        arcs[vertex] = points
        tangents[vertex] = tangent
    for vertex in range(1, len(waypoints) - 1):
        if vertex not in arcs:
            continue
        for segment in (vertex - 1, vertex):
            # The other end of the segment: vertex - 1 for the incoming one, vertex + 1
            # for the outgoing one (0 at the start and the goal, which are not filleted).
            other = tangents[segment] if segment == vertex - 1 else tangents[segment + 1]
            room = lengths[segment] - other
            rest = room - tangents[vertex]
            # The straight rest of the segment must be none (the arcs meet) or at least
            # half a chord: the heading blends over half the shorter neighbour, and a
            # shorter rest would turn it faster than tube.max_turn_rate.
            if rest < -1e-9 or 1e-9 < rest < MIN_REST * chord:
                turn = wrap_angle(headings[vertex] - headings[vertex - 1])
                admissible = _admissible_turn(room - MIN_REST * chord, chord, step)
                # Rounded down: every turn below the admissible one fits (the tangent
                # distance grows with the turn).
                shown = math.floor(math.degrees(admissible) * 10.0) / 10.0
                raise InputError(
                    f'turn of {math.degrees(turn):.1f} deg cannot be absorbed: its arc at '
                    f'tube.max_turn_rate_degps = {math.degrees(scenario.tube.max_turn_rate):g}'
                    f' needs {tangents[vertex]:.2f} m of segment {segment}, which has '
                    f'{room:.2f} m left (a straight rest must be none or at least '
                    f'{MIN_REST * chord:.3f} m); admissible turn here: {shown:.1f} deg',
                    file=scenario.source, key=key, robot=robot, waypoint=vertex)
    out = [waypoints[0]]
    origin = [0]
    for vertex in range(1, len(waypoints)):
        if vertex in arcs:
            out.extend(arcs[vertex])
            origin.extend([vertex] * len(arcs[vertex]))
        else:
            out.append(waypoints[vertex])
            origin.append(vertex)
    dense = np.asarray(out)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(dense, axis=0), axis=1) > 1e-9])
    dense = dense[keep]
    _check_blend_rates(scenario, robot, key, dense, [o for o, k in zip(origin, keep) if k])
    return dense


def _check_blend_rates(scenario: Scenario, robot: str, key: str, dense: np.ndarray,
                       origin: list[int]) -> None:
    """
    Reject a reference whose blended heading turns faster than the tube admits.

    The tube (model.py, curvature blocks) holds for ``|w_D| <= tube.max_turn_rate``. The
    heading blends over half the shorter adjacent segment
    (:meth:`~skidsync_ros.core.common.trajectory.TimedTrajectory.heading_and_rate_at`), so a
    straight piece much shorter than one period of travel, left between two arcs or next
    to a small unfilleted corner, would make w_D exceed it.

    Raises
    ------
    InputError
        naming the robot and the (original) waypoint.

    """
    trajectory = TimedTrajectory.from_waypoints(dense, scenario.nominal_speed)
    bound = scenario.tube.max_turn_rate
    turns = trajectory.turn_angles()
    for vertex in range(1, trajectory.segment_count):
        turn = abs(float(turns[vertex - 1]))
        rate = turn / (2.0 * trajectory.blend_half_width(vertex))
        if rate <= bound * (1.0 + 1e-9):
            continue
        lengths = np.linalg.norm(dense[vertex] - dense[[vertex - 1, vertex + 1]], axis=1)
        needed = scenario.nominal_speed * turn / bound
        raise InputError(
            f'the reference heading would turn at {math.degrees(rate):.1f} deg/s here, above '
            f'tube.max_turn_rate_degps = {math.degrees(bound):g}: a straight piece of '
            f'{lengths.min():.4f} m next to a turn of {math.degrees(turn):.2f} deg is too '
            f'short; expected at least {needed:.4f} m (or none, arcs meeting directly)',
            file=scenario.source, key=key, robot=robot, waypoint=origin[vertex])


def _admissible_turn(room: float, chord: float, step: float) -> float:
    """
    Largest turn whose fillet's tangent distance fits in ``room`` metres.

    The tangent distance grows with the turn (within a chord count the radius shrinks
    more slowly than ``tan(turn / 2)`` grows, and one more chord enlarges the radius), so
    bisection finds the threshold.
    """
    low, high = 0.0, MAX_CORNER_TURN
    for _ in range(60):
        middle = 0.5 * (low + high)
        if middle <= step:
            low = middle
            continue
        count = int(math.ceil(middle / step - 1e-12))
        radius = chord / (2.0 * math.sin(middle / count / 2.0))
        if radius * math.tan(middle / 2.0) <= room:
            low = middle
        else:
            high = middle
    return low


def max_ground_speed(scenario: Scenario) -> float:
    """
    Largest speed of the robot for commands inside the Table I box (m/s).

    By eq. 5 the applied speed is ``(mu_r + mu_l)/2 v_hat + G (mu_r - mu_l)/4 w_hat``; with
    ``|mu - 1| <= beta``, ``|v_hat| <= v_max`` and ``|w_hat| <= w_max`` it is at most
    ``(1 + beta) v_max + beta G w_max / 2`` (the second term is the speed that a yaw-rate
    command produces under unequal slip). This closed form is an upper bound in every
    case; the former ``(1 + beta) v_max`` is the maximum only while
    ``v_max >= G w_max / 2`` (for the shipped robot the inter-sample margin grows 0.7 mm).
    """
    beta = scenario.control.slip_band
    limits = scenario.limits
    return ((1.0 + beta) * limits.speed_max
            + 0.5 * beta * scenario.geometry.track_gauge * limits.yaw_rate_max)


def intersample_margin(scenario: Scenario) -> float:
    """
    Motion between a time and its nearest sampling instant (m).

    The tube holds at sampling instants (paper-notes 2). Within half a period of the
    nearest sample the robot moves at most ``max_ground_speed Ts / 2``
    (:func:`max_ground_speed`) and the reference ``vD Ts / 2``.
    """
    return 0.5 * scenario.control.sampling_time * (max_ground_speed(scenario)
                                                   + scenario.nominal_speed)


def stop_margin(scenario: Scenario) -> float:
    """Motion after arrival: stale commands for tau_max plus one period (m)."""
    control = scenario.control
    return max_ground_speed(scenario) * (control.max_delay + control.sampling_time)


def _contain_factor(base: np.ndarray, others: list[np.ndarray]) -> float:
    """Smallest s >= 1 with ``W <= s base`` for every W in ``others`` (ellipse cover)."""
    values, vectors = np.linalg.eigh(base)
    root_inv = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
    return max([1.0] + [float(np.linalg.eigvalsh(root_inv @ w @ root_inv).max())
                        for w in others])


def robot_pieces(trajectory: TimedTrajectory, tube: Tube, levels: np.ndarray,
                 margin: float, stop: float) -> list[TubePiece]:
    """
    Cut a timed reference into tube pieces of constant level (eqs. 21, 24-25).

    Segments are split at the level rows, then consecutive atoms with the same level and
    a heading spread within :data:`CHORD_GROUP_SPREAD` become one piece along the chord
    from the first to the last point. The piece's margin adds the largest distance
    between the polyline and that chord at equal times; its shape covers the rotated
    tube of every heading in the group and its neighbours (the blended heading lies
    between adjacent segment headings).
    """
    breaks = sorted(set(float(t) for t in trajectory.times) | set(float(t) for t in levels[:, 0]
                                                                  if t < trajectory.duration))
    atoms = []
    for t0, t1 in zip(breaks[:-1], breaks[1:]):
        if t1 - t0 < 1e-12:
            continue
        segment = trajectory.segment_at(0.5 * (t0 + t1))
        row = int(np.searchsorted(levels[:, 0], t0 + 1e-12, side='right')) - 1
        atoms.append((t0, t1, segment, float(levels[max(row, 0), 1])))
    headings = trajectory.headings
    pieces: list[TubePiece] = []
    group: list[tuple[float, float, int, float]] = []
    group_segments: set[int] = set()
    # The spread of a group depends only on its set of segments: computed once per set.
    spreads: dict[frozenset[int], float] = {}
    # Neighbouring groups share headings: each rotated shape is computed once.
    shapes: dict[tuple[float, float], np.ndarray] = {}

    def heading_set(segments: set[int] | frozenset[int]) -> list[float]:
        neighbours = {s + d for s in segments for d in (-1, 1)
                      if 0 <= s + d < trajectory.segment_count}
        return [float(headings[s]) for s in sorted(segments | neighbours)]

    def spread(values: list[float]) -> float:
        base = values[0]
        offsets = [wrap_angle(v - base) for v in values]
        return max(offsets) - min(offsets)

    def flush() -> None:
        if not group:
            return
        t0, t1 = group[0][0], group[-1][1]
        start = trajectory.position_at(t0)
        end = trajectory.position_at(t1)
        deviation = 0.0
        # Each atom's ends, every time once (an atom starts where the previous one ends);
        # the gap's norm is np.linalg.norm's sqrt(gap . gap).
        for t in dict.fromkeys(t for atom in group for t in (atom[0], atom[1])):
            gap = trajectory.position_at(t) - (start + (t - t0) / (t1 - t0) * (end - start))
            deviation = max(deviation, math.sqrt(float(gap.dot(gap))))
        angles = heading_set(group_segments)
        offsets = [wrap_angle(a - angles[0]) for a in angles]
        middle = angles[0] + 0.5 * (max(offsets) + min(offsets))
        level = group[0][3]
        level_shape = level * tube.xy_shape
        base = world_shape(level_shape, middle)
        factor = _contain_factor(base, [rotated(level, level_shape, a) for a in angles])
        pieces.append(TubePiece(start=start, end=end, t_start=t0, t_end=t1,
                                shape=factor * base, margin=margin + deviation,
                                segment=group[0][2]))
        group.clear()
        group_segments.clear()

    def rotated(level: float, level_shape: np.ndarray, angle: float) -> np.ndarray:
        key = (level, angle)
        if key not in shapes:
            shapes[key] = world_shape(level_shape, angle)
        return shapes[key]

    def spread_with(segment: int) -> float:
        key = frozenset(group_segments | {segment})
        if key not in spreads:
            spreads[key] = spread(heading_set(key))
        return spreads[key]

    for atom in atoms:
        if group and (atom[3] != group[-1][3] or spread_with(atom[2]) > CHORD_GROUP_SPREAD):
            flush()
        group.append(atom)
        group_segments.add(atom[2])
    flush()
    first_shape = world_shape(tube.xy_shape, float(headings[0]))
    last_level = float(levels[-1, 1])
    last_shape = world_shape(last_level * tube.xy_shape, float(headings[-1]))
    start_dwell = TubePiece(start=trajectory.waypoints[0].copy(),
                            end=trajectory.waypoints[0].copy(), t_start=-math.inf, t_end=0.0,
                            shape=first_shape, margin=0.0, segment=-1)
    goal_dwell = TubePiece(start=trajectory.waypoints[-1].copy(),
                           end=trajectory.waypoints[-1].copy(),
                           t_start=trajectory.duration, t_end=math.inf, shape=last_shape,
                           margin=margin + stop, segment=trajectory.segment_count - 1)
    return [start_dwell] + pieces + [goal_dwell]


def default_departure_tolerance(windows: dict[tuple[str, str], list[tuple[float, float]]],
                                sampling_time: float) -> float:
    """
    Return the departure tolerance derived from the slack the windows leave (s).

    A tracker departs at its first control step at or after its granted start, so up to
    one period late: the tolerance is at least Ts. Beyond that it is a quarter of the
    narrowest safe gap between two forbidden intervals of any pair (widening by it keeps
    three quarters of every gap), capped at 10 Ts.
    """
    gaps = [b[0] - a[1] for intervals in windows.values()
            for a, b in zip(intervals[:-1], intervals[1:])]
    narrowest = min(gaps, default=math.inf)
    return float(min(max(sampling_time, 0.25 * narrowest), 10.0 * sampling_time))


def widen_windows(windows: dict[tuple[str, str], list[tuple[float, float]]],
                  tolerance: float) -> dict[tuple[str, str], list[tuple[float, float]]]:
    """
    Widen every forbidden interval by the departure tolerance on both sides.

    If each robot departs within ``[s, s + tolerance]`` of its grant, every pair's actual
    offset is within ``tolerance`` of the granted one; a granted offset outside the
    widened windows therefore keeps the actual one outside the exact windows.
    """
    widened = {}
    for pair, intervals in windows.items():
        widened[pair] = interval_union([(lo - tolerance, hi + tolerance)
                                        for lo, hi in intervals], MERGE_TOLERANCE)
    return widened


@dataclass
class OfflineResult:
    """
    Everything the offline phase computes for a scenario.

    ``tubes`` maps each robot type to its tube (``''`` in a single-type scenario, whose
    tube is also :attr:`tube`); ``nonlinear`` holds every type's search results, in the
    order of the types.
    """

    scenario: Scenario
    tubes: dict[str, Tube]
    trajectories: dict[str, TimedTrajectory]
    levels: dict[str, np.ndarray]
    pieces: dict[str, list[TubePiece]]
    windows: dict[tuple[str, str], list[tuple[float, float]]]
    method: str
    departure_tolerance: float
    exact_windows: dict[tuple[str, str], list[tuple[float, float]]]
    nonlinear: list[LevelResult] = field(default_factory=list)
    nonlinear_by_type: dict[str, list[LevelResult]] = field(default_factory=dict)

    @property
    def tube(self) -> Tube:
        """Return the fleet's tube; a mixed fleet has one per type (``tubes``, ``tube_of``)."""
        if self.scenario.mixed:
            raise MixedFleetError(
                f'OfflineResult.tube differs per robot in this mixed fleet (robot types '
                f'{", ".join(self.tubes)}): expected a per-robot access, '
                'OfflineResult.tube_of(robot)', file=self.scenario.source, key='robot_types')
        return self.tubes['']

    def tube_of(self, robot: str) -> Tube:
        """Return the tube of ``robot``'s type."""
        return self.tubes[self.scenario.robot_type_name(robot)]

    def delays_data(self) -> DelaysData:
        """Return the delays-file content (eq. 36 matrices, windows, tube, references)."""
        scenario = self.scenario
        robots = scenario.robot_names
        lower, upper = windows_matrices(robots, self.windows)
        fleet = dict(robots=robots, sampling_time=scenario.sampling_time, delta_lower=lower,
                     delta_upper=upper,
                     windows={pair: list(v) for pair, v in self.windows.items() if v},
                     trajectories=self.trajectories, tube_levels=self.levels,
                     method=self.method, departure_tolerance=self.departure_tolerance,
                     scenario_name=scenario.name, scenario_digest=scenario.digest)
        if not scenario.mixed:
            return DelaysData(safety_distance=2.0 * scenario.gamma,
                              **_type_fields(scenario, self.tubes['']), **fleet)
        types = {name: RobotTypeData(**_type_fields(view, self.tubes[name]))
                 for name, view in scenario.type_views().items()}
        return DelaysData.mixed_fleet(
            types, {plan.name: plan.robot_type for plan in scenario.robots}, **fleet)


def _type_fields(view: Scenario, tube: Tube) -> dict[str, Any]:
    """Return the delays file's per-type values of a one-type view and its tube."""
    return dict(
        gamma=view.gamma, nominal_speed=view.nominal_speed,
        delay_steps=tube.model.delay_steps, track_gauge=view.geometry.track_gauge,
        gear_radius=view.geometry.gear_radius,
        tube=TubeData(gain=tube.gain, shape_matrix=tube.shape_matrix,
                      xy_shape=tube.xy_shape, contraction=tube.contraction,
                      margin=intersample_margin(view), corner_level_max=tube.level_max),
        error_box=view.limits.error_box, speed_min=view.limits.speed_min,
        speed_max=view.limits.speed_max, yaw_rate_max=view.limits.yaw_rate_max)


def prepare_references(scenario: Scenario, tube: Tube
                       ) -> tuple[dict[str, TimedTrajectory], dict[str, np.ndarray]]:
    """Filleted, timed references and their level profiles, per robot."""
    trajectories: dict[str, TimedTrajectory] = {}
    levels: dict[str, np.ndarray] = {}
    for plan in scenario.robots:
        dense = filleted_waypoints(scenario, plan.name, plan.waypoints)
        trajectory = TimedTrajectory.from_waypoints(dense, scenario.nominal_speed)
        profile = level_profile(tube, trajectory, scenario.initial_error,
                                scenario.tube.level_excess_ratio)
        if profile[:, 1].max() > tube.level_max:
            raise InputError(
                f'the tube level reaches {profile[:, 1].max():.2f} along this trajectory '
                f'(departure and corner transients), above tube.corner_level_max = '
                f'{tube.level_max:g}: expected gentler corners or a larger level cap',
                file=scenario.source, key='tube.corner_level_max', robot=plan.name)
        trajectories[plan.name] = trajectory
        levels[plan.name] = profile
    return trajectories, levels


# --------------------------------------------------------------------------- tube cache

#: Environment variable naming the tube cache directory (``offline --cache-dir`` wins).
CACHE_ENV = 'SKIDSYNC_CACHE_DIR'
#: Version of the cache entries; bump it when their layout changes.
CACHE_FORMAT = 1


def default_cache_dir() -> Path:
    """``$SKIDSYNC_CACHE_DIR``, else ``$XDG_CACHE_HOME/skidsync_ros`` or ``~/.cache/...``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'skidsync_ros'


def _code_digest() -> str:
    """SHA-256 of the modules that define the tube, so that a code change misses the cache."""
    digest = hashlib.sha256()
    for module in (model_module, lmi, tube_module):
        digest.update(Path(str(module.__file__)).read_bytes())
    return digest.hexdigest()


def tube_digest(scenario: Scenario, nonlinear_lmi: bool = False) -> str:
    """
    Digest of everything the tube depends on: not the routes, the environment or names.

    The robot geometry, the nominal speed, the control loop and its bounds, the limits,
    the initial-error box and the tube options (as parsed, defaults filled in), plus the
    source of the modules that build and solve the LMIs, the cache format and whether the
    LMIs carry the nonlinear terms.
    """
    sections = {
        'format': CACHE_FORMAT, 'code': _code_digest(),
        'robot': dataclasses.asdict(scenario.geometry), 'nominal_speed': scenario.nominal_speed,
        'control': dataclasses.asdict(scenario.control),
        'limits': dataclasses.asdict(scenario.limits),
        'initial_error': list(scenario.initial_error),
        'tube': dataclasses.asdict(scenario.tube), 'nonlinear_lmi': bool(nonlinear_lmi),
    }
    text = json.dumps(sections, sort_keys=True, default=list)
    return hashlib.sha256(text.encode('utf-8')).hexdigest()


class TubeCache:
    """
    Synthesised tubes (K, P, lambda, the noise bound) and nonlinear-check verdicts on disk.

    One JSON file per :func:`tube_digest`, ``tube-<digest>.json``, written atomically; a
    file that cannot be read or does not match is ignored (and overwritten), never
    trusted. The LMI multipliers are not stored: a cached tube has no ``certificate``.
    """

    def __init__(self, directory: str | os.PathLike[str], nonlinear_lmi: bool = False) -> None:
        """Use ``directory`` (created on the first store), for tubes of one LMI variant."""
        self.directory = Path(directory)
        self.nonlinear_lmi = bool(nonlinear_lmi)

    def digest(self, scenario: Scenario) -> str:
        """Return the :func:`tube_digest` of a scenario for this cache's LMI variant."""
        return tube_digest(scenario, self.nonlinear_lmi)

    def path(self, digest: str) -> Path:
        """Return the file of a digest."""
        return self.directory / f'tube-{digest}.json'

    def clear(self) -> int:
        """Delete every cache entry of the directory; returns how many."""
        count = 0
        if self.directory.is_dir():
            for entry in self.directory.glob('tube-*.json'):
                entry.unlink()
                count += 1
        return count

    def _read(self, digest: str) -> Optional[dict[str, Any]]:
        try:
            data = json.loads(self.path(digest).read_text(encoding='utf-8'))
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get('digest') != digest:
            return None
        return data

    def load(self, scenario: Scenario) -> Optional[Tube]:
        """Return the cached tube of a scenario, or None."""
        data = self._read(self.digest(scenario))
        if data is None:
            return None
        try:
            noise = (float(data['input_noise'][0]), float(data['input_noise'][1]))
            model = scenario_model(scenario, noise)
            gain = np.asarray(data['gain'], dtype=float)
            shape = np.asarray(data['shape_matrix'], dtype=float)
            n = model.state_dim
            if gain.shape != (2, n) or shape.shape != (n, n):
                return None
            return Tube(model=model, gain=gain, shape_matrix=shape,
                        contraction=float(data['contraction']),
                        level_max=float(data['level_max']), objective=float(data['objective']))
        except (KeyError, TypeError, ValueError, IndexError):
            return None

    def store(self, scenario: Scenario, tube: Tube) -> None:
        """Write a tube's entry (keeping its stored nonlinear verdicts if the tube is equal)."""
        digest = self.digest(scenario)
        data = {'digest': digest, 'format': CACHE_FORMAT,
                'gain': tube.gain.tolist(), 'shape_matrix': tube.shape_matrix.tolist(),
                'contraction': tube.contraction, 'level_max': tube.level_max,
                'objective': tube.objective,
                'input_noise': [float(v) for v in tube.model.input_noise], 'nonlinear': {}}
        old = self._read(digest)
        if old is not None and old.get('gain') == data['gain'] and \
                old.get('shape_matrix') == data['shape_matrix']:
            data['nonlinear'] = old.get('nonlinear', {})
        self.directory.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path(digest), json.dumps(data))

    def load_check(self, scenario: Scenario, key: str) -> Optional[list[LevelResult]]:
        """Return the stored nonlinear-check results of a search key, or None."""
        data = self._read(self.digest(scenario))
        if data is None or key not in data.get('nonlinear', {}):
            return None
        try:
            return [LevelResult(level=float(r['level']), promise=float(r['promise']),
                                worst=float(r['worst']), xi=np.asarray(r['xi']),
                                command=np.asarray(r['command']),
                                arrival=np.asarray(r['arrival']),
                                slip_right=np.asarray(r['slip_right']),
                                slip_left=np.asarray(r['slip_left']),
                                turn_rate=float(r['turn_rate']), starts=int(r['starts']))
                    for r in data['nonlinear'][key]]
        except (KeyError, TypeError, ValueError):
            return None

    def store_check(self, scenario: Scenario, key: str, results: list[LevelResult]) -> None:
        """Add nonlinear-check results under a search key to the scenario's entry."""
        digest = self.digest(scenario)
        data = self._read(digest)
        if data is None:
            return
        data.setdefault('nonlinear', {})[key] = [
            {name: (value.tolist() if isinstance(value, np.ndarray) else value)
             for name, value in dataclasses.asdict(result).items()} for result in results]
        atomic_write_text(self.path(digest), json.dumps(data))


#: What :func:`run_offline` does with the nonlinear check's verdict.
NONLINEAR_CHECK_MODES = ('refuse', 'warn', 'off')


def nonlinear_levels(tube: Tube, levels: dict[str, np.ndarray]) -> list[float]:
    """
    Return the levels the schedule relies on: 1, the highest level used, the cap.

    The level schedule ``c(t)`` (:func:`skidsync_ros.core.offline.tube.level_profile`) uses the
    contraction ``V+ <= 1 + lam (c - 1)`` at every level it passes through; the search
    covers level 1, the largest level of any robot's schedule (departure or corner) and
    ``corner_level_max`` (the state and input boxes hold up to it).
    """
    used = max([1.0] + [float(profile[:, 1].max()) for profile in levels.values()])
    out: list[float] = []
    for level in sorted({1.0, used, float(tube.level_max)}, reverse=True):
        if not out or level < out[-1] * (1.0 - 1e-3):   # one search per distinct level
            out.append(level)
    return sorted(out)


def check_nonlinear(scenario: Scenario, tube: Tube, levels: dict[str, np.ndarray],
                    mode: str, say: Progress, starts: int = 12,
                    seed: int = 0, cache: Optional[TubeCache] = None,
                    jobs: int = 1) -> list[LevelResult]:
    """
    Search the tube's levels on the exact nonlinear plant (:mod:`nonlinear_check`).

    The verdicts are cached with the tube (:class:`TubeCache`) under the searched levels,
    the number of starts and the seed; ``jobs`` levels are searched at once.

    Raises
    ------
    InputError
        mode ``'refuse'`` and a state found whose next ``xi' P xi`` exceeds the promise
            ``1 + lam (c - 1)``: one line naming the level and the worst case.

    """
    if mode not in NONLINEAR_CHECK_MODES:
        raise InputError(f'expected a nonlinear check mode in {NONLINEAR_CHECK_MODES}, got '
                         f'{mode!r}', key='nonlinear_check')
    if mode == 'off':
        return []
    searched = nonlinear_levels(tube, levels)
    key = json.dumps({'levels': searched, 'starts': starts, 'seed': seed})
    results = cache.load_check(scenario, key) if cache is not None else None
    if results is not None:
        say(f'nonlinear check: cached verdicts of levels {searched}')
    else:
        results = adversarial_check(tube, searched, starts=starts, seed=seed,
                                    max_delay=scenario.control.max_delay, progress=say,
                                    jobs=jobs)
        if cache is not None:
            cache.store_check(scenario, key, results)
    for result in results:
        verdict = 'holds' if result.holds else 'BROKEN'
        say(f'nonlinear check {verdict}: {result.summary()}')
    broken = [result for result in results if not result.holds]
    if broken and mode == 'refuse':
        worst = max(broken, key=lambda result: result.worst - result.promise)
        raise InputError('the tube is not invariant on the nonlinear plant: ' + worst.summary(),
                         file=scenario.source)
    return results


def run_offline(scenario: Scenario, method: str = 'exact', jobs: int = 1,
                progress: Optional[Progress] = None,
                departure_tolerance: Optional[float] = None,
                nonlinear_check: str = 'warn',
                cache: Optional[TubeCache] = None,
                nonlinear_lmi: bool = False,
                diagnosis_budget: Optional[float] = None) -> OfflineResult:
    """
    Return the whole offline phase for a scenario (see the module docstring).

    The windows written to the delays file are the exact ones widened by the departure
    tolerance (:func:`default_departure_tolerance` unless given). After the synthesis the
    tube's levels are searched on the exact nonlinear plant (:func:`check_nonlinear`);
    ``nonlinear_check`` says whether a broken level refuses the scenario, only reports
    it, or skips the search. With a ``cache`` (:class:`TubeCache`) the tube and the
    verdicts are reused when the sections they depend on are unchanged
    (:func:`tube_digest`): a change of the routes only skips the synthesis. With
    ``nonlinear_lmi`` the LMIs carry the nonlinear terms
    (:func:`skidsync_ros.core.offline.tube.synthesize_tube`); ``diagnosis_budget`` bounds the
    search for the bound to name when the LMIs are infeasible.
    """
    if cache is not None and cache.nonlinear_lmi != nonlinear_lmi:
        raise ValueError('the cache is for the other LMI variant')
    say = progress or (lambda message: None)
    tubes: dict[str, Tube] = {}
    trajectories: dict[str, TimedTrajectory] = {}
    levels: dict[str, np.ndarray] = {}
    pieces: dict[str, list[TubePiece]] = {}
    nonlinear: dict[str, list[LevelResult]] = {}
    views = scenario.type_views()
    for type_name, view in views.items():
        type_say = say if not type_name else (
            lambda message, label=type_name: say(f'[{label}] {message}'))
        try:
            tube = type_tube(view, type_say, cache, nonlinear_lmi, diagnosis_budget, jobs)
            type_trajectories, type_levels = prepare_references(view, tube)
            nonlinear[type_name] = check_nonlinear(view, tube, type_levels, nonlinear_check,
                                                   type_say, cache=cache, jobs=jobs)
        except InputError as error:
            raise _in_robot_type(error, type_name) from None
        margin = intersample_margin(view)
        stop = stop_margin(view)
        for name, trajectory in type_trajectories.items():
            pieces[name] = robot_pieces(trajectory, tube, type_levels[name], margin, stop)
        tubes[type_name] = tube
        trajectories.update(type_trajectories)
        levels.update(type_levels)
    # The robots in the scenario's order (the row order of eq. 36), whatever their types.
    order = scenario.robot_names
    trajectories = {name: trajectories[name] for name in order}
    levels = {name: levels[name] for name in order}
    pieces = {name: pieces[name] for name in order}
    say('tube pieces: ' + ', '.join(f'{name} {len(p)}' for name, p in pieces.items()))

    def report(done: int, total: int, label: str) -> None:
        say(f'windows: {done}/{total} robot pairs ({label})')

    gammas = {name: scenario.gamma_of(name) for name in order}
    windows = fleet_windows(pieces, gammas=gammas, method=method, jobs=jobs, progress=report,
                            sampling_time=scenario.sampling_time,
                            nominal_speed=min(view.nominal_speed for view in views.values()))
    for (first, second), intervals in windows.items():
        if any(lo == -math.inf and hi == math.inf for lo, hi in intervals):
            distance = ('2 gamma' if not scenario.mixed else
                        f'gamma_{first} + gamma_{second} = '
                        f'{scenario.safety_distance(first, second):.4f} m')
            raise InputError(f'robots {first!r} and {second!r} conflict at every departure '
                             'offset (their starts or goals are too close): expected them at '
                             f'least {distance} plus their tubes apart', file=scenario.source,
                             key='robots', robot=second)
    tolerance = (default_departure_tolerance(windows, scenario.sampling_time)
                 if departure_tolerance is None else float(departure_tolerance))
    if tolerance < 0.0 or not math.isfinite(tolerance):
        raise InputError(f'expected a finite departure tolerance >= 0 s, got {tolerance}')
    say(f'departure tolerance: {tolerance:.2f} s (windows widened by it)')
    return OfflineResult(scenario=scenario, tubes=tubes, trajectories=trajectories,
                         levels=levels, pieces=pieces, windows=widen_windows(windows, tolerance),
                         method=method, departure_tolerance=tolerance, exact_windows=windows,
                         nonlinear=[result for results in nonlinear.values()
                                    for result in results],
                         nonlinear_by_type=nonlinear)


def _in_robot_type(error: InputError, type_name: str) -> InputError:
    """
    Return ``error`` with its key inside ``robot_types.<type>`` (unchanged for one type).

    The one-type view names its own sections (``control.slip_band``, ``tube``); in a mixed
    fleet they are the type's. A key of a robot (``robots[2].waypoints_m``) is kept; a
    refusal of the tube itself (no key) names the type.
    """
    if not type_name or (error.key or '').startswith('robots'):
        return error
    key = f'robot_types.{type_name}' + (f'.{error.key}' if error.key else '')
    return type(error)(error.detail, file=error.file, key=key, robot=error.robot,
                       waypoint=error.waypoint)


def type_tube(view: Scenario, say: Progress, cache: Optional[TubeCache] = None,
              nonlinear_lmi: bool = False, diagnosis_budget: Optional[float] = None,
              jobs: int = 1) -> Tube:
    """
    Return the tube of a one-type view: cached (:class:`TubeCache`), else synthesised.

    The cache key is the view's :func:`tube_digest`, so each robot type has its own entry
    (its sections, not the fleet's, decide it), and a synthesised tube is stored under it.
    """
    if cache is not None:
        tube = cache.load(view)
        if tube is not None:
            say(f'tube: cached in {cache.path(cache.digest(view))} (lambda = '
                f'{tube.contraction:.3f}); no synthesis')
            return tube
    tube = synthesize_tube(view, progress=say, nonlinear=nonlinear_lmi,
                           diagnosis_budget=diagnosis_budget, jobs=jobs)
    if cache is not None:
        cache.store(view, tube)
    return tube


def scenario_tube_pieces(scenario: Scenario
                         ) -> tuple[dict[str, list[TubePiece]], float, float, float]:
    """Tube pieces of a scenario for benchmarks: (pieces, 2 gamma, Ts, vD)."""
    tube = synthesize_tube(scenario)
    trajectories, levels = prepare_references(scenario, tube)
    margin = intersample_margin(scenario)
    stop = stop_margin(scenario)
    pieces = {name: robot_pieces(trajectory, tube, levels[name], margin, stop)
              for name, trajectory in trajectories.items()}
    return (pieces, 2.0 * scenario.gamma, scenario.control.sampling_time,
            scenario.nominal_speed)
