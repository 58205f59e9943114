"""A dataset's fingerprint: what a training state records of the data it was trained on, so that
resuming it on other data is refused rather than silently mixing the two."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np


def fingerprint(arrays: Iterable[np.ndarray]) -> str:
    """SHA-256 (hex) over each array's dtype, shape and bytes, in order: equal for the same data
    split the same way, different if any value, dtype, shape or split differs."""
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()
