"""Returns-to-go (the diffusion model's condition R) on values computed by hand."""

import numpy as np
import pytest

from futuredd_agent.config import make_config
from futuredd_agent.data import returns_to_go


def test_discounted_returns_to_go_with_the_termination_penalty_by_hand():
    config = make_config("cpu", discount=0.5, termination_penalty=-10.0, returns_scale=2.0)
    rewards = np.array([1.0, 2.0, 4.0])
    # From the end: 0 at the last observation; then 4, 2 + 0.5 * 4 = 4, 1 + 0.5 * 4 = 3, all over 2.
    np.testing.assert_allclose(returns_to_go(rewards, False, config), [1.5, 2.0, 2.0, 0.0])
    # A termination adds the penalty to the last reward: -6, 2 - 3 = -1, 1 - 0.5 = 0.5, over 2.
    np.testing.assert_allclose(returns_to_go(rewards, True, config), [0.25, -0.5, -3.0, 0.0])


def test_returns_to_go_use_the_preset_discount_and_scale_and_leave_rewards_alone():
    config = make_config("cpu")
    rewards = np.array([1.0, 1.0], dtype=np.float32)
    rtg = returns_to_go(rewards, True, config)
    gamma, penalty, scale = config.discount, config.termination_penalty, config.returns_scale
    assert rtg.dtype == np.float32 and rtg.shape == (3,)
    np.testing.assert_allclose(rtg, [(1 + gamma * (1 + penalty)) / scale, (1 + penalty) / scale, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(rewards, [1.0, 1.0])  # the penalty is not written into the data
    assert returns_to_go(np.zeros(0), True, config).tolist() == [0.0]  # an episode of no steps: no penalty


@pytest.mark.parametrize("terminated", [False, True])
def test_returns_to_go_satisfy_the_bellman_recursion(terminated):
    config = make_config("cpu", discount=0.9, termination_penalty=-5.0, returns_scale=10.0)
    rewards = np.random.default_rng(0).normal(size=50)
    rtg = returns_to_go(rewards, terminated, config).astype(np.float64) * config.returns_scale
    shaped = rewards.copy()
    shaped[-1] += config.termination_penalty if terminated else 0.0
    np.testing.assert_allclose(rtg[:-1], shaped + config.discount * rtg[1:], rtol=1e-5, atol=1e-5)
