"""
Route mode of the tracker: the robot type from its files, the level schedule of a plan.

In route mode a tracker has no delays file of its robot (no route, no windows, no level
schedule of its own): it knows only its robot type, and takes its timed reference from the
coordinator's granted plan (``<robot>/plan``). This module gives it the two things it needs
besides the plan:

* :func:`load_robot_type`, :func:`load_robot_types`: the robot type(s) from a tube file (a
  delays file of the type's scenario: its tube, controller and control parameters; its
  routes and windows are not used; a mixed fleet's file lists each robot's type) and the
  scenario, as the coordinator's route mode reads them;
* :func:`plan_level_schedule`: the guaranteed tube-level schedule ``c(tau)`` of the plan,
  by the offline phase's own steps after the fillet
  (:func:`skidsync_ros.core.offline.pipeline.prepare_references`: the poses timed at vD by
  ``TimedTrajectory.from_waypoints``, then
  :func:`skidsync_ros.core.offline.tube.level_profile`), with the same cap
  ``tube.corner_level_max``.

The plan is the certified reference itself (the coordinator stamps the filleted waypoints
of :func:`skidsync_ros.core.online.routes.route_reference` from the granted start), so its
schedule is the one the coordinator certified, bit for bit (test/test_tracker_route.py:
the shipped routes against the delays file's ``tube_levels``, seeded random routes against
``route_reference``). No corner is filleted here: the plan's poses are already the
filleted ones.

Departure from reading the plan's stamps: the schedule is computed from the poses timed
at vD, not from the stamps (the tracker has checked that the stamps time every segment at
vD, to a relative 1e-3). A stamp is ``start + t_k`` rounded to a float and then to a
nanosecond: on a wall clock (start near 1.7e9 s, floats spaced 2^-22 s = 2.4e-7 s) the
pose times are off by a few 1e-7 s, which opens gaps of that size between the heading
blends of the filleted arc's waypoints, and the level rule (which adds an injection
wherever the feed-forward yaw rate changes) then counts every gap twice: the schedule of
the route used in the tests exceeds 200 instead of staying below 3 from such stamps
(``test_the_schedule_comes_from_the_poses_not_the_wall_clock_stamps``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.io.delays import check_delays_size, DelaysData, load_delays
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.offline.tube import level_profile
from skidsync_ros.core.online.routes import RobotTube, tube_from_delays


def load_robot_type(tube_file: str, scenario_file: str, robot: str = ''
                    ) -> tuple[DelaysData, RobotTube]:
    """
    Read a robot type: its tube file (a delays file) and the scenario it was made from.

    A single-type file is the type of every robot. A mixed fleet's file (``robot_types``)
    holds several; then ``robot`` names the robot whose type is wanted, and the file's
    ``robot_type`` must list it (:func:`load_robot_types` for a whole fleet).

    Returns
    -------
        The tube file's data for that type (controller K, P, lambda, vD, Ts, Nbar, G, R,
        limits and the departure tolerance; its robots, routes and windows are not the
        caller's; ``DelaysData.for_robot`` of a mixed file) and the robot type
        (:class:`~skidsync_ros.core.online.routes.RobotTube`).

    Raises
    ------
    InputError
        an oversized or bad tube or scenario file, a mixed fleet's file without a robot
            it lists (key ``robot_type``), a tube file made from another scenario (key
            ``scenario_digest``, naming the tube file), or a tube that does not belong to
            the scenario (:func:`~skidsync_ros.core.online.routes.tube_from_delays`).

    """
    data, types = load_robot_types(tube_file, scenario_file, [robot] if robot else [])
    if data.mixed and not robot:
        raise InputError(f'a mixed fleet\'s file (robot types {list(data.robot_types)}): '
                         'expected the delays file of one robot type, or the robot whose '
                         'type it lists', file=tube_file, key='robot_types')
    if not robot:
        return data, types['']
    return (data.for_robot(robot) if data.mixed else data), types[robot]


def load_robot_types(tube_file: str, scenario_file: str, robots: Sequence[str]
                     ) -> tuple[DelaysData, dict[str, RobotTube]]:
    """
    Read the robot types of a fleet in route mode: robot -> its :class:`RobotTube`.

    A single-type tube file gives every robot of ``robots`` its one type (also under the
    key ``''``); a mixed fleet's file gives each robot the type its ``robot_type`` lists
    (the offline phase's scenario names each robot's type), one :class:`RobotTube` per
    type, shared by the robots of that type. The scenario must be the one the file was
    made from (its digest).

    Raises
    ------
    InputError
        see :func:`load_robot_type`; a robot a mixed file does not list is refused naming
            it and the robots it lists.

    """
    check_delays_size(tube_file)
    data = load_delays(tube_file)
    scenario = load_scenario(scenario_file)
    if data.scenario_digest != scenario.digest:
        raise InputError(f'the tube file was made from scenario digest '
                         f'{data.scenario_digest!r}, scenario_file has '
                         f'{scenario.digest!r}: expected the tube of this robot type',
                         file=tube_file, key='scenario_digest')
    if not data.mixed:
        single = RobotTube(scenario, tube_from_delays(data, scenario))
        return data, {'': single, **{robot: single for robot in robots}}
    by_type: dict[str, RobotTube] = {}
    out: dict[str, RobotTube] = {}
    for robot in robots:
        if robot not in data.robot_type:
            raise InputError(f'robot not listed in this mixed fleet\'s robot_type (it lists '
                             f'{", ".join(data.robot_type)}): expected each robot of a '
                             'mixed fleet in the tube file, with its type', file=tube_file,
                             key='robot_type', robot=robot)
        kind = data.robot_type[robot]
        if kind not in by_type:
            view = scenario.robot_type_of(robot)
            by_type[kind] = RobotTube(view, tube_from_delays(data.for_robot(robot), view))
        out[robot] = by_type[kind]
    return data, out


def plan_level_schedule(positions: Sequence[Sequence[float]] | np.ndarray,
                        robot_tube: RobotTube) -> np.ndarray:
    """
    Return the guaranteed tube-level schedule ``c(tau)`` of a plan, rows ``(tau, c)``.

    ``positions`` are the plan's (x, y) poses (checked already: at least two, finite,
    no repeated pose). They are timed at the type's vD, as
    :func:`~skidsync_ros.core.offline.pipeline.prepare_references` times the filleted
    waypoints, and the offline phase's rule applies (design.md, tube levels;
    :func:`~skidsync_ros.core.offline.tube.level_profile`): the departure level of the
    type's initial-error box contracting at lambda per period, plus the injections where
    the feed-forward yaw rate changes, rows merged by the type's
    ``tube.level_excess_ratio``. A row holds from its time to the next one's.

    Raises
    ------
    InputError
        the schedule reaches above ``tube.corner_level_max`` (a plan with corners the
            type cannot take: the coordinator never grants one), key ``plan``.

    """
    scenario = robot_tube.scenario
    reference = TimedTrajectory.from_waypoints(np.asarray(positions, dtype=float),
                                               scenario.nominal_speed)
    profile = level_profile(robot_tube.tube, reference, scenario.initial_error,
                            scenario.tube.level_excess_ratio)
    highest = float(profile[:, 1].max())
    if highest > robot_tube.tube.level_max:
        raise InputError(f'its tube level reaches {highest:.2f} (departure and corner '
                         f'transients), above tube.corner_level_max = '
                         f'{robot_tube.tube.level_max:g} of the robot type: expected a '
                         'filleted plan of this robot type (as the coordinator grants)',
                         key='plan')
    return profile
