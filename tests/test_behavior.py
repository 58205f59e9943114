"""Behaviour-policy training state: saved without pickling, restored with or without its replay buffer."""

import numpy as np
import pytest
import torch

from offline_data.behavior import (
    EVAL_EPISODES,
    load_training_state,
    make_sac,
    refill_replay_buffer,
    save_training_state,
)


def test_training_state_round_trip_and_resume_without_the_buffer(tmp_path):
    model = make_sac("Hopper", seed=0)
    model.learn(300)
    with torch.no_grad():
        model.log_ent_coef.fill_(-1.5)  # as if trained: get_parameters() alone would lose it
    save_training_state(model, tmp_path / "state")

    restored = make_sac("Hopper", seed=1)
    assert load_training_state(restored, tmp_path / "state")
    assert restored.num_timesteps == model.num_timesteps == 300
    assert restored.replay_buffer.pos == 300
    np.testing.assert_array_equal(restored.replay_buffer.observations[:300], model.replay_buffer.observations[:300])
    for (name, a), b in zip(model.policy.state_dict().items(), restored.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert restored.log_ent_coef.item() == -1.5
    assert restored.ent_coef_optimizer.param_groups[0]["params"][0] is restored.log_ent_coef

    (tmp_path / "state" / "replay_buffer.safetensors").unlink()  # as shipped in the repository
    shipped = make_sac("Hopper", seed=2)
    assert not load_training_state(shipped, tmp_path / "state")
    assert shipped.num_timesteps == 300 and shipped.replay_buffer.pos == 0
    refill_replay_buffer(shipped, 50, seed=0)
    assert shipped.replay_buffer.pos == 50
    assert np.abs(shipped.replay_buffer.actions[:50]).max() <= 1.0


def test_shipped_manifest_is_consistent_and_tabled():
    """Every shipped checkpoint exists, its normalized score follows D4RL's constants, and docs/datasets.md's table
    shows it."""
    from offline_data.checkpoints import SHIPPED_DIR, markdown_table, shipped_manifest
    from offline_data.references import normalized_score

    manifest = shipped_manifest()
    assert manifest, "no shipped behaviour checkpoints"
    table = markdown_table(manifest)
    for task, chosen in manifest.items():
        for record in [chosen["medium"], chosen["expert"], *chosen["medium_replay"]]:
            assert (SHIPPED_DIR / record["file"]).is_file(), record["file"]
            assert record["n_episodes"] >= EVAL_EPISODES
            assert abs(record["normalized"] - normalized_score(task, record["return_mean"])) < 1e-6
        assert chosen["medium_replay"][-1]["steps"] == chosen["medium"]["steps"]
        assert chosen["medium"]["return_mean"] < chosen["expert"]["return_mean"]
        assert f"| {task} | expert | {chosen['expert']['steps']:,} |" in table


def test_merge_rerun_adds_denser_checkpoints_only_when_the_rerun_retraced_the_run(tmp_path):
    from dataclasses import asdict

    import pytest

    from offline_data.behavior import CheckpointRecord, merge_rerun, read_manifest
    from rl_common.io import write_json

    def run(name, steps, weights):
        directory = tmp_path / name
        (directory / "actors").mkdir(parents=True)
        records = []
        for step in steps:
            file = f"actors/step_{step:09d}.safetensors"
            (directory / file).write_bytes(weights(step))
            records.append(CheckpointRecord(step, file, float(step), 1.0, 10, 0.0, 0, f"train {name}"))
        write_json(directory / "manifest.json", [asdict(r) for r in records])
        return directory

    main = run("main", [20, 40, 60], lambda s: b"w%d" % s)
    fine = run("fine", [5, 10, 15, 20, 25], lambda s: b"w%d" % s)
    merged = merge_rerun(main, fine)
    assert [r.steps for r in merged] == [5, 10, 15, 20, 25, 40, 60]
    assert [r.steps for r in read_manifest(main / "manifest.json")] == [5, 10, 15, 20, 25, 40, 60]
    assert (main / "actors/step_000000025.safetensors").read_bytes() == b"w25"
    assert merged[3].command == "train main"  # a shared step keeps the run's own record

    other = run("other", [10, 20], lambda s: b"x%d" % s)
    with pytest.raises(ValueError, match="did not retrace"):
        merge_rerun(main, other)
    with pytest.raises(ValueError, match="share no checkpoint"):
        merge_rerun(main, run("late", [80], lambda s: b"w%d" % s))


def test_every_checkpoint_is_evaluated_on_the_same_episodes(tmp_path):
    from stable_baselines3.common.logger import Logger

    from offline_data.behavior import CheckpointCallback

    model = make_sac("Hopper", seed=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    callback = CheckpointCallback("Hopper", tmp_path / "run", every=1000, seed=0)
    callback.init_callback(model)
    first, second = callback.checkpoint(), callback.checkpoint()
    assert (first.return_mean, first.return_std) == (second.return_mean, second.return_std)
    assert first.n_episodes == EVAL_EPISODES and first.return_std > 0  # different episodes


def test_export_ships_the_actors_the_datasets_act_with_under_the_runs_name(tmp_path, monkeypatch):
    import json
    import sys
    from dataclasses import asdict
    from pathlib import Path

    import offline_data.checkpoints as checkpoints
    from offline_data.behavior import CheckpointRecord
    from rl_common.io import write_json

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import train_behavior

    shipped = tmp_path / "shipped"
    monkeypatch.setattr(checkpoints, "SHIPPED_DIR", shipped)
    monkeypatch.setattr(checkpoints, "MANIFEST", shipped / "manifest.json")
    monkeypatch.setattr(train_behavior, "SHIPPED_DIR", shipped)
    run = tmp_path / "runs" / "Hopper"
    (run / "actors").mkdir(parents=True)
    (run / "resume").mkdir()
    for name in ("parameters.safetensors", "state.json"):
        (run / "resume" / name).write_text(name)
    records = []
    for steps, ret in [(5_000, 10.0), (6_000, 12.0), (10_000, 30.0), (11_000, 90.0)]:
        file = f"actors/step_{steps:09d}.safetensors"
        (run / file).write_bytes(b"actor %d" % steps)
        records.append(CheckpointRecord(steps, file, ret, 1.0, 10, 1.0, 0, "train"))
    write_json(run / "manifest.json", [asdict(r) for r in records])

    export = ["export", "--task", "Hopper", "--out", str(tmp_path / "runs")]
    train_behavior.main([*export, "--run-name", "dense", "--replay-every", "5000"])
    dest = shipped / "Hopper" / "dense"
    # medium: 30, nearest a third of 90; 6k is not at a multiple of 5k, so no dataset acts with it
    assert sorted(p.name for p in dest.glob("step_*")) == [
        "step_000005000.safetensors", "step_000010000.safetensors", "step_000011000.safetensors"]
    assert (dest / "resume" / "state.json").read_text() == "state.json"
    assert len(json.loads((dest / "run_manifest.json").read_text())) == 4  # every checkpoint's record
    entry = checkpoints.shipped_manifest()["Hopper"]
    assert entry["run"] == "Hopper/dense" and entry["medium"]["file"] == "Hopper/dense/step_000010000.safetensors"
    assert checkpoints.shipped_run_dir("Hopper") == dest
    (run / "actors/step_000011000.safetensors").rename(tmp_path / "away")  # a run seeded from a shipped copy
    with pytest.raises(SystemExit, match=r"missing \[.*step_000011000.safetensors"):
        train_behavior.main([*export, "--run-name", "partial", "--replay-every", "5000"])
    assert not (shipped / "Hopper" / "partial").exists()  # nothing half-copied
    assert checkpoints.shipped_manifest()["Hopper"]["run"] == "Hopper/dense"
    (tmp_path / "away").rename(run / "actors/step_000011000.safetensors")

    # a rerun as far as medium, beside the shipped expert (11k, 90): medium is measured against a third of it
    rerun = [CheckpointRecord(s, f"actors/step_{s:09d}.safetensors", r, 1.0, 10, 1.0, 0, "rerun")
             for s, r in [(2_000, 5.0), (4_000, 28.0), (6_000, 33.0)]]
    for record in rerun:
        (run / record.file).write_bytes(b"rerun %d" % record.steps)
    write_json(run / "manifest.json", [asdict(r) for r in rerun])
    train_behavior.main([*export, "--run-name", "rerun", "--keep-expert"])
    entry = checkpoints.shipped_manifest()["Hopper"]
    assert entry["dataset_version"] == 1 and entry["run"] == "Hopper/rerun"
    assert entry["expert"]["file"] == "Hopper/dense/step_000011000.safetensors" and entry["expert"]["steps"] == 11_000
    # 28 is nearest 30 among those up to 33, the first past it
    assert entry["medium"]["file"] == "Hopper/rerun/step_000004000.safetensors"
    assert [r["steps"] for r in entry["medium_replay"]] == [2_000, 4_000]
    assert sorted(p.name for p in (shipped / "Hopper" / "rerun").glob("step_*")) == [
        "step_000002000.safetensors", "step_000004000.safetensors"]
