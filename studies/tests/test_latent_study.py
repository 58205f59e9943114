"""studies/latent_study.py's table: scores and diagnostics per dataset and configuration, never pooled across
datasets."""

import json
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

import latent_study  # noqa: E402


def write_run(out: Path, name: str, kind: str, seed: int, score: float, next_obs_mse: float) -> None:
    spec = latent_study.spec_of(name, "Hopper", kind, "D2", seed, steps=10, episodes=2)
    path = spec.result_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"run_id": spec.run_id, "spec": asdict(spec),
                                "scores": {"mean_normalized": score}}))
    planning = {"obs_eps_mse": {"5": 0.1}, "plan_next_obs_mse": next_obs_mse, "plan_action_mse": 0.0,
                "inverse_on_data_mse": 0.0}
    diagnosis = out / "diagnostics" / f"{spec.run_id}.json"
    diagnosis.parent.mkdir(parents=True, exist_ok=True)
    diagnosis.write_text(json.dumps({"run_id": spec.run_id, "planning": planning}))


def test_the_table_keeps_each_datasets_scores_and_diagnostics_apart(tmp_path):
    for seed, (me, med) in enumerate([(10.0, 1.0), (30.0, 3.0)]):
        write_run(tmp_path, "dd", "medium-expert", seed, me, next_obs_mse=0.5)
        write_run(tmp_path, "dd", "medium", seed, med, next_obs_mse=0.1)
    write_run(tmp_path, "futuredd", "medium", 0, 40.0, next_obs_mse=0.2)
    text = latent_study.table(tmp_path)
    assert "| hopper-medium-expert (D2) | 20.0 ± 14.1 (n=2) | – |" in text
    assert "| hopper-medium (D2) | 2.0 ± 1.4 (n=2) | 40.0 (n=1) |" in text
    assert "| hopper-medium (D2) | dd | 2 | 0.1000 | 0.1000 |" in text  # not pooled with medium-expert's 0.5
    assert "| hopper-medium-expert (D2) | dd | 2 | 0.1000 | 0.5000 |" in text
    assert "| hopper-medium (D2) | futuredd | 1 | 0.1000 | 0.2000 | 0.0000 | 0.0000 | – |" in text


def test_only_finished_diffusion_runs_with_a_saved_agent_are_diagnosed(tmp_path):
    agents = tmp_path / "agents"
    specs = {name: latent_study.spec_of(name, "Hopper", "medium-expert", "D2", 0, steps=10, episodes=2)
             for name in ("dd", "futuredd", "bc", "fdd_lw01")}
    for name in ("dd", "futuredd", "bc"):
        write_run(tmp_path, name, "medium-expert", 0, 1.0, next_obs_mse=0.0)
    for name in ("dd", "bc", "fdd_lw01"):
        (agents / specs[name].run_id).mkdir(parents=True)
    # futuredd has no agent, fdd_lw01 no result, and BC is no diffusion agent
    assert latent_study.diagnosable(list(specs.values()), tmp_path, agents) == [specs["dd"]]


def test_the_studies_stay_on_the_datasets_they_ran_on():
    assert latent_study.spec_of("futuredd", "Hopper", "medium", "D2", 0, 10, 10).dataset_version == 0
