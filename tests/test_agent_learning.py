"""FutureDD-cpu learns: trained briefly on a small masked Hopper dataset, its return
is clearly above a uniform-random policy's on the same masked env and seeds.

The short CI run learns from rollouts of the first shipped behaviour checkpoint
(20k SAC steps; its episodes return about 213 and last about 100 steps), which
later training never changes. Measured here: over these 5 seeds and a 100-step
limit the random policy returned 28 and FutureDD-cpu after 600 steps 193 (216.8
under an earlier cpu preset). Beating
random is not enough: Hopper pays 1 a step for staying up, so the constant zero
action returns 98 here (3x random is 84). The bar is 70% of the data's return
(about 149), above the zero action and far below the agent.

The slow run learns from the shipped ``medium`` checkpoint (about a third of the
expert) for longer; see its own docstring.
"""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

import pomdp_envs
from futuredd_agent import FutureDD
from offline_data.checkpoints import SHIPPED_DIR, task_selection
from offline_data.collect import ActorPolicy, collect_kind, source_env_id
from offline_data.rollout import collect_episodes, episode_seeds, make_vector_env

ENV_ID = pomdp_envs.env_id("Hopper", "D2")


class UniformRandom:
    """The random baseline, with SB3's predict signature."""

    def __init__(self, action_space, seed=0):
        self.space = action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        actions = self.rng.uniform(self.space.low, self.space.high, size=(len(obs), *self.space.shape))
        return actions.astype(self.space.dtype), state


class ConstantAction:
    """A policy that stands still: what surviving alone earns on Hopper."""

    def __init__(self, action):
        self.action = action

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.repeat(self.action[None], len(obs), axis=0), state


def _returns(policy, n_episodes, max_steps, seed=100):
    venv = DummyVecEnv([lambda: gym.make(ENV_ID, max_episode_steps=max_steps)] * min(n_episodes, 10))
    venv.seed(seed)
    rewards, _ = evaluate_policy(policy, venv, n_eval_episodes=n_episodes, return_episode_rewards=True)
    return np.array(rewards)


def _first_checkpoint_episodes(steps):
    # version 0's first checkpoint, at 20k env steps (212, above random); version 1's first is from SAC's warm-up
    first = min(task_selection("Hopper", 0)["medium_replay"], key=lambda r: r["steps"])
    envs = make_vector_env(source_env_id("Hopper"), num_envs=8)
    policy = ActorPolicy(SHIPPED_DIR / first["file"], envs.single_observation_space, envs.single_action_space)
    episodes = collect_episodes(envs, policy, steps, episode_seeds(0), progress=False)
    envs.close()
    return episodes


def _train(steps, episodes, variant="futuredd"):
    data = [{"observations": e.observations, "actions": e.actions, "rewards": e.rewards,
             "terminations": e.terminations} for e in episodes]
    env = gym.make(ENV_ID)
    agent = FutureDD(env.observation_space, env.action_space, config="cpu", variant=variant, seed=0,
                     mask=env.get_wrapper_attr("observation_mask"))
    agent.learn(data, total_steps=steps, progress_bar=False)
    return agent, np.mean([e.episode_return for e in episodes]), env.action_space


def test_futuredd_cpu_beats_random_after_a_short_run():
    agent, data_return, action_space = _train(steps=600, episodes=_first_checkpoint_episodes(20_000))
    random_returns = _returns(UniformRandom(action_space), n_episodes=5, max_steps=100)
    still_returns = _returns(ConstantAction(np.zeros(action_space.shape, action_space.dtype)), n_episodes=5,
                             max_steps=100)
    agent_returns = _returns(agent, n_episodes=5, max_steps=100)
    print(f"random {random_returns.mean():.1f}, zero action {still_returns.mean():.1f}, dataset {data_return:.1f}, "
          f"FutureDD-cpu (600 steps) {agent_returns.mean():.1f}")
    assert agent_returns.mean() > 3 * random_returns.mean()
    assert agent_returns.mean() > 0.7 * data_return > still_returns.mean()


@pytest.mark.slow
@pytest.mark.parametrize("variant", [
    pytest.param("futuredd", marks=pytest.mark.xfail(
        strict=True, raises=AssertionError,
        reason="FutureDD-cpu's mean return on 10 masked-Hopper episodes after 4000 steps misses the bar (5x random's "
               "and half the data's); an XPASS says it now learns: drop this mark")),
    "dd"])
def test_cpu_preset_learns_on_masked_hopper(variant):
    """The cpu preset for 4000 steps on 50k steps of the medium checkpoint's rollouts.

    The bar is what "learns" should mean: 5x random and half the data's return.
    FutureDD does NOT meet it yet; Decision Diffuser does. Measured under an earlier cpu preset,
    with medium = the 140k-step checkpoint (episodes returning 525), 10 episodes:
    random 22.5; FutureDD-cpu 104.5 +- 130.9 (some hop, some fall at once);
    DD-cpu 297.0 +- 3.1.
    """
    episodes = collect_kind("Hopper", "medium", steps=50_000, num_envs=8, seed=0, progress=False)
    agent, data_return, action_space = _train(steps=4000, episodes=episodes, variant=variant)
    random_returns = _returns(UniformRandom(action_space), n_episodes=10, max_steps=1000)
    agent_returns = _returns(agent, n_episodes=10, max_steps=1000)
    print(f"random {random_returns.mean():.1f}, dataset {data_return:.1f}, "
          f"{variant}-cpu (4000 steps) {agent_returns.mean():.1f} +- {agent_returns.std():.1f}")
    assert agent_returns.mean() > 5 * random_returns.mean()
    assert agent_returns.mean() > 0.5 * data_return
