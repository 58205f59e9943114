"""Every registered id passes Gymnasium's env checker and vectorizes."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import pomdp_envs
from conftest import ALL_IDS, BASE_TASKS
from pomdp_envs.catalog import catalog, format_markdown
from pomdp_envs.tasks import DM_CONTROL, MUJOCO, ROBOTICS


def test_import_does_not_pull_in_torch_or_optional_simulators():
    heavy = ("torch", "dm_control", "gymnasium_robotics")
    code = f"import json, sys, pomdp_envs; print(json.dumps([m for m in {heavy} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def test_catalog_lists_the_documented_ids_across_all_three_families():
    rows = catalog()
    assert len(rows) == len(ALL_IDS) == len(pomdp_envs.BASE_TASKS) * (len(pomdp_envs.PRESETS) + 1)
    assert f"{len(pomdp_envs.BASE_TASKS)} base tasks give {len(rows)} ids" in README  # 24 and 120
    assert {row.family for row in rows} == {MUJOCO, DM_CONTROL, ROBOTICS}
    assert all(row.kept is not None and 0 < row.kept <= row.total for row in rows)


def test_the_readme_table_of_ids_is_the_catalog():
    """Its dims, kept-by-P and kept-by-V counts and D2 drops are what the masks resolve to."""
    assert format_markdown(catalog()) in README


def test_cli_prints_every_id():
    out = subprocess.run([sys.executable, "-m", "pomdp_envs"], capture_output=True, text=True, check=True,
                         timeout=300).stdout
    assert all(env_id in out for env_id in ALL_IDS)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_env_checker(env_id, make):
    env = make(env_id, disable_env_checker=True)
    check_env(env, skip_render_check=True)
    assert json.loads(env.spec.to_json())["entry_point"] == "pomdp_envs.tasks:make_pomdp_env"


@pytest.mark.parametrize("task", BASE_TASKS)
def test_env_checker_with_every_corruption_on(task, make):
    env = make(pomdp_envs.env_id(task), mask="D2", noise_std=0.1, dropout_prob=0.1, flicker_prob=0.2,
               disable_env_checker=True)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("env_id", ALL_IDS)
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(env_id, mode):
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode)
    try:
        obs, _ = envs.reset(seed=0)
        assert envs.single_observation_space.contains(gym.vector.utils.iterate(envs.observation_space, obs).__next__())
        envs.action_space.seed(0)
        obs, rewards, terminated, truncated, _ = envs.step(envs.action_space.sample())
        assert rewards.shape == terminated.shape == truncated.shape == (2,)
        assert obs in envs.observation_space
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_sb3_dummy_vec_env(env_id):
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make(env_id)] * 2)
    try:
        venv.seed(0)
        obs = venv.reset()
        actions = np.stack([venv.action_space.sample() for _ in range(2)])
        obs, rewards, dones, infos = venv.step(actions)
        assert rewards.shape == dones.shape == (2,)
        first = obs if not isinstance(obs, dict) else obs["observation"]
        space = venv.observation_space if not isinstance(obs, dict) else venv.observation_space["observation"]
        assert first.shape == (2, *space.shape)
    finally:
        venv.close()


@pytest.mark.parametrize("task", [t for t, b in pomdp_envs.BASE_TASKS.items() if b.family == DM_CONTROL])
def test_dm_control_time_limit_matches_the_suite_and_is_a_truncation(task):
    spec_steps = gym.spec(pomdp_envs.env_id(task, "D2")).max_episode_steps
    env, _ = pomdp_envs.make_base_env(task)
    try:
        assert spec_steps == int(env.unwrapped._env._step_limit)
    finally:
        env.close()


def test_dm_control_episode_ends_truncated_not_terminated(make):
    env = make(pomdp_envs.env_id("cartpole-swingup", "D2"))
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    flags = [env.step(action)[2:4] for _ in range(env.spec.max_episode_steps)]
    assert all(flag == (False, False) for flag in flags[:-1])
    assert flags[-1] == (False, True)
