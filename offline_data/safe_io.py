"""Atomic writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path


def _previous(path: Path) -> Path:
    """Where :func:`atomic_path` keeps a directory's previous version while it swaps in the new one."""
    return path.with_name(f".{path.name}.old")


@contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    Works for a file or a directory written at the yielded path. A file is
    replaced by one rename. A directory cannot be renamed over a non-empty one,
    so it is swapped by two: the old version to ``.<name>.old``, then the new one
    to ``path``. A process killed between them leaves only ``.<name>.old``;
    :func:`recover` (which readers of such directories call) puts it back.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)) / path.name
    try:
        yield tmp
        if tmp.is_dir() and recover(path).is_dir():
            old = _previous(path)
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)  # a kill before this line leaves only `old`: see recover()
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)


def recover(path: str | os.PathLike) -> Path:
    """``path``, after undoing a directory swap of :func:`atomic_path` that was cut off between its two
    renames: if ``path`` is missing and its previous version ``.<name>.old`` is there, that version is
    renamed back (one rename, so this is itself safe to cut off). A reader then sees the last complete
    version; a training checkpoint loses at most one checkpoint interval."""
    path = Path(path)
    previous = _previous(path)
    if not os.path.lexists(path) and previous.is_dir():
        try:
            os.replace(previous, path)
        except OSError:  # another process recovered it, or wrote a new version, first
            if not path.exists():
                raise
    return path


def write_json(path: str | os.PathLike, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
