"""The evaluation harness on known policies, with scores computed by hand."""

import gymnasium as gym
import numpy as np
import pytest

from benchmarking import evaluate
from conftest import HOPPER_D2_DIM
from offline_data.references import D4RL_REF_SCORES

ENV_ID = "pomdp_envs/Hopper-D2-v0"


class ConstantPolicy:
    """The same action everywhere; records what predict was given."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)
        self.calls = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls.append((observation.shape, None if episode_start is None else episode_start.copy(), state))
        count = 0 if state is None else state
        return np.tile(self.action, (len(observation), 1)), count + 1


def _by_hand(action, seeds, max_steps=None):
    env = gym.make(ENV_ID, **({} if max_steps is None else {"max_episode_steps": max_steps}))
    returns, lengths = [], []
    for seed in seeds:
        env.reset(seed=seed)
        total, n, done = 0.0, 0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(action)
            total, n, done = total + reward, n + 1, terminated or truncated
        returns.append(total)
        lengths.append(n)
    return np.array(returns), lengths


def test_returns_lengths_and_normalized_scores_match_a_hand_rollout():
    action = np.array([0.3, -0.2, 0.1], dtype=np.float32)
    result = evaluate(ConstantPolicy(action), ENV_ID, n_episodes=5, seed=40, n_envs=2)
    returns, lengths = _by_hand(action, range(40, 45))
    np.testing.assert_allclose(result.returns, returns)
    assert result.lengths == lengths
    low, high = D4RL_REF_SCORES["Hopper"]
    np.testing.assert_allclose(result.normalized, 100 * (returns - low) / (high - low))
    assert result.to_dict()["mean_normalized"] == pytest.approx(np.mean(100 * (returns - low) / (high - low)))


def test_predict_gets_batched_envs_state_and_episode_starts():
    policy = ConstantPolicy(np.zeros(3))
    evaluate(policy, ENV_ID, n_episodes=3, seed=0, n_envs=3, max_episode_steps=4)
    shapes, starts, states = zip(*policy.calls, strict=True)
    assert set(shapes) == {(3, HOPPER_D2_DIM)}  # all envs in one call, masked observations
    assert starts[0].all() and not starts[1].any()
    assert states[0] is None and states[1] == 1  # the state predict returned comes back


def test_reference_scores_can_come_from_a_pair_or_a_dataset(tiny_hopper):
    data, _, _ = tiny_hopper
    policy = ConstantPolicy(np.zeros(3))
    pair = evaluate(policy, ENV_ID, n_episodes=1, ref_scores=(0.0, 100.0), max_episode_steps=5)
    assert pair.normalized == [pytest.approx(pair.returns[0])]
    from_data = evaluate(policy, ENV_ID, n_episodes=1, ref_scores=data, max_episode_steps=5)
    assert from_data.ref_scores == (data.ref_min_score, data.ref_max_score)


@pytest.mark.parametrize("kwargs, message", [
    ({"n_episodes": 0}, "n_episodes must be at least 1"),
    ({"n_episodes": 2, "n_envs": 3}, "n_envs must be between 1 and n_episodes"),
    ({"ref_scores": (5.0, 1.0)}, "max > min"),
])
def test_bad_arguments_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        evaluate(ConstantPolicy(np.zeros(3)), ENV_ID, **kwargs)


def test_an_object_without_predict_is_rejected():
    with pytest.raises(ValueError, match="has no predict"):
        evaluate(object(), ENV_ID, n_episodes=1)


def test_a_model_of_another_mask_of_the_same_size_is_refused():
    import pomdp_envs

    policy = ConstantPolicy(np.zeros(3))
    policy.mask = pomdp_envs.get_mask(ENV_ID)  # D2: drops qvel[0], qvel[1]
    with pytest.raises(ValueError, match="masked"):
        evaluate(policy, "pomdp_envs/Hopper-v0", n_episodes=1, env_kwargs={"mask": "drop:0,1"})
    assert evaluate(policy, ENV_ID, n_episodes=1, max_episode_steps=3).lengths == [3]


class LinearPolicy:
    """Acts on the observation (a fixed linear map), so an episode is only reproduced if predict gets the
    right observations after each reset; records every call."""

    def __init__(self, obs_dim, act_dim):
        self.weights = np.random.default_rng(1).normal(scale=0.1, size=(obs_dim, act_dim))
        self.calls = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls.append((observation.copy(), episode_start.copy()))
        return np.tanh(observation @ self.weights).astype(np.float32), state


def _hand_rollout(policy, seed):
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=seed)
    first, total, n, done = obs, 0.0, 0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(policy.predict(obs[None], episode_start=np.zeros(1))[0][0])
        total, n, done = total + reward, n + 1, terminated or truncated
    return first, total, n


def test_envs_that_end_at_different_steps_are_reset_mid_evaluation_with_the_next_episode():
    env = gym.make(ENV_ID)
    policy = LinearPolicy(env.observation_space.shape[0], env.action_space.shape[0])
    result = evaluate(policy, ENV_ID, n_episodes=5, seed=20, n_envs=2)
    hand = [_hand_rollout(LinearPolicy(*policy.weights.shape), 20 + i) for i in range(5)]
    assert result.lengths == [n for _, _, n in hand]
    np.testing.assert_allclose(result.returns, [r for _, r, _ in hand])
    assert len(set(result.lengths)) == 5  # every episode ends at its own step (69 to 76 here)

    # Replay the calls: an env whose episode ended is reset with the next episode's seed and flagged as a
    # start, while the other env goes on with its episode.
    first_obs = [obs for obs, _, _ in hand]
    observations, starts = zip(*policy.calls, strict=True)
    assert starts[0].all()
    np.testing.assert_array_equal(observations[0], np.stack(first_obs[:2]))
    playing, steps, next_episode, resets = [0, 1], [0, 0], 2, 0
    for obs, start in zip(observations[1:], starts[1:], strict=False):
        for i in range(2):
            steps[i] += 1
            ended = playing[i] is not None and steps[i] == result.lengths[playing[i]]
            assert start[i] == ended
            if ended:
                playing[i], steps[i] = (next_episode, 0) if next_episode < 5 else (None, 0)
                if playing[i] is not None:
                    np.testing.assert_array_equal(obs[i], first_obs[playing[i]])
                    next_episode, resets = next_episode + 1, resets + 1
        if playing == [None, None]:
            break
    assert resets == 3 and not start.all()


def test_scores_do_not_depend_on_the_number_of_envs():
    """With a policy that acts on its observations, at every n_envs each episode is the one played by hand: a
    harness that gave an env another env's observation, or a stale one, would pass with a policy that ignores them."""
    env = gym.make(ENV_ID)
    dims = env.observation_space.shape[0], env.action_space.shape[0]
    hand = [_hand_rollout(LinearPolicy(*dims), 7 + i) for i in range(4)]
    for n_envs in (1, 3, 4):
        result = evaluate(LinearPolicy(*dims), ENV_ID, n_episodes=4, seed=7, n_envs=n_envs)
        assert result.lengths == [n for _, _, n in hand], n_envs
        np.testing.assert_allclose(result.returns, [r for _, r, _ in hand], err_msg=f"n_envs={n_envs}")
        assert result.to_dict()["n_envs"] == n_envs  # a batched model's rounding can differ: recorded
    # the policy's observations decide the episodes: a constant action plays other ones on the same seeds
    constant = evaluate(ConstantPolicy(np.zeros(3)), ENV_ID, n_episodes=4, seed=7, n_envs=4)
    assert constant.lengths != result.lengths


def test_reference_scores_are_d4rls_published_constants():
    """The one place the numbers are written twice, on purpose: a spec pin against d4rl/infos.py's
    REF_MIN_SCORE / REF_MAX_SCORE (the same for v0-v2), so a typo in offline_data/references.py cannot pass."""
    assert D4RL_REF_SCORES == {"Hopper": (-20.272305, 3234.3), "HalfCheetah": (-280.178953, 12135.0),
                               "Walker2d": (1.629008, 4592.3), "Ant": (-325.6, 3879.7)}
