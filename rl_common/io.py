"""File I/O that every package shares: atomic writes (a reader sees the old file or the new one, never half of
one) and the fingerprint of arrays (what a saved training state records of the data it was trained on)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _settle(path: Path) -> None:
    """Before the rename: give the files under ``path`` (a file or a directory) the mode ``open`` would (0666 less
    the umask; safetensors writes 0600, which leaves a shared checkpoint or a shipped agent unreadable to others),
    and flush them and the directory to the disk (a rename is atomic, but without this a power cut can leave the
    new name on empty or partial data)."""
    umask = os.umask(0)
    os.umask(umask)
    for file in [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]:
        os.chmod(file, 0o666 & ~umask)
        with open(file, "rb") as handle:
            os.fsync(handle.fileno())
    _fsync_dir(path if path.is_dir() else path.parent)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # a platform that cannot open a directory (Windows): its renames are flushed by the OS
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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
    :func:`recover` (which readers of such directories call) puts it back. A
    directory holding a name that the new version lacks is not replaced
    (``FileExistsError``): the swap would delete what some other writer put there.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)) / path.name
    try:
        yield tmp
        _settle(tmp)
        if tmp.is_dir() and recover(path).is_dir():
            foreign = sorted(set(os.listdir(path)) - set(os.listdir(tmp)))
            if foreign:
                raise FileExistsError(f"refusing to replace {path}: it holds {foreign[:5]}, which are not part of "
                                      f"what is written there ({sorted(os.listdir(tmp))}); write to another "
                                      f"directory, or remove them")
            old = _previous(path)
            for attempt in range(3):
                shutil.rmtree(old, ignore_errors=True)
                os.replace(path, old)
                try:
                    os.replace(tmp, path)  # a kill before this line leaves only `old`: see recover()
                    break
                except OSError:  # a reader's recover() put `old` back between the renames: swap again
                    if attempt == 2 or not path.is_dir():
                        raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
        _fsync_dir(path.parent)  # the renames themselves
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


def fingerprint(arrays: Iterable[np.ndarray]) -> str:
    """SHA-256 (hex) over each array's dtype, shape and bytes, in order: equal for the same data
    split the same way, different if any value, dtype, shape or split differs. A training state records it,
    so that resuming on other data is refused rather than silently mixing the two."""
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()
