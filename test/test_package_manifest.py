"""
package.xml declares every package the code imports, and nothing it does not use.

``rosdep install`` only installs what package.xml names, so an import without a
declaration works here (the venv has everything) and fails on a fresh Jazzy machine. The
check walks the imports (``ast``) of the package sources and the launch files against the
``exec_depend``/``depend`` keys, and of the tests against those plus ``test_depend``.

A ROS package is imported under its own name (``rclpy``, ``std_msgs``...). The other
modules map to rosdep keys of ros/rosdistro ``rosdep/python.yaml`` through
:data:`PYTHON_MODULE_KEYS` (module -> key); a module in neither is undeclared.

``rosdep install`` also stops at a key it cannot resolve, and rosdep cannot run here. So
every key of package.xml is listed in :data:`VERIFIED_KEYS` with where it was found in
ros/rosdistro (the commits read are named there), or in :data:`UNVERIFIED_KEYS` with why
it could not be found; the README names the unverified ones. Names that are no keys
(:data:`NOT_KEYS`, looked up in the same files) are refused.
"""

from __future__ import annotations

import ast
from pathlib import Path
import sys
from typing import Iterable
import xml.etree.ElementTree as ElementTree

import pytest

pytestmark = pytest.mark.pure
ROOT = Path(__file__).resolve().parents[1]
PACKAGE_NAME = 'skidsync_ros'

#: Python modules that are not ROS packages -> their rosdep key (ros/rosdistro
#: rosdep/python.yaml). cvxpy has no Debian/Ubuntu package: the -pip key installs it
#: from PyPI, together with clarabel, osqp and scs (dependencies of the cvxpy
#: distribution), so Clarabel, which the tube synthesis selects by name and the window
#: SOCPs call directly (core/offline/windows/exact.py), comes with cvxpy's key.
PYTHON_MODULE_KEYS = {
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib',
    'cvxpy': 'python3-cvxpy-pip',
    'clarabel': 'python3-cvxpy-pip',
    'rosbags': 'python3-rosbags-pip',
    'pytest': 'python3-pytest',
    'hypothesis': 'python3-hypothesis',
}

#: Modules the tests import only through ``pytest.importorskip`` and that are deliberately
#: not dependencies, with the reason.
OPTIONAL_TEST_MODULES = {
    'ament_copyright': 'test_lint.py skips it: the sources carry no copyright headers',
    'mcap': 'test_bag_recording.py skips its second reader without it: the MCAP Python '
            'reader has no key in rosdep/python.yaml (NOT_KEYS)',
}

#: Where each key of package.xml was found in ros/rosdistro, read with the repository
#: search of the development machine:
#: - ROS packages: jazzy/distribution.yaml at commit
#:   0006cdad667d515a8328dae16964acbaf8fe1ad7 (``release: packages`` of the repository);
#: - system keys: rosdep/python.yaml at commit 000730dc5f916eb05b15d3f183bd1c17bf1b4722.
VERIFIED_KEYS = {
    'rclpy': 'distribution.yaml, repository rclpy (7.1.6-1)',
    'rcl_interfaces': 'distribution.yaml, repository rcl_interfaces',
    'builtin_interfaces': 'distribution.yaml, repository rcl_interfaces',
    'rosgraph_msgs': 'distribution.yaml, repository rcl_interfaces',
    'ament_index_python': 'distribution.yaml, repository ament_index',
    'std_msgs': 'distribution.yaml, repository common_interfaces',
    'std_srvs': 'distribution.yaml, repository common_interfaces',
    'geometry_msgs': 'distribution.yaml, repository common_interfaces',
    'nav_msgs': 'distribution.yaml, repository common_interfaces',
    'diagnostic_msgs': 'distribution.yaml, repository common_interfaces',
    'visualization_msgs': 'distribution.yaml, repository common_interfaces',
    'launch': 'distribution.yaml, repository launch',
    'launch_ros': 'distribution.yaml, repository launch_ros',
    'ament_flake8': 'distribution.yaml, repository ament_lint',
    'ament_pep257': 'distribution.yaml, repository ament_lint',
    'python3-numpy': 'python.yaml, ubuntu: [python3-numpy]',
    'python3-scipy': 'python.yaml, ubuntu: [python3-scipy]',
    'python3-yaml': 'python.yaml, ubuntu: [python3-yaml]',
    'python3-matplotlib': 'python.yaml, ubuntu: [python3-matplotlib]',
    'python3-pytest': 'python.yaml, ubuntu: [python3-pytest]',
    'python3-hypothesis': 'python.yaml, ubuntu: [python3-hypothesis]',
    # An alias of the legacy python-cvxpy-pip (anchor migrate_eol_2025_04_30_python3_cvxpy_pip).
    'python3-cvxpy-pip': 'python.yaml, alias of python-cvxpy-pip: ubuntu pip packages [cvxpy]',
}
#: Keys of package.xml that the files above do not contain, with what is known of them.
UNVERIFIED_KEYS = {
    'python3-rosbags-pip': 'not in that copy of rosdep/python.yaml; ros/rosdistro pull '
                           'request 37795 "Add python3-rosbags-pip" was merged',
}
#: Names that are no rosdep keys in the same files (package.xml must not use them).
NOT_KEYS = {
    'python3-cvxpy': 'cvxpy has no Debian or Ubuntu package; only python3-cvxpy-pip exists',
    'python3-clarabel-pip': 'no key; the cvxpy distribution requires clarabel (cvxpy 1.9.3: '
                            "'clarabel>=0.5.0' in importlib.metadata.requires('cvxpy'))",
    'python3-clarabel': 'no key',
    'python3-mcap': 'no key (the ROS package mcap_vendor is the C++ library)',
    'python3-mcap-pip': 'no key',
}


def imported_top_level(source: str, filename: str = '<source>') -> set[str]:
    """Top-level names of the absolute imports (and ``importorskip`` calls) in ``source``."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split('.')[0])
        elif isinstance(node, ast.Call) and getattr(node.func, 'attr', '') == 'importorskip' \
                and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            names.add(node.args[0].value.split('.')[0])
    return names


def third_party(names: Iterable[str], local: Iterable[str] = ()) -> set[str]:
    """Drop the standard library, the package itself and local modules."""
    skip = set(sys.stdlib_module_names) | {PACKAGE_NAME, '__future__'} | set(local)
    return {name for name in names if name not in skip}


def declared_keys(package_xml: str, tags: Iterable[str]) -> set[str]:
    """Return the dependency keys of the given tags in a package.xml text."""
    root = ElementTree.fromstring(package_xml)
    return {(element.text or '').strip() for tag in tags for element in root.iter(tag)}


def key_of(module: str) -> str:
    """Return the rosdep key that installs a module (ROS packages: their own name)."""
    return PYTHON_MODULE_KEYS.get(module, module)


def undeclared(modules: Iterable[str], keys: set[str]) -> dict[str, str]:
    """Modules whose key is not declared -> the key they need."""
    return {module: key_of(module) for module in sorted(modules) if key_of(module) not in keys}


def sources(*patterns: str) -> dict[str, str]:
    """Relative path -> text of the files matching the glob patterns under the root."""
    return {str(path.relative_to(ROOT)): path.read_text(encoding='utf-8')
            for pattern in patterns for path in sorted(ROOT.glob(pattern))}


def imports_of(files: dict[str, str], local: Iterable[str] = ()) -> dict[str, set[str]]:
    """Third-party module -> the files importing it."""
    found: dict[str, set[str]] = {}
    for name, text in files.items():
        for module in third_party(imported_top_level(text, name), local):
            found.setdefault(module, set()).add(name)
    return found


PACKAGE_XML = (ROOT / 'package.xml').read_text(encoding='utf-8')
RUN_KEYS = declared_keys(PACKAGE_XML, ('depend', 'exec_depend'))
TEST_KEYS = RUN_KEYS | declared_keys(PACKAGE_XML, ('test_depend',))
RUN_SOURCES = sources('skidsync_ros/**/*.py', 'launch/*.py')
TEST_SOURCES = sources('test/**/*.py')
LOCAL_TEST_MODULES = {Path(name).stem for name in TEST_SOURCES} | {'support'}


def test_every_module_the_package_imports_is_an_exec_depend() -> None:
    """An import of skidsync_ros/ or launch/ whose key package.xml lacks is reported."""
    used = imports_of(RUN_SOURCES)
    assert {'rclpy', 'rcl_interfaces', 'numpy', 'cvxpy', 'launch_ros'} <= set(used)
    missing = undeclared(used, RUN_KEYS)
    assert not missing, 'package.xml lacks exec_depend for: ' + ', '.join(
        f'{key} (import {module} in {sorted(used[module])[0]})'
        for module, key in missing.items())


def test_every_exec_depend_is_used() -> None:
    """No stale run dependency: each exec_depend is imported by the package or launch."""
    used_keys = {key_of(module) for module in imports_of(RUN_SOURCES)}
    assert not RUN_KEYS - used_keys, f'declared but never imported: {RUN_KEYS - used_keys}'


def test_every_module_the_tests_import_is_declared() -> None:
    """Test imports need an exec_depend or a test_depend (or are documented optional)."""
    used = imports_of(TEST_SOURCES, LOCAL_TEST_MODULES)
    missing = undeclared(set(used) - set(OPTIONAL_TEST_MODULES), TEST_KEYS)
    assert not missing, 'package.xml lacks test_depend for: ' + ', '.join(
        f'{key} (import {module} in {sorted(used[module])[0]})'
        for module, key in missing.items())


@pytest.mark.parametrize('source, expected', [
    ('import rclpy.node\nfrom std_msgs.msg import String\n', {'rclpy', 'std_msgs'}),
    ('from . import sibling\nimport os\nfrom skidsync_ros.core import tube\n', set()),
    ('import cvxpy as cp\n', {'cvxpy'}),
    ("ament = pytest.importorskip('ament_flake8.main')\n", {'ament_flake8'}),
])
def test_import_walk_finds_the_top_level_modules(source: str, expected: set[str]) -> None:
    """The walker sees plain, dotted and from-imports, skips relative and stdlib imports."""
    assert third_party(imported_top_level(source)) == expected


def test_an_undeclared_import_is_reported_with_its_key() -> None:
    """The check can fail: a package.xml without cvxpy's key and without tf2_ros."""
    manifest = PACKAGE_XML.replace('<exec_depend>python3-cvxpy-pip</exec_depend>', '')
    keys = declared_keys(manifest, ('exec_depend',))
    modules = third_party(imported_top_level('import cvxpy\nimport tf2_ros\nimport numpy\n'))
    assert undeclared(modules, keys) == {'cvxpy': 'python3-cvxpy-pip', 'tf2_ros': 'tf2_ros'}


def test_every_declared_key_was_looked_up() -> None:
    """Each key of package.xml is verified or explained, and no entry is stale."""
    declared = declared_keys(PACKAGE_XML, ('depend', 'exec_depend', 'build_depend',
                                           'test_depend', 'buildtool_depend'))
    listed = set(VERIFIED_KEYS) | set(UNVERIFIED_KEYS)
    assert not set(VERIFIED_KEYS) & set(UNVERIFIED_KEYS)
    assert declared - listed == set(), 'keys never looked up in ros/rosdistro'
    assert listed - declared == set(), 'looked-up keys package.xml no longer declares'
    assert not declared & set(NOT_KEYS), {key: NOT_KEYS[key] for key in declared & set(NOT_KEYS)}


def test_the_module_map_uses_looked_up_keys_only() -> None:
    """The module -> key map never names a key that is not in the lists above."""
    listed = set(VERIFIED_KEYS) | set(UNVERIFIED_KEYS)
    assert set(PYTHON_MODULE_KEYS.values()) <= listed
    assert not set(PYTHON_MODULE_KEYS.values()) & set(NOT_KEYS)


def test_readme_names_the_unverified_keys() -> None:
    """The README's "What cannot be checked here" names every key we could not verify."""
    readme = (ROOT / 'README.md').read_text(encoding='utf-8')
    section = readme.split('### What cannot be checked here', 1)[1].split('\n## ', 1)[0]
    for key in UNVERIFIED_KEYS:
        assert f'`{key}`' in section, key


def test_license_and_urls() -> None:
    """A license tag that matches the LICENSE file, setup.py's license and the urls."""
    root = ElementTree.fromstring(PACKAGE_XML)
    assert [element.text for element in root.iter('license')] == ['Apache-2.0']
    assert 'Apache License' in (ROOT / 'LICENSE').read_text(encoding='utf-8')[:200]
    assert "license='Apache-2.0'" in (ROOT / 'setup.py').read_text(encoding='utf-8')
    url_types = {element.get('type') for element in root.iter('url')}
    assert {'website', 'repository', 'bugtracker'} <= url_types


def test_setup_installs_the_launch_rviz_and_example_files() -> None:
    """Every launch file, RViz config and example scenario is in setup.py's data_files."""
    setup_tree = ast.parse((ROOT / 'setup.py').read_text(encoding='utf-8'))
    globs = {node.args[0].value for node in ast.walk(setup_tree)
             if isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'glob'}
    assert {'config/*.yaml', 'config/examples/*.yaml', 'launch/*.launch.py',
            'rviz/*.rviz'} <= globs
    for pattern in globs:
        assert list(ROOT.glob(pattern)), f'{pattern} installs nothing'
