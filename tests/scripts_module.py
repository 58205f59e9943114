"""A script imported as a module, for tests that call its functions rather than run it."""

import importlib.util
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parent.parent


def load_script(path: str) -> ModuleType:
    """``path`` (relative to the repository, e.g. ``scripts/benchmark.py``) executed as the module
    ``<stem>_script``; its ``main`` is not run."""
    spec = importlib.util.spec_from_file_location(f"{Path(path).stem}_script", REPO / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
