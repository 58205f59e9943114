"""The README as a user meets it: short, every code block tested, its Figure-2 table the one the report renders.

- Every ```python block runs in a fresh process, in an empty working directory, with Minari's root holding a tiny
  ``pomdp/hopper/medium-v1`` collected by ``offline_data.build``. The blocks run as written except for their size:
  each ``total_steps=<N>`` literal is scaled down to a few steps, and a prelude caps the ``pomdp_envs`` ids'
  episodes at a few dozen steps and sets one torch thread. Nothing else of a block is changed.
- Every ```bash block and inline ``python scripts/...`` command names a script or module that exists, and only
  options its ``--help`` lists; ``pip install -e ".[x]"`` names extras that pyproject.toml defines. The two
  install commands come first, and the test command is byte-identical to the one ``.ci/run`` runs.
- The Figure-2 table is the D2 rows of what ``benchmarking.report.markdown_table`` renders from ``results/figure2``
  (the table that ``scripts/benchmark.py --out results/figure2 --report-only`` writes to ``table.md``).
"""

import os
import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()
MAX_LINES = 250
QUICKSTART = 'pip install torch==2.13.0 && pip install -e ".[benchmark]" && python scripts/quickstart.py'
TESTS = 'pip install torch==2.13.0 && pip install -e ".[dev]" && python -m pytest -n 2'
#: What a README block may train at test time, by the class whose ``learn`` it calls.
TINY_STEPS = {"FutureDD": 20, "TD3BC": 200}
TINY_EPISODE_STEPS = 50
PRELUDE = f"""\
import torch
torch.set_num_threads(1)
import gymnasium
import pomdp_envs
for _id, _spec in gymnasium.envs.registry.items():  # tiny size: short episodes
    if _id.startswith("pomdp_envs/"):
        _spec.max_episode_steps = {TINY_EPISODE_STEPS}
"""
#: The scripts the README's index lists: every script of scripts/ (the studies' scripts are in studies/).
INDEXED = ("quickstart", "collect_datasets", "train_behavior", "benchmark", "figure2_sweep", "compare_runs", "enjoy",
           "export_pretrained", "bench_agent", "gpu_check")


def blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README, re.S)


def _env(**extra) -> dict:
    """This checkout's packages first (an editable install may point at another checkout)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]), **extra}


def test_the_readme_is_short_and_every_block_is_one_this_file_tests():
    lines = README.count("\n") + (not README.endswith("\n"))
    assert lines <= MAX_LINES, f"README.md has {lines} lines; at most {MAX_LINES}"
    languages = re.findall(r"^```(\w*)$\n", README, re.M)[::2]  # every opening fence, then its closing one
    assert languages and set(languages) <= {"python", "bash"}, f"blocks this test does not run: {languages}"


def test_the_two_install_commands_come_first_and_the_test_command_is_the_one_ci_runs():
    assert blocks("bash")[:2] == [QUICKSTART + "\n", TESTS + "\n"]
    assert TESTS in (REPO / ".ci" / "run").read_text().splitlines()
    first_python = README.index("```python")
    assert README.index(TESTS) < first_python, "the two commands must come before the snippets"


# ----------------------------------------------------------------------------------------------- python blocks
@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """Minari's root with a tiny medium Hopper dataset under the id the snippets name."""
    from offline_data.build import build_datasets

    root = tmp_path_factory.mktemp("readme-minari")
    built = build_datasets("Hopper", ["medium"], 600, root=root, num_envs=2, progress=False)
    assert [b.dataset_id for b in built] == ["pomdp/hopper/medium-v1"], "the snippets name another dataset id"
    return root


def scaled(block: str) -> str:
    """The block with the ``total_steps=<N>`` of each ``learn`` call scaled down to its class's tiny size."""
    out = []
    for line in block.splitlines(keepends=True):
        if "total_steps=" in line:
            owner = "TD3BC" if "TD3BC" in line else "FutureDD" if "agent.learn(" in line else None
            assert owner, f"a README line trains something this test cannot size: {line!r}"
            line, n = re.subn(r"total_steps=[\d_]+", f"total_steps={TINY_STEPS[owner]}", line)
            assert n == 1, line
        out.append(line)
    return "".join(out)


#: What each block must have done, by a name it binds: checked after it runs, in the same process.
CHECKS = {
    "masked = ": "assert masked.shape == (4, 9), masked.shape",
    "FutureDD.load(": f"assert done and agent.num_timesteps == {TINY_STEPS['FutureDD']}",
    "TD3BC.load(": f"import math; assert math.isfinite(result.mean_normalized) and model.num_timesteps == "
                   f"{TINY_STEPS['TD3BC']}",
}


@pytest.mark.parametrize("index", range(len(blocks("python"))))
def test_a_python_block_runs_as_written_at_a_tiny_size(index, tiny_root, tmp_path):
    block = blocks("python")[index]
    checks = [check for marker, check in CHECKS.items() if marker in block]
    assert checks, f"README python block {index} has no check in CHECKS: add what it must do"
    code = PRELUDE + scaled(block) + "\n" + "\n".join(checks) + "\nprint('README block ok')\n"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=_env(MINARI_DATASETS_PATH=str(tiny_root), TQDM_DISABLE="1"))
    assert done.returncode == 0 and "README block ok" in done.stdout, done.stderr[-4000:]


def test_the_datasets_the_readme_names_are_the_versions_collection_writes_today():
    from offline_data.checkpoints import dataset_version
    from offline_data.collect import dataset_id

    named = re.findall(r"pomdp/([a-z0-9]+)/([a-z-]+)-v(\d+)", README)
    assert named
    tasks = {"hopper": "Hopper", "walker2d": "Walker2d", "halfcheetah": "HalfCheetah"}
    for task, kind, version in named:
        assert f"pomdp/{task}/{kind}-v{version}" == dataset_id(tasks[task], kind, dataset_version(tasks[task]))


# ------------------------------------------------------------------------------------------------- commands
def commands() -> list[str]:
    """Every shell command of the README: its bash blocks (lines joined at a trailing backslash, comments cut,
    split at && ; |), and its inline `python ...`, `pip ...` and `mkdocs ...` spans."""
    found = []
    for block in blocks("bash"):
        if block.strip() in (QUICKSTART, TESTS):
            continue  # run by .ci/run and by a fresh install, not here
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"(^|\s)#.*", "", line).strip()
            found += [part.strip() for part in re.split(r"&&|;|\|", line) if part.strip()]
    prose = re.sub(r"```.*?```", "", README, flags=re.S)
    found += [" ".join(span.split()) for span in re.findall(r"`((?:python|pip|mkdocs) [^`]*)`", prose)]
    return [c for c in found if c not in (QUICKSTART, TESTS)]


def extras_defined() -> set[str]:
    """The extras of pyproject.toml's [project.optional-dependencies] (tomllib is Python 3.11's; we support 3.10)."""
    text = (REPO / "pyproject.toml").read_text()
    section = text.split("[project.optional-dependencies]")[1].split("\n[")[0]
    return set(re.findall(r"^([\w-]+) = \[", section, re.M))


@cache
def help_text(*program: str) -> str:
    done = subprocess.run([sys.executable, *program, "--help"], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=_env())
    assert done.returncode == 0, f"{' '.join(program)} --help failed: {done.stderr[-2000:]}"
    return done.stdout


def options(help_output: str) -> set[str]:
    return set(re.findall(r"(?<![\w-])(--[a-z][\w-]*)", help_output))


@pytest.mark.parametrize("command", commands())
def test_a_readme_command_names_a_script_and_options_that_exist(command):
    words = shlex.split(command)
    if words[0] == "pip":
        assert words[1] == "install", command
        defined = extras_defined()
        for extras in re.findall(r"\.\[([\w,-]+)\]", command):
            assert set(extras.split(",")) <= defined, f"{command}: no such extra in pyproject.toml"
        return
    if words[0] == "mkdocs":
        assert words[1] in ("serve", "build") and (REPO / "mkdocs.yml").is_file(), command
        return
    assert words[0] == "python", f"a README command this test cannot check: {command!r}"
    if words[1] == "-m":
        program, rest = ("-m", words[2]), words[3:]
    else:
        assert (REPO / words[1]).is_file(), f"{command}: {words[1]} does not exist"
        program, rest = (words[1],), words[2:]
    text = help_text(*program)
    subcommands = re.search(r"\{([\w,-]+)\}", text)
    if rest and subcommands and rest[0] in subcommands.group(1).split(","):
        text = help_text(*program, rest[0])
    given = {word.split("=")[0] for word in rest if word.startswith("--")}
    assert given <= options(text), f"{command}: {sorted(given - options(text))} not in its --help"


def test_the_index_of_scripts_lists_each_script_once_and_only_scripts_that_exist():
    table = README[README.index("## Scripts"):]
    listed = re.findall(r"^\| `scripts/(\w+)\.py` \|", table, re.M)
    assert tuple(listed) == INDEXED
    for name in listed:
        assert (REPO / "scripts" / f"{name}.py").is_file(), name
    unlisted = {p.stem for p in (REPO / "scripts").glob("*.py")} - set(listed)
    assert not unlisted, f"scripts/ holds scripts the README's index does not list: {sorted(unlisted)}"


# --------------------------------------------------------------------------------------------- Figure 2 table
def test_the_figure2_table_is_the_d2_rows_that_the_report_renders():
    from benchmarking.report import load_results, markdown_table

    rendered = markdown_table(load_results(REPO / "results" / "figure2")).splitlines()
    expected = rendered[:2] + [row for row in rendered[2:] if re.match(r"\| [^|]+ \(D2\) \|", row)]
    assert len(expected) > 2
    start = README.index(expected[0])
    shown = README[start:].split("\n\n")[0].splitlines()
    assert shown == expected, ("README's Figure-2 table differs from the D2 rows of results/figure2: render them with "
                               "`python scripts/benchmark.py --out results/figure2 --report-only` and paste them")

