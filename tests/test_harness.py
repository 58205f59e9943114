"""The evaluation harness on known policies, with scores computed by hand."""

import gymnasium as gym
import numpy as np
import pytest

from benchmarking import evaluate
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


def test_scores_do_not_depend_on_the_number_of_envs():
    action = np.array([-0.5, 0.5, 0.2], dtype=np.float32)
    one = evaluate(ConstantPolicy(action), ENV_ID, n_episodes=4, seed=7, n_envs=1)
    four = evaluate(ConstantPolicy(action), ENV_ID, n_episodes=4, seed=7, n_envs=4)
    assert one.returns == four.returns and one.lengths == four.lengths


def test_predict_gets_batched_envs_state_and_episode_starts():
    policy = ConstantPolicy(np.zeros(3))
    evaluate(policy, ENV_ID, n_episodes=3, seed=0, n_envs=3, max_episode_steps=4)
    shapes, starts, states = zip(*policy.calls, strict=True)
    assert set(shapes) == {(3, 9)}  # all envs in one call, masked observations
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
