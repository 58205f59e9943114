"""Noise, dropout and flicker: reproducible from reset(seed), and of the requested strength."""

import gymnasium as gym
import numpy as np
import pytest

import pomdp_envs
from conftest import rollout, stack
from pomdp_envs import CorruptObservation, ObservationCorruption

ALL_ON = {"noise_std": 0.1, "dropout_prob": 0.1, "flicker_prob": 0.2}


@pytest.mark.parametrize("task", ["Hopper", "cheetah-run", "PointMaze_UMaze", "AntMaze_UMaze"])
def test_same_seed_same_corrupted_observations(task, make):
    env_id = pomdp_envs.env_id(task)
    first = stack(rollout(make(env_id, mask="D2", **ALL_ON), seed=11, n_steps=80))
    again = stack(rollout(make(env_id, mask="D2", **ALL_ON), seed=11, n_steps=80))
    other = stack(rollout(make(env_id, mask="D2", **ALL_ON), seed=12, n_steps=80))
    flat = (lambda o: o["observation"]) if isinstance(first, dict) else (lambda o: o)
    np.testing.assert_array_equal(flat(first), flat(again))
    assert not np.array_equal(flat(first), flat(other))


def test_reset_with_the_same_seed_replays_the_corruption(make):
    env = make("pomdp_envs/Hopper-v0", **ALL_ON)
    first = stack(rollout(env, seed=3, n_steps=40))
    second = stack(rollout(env, seed=3, n_steps=40))
    np.testing.assert_array_equal(first, second)


def _episode(env, seed):
    env.action_space.seed(seed)
    observations = [env.reset(seed=seed)[0]]
    while True:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        observations.append(obs)
        if terminated or truncated:
            return observations


def _paired(make, n_episodes=20, **corruption):
    """Clean and corrupted observations of the same seeded Hopper episodes."""
    clean_env, corrupt_env = make("pomdp_envs/Hopper-v0"), make("pomdp_envs/Hopper-v0", **corruption)
    clean = [o for seed in range(n_episodes) for o in _episode(clean_env, seed)]
    corrupted = [o for seed in range(n_episodes) for o in _episode(corrupt_env, seed)]
    return stack(clean), stack(corrupted)


# _paired gives about 460 observations of 11 dims. The thresholds below are
# 4 to 10 standard errors of each estimate at that sample size: loose enough for
# any seed, tight enough to catch a wrong strength or a wrong axis.


def test_noise_has_the_requested_std(make):
    clean, noisy = _paired(make, noise_std=0.1)
    residual = noisy - clean
    assert abs(residual.mean()) < 0.01
    assert residual.std() == pytest.approx(0.1, rel=0.1)


def test_dropout_zeroes_the_requested_fraction_of_dims(make):
    clean, dropped = _paired(make, dropout_prob=0.3)
    zeroed = (dropped == 0) & (clean != 0)
    assert zeroed.mean() == pytest.approx(0.3, abs=0.04)
    np.testing.assert_array_equal(dropped[~zeroed], clean[~zeroed])


def test_flicker_zeroes_whole_observations(make):
    clean, flickered = _paired(make, flicker_prob=0.5)
    blank = np.all(flickered == 0, axis=1)
    assert blank.mean() == pytest.approx(0.5, abs=0.1)
    np.testing.assert_array_equal(flickered[~blank], clean[~blank])


def test_corruption_draws_leave_the_envs_initial_states_as_the_clean_envs_and_the_seed_reproduces_them(make):
    clean, noisy = make("pomdp_envs/Hopper-v0"), make("pomdp_envs/Hopper-v0", noise_std=0.1, flicker_prob=0.3)
    runs = []
    for _ in range(2):
        observations, states = [], []
        for env in (clean, noisy):
            env.reset(seed=7)
            env.action_space.seed(7)
            for _ in range(3):  # unseeded resets after a seeded one: the env's own stream goes on
                for _ in range(5):
                    observations.append(env.step(env.action_space.sample())[0])
                env.reset()
                states.append(env.unwrapped.data.qpos.copy())
        np.testing.assert_array_equal(states[:3], states[3:])  # noisy draws left the initial states alone
        runs.append(np.array(observations))
    np.testing.assert_array_equal(runs[0], runs[1])  # reset(seed=7) reproduces every draw
    assert not np.array_equal(runs[0][:15], runs[0][15:])  # and the noisy env's observations are noisy


def test_maze_corruption_leaves_goal_keys_alone(make):
    env = make("pomdp_envs/PointMaze_UMaze-v0", mask="P", flicker_prob=1.0)
    clean_env = make("pomdp_envs/PointMaze_UMaze-v0", mask="P")
    obs, _ = env.reset(seed=0)
    clean, _ = clean_env.reset(seed=0)
    assert not obs["observation"].any()
    np.testing.assert_array_equal(obs["desired_goal"], clean["desired_goal"])
    np.testing.assert_array_equal(obs["achieved_goal"], clean["achieved_goal"])


class _BoundedEnv(gym.Env):
    observation_space = gym.spaces.Box(1.0, 2.0, shape=(3,), dtype=np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.full(3, 1.5, dtype=np.float32), {}

    def step(self, action):
        return np.full(3, 1.5, dtype=np.float32), 0.0, False, False, {}


@pytest.mark.parametrize(
    "corruption, low, high",
    [
        (ObservationCorruption(), 1.0, 2.0),
        (ObservationCorruption(dropout_prob=0.5), 0.0, 2.0),
        (ObservationCorruption(flicker_prob=0.5), 0.0, 2.0),
        (ObservationCorruption(noise_std=0.1), -np.inf, np.inf),
    ],
)
def test_corrupted_space_bounds_cover_what_can_be_emitted(corruption, low, high):
    env = CorruptObservation(_BoundedEnv(), corruption)
    assert env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.observation_space.low, low)
    np.testing.assert_array_equal(env.observation_space.high, high)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs in env.observation_space


def test_offline_corruption_of_a_batch_is_per_row():
    rng = np.random.default_rng(0)
    batch = np.ones((1000, 5))
    out = ObservationCorruption(flicker_prob=0.5).apply(batch, rng)
    rows_blank = np.all(out == 0, axis=1)
    assert np.all(rows_blank | np.all(out == 1, axis=1))
    assert 0.4 < rows_blank.mean() < 0.6
