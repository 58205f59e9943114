"""studies/replan.py: saved agents re-evaluated with planning settings changed."""

import json

import pytest

from tests.agent_job import tiny_agent, tiny_episodes
from tests.scripts_module import load_script


@pytest.fixture(scope="module")
def replan():
    return load_script("studies/replan.py")


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("agents") / "hopper-medium-D2" / "futuredd" / "seed0"
    tiny_agent(start_padding="none").learn(tiny_episodes(), total_steps=3, progress_bar=False).save(path)
    return path


def test_replanned_sets_planning_fields_and_inference_settings_and_refuses_the_rest(replan, saved):
    from futuredd_agent import FutureDD

    agent = replan.replanned(FutureDD.load(saved), {"start_padding": "first", "guidance_weight": 2.5})
    assert agent.config.start_padding == "first" and agent.guidance_weight == 2.5
    with pytest.raises(ValueError, match="not planning settings"):
        replan.replanned(FutureDD.load(saved), {"beta": 0.5})
    with pytest.raises(ValueError, match="start_padding must be one of"):
        replan.replanned(FutureDD.load(saved), {"start_padding": "last"})


def test_every_setting_plays_the_same_episodes_and_writes_its_json(replan, saved, tmp_path, capsys):
    replan.main(["--agents", str(saved), "--env", "pomdp_envs/Hopper-D2-v0", "--episodes", "2", "--seed", "1234",
                 "--plan", "", "start_padding=first", "--out", str(tmp_path)])
    records = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "hopper-medium-D2/futuredd/seed0").glob("*.json")}
    assert set(records) == {"as_saved", "start_padding=first"}
    assert records["start_padding=first"]["config"]["start_padding"] == "first"
    assert records["as_saved"]["config"]["start_padding"] == "none"
    assert all(r["scores"]["seed"] == 1234 and len(r["scores"]["returns"]) == 2 for r in records.values())
    assert capsys.readouterr().out.splitlines()[0] == "| agent | as saved | start_padding=first |"


def test_trace_gives_each_steps_action_the_planned_and_the_real_next_observation(replan, saved, tmp_path, capsys):
    import gymnasium as gym
    import numpy as np

    from futuredd_agent import FutureDD

    env_id, seed = "pomdp_envs/Hopper-D2-v0", 1234
    rows = replan.trace(FutureDD.load(saved), env_id, seed=seed, steps=4)
    assert [r["step"] for r in rows] == list(range(len(rows))) and 1 <= len(rows) <= 4
    agent, env = FutureDD.load(saved), gym.make(env_id)  # the same episode played by hand
    obs, _ = env.reset(seed=seed)
    state = None
    for step, row in enumerate(rows):
        action, state = agent.predict(obs[None], state=state, episode_start=np.array([step == 0]))
        assert np.allclose(row["action"], action[0])
        rows_of_plan = agent.obs_normalizer.unnormalize(state.plans[0, :, : obs.shape[0]])
        assert np.allclose(rows_of_plan[state.lengths[0] - 1], obs, atol=1e-4)  # the current step, in-painted
        planned = rows_of_plan[state.lengths[0]]  # so the next row is the plan's next observation
        obs, *_ = env.step(action[0])
        assert np.allclose(row["next"], obs) and np.allclose(row["planned_next"], planned)
        assert row["gap"] == pytest.approx(np.max(np.abs(planned - obs)), rel=1e-5)

    replan.main(["--agents", str(saved), "--env", env_id, "--plan", "", "--trace", "3", "--seed", str(seed),
                 "--out", str(tmp_path)])
    record = json.loads((tmp_path / "hopper-medium-D2/futuredd/seed0/as_saved.trace.json").read_text())
    assert record["seed"] == seed and [r["action"] for r in record["steps"]] == [r["action"] for r in rows[:3]]
    assert "| step | action | planned next obs[0] |" in capsys.readouterr().out
