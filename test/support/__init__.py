"""
Shared test support: the ROS harnesses, fixtures, the regression-file reader, stand-ins.

- ``ros_harness``: one rclpy Context and DDS domain per harness, spin helpers, the domain
  ids of every test file (``DOMAIN_RANGES``);
- ``coordinator_harness``: the coordinator's harness, sim clock, service call and process;
- ``fixtures``: small hand-made delays data and scenarios;
- ``regressions``: the expected outcome of a file of ``test/regressions``;
- ``launch_standin``: a stand-in for the ROS 2 launch tools these machines do not have.

Tests import ``support.<module>``: ``test/`` is not a package, and pytest's ``prepend``
import mode puts it on ``sys.path`` (the first directory without ``__init__.py`` above a
test file). ``test`` cannot be imported as a package (the standard library's own ``test``
package wins), so a benchmark run as ``python benchmarks/x.py`` loads this package by its
path, with no change to ``sys.path``::

    from importlib.util import module_from_spec, spec_from_file_location
    ROOT = Path(__file__).resolve().parents[1]
    _support = spec_from_file_location('support', ROOT / 'test' / 'support' / '__init__.py')
    sys.modules['support'] = module_from_spec(_support)
    _support.loader.exec_module(sys.modules['support'])
    from support.fixtures import make_delays  # noqa: E402

(a spec made from an ``__init__.py`` is a package's, so ``support.<module>`` then imports
from this directory).
"""
