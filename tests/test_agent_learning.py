"""FutureDD-cpu learns: trained briefly on a small masked Hopper dataset, its return
is clearly above a uniform-random policy's on the same masked env and seeds.

The data are rollouts of the shipped ``medium`` behaviour checkpoint. Measured
here with the interim 20k-step checkpoint (episodes returning 213): over these 5
seeds and a 100-step limit the random policy returned 28 and FutureDD-cpu after
600 steps 193; after 1500 steps, on full episodes, FutureDD-cpu returned 215.
The thresholds sit far from both: 3x the random return for the short CI run; 5x
and half the dataset's mean return for the slow run.
"""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

import pomdp_envs
from futuredd_agent import FutureDD
from offline_data.collect import collect_kind

ENV_ID = pomdp_envs.env_id("Hopper", "D2")


class UniformRandom:
    """The random baseline, with SB3's predict signature."""

    def __init__(self, action_space, seed=0):
        self.space = action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        actions = self.rng.uniform(self.space.low, self.space.high, size=(len(obs), *self.space.shape))
        return actions.astype(self.space.dtype), state


def _returns(policy, n_episodes, max_steps, seed=100):
    venv = DummyVecEnv([lambda: gym.make(ENV_ID, max_episode_steps=max_steps)] * min(n_episodes, 10))
    venv.seed(seed)
    rewards, _ = evaluate_policy(policy, venv, n_eval_episodes=n_episodes, return_episode_rewards=True)
    return np.array(rewards)


def _train(steps, dataset_steps):
    episodes = collect_kind("Hopper", "medium", steps=dataset_steps, num_envs=8, seed=0, progress=False)
    data = [{"observations": e.observations, "actions": e.actions, "rewards": e.rewards,
             "terminations": e.terminations} for e in episodes]
    env = gym.make(ENV_ID)
    agent = FutureDD(env.observation_space, env.action_space, config="cpu", seed=0,
                     mask=env.get_wrapper_attr("observation_mask"))
    agent.learn(data, total_steps=steps, progress_bar=False)
    return agent, np.mean([e.episode_return for e in episodes]), env.action_space


def test_futuredd_cpu_beats_random_after_a_short_run():
    agent, _, action_space = _train(steps=600, dataset_steps=20_000)
    random_returns = _returns(UniformRandom(action_space), n_episodes=5, max_steps=100)
    agent_returns = _returns(agent, n_episodes=5, max_steps=100)
    print(f"random {random_returns.mean():.1f}, FutureDD-cpu (600 steps) {agent_returns.mean():.1f}")
    assert agent_returns.mean() > 3 * random_returns.mean()


@pytest.mark.slow
def test_futuredd_cpu_learns_on_masked_hopper():
    agent, data_return, action_space = _train(steps=3000, dataset_steps=50_000)
    random_returns = _returns(UniformRandom(action_space), n_episodes=10, max_steps=1000)
    agent_returns = _returns(agent, n_episodes=10, max_steps=1000)
    print(f"random {random_returns.mean():.1f}, dataset {data_return:.1f}, "
          f"FutureDD-cpu (3000 steps) {agent_returns.mean():.1f} +- {agent_returns.std():.1f}")
    assert agent_returns.mean() > 5 * random_returns.mean()
    assert agent_returns.mean() > 0.5 * data_return
