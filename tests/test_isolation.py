"""A test run is isolated from the user's machine."""

import tempfile
from pathlib import Path

from offline_data.minari_write import datasets_root


def test_minari_reads_a_temporary_root_never_the_users_datasets():
    root = datasets_root()
    assert Path(tempfile.gettempdir()).resolve() in root.parents
    assert (Path.home() / ".minari").resolve() not in (root, *root.parents)
