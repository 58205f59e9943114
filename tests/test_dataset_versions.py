"""Dataset versions: an export that selects other checkpoints makes a new version of a task's datasets and keeps
the earlier selection, so that the datasets every earlier result was measured on can be collected again."""

import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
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


def test_datasets_are_collected_and_named_at_the_version_asked_for(manifest, tmp_path, monkeypatch):
    import offline_data.build as build
    from offline_data.rollout import Episode

    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 260_000, [20_000, 140_000, 155_000]))
    calls = []
    episode = Episode(0, np.zeros((2, 11)), np.zeros((1, 3)), np.ones(1), np.zeros(1, bool), np.ones(1, bool))

    def collect_kind(task, kind, steps, *args, version=None, **kwargs):
        calls.append((kind, version))
        return [episode]

    monkeypatch.setattr(build, "collect_kind", collect_kind)
    monkeypatch.setattr(build, "write_dataset", lambda name, *args, **kwargs: calls.append(name))
    build.build_datasets("Hopper", ["medium"], 10, root=tmp_path, version=0)
    build.build_datasets("Hopper", ["medium"], 10, root=tmp_path)
    assert calls == [("medium", 0), "pomdp/hopper/medium-v0", ("medium", 1), "pomdp/hopper/medium-v1"]
    with pytest.raises(ValueError, match="no dataset version 3"):
        build.check_ids_absent(["Hopper"], ["medium"], tmp_path, force=False, version=3)


def test_an_export_may_not_change_a_checkpoint_that_a_version_acts_with(manifest, tmp_path, monkeypatch):
    shipped = tmp_path / "shipped"
    (shipped / "Hopper").mkdir(parents=True)
    monkeypatch.setattr(checkpoints, "SHIPPED_DIR", shipped)
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    checkpoints.update_shipped_manifest("Hopper", chosen(155_000, 260_000, [20_000, 140_000, 155_000]))
    for steps in (20_000, 140_000, 155_000, 260_000, 280_000):
        (shipped / "Hopper" / f"step_{steps:09d}.safetensors").write_bytes(b"shipped")
    run = tmp_path / "run"
    run.mkdir()
    (run / "same").write_bytes(b"shipped")
    (run / "other").write_bytes(b"retrained")
    name = "step_{:09d}.safetensors".format
    checkpoints.check_versions_unchanged("Hopper", {name(s): run / "same" for s in (20_000, 140_000, 155_000)})
    checkpoints.check_versions_unchanged("Hopper", {name(280_000): run / "other"})  # no version acts with it
    with pytest.raises(ValueError, match=r"change Hopper's shipped checkpoints \['step_000140000.safetensors'\]"):
        checkpoints.check_versions_unchanged("Hopper", {name(140_000): run / "other"})  # version 0's medium


def test_the_gap_table_keeps_dataset_versions_apart():
    from benchmarking.report import pomdp_gap_table

    def result(mask, version, score):
        spec = RunSpec("dd", "Hopper", "medium", mask, 0, 10, dataset_version=version)
        return {"spec": asdict(spec), "scores": {"mean_normalized": score}}

    text = pomdp_gap_table([result("F", 0, 30.0), result("D2", 0, 10.0), result("F", 1, 60.0), result("D2", 1, 20.0)])
    assert "| hopper-medium | 30.0 (n=1) | 10.0 (n=1) | 20.0 |" in text
    assert "| hopper-medium-v1 | 60.0 (n=1) | 20.0 (n=1) | 40.0 |" in text


def test_a_named_run_ships_beside_the_earlier_one_and_thins_medium_replay(manifest, tmp_path, monkeypatch):
    """A retrain that cannot be merged (its actors differ at shared steps) is exported under <task>/<run>/: a new
    version whose files cannot collide with version 0's, and the run that training resumes from."""
    monkeypatch.setattr(checkpoints, "SHIPPED_DIR", tmp_path)
    checkpoints.update_shipped_manifest("Hopper", chosen(140_000, 260_000, [20_000, 140_000]))
    assert checkpoints.shipped_run_dir("Hopper") == tmp_path / "Hopper"
    records = [CheckpointRecord(s, f"actors/step_{s:09d}.safetensors", r, 1.0, 10, 1.0, 0, "train")
               for s, r in [(5_000, 10.0), (10_000, 20.0), (11_000, 25.0), (12_000, 60.0), (15_000, 100.0)]]
    picked = checkpoints.select_checkpoints(records, replay_every=5_000)
    assert (picked["medium"].steps, picked["expert"].steps) == (11_000, 15_000)  # 25 is nearest a third of 100
    assert [r.steps for r in picked["medium_replay"]] == [5_000, 10_000, 11_000]
    assert [r.steps for r in checkpoints.select_checkpoints(records)["medium_replay"]] == [5_000, 10_000, 11_000]
    with pytest.raises(ValueError, match="replay_every"):
        checkpoints.select_checkpoints(records, replay_every=0)
    checkpoints.update_shipped_manifest("Hopper", picked, run="dense1k")
    assert checkpoints.dataset_version("Hopper") == 1
    assert checkpoints.shipped_run_dir("Hopper") == tmp_path / "Hopper" / "dense1k"
    assert checkpoints.task_selection("Hopper")["medium"]["file"] == "Hopper/dense1k/step_000011000.safetensors"
    assert checkpoints.task_selection("Hopper", 0)["medium"]["file"] == "Hopper/step_000140000.safetensors"
    assert segments("Hopper", "medium")[0].checkpoint.as_posix().endswith("/Hopper/dense1k/step_000011000.safetensors")
