"""A script imported as a module, for tests that call its functions rather than run it."""

import importlib.util
import re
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



def check_help(path: str, before: list[str], option: str, default: str, capsys) -> None:
    """The ``--help`` of the script at ``path`` (after the arguments ``before``) shows ``option``'s default, and no
    option's default is None or False (HelpFormatter leaves those out)."""
    import pytest

    with pytest.raises(SystemExit) as stop:
        load_script(path).main([*before, "--help"])
    assert stop.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    options = out.split(" options: ", 1)[-1]  # the option list, past the usage and the description's examples
    entries = re.split(r" (?=-{1,2}[a-z])", options)  # an entry per option
    entry = next((e for e in entries if e.startswith(f"{option} ")), None)
    assert entry is not None and f"(default: {default})" in entry, entry
    assert "(default: None)" not in out and "(default: False)" not in out
