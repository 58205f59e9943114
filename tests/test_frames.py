"""Frame stacking: Gymnasium's wrapper over the masked env, the same stacking of a dataset, and the stack a model's
predict keeps agree step for step; the stacked baselines train on it, save, load and play the plain masked env."""

import json

import gymnasium as gym
import numpy as np
import pytest

from baselines import TD3BC
from baselines.frames import frame_space, push_frame, stacked_dataset, stacked_env, stacked_space
from benchmarking import evaluate
from benchmarking.methods import METHODS, train_method
from benchmarking.saved import load_model, trained_env
from conftest import HOPPER_D2_DIM
from offline_data.loading import MaskedDataset

ENV_ID = "pomdp_envs/Hopper-D2-v0"
FRAMES = 4
STACKED = ("td3bc_stack4", "bc_stack4")


def _episode(length: int, seed: int, frames: int = FRAMES):
    """One episode of at most ``length`` steps, played with seeded random actions on the plain masked env and on
    ``stacked_env`` at once: (plain observations, N+1; stacked observations, N+1; actions; terminated)."""
    plain, stacked = gym.make(ENV_ID, max_episode_steps=length), stacked_env(ENV_ID, frames, max_episode_steps=length)
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(length, *plain.action_space.shape))
    observations, stacks = [plain.reset(seed=seed)[0]], [stacked.reset(seed=seed)[0]]
    for action in actions:
        obs, _, terminated, truncated, _ = plain.step(action)
        stack, *_ = stacked.step(action)
        observations.append(obs)
        stacks.append(stack)
        if terminated or truncated:
            break
    n = len(observations) - 1
    return np.array(observations), np.array(stacks), actions[:n], terminated


def _last(n: int, flag: bool) -> np.ndarray:
    flags = np.zeros(n, dtype=bool)
    flags[-1] = flag
    return flags


def _dataset(episodes) -> MaskedDataset:
    """The episodes as ``load_masked`` lays a dataset out."""
    lengths = np.array([len(actions) for _, _, actions, _ in episodes])
    ends = np.cumsum(lengths)
    return MaskedDataset(
        dataset_id="recorded", observations=np.concatenate([obs[:-1] for obs, *_ in episodes]),
        actions=np.concatenate([actions for _, _, actions, _ in episodes]), rewards=np.zeros(ends[-1]),
        terminations=np.concatenate([_last(len(a), term) for _, _, a, term in episodes]),
        truncations=np.concatenate([_last(len(a), not term) for _, _, a, term in episodes]),
        episode_starts=ends - lengths, episode_ends=ends,
        final_observations=np.array([obs[-1] for obs, *_ in episodes]), mask=None, ref_min_score=None,
        ref_max_score=None)


def test_the_dataset_stacking_agrees_with_gymnasiums_wrapper_step_for_step():
    # An episode shorter than the stack (its final observation's frames are padded too), then longer ones.
    episodes = [_episode(2, seed=0), _episode(9, seed=1), _episode(6, seed=2)]
    data = _dataset(episodes)
    stacked = stacked_dataset(data, FRAMES)
    assert stacked.observations.shape == (data.num_steps, FRAMES * HOPPER_D2_DIM)
    nxt = stacked.next_observations()
    for i, (observations, stacks, _, _) in enumerate(episodes):
        start, end = data.episode_starts[i], data.episode_ends[i]
        np.testing.assert_array_equal(stacked.observations[start:end], stacks[:-1])
        np.testing.assert_array_equal(stacked.final_observations[i], stacks[-1])
        np.testing.assert_array_equal(nxt[start:end], stacks[1:])
        np.testing.assert_array_equal(stacked.episode_observations(i), stacks)
        # oldest first, the episode's first observation repeated before it
        np.testing.assert_array_equal(stacks[1].reshape(FRAMES, -1), observations[[0, 0, 0, 1]])
    np.testing.assert_array_equal(stacked.actions, data.actions)
    assert stacked_dataset(data, 1) is data
    env = stacked_env(ENV_ID, FRAMES)
    assert env.observation_space == stacked_space(gym.make(ENV_ID).observation_space, FRAMES)
    assert frame_space(env.observation_space, FRAMES) == gym.make(ENV_ID).observation_space
    assert env.get_wrapper_attr("observation_mask") == gym.make(ENV_ID).get_wrapper_attr("observation_mask")


def test_predict_keeps_the_wrappers_stack_and_restarts_it_at_an_episode_start():
    """Two episodes played one after the other with the state carried across: at each step the state the model
    returns is the wrapper's observation, and its action is the one it takes on that observation."""
    env = gym.make(ENV_ID)
    model = TD3BC(env.observation_space, env.action_space, frame_stack=FRAMES, seed=0)
    assert model.observation_space == stacked_space(env.observation_space, FRAMES)
    state = None
    for seed, length in ((3, 6), (4, 5)):
        observations, stacks, _, _ = _episode(length, seed)
        for t, (obs, stack) in enumerate(zip(observations, stacks, strict=True)):
            action, state = model.predict(obs, state=state, episode_start=np.array([t == 0]))
            np.testing.assert_array_equal(state.reshape(-1), stack)
            np.testing.assert_array_equal(action, model.predict(stack)[0])  # already stacked: acted on as it is
    # A batch: each env's stack moves on its own, and restarts where its episode starts.
    a, b = _episode(6, 5)[:2], _episode(6, 6)[:2]
    stack, _ = push_frame(None, np.stack([a[0][0], b[0][0]]), None, FRAMES)
    for t in range(1, 3):
        stack, _ = push_frame(stack, np.stack([a[0][t], b[0][t]]), None, FRAMES)
    stack, flat = push_frame(stack, np.stack([a[0][3], b[0][0]]), np.array([False, True]), FRAMES)
    np.testing.assert_array_equal(flat, np.stack([a[1][3], b[1][0]]))


@pytest.mark.parametrize("name", STACKED)
def test_a_stacked_baseline_learns_the_stacked_data_plays_the_plain_env_and_round_trips(name, tiny_hopper, tmp_path):
    data, env_id, _ = tiny_hopper
    plain = METHODS[name.removesuffix("_stack4")]
    assert METHODS[name].label == f"{plain.label} (4 frames)" and METHODS[name].offline
    model = train_method(name, env_id, data, steps=6, seed=0)
    assert model.frame_stack == FRAMES and model.observation_space.shape == (FRAMES * HOPPER_D2_DIM,)
    np.testing.assert_allclose(model.obs_mean, stacked_dataset(data, FRAMES).observations.mean(axis=0))
    result = evaluate(model, env_id, n_episodes=2, seed=5, max_episode_steps=20)  # the plain masked env
    assert len(result.returns) == 2
    model.save(tmp_path / name)
    meta = json.loads((tmp_path / name / "baseline.json").read_text())
    assert meta["frame_stack"] == meta["kwargs"]["frame_stack"] == FRAMES
    loaded = load_model(tmp_path / name, env=gym.make(env_id))
    assert isinstance(loaded, TD3BC) and loaded.frame_stack == FRAMES and trained_env(tmp_path / name) == (env_id, {})
    state_a = state_b = None
    for t, obs in enumerate(data.observations[:6]):
        start = np.array([t in (0, 4)])
        action_a, state_a = model.predict(obs, state_a, start)
        action_b, state_b = loaded.predict(obs, state_b, start)
        np.testing.assert_array_equal(action_a, action_b)
    with pytest.raises(ValueError, match="does not match"):
        TD3BC.load(tmp_path / name, env=gym.make("Hopper-v5"))


def test_the_stacked_baselines_see_the_planners_history_padded_as_they_pad_it_and_resume_only_stacked():
    from futuredd_agent.config import make_config

    config = make_config("cpu", "futuredd")
    env = gym.make(ENV_ID)
    for name in STACKED:
        model = METHODS[name].build(env.observation_space, env.action_space, ENV_ID, 0, None)
        assert model.frame_stack == config.history and config.start_padding == "first"
        assert model._resume_settings()["frame_stack"] == FRAMES  # a checkpoint of one frame is not resumed
    assert "frame_stack" not in METHODS["td3bc"].build(env.observation_space, env.action_space, ENV_ID, 0,
                                                       None)._resume_settings()
    with pytest.raises(ValueError, match="frame_stack must be a positive integer"):
        TD3BC(env.observation_space, env.action_space, frame_stack=0)


def test_a_stacked_run_records_its_frames_and_the_masked_datasets_fingerprint(tiny_hopper, tmp_path):
    from benchmarking.runs import RunSpec, run_one

    data, _, root = tiny_hopper
    spec = RunSpec("bc_stack4", "Hopper", "medium", "D2", 0, steps=3, eval_episodes=1, max_episode_steps=10)
    record = run_one(spec, tmp_path, root, model_dir=tmp_path / "agent")
    assert record["config"]["class"] == "TD3BC" and record["config"]["frame_stack"] == FRAMES
    assert record["dataset"]["sha256"] == data.fingerprint()  # the same data as BC's runs, stacked only to learn
    assert record["method_label"] == "BC (4 frames)" and load_model(tmp_path / "agent").frame_stack == FRAMES
