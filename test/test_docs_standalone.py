"""
The repository stands alone: no pointer into ``shared/`` and no path of a build machine.

The README, docs/, config/, the package sources, the launch files and the RViz config
must read the same in a fresh clone on any machine: they cite the paper by title (and our
own errata in docs/paper-errata.md, the test vectors in docs/test-vectors.md), and never
name ``/work``, ``/tmp``, ``/root`` or ``/home`` paths. Files that others own and that
still break the rule are listed in :data:`PENDING` with the owner's fix: strict xfail, so
the entry must be removed when the file is fixed.
"""

from __future__ import annotations

from pathlib import Path
import re

import pytest

pytestmark = pytest.mark.pure
ROOT = Path(__file__).resolve().parents[1]
PATTERNS = ('README.md', 'docs/**/*', 'config/**/*', 'skidsync_ros/**/*.py',
            'launch/**/*', 'rviz/**/*', 'package.xml', 'setup.py', 'setup.cfg', 'Makefile')
TEXT_SUFFIXES = {'', '.md', '.py', '.yaml', '.yml', '.json', '.csv', '.rviz', '.xml', '.cfg',
                 '.txt'}

#: ``shared/`` as a path component, and absolute scratch or home paths of a machine
#: (``/tmp``, ``/var/tmp``, ...). A path component inside a longer path or a URL's
#: ``/home`` is not matched (preceded by a name character); ``/var/lib`` and ``/opt/ros``
#: are deployment paths of a real robot and are allowed.
SHARED = re.compile(r'(?<![\w.~-])shared/')
MACHINE_PATH = re.compile(r'(?<![\w.~:-])/(?:work|tmp|var/tmp|root|home)(?:/|\b)')

#: Files owned by others that still break the rule, with the fix reported to their owner.
PENDING: dict[str, str] = {}


def offences(text: str) -> list[str]:
    """Return each line of ``text`` that names shared/ or a machine path, numbered."""
    return [f'{number}: {line.strip()}' for number, line in enumerate(text.splitlines(), 1)
            if SHARED.search(line) or MACHINE_PATH.search(line)]


def checked_files() -> list[str]:
    """Relative paths of the text files the rule covers."""
    found = set()
    for pattern in PATTERNS:
        for path in ROOT.glob(pattern):
            if path.is_file() and path.suffix in TEXT_SUFFIXES and '__pycache__' not in \
                    path.parts:
                found.add(str(path.relative_to(ROOT)))
    return sorted(found)


def file_cases() -> list:
    """One case per file, strict xfail for the pending ones."""
    cases = []
    for name in checked_files():
        marks = [pytest.mark.xfail(strict=True, reason=PENDING[name])] if name in PENDING \
            else []
        cases.append(pytest.param(name, marks=marks, id=name))
    return cases


@pytest.mark.parametrize('name', file_cases())
def test_no_shared_reference_or_machine_path(name: str) -> None:
    """Each file reads the same on any machine."""
    found = offences((ROOT / name).read_text(encoding='utf-8', errors='replace'))
    assert not found, f'{name}:\n' + '\n'.join(found)


def test_the_rule_covers_the_docs_and_the_package() -> None:
    """The walk sees the files the rule is about (it cannot pass by checking nothing)."""
    files = checked_files()
    for name in ('README.md', 'docs/design.md', 'docs/paper-errata.md', 'docs/test-vectors.md',
                 'config/examples/minimal_scenario.yaml',
                 'skidsync_ros/core/offline/windows/__init__.py',
                 'launch/fleet.launch.py', 'rviz/fleet.rviz', 'package.xml'):
        assert name in files
    assert set(PENDING) <= set(files)


@pytest.mark.parametrize('line, bad', [
    ('the paper in `shared/seeds/` (Sect. II)', True),
    ('case two-crossings of `/work/shared/design/test-vectors.md`', True),
    ('- scenario: /work/main/config/paper_scenario.yaml', True),
    ('written to /tmp/run and read back', True),
    ('see /root/.cache', True),
    ('a state file such as -p state_file:=/var/tmp/coordinator.json', True),
    ('a state file such as -p state_file:=/var/lib/skidsync/state.json', False),
    ('install into share/skidsync_ros/config', False),
    ('https://example.com/home/page and docs/test-vectors.md', False),
    ('.venv/bin/python -m skidsync_ros.tools.rosutil', False),
])
def test_detector(line: str, bad: bool) -> None:
    """The patterns catch shared/ and machine paths and leave ordinary paths alone."""
    assert bool(offences(line)) is bad


def test_paper_notes_references_resolve_to_errata_sections() -> None:
    """Every "paper-notes N" cited in docs, sources and tests is a section of the errata."""
    errata = (ROOT / 'docs' / 'paper-errata.md').read_text(encoding='utf-8')
    sections = {int(number) for number in re.findall(r'^## (\d+)\. ', errata, re.MULTILINE)}
    assert sections == {1, 2, 3, 4, 5} and '**paper-notes 1**' in errata
    cited: dict[int, str] = {}
    for name in checked_files() + sorted(str(path.relative_to(ROOT))
                                         for path in ROOT.glob('test/**/*.py')):
        text = (ROOT / name).read_text(encoding='utf-8', errors='replace')
        for match in re.finditer(r'paper-notes(?: section)? (\d+)(?:-(\d+))?', text):
            for number in filter(None, match.groups()):
                cited.setdefault(int(number), name)
    assert cited and set(cited) <= sections, f'no such errata section: {cited}'


def test_docs_cite_the_paper_by_title() -> None:
    """README and the errata name the paper; the errata and vectors are linked."""
    title = ('Set-theoretic Time-based Trajectory Synchronization Approach for Skid-Steered '
             'Robotic units subject to Constraints, Uncertainties, and External Disturbances')
    readme = ' '.join((ROOT / 'README.md').read_text(encoding='utf-8').split())
    errata = ' '.join((ROOT / 'docs' / 'paper-errata.md').read_text(encoding='utf-8').split())
    assert title in readme and title in errata
    assert 'docs/paper-errata.md' in readme and 'docs/test-vectors.md' in readme
