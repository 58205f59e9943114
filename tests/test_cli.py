"""Every script's --help shows the defaults (pomdp_envs.cli.HelpFormatter) and its description as written."""

import re

import pytest
from scripts_module import load_script

#: (script, arguments before --help, an option and the default its help must show)
SCRIPTS = [
    ("scripts/quickstart.py", [], "--out", "runs/quickstart"),
    ("scripts/enjoy.py", [], "--episodes", "1"),
    ("scripts/benchmark.py", [], "--seeds", "[0, 1, 2]"),
    ("scripts/collect_datasets.py", [], "--num-envs", "16"),
    ("scripts/bench_collect.py", [], "--steps", "20000"),
    ("scripts/diagnose_latent.py", [], "--windows", "512"),
    ("scripts/diagnose_data.py", [], "--flip-angle", "2.0"),
    ("scripts/compare_runs.py", [], "--min-seeds", "2"),
    ("scripts/adopt_runs.py", [], "--adopt", "[]"),
    ("scripts/refit_prior.py", [], "--steps", "3000"),
    ("scripts/train_behavior.py", ["train"], "--checkpoint-every", "20000"),
    ("scripts/train_behavior.py", ["merge"], "--out", "runs/behavior"),
    ("pomdp_envs/demo.py", [], "--seed", "0"),
]


def _main(path: str):
    return load_script(path).main


@pytest.mark.parametrize("path, before, option, default", SCRIPTS, ids=lambda v: v if isinstance(v, str) else None)
def test_help_shows_every_default(path, before, option, default, capsys):
    with pytest.raises(SystemExit) as stop:
        _main(path)([*before, "--help"])
    assert stop.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    options = out.split(" options: ", 1)[-1]  # the option list, past the usage and the description's examples
    entries = re.split(r" (?=-{1,2}[a-z])", options)  # an entry per option
    entry = next((e for e in entries if e.startswith(f"{option} ")), None)
    assert entry is not None and f"(default: {default})" in entry, entry
    assert "(default: None)" not in out and "(default: False)" not in out
