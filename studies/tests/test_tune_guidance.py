"""studies/tune_guidance.py: validation episodes apart from the test episodes, the best setting per configuration,
and re-evaluation that, at the untuned setting, reproduces the benchmark's own evaluation."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

import tune_guidance  # noqa: E402

from benchmarking.runs import RunSpec, finished  # noqa: E402
from benchmarking.sweep import run_sweep  # noqa: E402
from futuredd_agent import FutureDD  # noqa: E402

TINY_DD = "horizon=8,history=2,unet_dim=8,diffusion_steps=5,inverse_hidden=32,batch_size=8,ema_start=4,ema_every=2"


@pytest.fixture(scope="module")
def trained_runs(tiny_hopper, tmp_path_factory):
    _, _, root = tiny_hopper
    base = tmp_path_factory.mktemp("tuning")
    specs = [RunSpec("dd", "Hopper", "medium", "D2", seed, steps=3, eval_episodes=2, max_episode_steps=20,
                     config=TINY_DD) for seed in (0, 1)]
    agents = base / "agents"
    outcome = run_sweep(specs, base / "results", root, workers=1, progress=False,
                        model_dirs={s.run_id: agents / s.run_id for s in specs})
    assert not outcome.failed, outcome.failed
    return specs, base, agents, root


def test_tuning_plays_validation_episodes_at_each_setting(trained_runs):
    specs, base, agents, root = trained_runs
    spec = specs[1]
    tune_guidance.tune_one(spec, agents, base / "tuning", 3.0, 0.5, 2, root)
    record = json.loads((base / "tuning" / spec.run_id / "w3_t0.5.json").read_text())
    assert record["episode_seed"] == tune_guidance.VALIDATION_SEED + spec.episode_seed
    assert record["episode_seed"] > specs[-1].episode_seed + 1000  # far from every run's test episodes
    saved = FutureDD.load(agents / spec.run_id)
    assert record["target_return"] == pytest.approx(0.5 * saved.target_return)
    assert record["guidance_weight"] == 3.0 and len(record["scores"]["returns"]) == 2


def test_the_best_setting_has_the_highest_mean_and_needs_every_point_complete():
    table = {("hopper-medium (D2)", "dd"): {(1.2, 1.0): [10.0, 20.0], (2.0, 1.0): [30.0, 1.0], (2.0, 0.8): [5, 5]},
             ("hopper-medium (D2)", "futuredd"): {(1.2, 1.0): [10.0, 20.0], (2.0, 1.0): [30.0]}}
    assert tune_guidance.best_points(table) == {("hopper-medium (D2)", "dd"): (2.0, 1.0)}


def test_re_evaluation_at_the_untuned_setting_reproduces_the_benchmarks_evaluation(trained_runs):
    specs, base, agents, root = trained_runs
    record = json.loads(specs[0].result_path(base / "results").read_text())
    default = FutureDD.load(agents / specs[0].run_id).guidance_weight
    _, scores, _ = tune_guidance._evaluate(specs[0], agents, default, 1.0, specs[0].eval_episodes,
                                           specs[0].episode_seed, root)
    assert scores["returns"] == record["scores"]["returns"]


def test_apply_reuses_the_scores_at_the_agents_own_setting_and_evaluates_elsewhere(trained_runs, tmp_path,
                                                                                  monkeypatch):
    specs, base, agents, root = trained_runs
    record = json.loads(specs[0].result_path(base / "results").read_text())
    default = (FutureDD.load(agents / specs[0].run_id).guidance_weight, 1.0)
    played = []
    real = tune_guidance._evaluate
    monkeypatch.setattr(tune_guidance, "_evaluate", lambda *a: played.append(a[2:4]) or real(*a))
    tune_guidance.apply_one(record, agents, tmp_path / "default", default, [1], root)
    assert played == []  # reused: re-evaluation reproduces it exactly (the test above)
    assert finished(specs[0], tmp_path / "default")  # the same spec, so the study's report tabulates it
    applied = json.loads(specs[0].result_path(tmp_path / "default").read_text())
    assert applied["scores"] == record["scores"] and applied["tuning"]["reused_benchmark_scores"]
    assert applied["tuning"]["guidance_weight"] == default[0] and applied["tuning"]["chosen_on_seeds"] == [1]
    tune_guidance.apply_one(record, agents, tmp_path / "tuned", (default[0], 0.5), [1], root)
    assert played == [(default[0], 0.5)]
    applied = json.loads(specs[0].result_path(tmp_path / "tuned").read_text())
    assert not applied["tuning"]["reused_benchmark_scores"] and applied["tuning"]["target_fraction"] == 0.5


def test_the_table_keeps_every_kind_tuned_before_not_only_this_calls(tmp_path):
    results, out = tmp_path / "results", tmp_path / "tuning"
    for kind, seed, score in [("medium", 0, 10.0), ("medium-expert", 0, 20.0), ("medium", 5, 99.0)]:
        spec = RunSpec("dd", "Hopper", kind, "D2", seed, steps=3)
        path = spec.result_path(results)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"run_id": spec.run_id, "spec": spec.__dict__, "scores": {}}))
        point = out / spec.run_id / "w1.2_t0.8.json"
        point.parent.mkdir(parents=True)
        point.write_text(json.dumps({"run_id": spec.run_id, "guidance_weight": 1.2, "target_fraction": 0.8,
                                     "scores": {"mean_normalized": score}}))
    table = tune_guidance.every_tuned_point(results, out, seeds=[0, 1])
    assert table == {("hopper-medium (D2)", "dd"): {(1.2, 0.8): [10.0]},
                     ("hopper-medium-expert (D2)", "dd"): {(1.2, 0.8): [20.0]}}  # seed 5 was not tuned on
