"""
The package's import structure: no circles, and no import from a lower layer to a higher one.

The layers, lowest first, follow the method's phases (docs/design.md): common building
blocks, file readers and writers, the offline phase, the online phase, the simulator, the
report, the ROS nodes, the command-line tools. A module may import from its own layer and
from the layers below it. On top of that: ``core`` never imports rclpy (pure core, thin
ROS glue), and only the report draws with matplotlib.

The imports are read with :mod:`ast` (every ``import`` statement, at any depth, so an
import hidden inside a function counts too), and circles are found by
:class:`graphlib.TopologicalSorter`.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / 'skidsync_ros'

LAYERS = ('common', 'io', 'offline', 'online', 'sim', 'report', 'nodes', 'tools')


def module_name(path: Path) -> str:
    """Return the dotted module name of a file of the package."""
    parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
    if parts[-1] == '__init__':
        parts = parts[:-1]
    return '.'.join(parts)


def layer_of(module: str) -> str:
    """Return the layer of a module: its folder under ``core``, else its package."""
    parts = module.split('.')
    if len(parts) < 2:
        return 'common'
    if parts[1] == 'core':
        if len(parts) == 2:
            return 'common'
        if parts[2] not in LAYERS:
            raise KeyError(module)
        return parts[2]
    return parts[1]


def imported_modules(path: Path) -> set[str]:
    """Return every module a file imports (absolute names, at any depth of the file)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f'{node.module}.{alias.name}' for alias in node.names)
    return found


def package_graph() -> dict[str, set[str]]:
    """Map each module to the package's modules it imports (externals under '<external>')."""
    files = {module_name(path): path for path in PACKAGE.rglob('*.py')}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        imports = imported_modules(path)
        graph[module] = {name for name in imports if name in files and name != module}
        graph[module].add('<external>:' + ','.join(sorted(
            name.split('.')[0] for name in imports if not name.startswith('skidsync_ros'))))
    return graph


def internal(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Return the graph without the external-import markers."""
    return {module: {name for name in names if not name.startswith('<external>')}
            for module, names in graph.items()}


def external(graph: dict[str, set[str]], module: str) -> set[str]:
    """Return the top-level external packages a module imports."""
    marker = next(name for name in graph[module] if name.startswith('<external>'))
    return {name for name in marker.split(':', 1)[1].split(',') if name}


GRAPH = package_graph()


def test_every_module_has_a_layer() -> None:
    """Every core module lives in a layer folder (core/common, core/io, ...)."""
    unplaced = []
    for module in GRAPH:
        try:
            assert layer_of(module) in LAYERS
        except KeyError:
            unplaced.append(module)
    assert unplaced == []


def test_no_import_circle() -> None:
    """The import graph of the package is acyclic."""
    try:
        tuple(graphlib.TopologicalSorter(internal(GRAPH)).static_order())
    except graphlib.CycleError as error:
        pytest.fail(f'import circle: {" -> ".join(error.args[1])}')


def test_no_import_runs_back_up() -> None:
    """A module imports only from its own layer and the layers below it."""
    upward = [f'{module} ({layer_of(module)}) imports {name} ({layer_of(name)})'
              for module, names in internal(GRAPH).items() for name in sorted(names)
              if LAYERS.index(layer_of(name)) > LAYERS.index(layer_of(module))]
    assert upward == []


def test_core_is_free_of_ros_and_only_the_report_draws() -> None:
    """``core`` never imports rclpy or ROS messages; matplotlib only in the report layer."""
    ros_packages = {'rclpy', 'rosidl_runtime_py', 'std_msgs', 'geometry_msgs', 'nav_msgs',
                    'std_srvs', 'diagnostic_msgs', 'visualization_msgs', 'rcl_interfaces',
                    'builtin_interfaces', 'rosgraph_msgs'}
    offenders = []
    for module in GRAPH:
        packages = external(GRAPH, module)
        if module.startswith('skidsync_ros.core') and packages & ros_packages:
            offenders.append(f'{module}: {sorted(packages & ros_packages)}')
        if 'matplotlib' in packages and layer_of(module) != 'report':
            offenders.append(f'{module}: matplotlib')
    assert offenders == []


def test_the_checks_can_fail(tmp_path: Path) -> None:
    """An import hidden in a function is seen, and a circle is reported."""
    source = tmp_path / 'hidden.py'
    source.write_text('def f():\n    from skidsync_ros.core.offline.tube import Tube\n',
                      encoding='utf-8')
    assert 'skidsync_ros.core.offline.tube' in imported_modules(source)
    with pytest.raises(graphlib.CycleError):
        tuple(graphlib.TopologicalSorter({'a': {'b'}, 'b': {'a'}}).static_order())


def test_every_module_has_a_row_in_design_md() -> None:
    """docs/design.md's module table names every module (package __init__s excepted)."""
    table = (PACKAGE.parent / 'docs' / 'design.md').read_text(encoding='utf-8')
    missing = []
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(PACKAGE).parts
        if len(parts) == 1 or path.name == '__main__.py':
            continue
        folder = '/'.join(parts[:2]) if parts[0] == 'core' else parts[0]
        name = '/'.join(parts[2:] if parts[0] == 'core' else parts[1:])
        if path.name == '__init__.py' and name.count('/') == 0:
            continue                                  # a layer package, not a module
        if f'| `{folder}` | `{name}` |' not in table:
            missing.append(f'{folder}/{name}')
    assert not missing, f'add a row to docs/design.md for: {", ".join(missing)}'
