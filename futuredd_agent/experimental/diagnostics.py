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

from futuredd_agent.config import FUTURE_OFFSET
from futuredd_agent.model import first_row_on_padding, masked_mean
from futuredd_agent.nets.future import gaussian_kl
from futuredd_agent.samplers import DDPM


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
    model = agent.ema
    batch = agent.window_sampler(episodes).sample(
        n_windows, np.random.default_rng(seed), agent.device)
    b = batch["obs"].shape[0]
    mu_q, log_std_q = (first_row_on_padding(v, batch["row_padding"]) for v in model.encode(batch))
    mu_p, log_std_p, real = model.window_prior(batch)  # the real rows: valid, not the copies of a first row
    valid = batch["row_valid"]
    pair_valid = batch["action_valid"][:, :-1] & valid[:, 1:]

    def inverse_mse(z: torch.Tensor) -> float:
        states = torch.cat([batch["obs"], z], dim=-1)
        predicted = model.inverse_actions(states, valid)
        return float(masked_mean((predicted - batch["actions"][:, :-1]) ** 2, pair_valid[..., None]))

    shuffled = mu_q[torch.randperm(b, generator=torch.Generator().manual_seed(seed)).to(mu_q.device)]
    return {
        "kl_standard": float(masked_mean(gaussian_kl(mu_q, log_std_q).sum(-1), real)),
        "kl_prior": float(masked_mean(gaussian_kl(mu_q, log_std_q, mu_p, log_std_p).sum(-1), real)),
        "encoder_mu_std": mu_q[real].std(0).tolist(),
        "encoder_sigma": log_std_q[real].exp().mean(0).tolist(),
        "prior_mu_std": mu_p[real].std(0).tolist(),
        "prior_sigma": log_std_p[real].exp().mean(0).tolist(),
        "prior_to_encoder_rms": float(((mu_q - mu_p)[real] ** 2).mean().sqrt()),
        "inverse_mse": {"encoder_mean": inverse_mse(mu_q), "prior_mean": inverse_mse(mu_p),
                        "zeros": inverse_mse(torch.zeros_like(mu_q)), "shuffled": inverse_mse(shuffled)},
        "n_windows": n_windows,
    }


def known_when_planning(batch: dict[str, torch.Tensor], history: int, future_offset: int) -> dict[str, torch.Tensor]:
    """``batch`` with the encoder's stream cut to what planning knows at the current row (row ``history`` - 1): the
    observations up to it and the actions before it (stream step i is window row i + ``future_offset``). A row's
    future is then cut short, as at an episode's end, which the encoder has met in training."""
    rows = torch.arange(batch["stream_obs_valid"].shape[1], device=batch["stream_obs_valid"].device) + future_offset
    return {**batch, "stream_obs_valid": batch["stream_obs_valid"] & (rows <= history - 1),
            "stream_action_valid": batch["stream_action_valid"] & (rows <= history - 2)}


def probed_noise_levels(diffusion_steps: int) -> list[int]:
    """The diffusion steps whose noise-prediction error ``planning_diagnostics`` reports: a quarter, half and all
    of the way to pure noise."""
    return sorted({diffusion_steps // 4, diffusion_steps // 2, diffusion_steps - 1})


@torch.no_grad()
def planning_diagnostics(agent, dataset, n_windows: int = 256, seed: int = 0, mask=None) -> dict[str, Any]:
    """How well the planning (EMA) networks denoise and plan on ``n_windows`` training windows; for DD too.

    ``obs_eps_mse``: the denoiser's eps error on the observation channels of the planned rows, at noise steps
    K/4, K/2 and K-1 (with returns); the actions are read from these channels, so a latent that raises it hurts.
    ``obs_eps_mse_per_dim``: the same per observation channel (the mask's kept dims, in order): a denoiser that
    fails on a few channels, even at K-1 where eps is nearly its input, shows which.
    ``plan_next_obs_mse`` and ``plan_action_mse``: one plan per window from its history rows (z in-painted as
    deterministic planning does: the prior's mean, or a sample with plan_latent="sample"), against the data's
    next observation and action (both normalized). A broken planner shows errors far above the inverse dynamics'
    own error on the real next observation (``inverse_on_data_mse``). ``plan_with_encoder_z`` (with in-painted
    z): the same plans with the encoder's mean on the history rows, which has seen the future. It is an oracle,
    not a target a prior can reach: with ``future_offset`` 1 the last history rows' futures hold the very next
    observation and action the plan is scored on, where a prior reads only the past. ``plan_with_past_encoder_z``:
    the same with the encoder's mean from what planning knows (``known_when_planning``): about what a prior that
    reads the past could give. A ``prior_history`` prior reads each history row's true past, as ``predict``
    gives it.
    ``plan_action_mse_with_true_dim``: the plan's action error with one planned dim of the next row set to the
    data's, per kept dim: the dims whose plan errors cost the actions most drop it most.
    """
    if agent.obs_normalizer is None:
        raise ValueError("the agent is not trained yet: learn() or load() it first")
    model, cfg = agent.ema, agent.config
    batch = agent.window_sampler(agent.masked_episodes(dataset, mask)).sample(
        n_windows, np.random.default_rng(seed), agent.device)
    obs, valid = batch["obs"], batch["row_valid"]
    b, h, c, obs_dim, device = obs.shape[0], obs.shape[1], cfg.history, model.obs_dim, obs.device
    g = torch.Generator().manual_seed(seed)

    def draw(shape):  # on the CPU's generator, so that a seed gives the same noise on every device
        return torch.randn(shape, generator=g).to(device)

    history_rows = (torch.arange(h, device=device) < c).expand(b, h)
    states = obs
    if cfg.uses_latent:
        mu_q, log_std_q = (first_row_on_padding(v, batch["row_padding"]) for v in model.encode(batch))
        states = torch.cat([obs, mu_q + log_std_q.exp() * draw(mu_q.shape)], dim=-1)
    planned_rows = (~history_rows & valid)[..., None].expand(-1, -1, obs_dim)
    obs_eps, obs_eps_per_dim = {}, {}
    for k in probed_noise_levels(cfg.diffusion_steps):
        steps = torch.full((b,), k, device=device)
        noise = draw(states.shape)
        x_k = torch.where(model.inpainted(history_rows), states, model.diffusion.q_sample(states, steps, noise))
        eps = model.unet(x_k * valid[..., None], steps, batch["returns"], torch.ones(b, device=device))
        per_dim = ((eps - noise)[..., :obs_dim] ** 2)[planned_rows].reshape(-1, obs_dim).mean(0)
        obs_eps[str(k)], obs_eps_per_dim[str(k)] = float(per_dim.mean()), per_dim.tolist()
    history, target = obs[:, :c], float(agent.target_return)
    has_action = batch["action_valid"][:, c - 1] & valid[:, c]
    data_action = batch["actions"][:, c - 1]

    lengths = torch.full((b,), c, device=device)

    def action_mse(actions: torch.Tensor) -> float:
        return float(((actions - data_action) ** 2).mean(-1)[has_action].mean())

    plan_noise: list[torch.Tensor] = []

    def plan_errors(history_z: torch.Tensor | None) -> tuple[float, float, torch.Tensor]:
        if plan_noise:  # every plan draws the first one's noise: their differences are the history z's alone
            g.set_state(plan_noise[0])
        else:
            plan_noise.append(g.get_state())
        rows = history if history_z is None else torch.cat([history, history_z], dim=-1)
        actions, x0 = model.plan(rows, lengths, target, agent.guidance_weight, draw, DDPM(cfg.diffusion_steps))
        return float(((x0[:, c, :obs_dim] - obs[:, c]) ** 2).mean(-1)[has_action].mean()), action_mse(actions), x0

    def with_true_dim(x0: torch.Tensor, d: int) -> torch.Tensor:
        x0 = x0.clone()
        x0[:, c, d] = obs[:, c, d]
        return x0

    planned_z = None
    if cfg.uses_latent:
        past = model.window_past(batch) if hasattr(model, "window_past") else None
        past = None if past is None else past[:, :c].reshape(b * c, model.planning_past, obs_dim)
        planned_z = model.planning_latent(obs[:, :c].reshape(b * c, obs_dim), target, draw,
                                 sample=cfg.plan_latent == "sample", past=past).reshape(b, c, -1)
        planned_z = first_row_on_padding(planned_z, batch["row_padding"][:, :c])  # one z, as predict repeats it
    next_obs_mse, plan_action_mse, x0 = plan_errors(planned_z)
    real_pair = torch.stack([states[:, c - 1], states[:, c]], dim=1)
    on_data = model.inverse_actions(real_pair, torch.ones(b, 2, dtype=torch.bool, device=device))[:, 0]
    result = {
        "obs_eps_mse": obs_eps,
        "obs_eps_mse_per_dim": obs_eps_per_dim,
        "plan_next_obs_mse": next_obs_mse,
        "plan_action_mse": plan_action_mse,
        "plan_action_mse_with_true_dim": [action_mse(model.plan_actions(with_true_dim(x0, d), lengths))
                                          for d in range(obs_dim)],
        "inverse_on_data_mse": float(((on_data - data_action) ** 2).mean(-1)[has_action].mean()),
        "n_windows": n_windows,
    }
    if cfg.uses_latent and getattr(cfg, "inpaints_latent", cfg.uses_latent):
        past_mu = first_row_on_padding(model.encode(known_when_planning(batch, c, FUTURE_OFFSET))[0],
                                       batch["row_padding"])
        for name, z in (("plan_with_encoder_z", mu_q), ("plan_with_past_encoder_z", past_mu)):
            result[name] = dict(zip(("next_obs_mse", "action_mse"), plan_errors(z[:, :c])[:2], strict=True))
    return result
