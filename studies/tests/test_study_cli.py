"""Every study script's --help shows the defaults (pomdp_envs.cli.HelpFormatter) and its description as written."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

from tests.scripts_module import check_help  # noqa: E402

#: (script, arguments before --help, an option and the default its help must show)
SCRIPTS = [
    ("studies/bench_collect.py", [], "--steps", "20000"),
    ("studies/diagnose_latent.py", [], "--windows", "512"),
    ("studies/diagnose_data.py", [], "--flip-angle", "2.0"),
    ("studies/adopt_runs.py", [], "--adopt", "[]"),
    ("studies/refit_prior.py", [], "--steps", "3000"),
    ("studies/two_stage_selection.py", [], "--samples", "[1, 32]"),
]


@pytest.mark.parametrize("path, before, option, default", SCRIPTS, ids=lambda v: v if isinstance(v, str) else None)
def test_help_shows_every_default(path, before, option, default, capsys):
    check_help(path, before, option, default, capsys)
