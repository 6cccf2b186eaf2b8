"""
Start a whole skidsync_ros fleet: coordinator, simulation, one tracker per robot, monitor.

Usage (ROS 2 Jazzy)::

    ros2 launch skidsync_ros fleet.launch.py
    ros2 launch skidsync_ros fleet.launch.py scenario:=s.yaml delays_file:=d.yaml
    ros2 launch skidsync_ros fleet.launch.py namespace:=fleet_a state_file:=grants.json
    ros2 launch skidsync_ros fleet.launch.py simulation:=false   # a real fleet
    ros2 launch skidsync_ros fleet.launch.py mode:=route robots:=robot1,robot2

Clocks: with ``simulation:=true`` (the default) the simulation node publishes ``/clock``
and every other node runs on sim time (``use_sim_time:=true``); with ``simulation:=false``
no simulation is started and every node runs on wall time: the robots' own drivers then
provide ``<robot>/odom`` and take ``<robot>/cmd_vel``. Mixing the two makes a tracker wait
for a start that its clock never reaches, so the clock of every node follows this one
argument.

The robots are read from the scenario file, one tracker per robot, in the namespace
``<namespace>/<robot>``; the coordinator, the simulation and the monitor run in
``<namespace>``. Every node gets the delays file as the ``delays_file`` parameter (a path),
not as a parameter tree.

Route mode (``mode:=route``, docs/route-mode.md): the coordinator certifies each robot's
route at its request (``<robot>/route``); it and the trackers get only the robot type,
``scenario`` and ``tube_file`` (a delays file of that scenario, default the shipped pair),
and no delays file; ``robots`` (comma-separated, default the scenario's robots) names the
robots coordinated, one tracker each. The simulation and the monitor read the tube file as
their delays file: the simulation starts the robots at their scenario routes' first poses
(``robots`` must then be robots of the scenario), the monitor supervises the robots it
names.
"""

from __future__ import annotations

import os
import re
from typing import Any

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'skidsync_ros'

#: Launch arguments: name -> (default, description).
ARGUMENTS = {
    'mode': ('offline', 'offline: the routes and windows of the delays file; route: each '
                        'robot\'s route is certified at its request (tube_file, robots).'),
    'tube_file': ('', 'Route mode: a delays file of the scenario\'s robot type, for its tube '
                      'and controller (default: the shipped paper delays file; required '
                      'with scenario:=...).'),
    'robots': ('', 'Route mode: the robots coordinated, comma-separated (e.g. robot1,robot2); '
                   'default: the scenario\'s robots.'),
    'scenario': ('', 'Scenario YAML file (default: the shipped paper scenario). Its robots '
                     'get one tracker each.'),
    'delays_file': ('', 'Delays file of the offline phase for that scenario (default: the '
                        'shipped paper delays file; required with scenario:=...).'),
    'state_file': ('', 'Coordinator state file (grants kept across restarts); empty: none.'),
    'namespace': ('', 'Namespace of the whole fleet, e.g. fleet_a (empty: the root).'),
    'simulation': ('true', 'true: start the simulation, every node on its /clock (sim '
                           'time); false: no simulation, every node on wall time.'),
    'pacing': ('realtime', 'Simulation pacing: realtime (Ts per wall period) or lockstep '
                           '(deterministic, runs as fast as the nodes answer).'),
    'seed': ('0', 'Seed of the simulation (slip, delays, noise), an integer >= 0.'),
    'rviz': ('false', 'true: also start rviz2 with rviz/fleet.rviz (needs ros-jazzy-rviz2).'),
}
#: Arguments with a fixed set of values (launch refuses others).
CHOICES = {'pacing': ['realtime', 'lockstep'], 'mode': ['offline', 'route']}
ROBOT_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')


def share_directory() -> str:
    """Return the installed share directory of the package (ament index)."""
    from ament_index_python.packages import get_package_share_directory
    return get_package_share_directory(PACKAGE)


def join_namespace(*parts: str) -> str:
    """Join namespace components into an absolute namespace ('' parts are skipped)."""
    names = [part.strip('/') for part in parts if part.strip('/')]
    return '/' + '/'.join(names)


def boolean(name: str, text: str) -> bool:
    """Parse a true/false launch argument."""
    if text.lower() not in ('true', 'false'):
        raise ValueError(f'launch argument {name}: expected true or false, got {text!r}')
    return text.lower() == 'true'


def integer(name: str, text: str) -> int:
    """Parse an integer launch argument."""
    try:
        return int(text)
    except ValueError:
        raise ValueError(f'launch argument {name}: expected an integer, got {text!r}') from None


def resolve_files(scenario: str, delays_file: str,
                  delays_argument: str = 'delays_file') -> tuple[str, str]:
    """
    Return the scenario and delays file paths, the shipped pair when neither is given.

    ``delays_argument`` names the launch argument of the delays file in errors
    (``tube_file`` in route mode).
    """
    if not scenario and not delays_file:
        config = os.path.join(share_directory(), 'config')
        return (os.path.join(config, 'paper_scenario.yaml'),
                os.path.join(config, 'paper_delays.yaml'))
    if not scenario or not delays_file:
        raise ValueError(f'launch arguments scenario and {delays_argument}: give both (a '
                         'delays file belongs to one scenario) or neither')
    return os.path.abspath(scenario), os.path.abspath(delays_file)


def robot_list(text: str, scenario_robots: list[str], simulated: bool) -> list[str]:
    """
    Parse the ``robots`` argument (comma-separated); empty: the scenario's robots.

    Raises
    ------
    ValueError
        an empty entry, a name that is no ROS name token, a repeated name, or (with the
            simulation) a robot the scenario does not place.

    """
    if not text.strip():
        return list(scenario_robots)
    robots = [name.strip() for name in text.split(',')]
    for name in robots:
        if not ROBOT_NAME.match(name):
            raise ValueError(f'launch argument robots: expected comma-separated ROS name '
                             f'tokens, got {name!r} in {text!r}')
    if len(set(robots)) != len(robots):
        raise ValueError(f'launch argument robots: expected distinct names, got {text!r}')
    unknown = [name for name in robots if name not in scenario_robots]
    if simulated and unknown:
        raise ValueError(f'launch argument robots: the simulation places the scenario\'s '
                         f'robots {scenario_robots}, not {unknown}')
    return robots


def robots_of(scenario_file: str) -> list[str]:
    """Return the robot names of a scenario file, in file order."""
    from skidsync_ros.core.io.scenario import load_scenario
    return load_scenario(scenario_file).robot_names


def fleet_nodes(context: Any) -> list[Node]:
    """Build the nodes from the launch arguments' values (an OpaqueFunction)."""
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    simulated = boolean('simulation', value['simulation'])
    route_mode = value['mode'] == 'route'
    if route_mode and value['delays_file']:
        raise ValueError('launch argument delays_file: route mode takes no delays file; give '
                         'the robot type as scenario and tube_file')
    if not route_mode and (value['tube_file'] or value['robots']):
        raise ValueError('launch arguments tube_file and robots belong to route mode: add '
                         'mode:=route (offline mode takes scenario and delays_file)')
    scenario, delays_file = resolve_files(
        value['scenario'], value['tube_file'] if route_mode else value['delays_file'],
        'tube_file' if route_mode else 'delays_file')
    fleet = join_namespace(value['namespace'])
    state_file = os.path.abspath(value['state_file']) if value['state_file'] else ''
    common = {'delays_file': delays_file, 'use_sim_time': simulated}
    robots = robots_of(scenario)
    # Route mode: the coordinator and the trackers get the robot type, no delays file.
    robot_type = {'tube_file': delays_file, 'scenario_file': scenario,
                  'use_sim_time': simulated}
    coordinator = dict(common, state_file=state_file)
    tracker = common
    if route_mode:
        robots = robot_list(value['robots'], robots, simulated)
        coordinator = dict(robot_type, state_file=state_file, mode='route', robots=robots)
        tracker = robot_type
    # /clock is absolute in every node (rclpy's time source subscribes to it): a fleet in a
    # namespace gets its own clock topic, so that two simulated fleets can run side by side.
    remappings = [('/clock', fleet.rstrip('/') + '/clock')] if fleet != '/' else []
    nodes = [Node(package=PACKAGE, executable='coordinator', name='coordinator',
                  namespace=fleet, output='screen', remappings=remappings,
                  parameters=[coordinator])]
    if simulated:
        nodes.append(Node(
            package=PACKAGE, executable='simulation', name='simulation', namespace=fleet,
            output='screen', remappings=remappings,
            # The clock source itself runs on wall time.
            parameters=[dict(common, use_sim_time=False, scenario_file=scenario,
                             pacing=value['pacing'], seed=integer('seed', value['seed']),
                             **({'robot_subset': robots} if route_mode else {}))]))
    for robot in robots:
        nodes.append(Node(package=PACKAGE, executable='tracker', name='tracker',
                          namespace=join_namespace(fleet, robot), output='screen',
                          remappings=remappings,
                          parameters=[dict(tracker, robot_name=robot)]))
    nodes.append(Node(package=PACKAGE, executable='monitor', name='monitor',
                      namespace=fleet, output='screen', remappings=remappings,
                      parameters=[dict(common)]))
    if boolean('rviz', value['rviz']):
        nodes.append(Node(package='rviz2', executable='rviz2', name='rviz2', namespace=fleet,
                          remappings=remappings,
                          arguments=['-d', os.path.join(share_directory(), 'rviz',
                                                        'fleet.rviz')],
                          parameters=[{'use_sim_time': simulated}]))
    return nodes


def generate_launch_description() -> LaunchDescription:
    """Declare the arguments, then build the nodes from their values."""
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=description,
                               choices=CHOICES.get(name))
         for name, (default, description) in ARGUMENTS.items()]
        + [OpaqueFunction(function=fleet_nodes)])
