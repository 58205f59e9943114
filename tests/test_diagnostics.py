"""The latent diagnostics tell a collapsed encoder from an informative one."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from futuredd_agent import FutureDD
from futuredd_agent.config import FUTURE_OFFSET
from futuredd_agent.data import WindowSampler
from futuredd_agent.experimental.diagnostics import (
    known_when_planning,
    latent_diagnostics,
    planning_diagnostics,
    probed_noise_levels,
)


def trained_agent(episodes, **overrides) -> FutureDD:
    env = gym.make("Hopper-v5")
    agent = FutureDD(env.observation_space, env.action_space, config="cpu", seed=0, batch_size=8, **overrides)
    env.close()
    return agent.learn(episodes, 2, progress_bar=False)


def test_a_collapsed_encoder_reads_as_collapsed(hopper_random_episodes):
    agent = trained_agent(hopper_random_episodes)
    head = agent.ema.encoder.head
    with torch.no_grad():  # q(z) = N(0, I) for every window: mean 0, log std 0
        head.weight.zero_()
        head.bias.zero_()
    stats = latent_diagnostics(agent, hopper_random_episodes, n_windows=64)
    assert stats["kl_standard"] == pytest.approx(0.0, abs=1e-6)
    assert max(stats["encoder_mu_std"]) == pytest.approx(0.0, abs=1e-6)
    assert stats["encoder_sigma"] == pytest.approx([1.0] * agent.config.latent_dim)
    assert stats["inverse_mse"]["encoder_mean"] == pytest.approx(stats["inverse_mse"]["zeros"])


def test_an_informative_encoder_reads_as_informative(hopper_random_episodes):
    agent = trained_agent(hopper_random_episodes)
    with torch.no_grad():  # a large, window-dependent mean
        agent.ema.encoder.head.weight.mul_(50.0)
    stats = latent_diagnostics(agent, hopper_random_episodes, n_windows=64)
    assert stats["kl_standard"] > 1.0
    assert min(stats["encoder_mu_std"]) > 0.1
    mse = stats["inverse_mse"]
    assert mse["encoder_mean"] != pytest.approx(mse["shuffled"], rel=1e-3)  # the inverse model sees z


def test_diagnostics_need_a_trained_agent_with_a_latent(hopper_random_episodes):
    env = gym.make("Hopper-v5")
    untrained = FutureDD(env.observation_space, env.action_space, config="cpu")
    with pytest.raises(ValueError, match="not trained"):
        latent_diagnostics(untrained, hopper_random_episodes)
    dd = FutureDD(env.observation_space, env.action_space, config="cpu", variant="dd")
    with pytest.raises(ValueError, match="no future latent"):
        latent_diagnostics(dd, hopper_random_episodes)


@pytest.mark.parametrize("variant", ["dd", "futuredd"])
def test_planning_diagnostics_see_a_broken_denoiser_and_a_broken_inverse(hopper_random_episodes, variant):
    agent = trained_agent(hopper_random_episodes, variant=variant)
    base = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    levels = [str(k) for k in probed_noise_levels(agent.config.diffusion_steps)]
    assert list(base["obs_eps_mse"]) == levels and len(levels) == 3 and base["n_windows"] == 32
    assert all(np.isfinite(v) for v in [*base["obs_eps_mse"].values(), base["plan_next_obs_mse"]])
    per_dim = base["obs_eps_mse_per_dim"]  # every planned row has every channel: the channels' mean is the mean
    assert all(len(per_dim[k]) == agent.ema.obs_dim and np.mean(per_dim[k]) == pytest.approx(base["obs_eps_mse"][k])
               for k in per_dim)
    forward = agent.ema.unet.forward
    agent.ema.unet.forward = lambda x, *args: forward(x, *args) + 3.0  # every eps off by 3
    broken = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    assert all(broken["obs_eps_mse"][k] > base["obs_eps_mse"][k] + 5.0 for k in base["obs_eps_mse"])
    agent.ema.unet.forward = lambda x, *args: forward(x, *args) + 3.0 * (torch.arange(x.shape[-1]) == 2)  # dim 2 only
    last = levels[-1]  # the noisiest level
    one = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)["obs_eps_mse_per_dim"][last]
    assert int(np.argmax(np.subtract(one, per_dim[last]))) == 2 and one[2] > per_dim[last][2] + 5.0
    agent.ema.unet.forward = forward
    with torch.no_grad():
        agent.ema.inverse[-1].bias.add_(2.0)  # actions off by 2: the inverse's own error shows it
    worse = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    assert worse["inverse_on_data_mse"] > base["inverse_on_data_mse"] + 1.0
    assert worse["plan_action_mse"] > base["plan_action_mse"] + 1.0


def test_the_true_dim_swap_finds_the_one_planned_dim_the_actions_read(hopper_random_episodes):
    agent = trained_agent(hopper_random_episodes, variant="dd")
    obs_dim = agent.ema.obs_dim
    with torch.no_grad():  # f reads the next row's dim 2 only: swapping in any other dim changes no action
        agent.ema.inverse[0].weight[:, obs_dim:2 * obs_dim][:, torch.arange(obs_dim) != 2] = 0.0
    result = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    swapped = result["plan_action_mse_with_true_dim"]
    assert len(swapped) == obs_dim
    assert all(swapped[d] == pytest.approx(result["plan_action_mse"], rel=1e-6) for d in range(obs_dim) if d != 2)
    assert abs(swapped[2] - result["plan_action_mse"]) > 1e-4


def test_the_encoder_z_plan_bypasses_the_prior_and_dd_has_none(hopper_random_episodes):
    agent = trained_agent(hopper_random_episodes)
    base = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    prior = agent.ema.prior.forward
    agent.ema.prior.forward = lambda *args: (prior(*args)[0] + 50.0, prior(*args)[1])  # a prior far off the encoder
    off = planning_diagnostics(agent, hopper_random_episodes, n_windows=32)
    assert off["plan_next_obs_mse"] != pytest.approx(base["plan_next_obs_mse"], rel=1e-3)  # planning asks the prior
    assert off["plan_with_encoder_z"] == base["plan_with_encoder_z"]  # this plan never does
    assert set(base["plan_with_encoder_z"]) == {"next_obs_mse", "action_mse"}
    assert "plan_with_encoder_z" not in planning_diagnostics(trained_agent(hopper_random_episodes, variant="dd"),
                                                             hopper_random_episodes, n_windows=32)


def test_the_past_encoder_z_reads_only_what_planning_knows(hopper_random_episodes):
    agent = trained_agent(hopper_random_episodes)
    cfg, model = agent.config, agent.ema
    batch = WindowSampler(agent.masked_episodes(hopper_random_episodes), cfg, agent.obs_normalizer,
                          agent.action_normalizer).sample(16, np.random.default_rng(0))
    c, u = cfg.history, FUTURE_OFFSET
    rows = torch.arange(batch["stream_obs"].shape[1]) + u  # the window row of each stream step
    moved = {**batch, "stream_obs": batch["stream_obs"] + 3.0 * (rows >= c)[None, :, None],
             "stream_actions": batch["stream_actions"] + 3.0 * (rows >= c - 1)[None, :, None]}
    past = model.encode(known_when_planning(batch, c, u))[0]
    torch.testing.assert_close(model.encode(known_when_planning(moved, c, u))[0], past)  # the future is cut
    assert not torch.allclose(model.encode(moved)[0], model.encode(batch)[0])  # which the full encoder reads
    known = {**batch, "stream_obs": batch["stream_obs"] + 3.0 * (rows == c - 1)[None, :, None]}
    assert not torch.allclose(model.encode(known_when_planning(known, c, u))[0], past)  # the current row is known
    plan = planning_diagnostics(agent, hopper_random_episodes, n_windows=16)
    assert set(plan["plan_with_past_encoder_z"]) == {"next_obs_mse", "action_mse"}


def test_every_plan_draws_the_same_noise(hopper_random_episodes):
    """With an encoder that ignores its input, the oracle's and the past-only z are one z: equal plans."""
    agent = trained_agent(hopper_random_episodes)
    with torch.no_grad():
        agent.ema.encoder.head.weight.zero_()
    plan = planning_diagnostics(agent, hopper_random_episodes, n_windows=16)
    assert plan["plan_with_encoder_z"] == plan["plan_with_past_encoder_z"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_diagnostics_run_on_the_agents_device_with_the_cpus_noise(hopper_random_episodes, tmp_path):
    agent = trained_agent(hopper_random_episodes)
    agent.save(tmp_path / "agent")
    on_gpu = FutureDD.load(tmp_path / "agent", device="cuda")
    for diagnose in (latent_diagnostics, planning_diagnostics):
        cpu, gpu = (diagnose(a, hopper_random_episodes, n_windows=32) for a in (agent, on_gpu))
        assert gpu["n_windows"] == 32
        for key, value in cpu.items():  # the same windows and noise: equal up to the devices' rounding
            if isinstance(value, float):
                assert gpu[key] == pytest.approx(value, rel=1e-3, abs=1e-5), key
