"""Durable file writes: a file on disk is either the old one or the complete new one."""

from __future__ import annotations

import os
from pathlib import Path
import tempfile


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """
    Write ``text`` to ``path`` atomically and durably.

    The text goes to a temporary file in the same directory, which is flushed, fsynced
    and renamed over the target; the directory is fsynced too. A crash at any moment
    leaves either the previous file or the new one, never a partial file.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path('.')
    directory.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(prefix=f'.{target.name}.', suffix='.tmp',
                                             dir=directory)
    try:
        with os.fdopen(descriptor, 'w', encoding='utf-8') as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise
    try:
        directory_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(directory_fd)
    finally:
        os.close(directory_fd)
