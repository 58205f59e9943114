"""Is FutureDD's future latent used, and can the prior stand in for the encoder?

Two failure modes are measured on training windows of a dataset, with the
planning (EMA) networks:

- **collapse**: the encoder ignores the future and q(z) is about N(0, I) for
  every window (``kl_standard`` near 0, ``encoder_mu_std`` near 0); z is then
  noise, and FutureDD is Decision Diffuser with extra noise channels;
- **prior gap**: z is informative, the inverse dynamics relies on it, but the
  prior's z (which planning uses) is not the encoder's, so the actions taken
  differ from the ones trained (``inverse_mse["prior_mean"]`` well above
  ``inverse_mse["encoder_mean"]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from futuredd_agent.data import WindowSampler
from futuredd_agent.model import masked_mean
from futuredd_agent.nets.future import gaussian_kl


@torch.no_grad()
def latent_diagnostics(agent, dataset, n_windows: int = 512, seed: int = 0, mask=None) -> dict[str, Any]:
    """Statistics of z over ``n_windows`` training windows of ``dataset`` (what ``learn`` accepts).

    ``inverse_mse`` is the inverse dynamics' error on the dataset's actions
    (normalized to [-1, 1]) with z from the encoder's mean, the prior's mean,
    zeros, and the encoder's mean of another window (shuffled).
    """
    if not agent.config.uses_latent:
        raise ValueError("this agent has no future latent (latent_dim=0, Decision Diffuser)")
    if agent.obs_normalizer is None:
        raise ValueError("the agent is not trained yet: learn() or load() it first")
    episodes = agent.masked_episodes(dataset, mask)
    model, cfg = agent.ema, agent.config
    batch = WindowSampler(episodes, cfg, agent.obs_normalizer, agent.action_normalizer).sample(
        n_windows, np.random.default_rng(seed))
    b = batch["obs"].shape[0]
    mu_q, log_std_q = model.encode(batch)
    mu_p, log_std_p = model.prior(batch["obs"], batch["row_returns"][..., None])
    valid = batch["row_valid"]
    pair_valid = batch["action_valid"][:, :-1] & valid[:, 1:]

    def inverse_mse(z: torch.Tensor) -> float:
        states = torch.cat([batch["obs"], z], dim=-1)
        predicted = model.inverse_actions(states, valid)
        return float(masked_mean((predicted - batch["actions"][:, :-1]) ** 2, pair_valid[..., None]))

    shuffled = mu_q[torch.randperm(b, generator=torch.Generator().manual_seed(seed))]
    return {
        "kl_standard": float(masked_mean(gaussian_kl(mu_q, log_std_q).sum(-1), valid)),
        "kl_prior": float(masked_mean(gaussian_kl(mu_q, log_std_q, mu_p, log_std_p).sum(-1), valid)),
        "encoder_mu_std": mu_q[valid].std(0).tolist(),
        "encoder_sigma": log_std_q[valid].exp().mean(0).tolist(),
        "prior_mu_std": mu_p[valid].std(0).tolist(),
        "prior_sigma": log_std_p[valid].exp().mean(0).tolist(),
        "prior_to_encoder_rms": float(((mu_q - mu_p)[valid] ** 2).mean().sqrt()),
        "inverse_mse": {"encoder_mean": inverse_mse(mu_q), "prior_mean": inverse_mse(mu_p),
                        "zeros": inverse_mse(torch.zeros_like(mu_q)), "shuffled": inverse_mse(shuffled)},
        "n_windows": n_windows,
    }
