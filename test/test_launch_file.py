"""
launch/fleet.launch.py, processed by the recording stand-in of launch / launch_ros.

``ros2 launch`` cannot run here (launch and launch_ros have no wheels):
:mod:`support.launch_standin` records the nodes the launch file would start, with the
arguments ``ros2 launch skidsync_ros fleet.launch.py name:=value`` would give it. The tests
check the executables, namespaces, remappings and parameters, the clock rule (every node on
the simulation's sim time, or every node on wall time), and that every parameter the launch
file sets is a parameter of the node that receives it: each recorded node is built
in-process with rclpy and exactly those parameters (no automatic declaration from
overrides), on the file's domain ids (``DOMAIN_RANGES`` in test/support/ros_harness.py).
"""

from __future__ import annotations

import ast
from pathlib import Path
import sys
from typing import Any, Iterator

import pytest
from rclpy.parameter import Parameter

from skidsync_ros.core.io.scenario import load_scenario

from support import launch_standin
from support.ros_harness import domain_id, RosHarness, wait_for

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / 'launch' / 'fleet.launch.py'
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
MINIMAL_SCENARIO = ROOT / 'config' / 'examples' / 'minimal_scenario.yaml'


def console_scripts() -> dict[str, str]:
    """setup.py's console scripts: executable -> 'module:function'."""
    tree = ast.parse((ROOT / 'setup.py').read_text(encoding='utf-8'))
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == \
                'CONSOLE_SCRIPTS':
            entries = [element.value for element in node.value.elts]
            return {entry.split('=')[0].strip(): entry.split('=')[1].strip()
                    for entry in entries}
    raise AssertionError('setup.py has no CONSOLE_SCRIPTS')


@pytest.fixture
def ament_prefix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Make an install prefix in which the ament index finds this checkout."""
    index = tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'skidsync_ros').write_text('')
    share = tmp_path / 'share' / 'skidsync_ros'
    share.mkdir()
    for folder in ('config', 'rviz', 'launch'):
        (share / folder).symlink_to(ROOT / folder)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    return share


@pytest.fixture
def launch_file() -> Iterator[Any]:
    """Import the launch file with the stand-in on sys.modules."""
    with launch_standin.installed():
        yield launch_standin.load_launch_file(LAUNCH_FILE)


def run(module: Any, **arguments: str) -> launch_standin.LaunchResult:
    """Process the launch file's description with ``name:=value`` arguments."""
    return launch_standin.visit(module.generate_launch_description(), arguments)


def by_executable(result: launch_standin.LaunchResult) -> dict[str, list[Any]]:
    """Group the recorded nodes by executable."""
    grouped: dict[str, list[Any]] = {}
    for node in result.nodes:
        grouped.setdefault(node.executable, []).append(node)
    return grouped


@pytest.mark.pure
def test_default_launch_starts_the_paper_fleet(launch_file: Any, ament_prefix: Path) -> None:
    """No argument: the shipped scenario and delays file, one tracker per robot, sim time."""
    result = run(launch_file)
    nodes = by_executable(result)
    assert list(nodes) == ['coordinator', 'simulation', 'tracker', 'monitor']
    robots = load_scenario(str(PAPER_SCENARIO)).robot_names
    assert [node.namespace for node in nodes['tracker']] == [f'/{robot}' for robot in robots]
    assert [node.parameters['robot_name'] for node in nodes['tracker']] == robots
    shipped = str(ament_prefix / 'config' / 'paper_delays.yaml')
    for node in result.nodes:
        assert node.package == 'skidsync_ros'
        assert node.executable in console_scripts()
        assert node.parameters['delays_file'] == shipped
        assert node.parameter_files == []          # a path, not the 35 KB parameter tree
        assert node.remappings == []
        assert node.output == 'screen'
    assert nodes['simulation'][0].parameters['scenario_file'] == str(
        ament_prefix / 'config' / 'paper_scenario.yaml')
    assert nodes['coordinator'][0].parameters['state_file'] == ''
    assert [node.fully_qualified_name for node in result.nodes] == (
        ['/coordinator', '/simulation'] + [f'/{robot}/tracker' for robot in robots]
        + ['/monitor'])


@pytest.mark.pure
def test_clocks_are_consistent(launch_file: Any, ament_prefix: Path) -> None:
    """Simulated: every node but the clock source on sim time. Real: no sim, wall time."""
    simulated = run(launch_file)
    for node in simulated.nodes:
        expected = node.executable != 'simulation'
        assert node.parameters['use_sim_time'] is expected, node.fully_qualified_name
    real = run(launch_file, simulation='false')
    assert 'simulation' not in by_executable(real)
    assert len(by_executable(real)['tracker']) == 3
    assert all(node.parameters['use_sim_time'] is False for node in real.nodes)


@pytest.mark.pure
def test_namespace_puts_the_whole_fleet_under_it(launch_file: Any, ament_prefix: Path) -> None:
    """namespace:=fleet_a: every node under /fleet_a, trackers in /fleet_a/<robot>, own clock."""
    result = run(launch_file, namespace='fleet_a', state_file='/var/tmp/grants.json',
                 pacing='lockstep', seed='7')
    nodes = by_executable(result)
    assert [node.namespace for node in result.nodes] == (
        ['/fleet_a', '/fleet_a'] + [f'/fleet_a/robot{k}' for k in (1, 2, 3)] + ['/fleet_a'])
    for node in result.nodes:
        assert node.remappings == [('/clock', '/fleet_a/clock')]
        assert '-r' in node.ros_arguments() and '/clock:=/fleet_a/clock' in \
            node.ros_arguments()
    assert nodes['coordinator'][0].parameters['state_file'] == '/var/tmp/grants.json'
    assert nodes['simulation'][0].parameters['pacing'] == 'lockstep'
    assert nodes['simulation'][0].parameters['seed'] == 7


@pytest.mark.pure
def test_trackers_follow_the_scenario(launch_file: Any, tmp_path: Path) -> None:
    """A two-robot scenario gives two trackers, named after its robots; paths made absolute."""
    delays = tmp_path / 'minimal_delays.yaml'
    result = run(launch_file, scenario=str(MINIMAL_SCENARIO), delays_file=str(delays))
    trackers = by_executable(result)['tracker']
    robots = load_scenario(str(MINIMAL_SCENARIO)).robot_names
    assert len(robots) == 2
    assert [node.parameters['robot_name'] for node in trackers] == robots
    assert all(node.parameters['delays_file'] == str(delays) for node in result.nodes)


@pytest.mark.pure
def test_route_mode_starts_trackers_without_a_delays_file(launch_file: Any,
                                                          ament_prefix: Path) -> None:
    """mode:=route: coordinator and trackers get the robot type only, for the robots given."""
    result = run(launch_file, mode='route', robots='robot1, robot3')
    nodes = by_executable(result)
    shipped_tube = str(ament_prefix / 'config' / 'paper_delays.yaml')
    shipped_scenario = str(ament_prefix / 'config' / 'paper_scenario.yaml')
    robot_type = {'tube_file': shipped_tube, 'scenario_file': shipped_scenario,
                  'use_sim_time': True}
    assert nodes['coordinator'][0].parameters == dict(
        robot_type, mode='route', robots=['robot1', 'robot3'], state_file='')
    assert [node.namespace for node in nodes['tracker']] == ['/robot1', '/robot3']
    assert [node.parameters for node in nodes['tracker']] == [
        dict(robot_type, robot_name='robot1'), dict(robot_type, robot_name='robot3')]
    assert nodes['simulation'][0].parameters['robot_subset'] == ['robot1', 'robot3']
    assert nodes['simulation'][0].parameters['delays_file'] == shipped_tube
    assert nodes['monitor'][0].parameters['delays_file'] == shipped_tube
    everyone = by_executable(run(launch_file, mode='route'))
    assert [node.parameters['robot_name'] for node in everyone['tracker']] == \
        load_scenario(str(PAPER_SCENARIO)).robot_names
    # A real fleet (no simulation) may name robots the scenario does not place.
    real = by_executable(run(launch_file, mode='route', robots='amr_a,amr_b',
                             simulation='false'))
    assert [node.namespace for node in real['tracker']] == ['/amr_a', '/amr_b']
    assert real['coordinator'][0].parameters['robots'] == ['amr_a', 'amr_b']
    assert all('delays_file' not in node.parameters for node in real['tracker'])


@pytest.mark.parametrize('arguments, message', [
    ({'mode': 'route', 'delays_file': str(PAPER_DELAYS)}, 'route mode takes no delays file'),
    ({'tube_file': str(PAPER_DELAYS)}, 'belong to route mode: add mode:=route'),
    ({'robots': 'robot1'}, 'belong to route mode: add mode:=route'),
    ({'mode': 'route', 'scenario': str(MINIMAL_SCENARIO)}, 'scenario and tube_file: give both'),
    ({'mode': 'route', 'robots': 'robot1,,robot2'}, "expected comma-separated ROS name tokens, "
                                                    "got '' in"),
    ({'mode': 'route', 'robots': 'robot1,robot1'}, 'expected distinct names'),
    ({'mode': 'route', 'robots': 'robot1,robot9'}, r"not \['robot9'\]"),
    ({'mode': 'routes'}, "argument 'mode' expected one of"),
    ({'scenario': str(MINIMAL_SCENARIO)}, 'give both'),
    ({'delays_file': str(PAPER_DELAYS)}, 'give both'),
    ({'simulation': 'yes'}, 'launch argument simulation: expected true or false'),
    ({'rviz': '1'}, 'launch argument rviz: expected true or false'),
    ({'seed': 'one'}, 'launch argument seed: expected an integer'),
    ({'pacing': 'fast'}, "argument 'pacing' expected one of"),
])
@pytest.mark.pure
def test_bad_arguments_fail_with_one_line(launch_file: Any, ament_prefix: Path,
                                          arguments: dict[str, str], message: str) -> None:
    """A scenario without its delays file, or a boolean that is not true/false."""
    with pytest.raises(ValueError, match=message):
        run(launch_file, **arguments)


@pytest.mark.pure
def test_rviz_option(launch_file: Any, ament_prefix: Path) -> None:
    """rviz:=true adds rviz2 with the shipped config, on the fleet's clock."""
    assert 'rviz2' not in by_executable(run(launch_file))
    rviz = by_executable(run(launch_file, rviz='true', namespace='fleet_b'))['rviz2'][0]
    config = Path(rviz.arguments[rviz.arguments.index('-d') + 1])
    assert config.name == 'fleet.rviz' and config.is_file()
    assert rviz.parameters == {'use_sim_time': True}
    assert rviz.remappings == [('/clock', '/fleet_b/clock')]


@pytest.mark.pure
def test_every_argument_is_declared_with_a_description(
        launch_file: Any, ament_prefix: Path) -> None:
    """ros2 launch --show-args lists them; the README's arguments are the declared ones."""
    result = run(launch_file)
    assert set(result.declared) == {'scenario', 'delays_file', 'state_file', 'namespace',
                                    'simulation', 'pacing', 'seed', 'rviz', 'mode',
                                    'tube_file', 'robots'}
    assert all(len(argument.description) > 20 for argument in result.declared.values())
    assert run(launch_file, namespac='x').undeclared == ['namespac']


def node_classes() -> dict[str, type]:
    """Map each executable the launch file starts to its node class."""
    from skidsync_ros.nodes.coordinator import Coordinator
    from skidsync_ros.nodes.monitor import MonitorNode
    from skidsync_ros.nodes.simulation import Simulation
    from skidsync_ros.nodes.tracker import TrackerNode
    return {'coordinator': Coordinator, 'simulation': Simulation, 'tracker': TrackerNode,
            'monitor': MonitorNode}


@pytest.mark.ros
@pytest.mark.parametrize('namespace', ['', 'fleet_c'])
@pytest.mark.parametrize('executable', ['coordinator', 'simulation', 'tracker', 'monitor'])
def test_every_parameter_exists_in_the_node_that_receives_it(
        launch_file: Any, ament_prefix: Path, tmp_path: Path, executable: str,
        namespace: str) -> None:
    """Build each launched node with exactly its launch parameters; each must be declared."""
    launched_nodes = []
    for mode in ('offline', 'route'):        # both modes on one domain
        result = run(launch_file, namespace=namespace, mode=mode,
                     state_file=str(tmp_path / f'{mode}_grants.json'))
        assert {node.executable for node in result.nodes} == set(node_classes())
        launched_nodes += [node for node in result.nodes if node.executable == executable]
    harness = RosHarness(domain_id(__file__))
    context = harness.context
    try:
        for launched in launched_nodes:
            overrides = [Parameter(name, value=value)
                         for name, value in launched.parameters.items()]
            node = node_classes()[executable](
                context=context, namespace=launched.namespace,
                parameter_overrides=overrides,
                automatically_declare_parameters_from_overrides=False,
                cli_args=launched.ros_arguments())
            try:
                unknown = [name for name in launched.parameters
                           if not node.has_parameter(name)]
                assert not unknown, f'{launched.fully_qualified_name} ignores {unknown}'
                assert node.get_fully_qualified_name() == launched.fully_qualified_name
                for name, value in launched.parameters.items():
                    assert node.get_parameter(name).value == value, name
            finally:
                node.destroy_node()
    finally:
        harness.close()


def wait_until(condition: Any, what: str) -> None:
    """Poll a graph condition; fail after 30 s (a hang detector, not a timing check)."""
    wait_for(condition, 30.0, what, period=0.05)


@pytest.mark.parametrize('namespace', ['', 'fleet_d'])
@pytest.mark.ros
def test_launched_fleet_is_wired(launch_file: Any, ament_prefix: Path, tmp_path: Path,
                                 namespace: str) -> None:
    """
    All launched nodes in one process: each robot's plan, odom, service and pose meet.

    Both modes, one after the other on one domain; in route mode the coordinator also
    reads each tracker's robot's route.
    """
    harness = RosHarness(domain_id(__file__))
    try:
        for mode in ('offline', 'route'):
            result = run(launch_file, namespace=namespace, mode=mode,
                         state_file=str(tmp_path / f'{mode}_grants.json'))
            check_wiring(harness, result, namespace, mode)
    finally:
        harness.close()


def check_wiring(harness: RosHarness, result: launch_standin.LaunchResult, namespace: str,
                 mode: str) -> None:
    """Build the launched nodes in the harness's context, check their topics meet, end them."""
    nodes: dict[str, Any] = {}
    try:
        for launched in result.nodes:
            nodes[launched.fully_qualified_name] = node_classes()[launched.executable](
                context=harness.context, namespace=launched.namespace,
                parameter_overrides=[Parameter(name, value=value)
                                     for name, value in launched.parameters.items()],
                automatically_declare_parameters_from_overrides=False,
                cli_args=launched.ros_arguments())
        prefix = f'/{namespace}' if namespace else ''
        monitor = nodes[f'{prefix}/monitor']
        coordinator = nodes[f'{prefix}/coordinator']
        assert coordinator.route_mode is (mode == 'route')
        for name, node in nodes.items():
            if not name.endswith('/tracker'):
                continue
            assert node.route_mode is (mode == 'route')
            plan, odom = node.resolve_topic_name('plan'), node.resolve_topic_name('odom')
            service = node.resolve_service_name('request_start')
            assert plan.startswith(f'{prefix}/robot')
            # The simulation was created after the coordinator in this one participant: once
            # the graph shows its odom publisher, it shows the coordinator's endpoints too.
            wait_until(lambda: node.count_publishers(odom) >= 1, f'a publisher of {odom}')
            wait_until(lambda: node.count_subscribers(node.resolve_topic_name('cmd_vel')) >= 1,
                       f'the simulation subscribed to {name} cmd_vel')
            assert node.count_publishers(plan) >= 1, f'no publisher of {plan}'
            assert service in dict(monitor.get_service_names_and_types()), f'no {service}'
            pose = odom.rsplit('/', 1)[0] + '/pose'
            assert node.count_subscribers(pose) >= 1, f'the monitor does not read {pose}'
            route = plan.rsplit('/', 1)[0] + '/route'
            assert (node.count_subscribers(route) >= 1) is (mode == 'route'), route
    finally:
        for node in nodes.values():
            node.destroy_node()


@pytest.mark.pure
def test_rviz_config_shows_markers_plans_and_poses() -> None:
    """rviz/fleet.rviz: frame map, the monitor's markers, each paper robot's plan and pose."""
    import yaml
    config = yaml.safe_load((ROOT / 'rviz' / 'fleet.rviz').read_text(encoding='utf-8'))
    manager = config['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == 'map'
    shown = {(display['Class'], display['Topic']['Value']): display
             for display in manager['Displays'] if 'Topic' in display}
    assert ('rviz_default_plugins/MarkerArray', 'markers') in shown
    for robot in load_scenario(str(PAPER_SCENARIO)).robot_names:
        plan = shown[('rviz_default_plugins/Path', f'{robot}/plan')]
        # The coordinator latches plans (TRANSIENT_LOCAL): a volatile display misses them.
        assert plan['Topic']['Durability Policy'] == 'Transient Local'
        assert ('rviz_default_plugins/Pose', f'{robot}/pose') in shown
    assert all(not topic.startswith('/') for _, topic in shown)


@pytest.mark.pure
def test_standin_checks_what_launch_checks() -> None:
    """The stand-in refuses what launch/launch_ros refuse, so the checks above can fail."""
    standin = launch_standin
    with pytest.raises(TypeError, match='parameter bad'):
        standin.Node(executable='x', parameters=[{'bad': None}])
    with pytest.raises(TypeError, match='parameter mixed'):
        standin.Node(executable='x', parameters=[{'mixed': [1, 'a']}])
    assert standin.Node(executable='x', parameters=[{'a': {'b': 1.5}}]).parameters == \
        {'a.b': 1.5}
    required = standin.LaunchDescription([standin.DeclareLaunchArgument('needed')])
    with pytest.raises(standin.SubstitutionFailure, match='needed'):
        standin.visit(required)
    with pytest.raises(standin.SubstitutionFailure, match='nowhere'):
        standin.LaunchConfiguration('nowhere').perform(standin.LaunchContext())
    chosen = standin.LaunchDescription([standin.DeclareLaunchArgument(
        'mode', default_value='a', choices=['a', 'b'])])
    with pytest.raises(ValueError, match="expected one of"):
        standin.visit(chosen, {'mode': 'c'})
    # Outside ``installed()`` (the fixture), no stand-in is left on sys.modules.
    assert not any('stand-in' in (getattr(sys.modules.get(name), '__doc__', '') or '')
                   for name in ('launch', 'launch.actions', 'launch_ros', 'launch_ros.actions'))
