"""The README's first command, in its reduced --smoke mode, and the README's user loop on the agents it saves."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from scripts_module import load_script

from benchmarking.runs import LOCKS, RunSpec
from conftest import HOPPER_FULL_DIM
from offline_data.checkpoints import dataset_version

REPO = Path(__file__).resolve().parent.parent


def readme_block(containing: str) -> str:
    """The README's python block that contains ``containing``."""
    blocks = [b for b in re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S) if containing in b]
    assert len(blocks) == 1, f"expected one README python block with {containing!r}; found {len(blocks)}"
    return blocks[0]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """From its own directory with the default, relative --out, as a user runs it (Minari mishandles relative
    roots)."""
    cwd = tmp_path_factory.mktemp("quickstart")
    script = str(REPO / "scripts" / "quickstart.py")
    done = subprocess.run([sys.executable, script, "--smoke", "--no-progress"], cwd=cwd, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return cwd, done.stdout


def test_quickstart_smoke_runs_end_to_end(smoke_run):
    cwd, out = smoke_run
    qs = cwd / "runs" / "quickstart"
    row = RunSpec("dd", "Hopper", "medium-expert", "D2", 0, 1, dataset_version=dataset_version("Hopper")).row
    planning = load_script("scripts/quickstart.py").PLANNING
    assert f"| dataset | FutureDD [{planning}] | DD [{planning}] |" in out and f"| {row} |" in out
    assert "warm-start sampler" in out  # it says which sampler it plans with, and why
    assert "(n=1)" in out and "± 0.0" not in out  # one seed: no std to show
    assert "short demo run" in out and "phases: collect" in out
    assert "agents: runs/quickstart/agents/futuredd, runs/quickstart/agents/dd" in out
    assert (qs / "scores.png").stat().st_size > 1000
    assert len(list((qs / "results").rglob("*.json"))) == 2
    for method in ("futuredd", "dd"):
        assert {p.name for p in (qs / "agents" / method).iterdir()} == {"agent.json", "weights.safetensors"}
    hidden = sorted(str(p.relative_to(qs)) for p in qs.rglob(".*") if LOCKS not in p.relative_to(qs).parts)
    assert hidden == [], f"the quickstart left {hidden} behind"  # no .checkpoints/ or .partial/; locks stay


def test_the_readme_user_loop_runs_on_the_saved_agent(smoke_run, monkeypatch):
    cwd, _ = smoke_run
    monkeypatch.chdir(cwd)
    namespace = {}
    block = readme_block("FutureDD.load(")
    loop = block[block.index("agent = FutureDD.load("):]  # the README's load-and-play half, on the quickstart's agent
    loop = re.sub(r'FutureDD\.load\("[^"]+"', 'FutureDD.load("runs/quickstart/agents/futuredd"', loop)
    exec(block[:block.index("env = ")] + 'env = gym.make("pomdp_envs/Hopper-D2-v0")\n' + loop, namespace)  # noqa: S102
    smoke_steps = load_script("scripts/quickstart.py").SIZES["smoke"][2]
    assert namespace["done"] and namespace["agent"].num_timesteps == smoke_steps  # the smoke run's gradient steps


def test_the_readme_pomdp_envs_snippet_runs():
    namespace = {}
    exec(readme_block("mask.apply(full_states)"), namespace)  # noqa: S102 - our README
    assert namespace["masked"].shape == (4, HOPPER_FULL_DIM - 2)  # drop:5,6


def test_the_readme_snippets_load_the_datasets_that_collection_writes_today():
    """A snippet's ``pomdp/<task>/<kind>-v<N>`` must be the version ``collect_datasets.py`` writes by default (each
    task's current one): a snippet left on an earlier version finds no data on a fresh machine."""
    from offline_data.collect import dataset_id

    snippets = "\n".join(re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S))
    named = re.findall(r"pomdp/([a-z0-9]+)/([a-z-]+)-v(\d+)", snippets)
    assert named, "the README's snippets name no pomdp dataset"
    tasks = {task.lower(): task for task in ("Hopper", "Walker2d", "HalfCheetah")}
    for task, kind, version in named:
        expected = dataset_id(tasks[task], kind, dataset_version(tasks[task]))
        assert f"pomdp/{task}/{kind}-v{version}" == expected, f"a README snippet loads an earlier version: {expected}"
