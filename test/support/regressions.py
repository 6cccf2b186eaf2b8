"""The regression files of ``test/regressions``: their expected outcome, read from the file."""

from __future__ import annotations

from pathlib import Path
from typing import Optional


def expectation(path: Path) -> tuple[str, Optional[str], list[str]]:
    """
    Read the '# expect:' and '# message:' header lines of a regression file.

    Return the outcome (``InputError`` or ``valid``), the key the error names (``-``: none)
    and the fragments its message must contain. Bytes that are not UTF-8 (a regression of
    the encoding check) are read as replacement characters.
    """
    outcome, key, fragments = '', None, []
    for line in path.read_bytes().decode('utf-8', errors='replace').splitlines():
        if line.startswith('# expect: '):
            words = line[len('# expect: '):].split()
            outcome = words[0]
            if len(words) > 1:
                key = None if words[1] == '-' else words[1]
        elif line.startswith('# message: '):
            fragments.append(line[len('# message: '):])
    return outcome, key, fragments
