"""Every script's --help shows the defaults (pomdp_envs.cli.HelpFormatter) and its description as written."""

import pytest
from scripts_module import check_help

#: (script, arguments before --help, an option and the default its help must show)
SCRIPTS = [
    ("scripts/quickstart.py", [], "--out", "runs/quickstart"),
    ("scripts/enjoy.py", [], "--episodes", "1"),
    ("scripts/benchmark.py", [], "--seeds", "[0, 1, 2]"),
    ("scripts/collect_datasets.py", [], "--num-envs", "16"),
    ("scripts/compare_runs.py", [], "--min-seeds", "2"),
    ("scripts/train_behavior.py", ["train"], "--checkpoint-every", "20000"),
    ("scripts/train_behavior.py", ["merge"], "--out", "runs/behavior"),
    ("pomdp_envs/demo.py", [], "--seed", "0"),
]


@pytest.mark.parametrize("path, before, option, default", SCRIPTS, ids=lambda v: v if isinstance(v, str) else None)
def test_help_shows_every_default(path, before, option, default, capsys):
    check_help(path, before, option, default, capsys)
