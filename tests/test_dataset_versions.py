"""Dataset versions: an export that selects other checkpoints makes a new version of a task's datasets and keeps
the earlier selection, so that the datasets every earlier result was measured on can be collected again."""

import sys
from pathlib import Path

import pytest

import offline_data.checkpoints as checkpoints
from benchmarking.runs import ONLINE, RunSpec
from offline_data.behavior import CheckpointRecord
from offline_data.collect import segments

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))

import benchmark  # noqa: E402


def record(steps: int, task: str = "Hopper") -> CheckpointRecord:
    return CheckpointRecord(steps, f"runs/behavior/{task}/actors/step_{steps:09d}.safetensors", float(steps), 1.0,
                            10, 1.0, 0, "train")


def chosen(medium: int, expert: int, replay: list[int]) -> dict:
    return {"medium": record(medium), "expert": record(expert), "medium_replay": [record(s) for s in replay]}


@pytest.fixture
def manifest(tmp_path, monkeypatch):
    path = tmp_path / "manifest.json"
    monkeypatch.setattr(checkpoints, "MANIFEST", path)
    return path


def test_an_export_of_other_checkpoints_is_a_new_version_and_keeps_the_earlier_one(manifest):
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    assert checkpoints.dataset_version("Hopper") == 0
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))  # the same again
    assert checkpoints.dataset_version("Hopper") == 0 and "earlier" not in checkpoints.shipped_manifest()["Hopper"]

    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 260_000, [20_000, 140_000, 155_000]))
    assert checkpoints.dataset_version("Hopper") == 1
    assert checkpoints.task_selection("Hopper")["medium"]["file"] == "Hopper/step_000155000.safetensors"
    assert checkpoints.task_selection("Hopper", 1) == checkpoints.task_selection("Hopper")
    v0 = checkpoints.task_selection("Hopper", 0)
    assert v0["medium"]["file"] == "Hopper/step_000140000.safetensors" and len(v0["medium_replay"]) == 2
    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 300_000, [20_000, 140_000, 155_000]))
    assert checkpoints.dataset_version("Hopper") == 2  # a new expert changes the expert datasets
    assert checkpoints.task_selection("Hopper", 0) == v0
    with pytest.raises(ValueError, match=r"no dataset version 5; the shipped manifest has \[0, 1, 2\]"):
        checkpoints.task_selection("Hopper", 5)
    with pytest.raises(ValueError, match="no shipped checkpoints for 'Ant'"):
        checkpoints.task_selection("Ant")
    assert checkpoints.dataset_version("Ant") == 0


def test_each_version_collects_from_its_own_checkpoints(manifest):
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 260_000, [20_000, 140_000, 155_000]))
    assert segments("Hopper", "medium")[0].checkpoint.name == "step_000155000.safetensors"
    assert segments("Hopper", "medium", version=0)[0].checkpoint.name == "step_000140000.safetensors"
    assert [s.name for s in segments("Hopper", "medium-replay", version=0)] == [
        "random-warmup", "step_20000", "step_140000"]
    assert [s.name for s in segments("Hopper", "medium-replay")][-1] == "step_155000"


def test_a_runs_dataset_version_names_its_dataset_and_its_run():
    v0 = RunSpec("dd", "Hopper", "medium", "D2", 0, 10)
    v1 = RunSpec("dd", "Hopper", "medium", "D2", 0, 10, dataset_version=1)
    assert (v0.dataset_id, v0.run_id, v0.row) == ("pomdp/hopper/medium-v0", "hopper-medium-D2/dd/seed0",
                                                  "hopper-medium (D2)")
    assert (v1.dataset_id, v1.run_id, v1.row) == ("pomdp/hopper/medium-v1", "hopper-medium-v1-D2/dd/seed0",
                                                  "hopper-medium-v1 (D2)")
    with pytest.raises(ValueError, match="dataset_version"):
        RunSpec("dd", "Hopper", "medium", "D2", 0, 10, dataset_version=-1)
    with pytest.raises(ValueError, match="0 for online methods"):
        RunSpec("sac_online", "Hopper", ONLINE, "D2", 0, 10, dataset_version=1)


def test_the_benchmark_runs_on_each_tasks_current_version_unless_told(manifest):
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 260_000, [20_000, 140_000, 155_000]))
    args = ["--methods", "dd", "sac_online", "--tasks", "Hopper", "--kinds", "medium", "--seeds", "0"]
    specs = benchmark.specs_from(benchmark.parse_args(args))
    assert {(s.method, s.dataset_version) for s in specs} == {("dd", 1), ("sac_online", 0)}
    specs = benchmark.specs_from(benchmark.parse_args([*args, "--dataset-version", "0"]))
    assert [s.dataset_id for s in specs if s.method == "dd"] == ["pomdp/hopper/medium-v0"]
