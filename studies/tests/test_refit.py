"""studies/refit.py: a finished run's saved agent with its prior fitted afresh, evaluated as a run of its own."""

import copy
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # studies/, as its scripts have it when they run

from refit import refit_run, refit_spec  # noqa: E402

from benchmarking.runs import RunSpec, finished, run_one  # noqa: E402
from futuredd_agent.experimental import StudyFutureDD  # noqa: E402

SOURCE = RunSpec("futuredd", "Hopper", "medium", "D2", 0, steps=3, eval_episodes=1, max_episode_steps=5,
                 config="free_bits=0.5")


@pytest.fixture(scope="module")
def source(tiny_hopper, tmp_path_factory):
    _, _, root = tiny_hopper
    folder = tmp_path_factory.mktemp("source")
    return run_one(SOURCE, folder / "runs", root, model_dir=folder / "agent"), root


def test_a_refit_run_keeps_the_sources_networks_and_meets_its_episodes(source, tmp_path):
    record, root = source
    out = refit_run(record, tmp_path / "refit", 20, {"prior_history": 2}, root, agents_dir=tmp_path / "agents")
    spec = RunSpec(**out["spec"])
    assert spec.config == "free_bits=0.5,prior_history=2,prior_refit_steps=20"
    assert out["config"]["prior_history"] == 2 and out["config"]["prior_refit_steps"] == 20
    assert finished(spec, tmp_path / "refit")  # its preset and overrides give the refit agent's config
    assert out["refit_from"] == {"run_id": SOURCE.run_id, "git_commit": record["git_commit"],
                                 "mean_normalized": record["scores"]["mean_normalized"]}
    assert out["scores"]["seed"] == record["scores"]["seed"] == SOURCE.episode_seed
    assert out["dataset"] == record["dataset"]
    # the networks' training losses are the source's; the refit's KL(q || p) is recorded apart
    assert out["train_losses"] == record["train_losses"] and "kl_prior" in record["train_losses"]
    assert out["refit_losses"]["steps"] == 20 and out["refit_losses"]["kl_prior"] >= 0
    assert out["wall_time_s"]["train"] == pytest.approx(record["wall_time_s"]["train"] + out["wall_time_s"]["refit"])
    refit, original = StudyFutureDD.load(tmp_path / "agents" / spec.run_id), StudyFutureDD.load(record["model_dir"])
    for name, value in original.ema.state_dict().items():
        if not name.startswith("prior."):
            assert torch.equal(value, refit.ema.state_dict()[name]), name
    assert refit.ema.prior.embed[0].in_features == 3 * refit.observation_space.shape[0] + 1
    again = refit_run(record, tmp_path / "refit", 20, {"prior_history": 2}, root)  # done: kept as it is
    assert again["finished_at"] == out["finished_at"] and again["scores"]["returns"] == out["scores"]["returns"]


def test_a_refit_refuses_what_it_cannot_refit(source, tmp_path):
    record, root = source
    with pytest.raises(ValueError, match="sets only the prior's fields"):
        refit_spec(SOURCE, 20, {"unet_dim": 16})
    with pytest.raises(ValueError, match="sets only the prior's fields"):
        refit_spec(SOURCE, 20, {"prior_refit_steps": 5})
    with pytest.raises(ValueError, match=r"already sets \['prior_history'\]"):
        refit_spec(RunSpec(**{**SOURCE.__dict__, "config": "prior_history=1"}), 20, {"prior_history": 2})
    with pytest.raises(ValueError, match="only FutureDD's runs have a prior"):
        refit_run({**record, "spec": {**record["spec"], "method": "td3bc", "config": ""}}, tmp_path, 20, {}, root)
    with pytest.raises(FileNotFoundError, match="kept no agent"):
        refit_run({**record, "model_dir": str(tmp_path / "gone")}, tmp_path, 20, {}, root)
    other_data = copy.deepcopy(record)
    other_data["dataset"]["sha256"] = "0" * 64
    with pytest.raises(ValueError, match="not the data"):
        refit_run(other_data, tmp_path, 20, {}, root)
    other_agent = copy.deepcopy(record)
    other_agent["config"]["free_bits"] = 0.0
    with pytest.raises(ValueError, match="not the one"):
        refit_run(other_agent, tmp_path, 20, {}, root)
