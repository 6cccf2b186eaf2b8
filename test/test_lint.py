"""Code style, as ament's linters check it in a ROS 2 workspace (flake8 and pep257)."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = [str(ROOT / name)
         for name in ('skidsync_ros', 'test', 'benchmarks', 'launch', 'scripts')]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8() -> None:
    """ament_flake8: 99 columns, single quotes, ament's configuration."""
    ament_flake8 = pytest.importorskip('ament_flake8.main')
    rc, errors = ament_flake8.main_with_errors(argv=PATHS)
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257() -> None:
    """ament_pep257 on the package (docstring conventions)."""
    ament_pep257 = pytest.importorskip('ament_pep257.main')
    rc = ament_pep257.main(argv=[str(ROOT / name) for name in ('skidsync_ros', 'test', 'launch')])
    assert rc == 0, 'Found code style errors / warnings'


@pytest.mark.copyright
@pytest.mark.linter
def test_copyright() -> None:
    """ament_copyright, where it can be imported (it has no PyPI wheel)."""
    ament_copyright = pytest.importorskip('ament_copyright.main')
    rc = ament_copyright.main(argv=[str(ROOT / 'skidsync_ros'), str(ROOT / 'test')])
    assert rc == 0, 'Found errors'
