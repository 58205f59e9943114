"""studies/two_stage_selection.py: a two-stage sweep's saved agents replanned with N prior draws, same episodes."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

import two_stage_selection  # noqa: E402

CONFIG = "stage1_steps=2,stage2_steps=2,stage_hidden=16,value_hidden=16,select_samples=2,unet_dim=8"


@pytest.fixture(scope="module")
def sweep(tiny_hopper, tmp_path_factory):
    """Two seeds of a tiny futuredd_2stage run (N = 2), each with its saved agent: (results, agents, root, specs)."""
    from benchmarking.runs import RunSpec, run_one

    _, _, root = tiny_hopper
    tmp = tmp_path_factory.mktemp("two_stage_sweep")
    specs = [RunSpec("futuredd_2stage", "Hopper", "medium", "D2", seed, steps=2, eval_episodes=2,
                     max_episode_steps=5, config=CONFIG) for seed in (0, 1)]
    for spec in specs:
        run_one(spec, tmp / "results", root, model_dir=tmp / "agents" / spec.run_id)
    return tmp / "results", tmp / "agents", root, specs


def test_each_n_replans_the_runs_episodes_and_the_run_itself_replays(sweep, tmp_path):
    from benchmarking import evaluate
    from benchmarking.saved import load_model
    from offline_data.minari_write import minari_root

    results, agents, root, specs = sweep
    out = tmp_path / "out"
    two_stage_selection.main(["--results", str(results), "--samples", "1", "2", "3", "--out", str(out),
                              "--root", str(root), "--workers", "1"])
    for spec in specs:
        run = json.loads(spec.result_path(results).read_text())
        assert not (out / spec.run_id / "select2.json").exists()  # the run's own N is the run's evaluation
        for n in (1, 3):
            record = json.loads((out / spec.run_id / f"select{n}.json").read_text())
            assert record["select_samples"] == n and len(record["scores"]["returns"]) == 2
            assert record["scores"]["seed"] == run["scores"]["seed"]  # the run's episode seeds
        # Only N changes: the loaded agent at the run's N replays the run's episodes exactly.
        agent = two_stage_selection.with_select_samples(load_model(agents / spec.run_id), 2)
        with minari_root(root):
            data = spec.load_dataset()
        again = evaluate(agent, spec.env_id, 2, seed=spec.episode_seed, ref_scores=data, max_episode_steps=5,
                         progress=False)
        assert again.to_dict()["returns"] == run["scores"]["returns"]
    rows = (out / "table.md").read_text().splitlines()[2:]
    assert [row.split(" | ")[1] for row in rows] == ["1", "2 (the run)", "3"]
    assert all("(n=2)" in row for row in rows)


def test_a_rerun_evaluates_nothing_and_a_lost_agent_is_a_clear_error(sweep, tmp_path):
    results, agents, root, specs = sweep
    out = tmp_path / "out"
    argv = ["--results", str(results), "--samples", "1", "--out", str(out), "--root", str(root), "--workers", "1"]
    two_stage_selection.main(argv)
    files = {p: p.stat().st_mtime_ns for p in out.rglob("select*.json")}
    assert len(files) == 2
    two_stage_selection.main(argv)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("select*.json")} == files
    with pytest.raises(FileNotFoundError, match="no saved agent"):
        two_stage_selection.main(["--results", str(results), "--samples", "1", "--out", str(tmp_path / "other"),
                                  "--agents", str(tmp_path / "nowhere"), "--root", str(root), "--workers", "1"])
    with pytest.raises(ValueError, match="select_samples must be >= 1"):
        two_stage_selection.with_select_samples(object(), 0)
