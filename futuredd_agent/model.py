"""FutureDD's four networks, its training loss and Algorithm 1's planning step."""

from __future__ import annotations

import torch
from torch import nn

from futuredd_agent.config import FutureDDConfig
from futuredd_agent.diffusion import GaussianDiffusion, guided_epsilon
from futuredd_agent.nets import FutureEncoder, InverseDynamics, Prior, TemporalUnet
from futuredd_agent.nets.future import gaussian_kl


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the positions where ``mask`` (broadcast) is true."""
    mask = mask.to(values.dtype).expand_as(values)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


class FutureDDModel(nn.Module):
    """With ``latent_dim == 0`` this is Decision Diffuser: s = o, no encoder, no prior."""

    def __init__(self, obs_dim: int, action_dim: int, config: FutureDDConfig):
        super().__init__()
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        self.state_dim = obs_dim + config.latent_dim
        log_std_range = (config.log_std_min, config.log_std_max)
        if config.uses_latent:
            self.encoder = FutureEncoder(obs_dim, action_dim, config.latent_dim, config.future_length,
                                         config.encoder_embed, config.encoder_layers, config.encoder_heads,
                                         config.encoder_dropout, log_std_range)
            self.prior = Prior(obs_dim, config.latent_dim, config.prior_condition == "obs_return",
                               config.prior_hidden, log_std_range)
        self.unet = TemporalUnet(self.state_dim, config.unet_dim, config.unet_mults)
        self.inverse = InverseDynamics(self.state_dim, action_dim, config.inverse_hidden)
        self.diffusion = GaussianDiffusion(config.diffusion_steps)

    # ----------------------------------------------------------------- training
    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.config
        obs, row_valid = batch["obs"], batch["row_valid"]
        b, h, _ = obs.shape
        logs: dict[str, torch.Tensor] = {}
        if cfg.uses_latent:
            length = cfg.future_length
            mu_q, log_std_q = self.encoder(
                batch["future_obs"].reshape(b * h, length, -1),
                batch["future_actions"].reshape(b * h, length, -1),
                batch["future_n_obs"].reshape(-1),
                batch["future_n_actions"].reshape(-1),
            )
            mu_q, log_std_q = mu_q.reshape(b, h, -1), log_std_q.reshape(b, h, -1)
            z = mu_q + log_std_q.exp() * torch.randn_like(mu_q)
            mu_p, log_std_p = self.prior(obs, batch["row_returns"][..., None])
            kl_standard = gaussian_kl(mu_q, log_std_q)
            kl_prior = gaussian_kl(mu_q.detach(), log_std_q.detach(), mu_p, log_std_p)
            logs["kl_standard"] = masked_mean(kl_standard, row_valid)
            logs["kl_prior"] = masked_mean(kl_prior, row_valid)
            future_loss = cfg.beta * logs["kl_standard"] + logs["kl_prior"]
            states = torch.cat([obs, z.detach() if cfg.detach_latent else z], dim=-1)
        else:
            future_loss = obs.new_zeros(())
            states = obs

        k = torch.randint(0, cfg.diffusion_steps, (b,))
        noise = torch.randn_like(states)
        x_k = self.diffusion.q_sample(states, k, noise)
        x_k = torch.cat([states[:, : cfg.history], x_k[:, cfg.history:]], dim=1)  # in-paint the history
        use_returns = (torch.rand(b) >= cfg.condition_dropout).float()
        eps = self.unet(x_k, k, batch["returns"], use_returns)
        planned = row_valid.clone()
        planned[:, : cfg.history] = False
        diffusion_loss = masked_mean((eps - noise) ** 2, planned[..., None])

        predicted = self.inverse(states[:, :-1], states[:, 1:])
        pair_valid = batch["action_valid"][:, :-1] & row_valid[:, 1:]
        inverse_loss = masked_mean((predicted - batch["actions"][:, :-1]) ** 2, pair_valid[..., None])

        total = future_loss + cfg.lambda_diff * diffusion_loss + cfg.lambda_inv * inverse_loss
        logs.update(future=future_loss, diffusion=diffusion_loss, inverse=inverse_loss, total=total)
        return total, {name: float(value.detach()) for name, value in logs.items()}

    # ---------------------------------------------------------------- inference
    def latent(self, obs: torch.Tensor, target_return: float, generator: torch.Generator | None) -> torch.Tensor:
        """z_t from the prior: its mean, or a sample when ``generator`` is given."""
        if not self.config.uses_latent:
            return obs.new_zeros(obs.shape[0], 0)
        returns = obs.new_full((obs.shape[0], 1), target_return)
        mu, log_std = self.prior(obs, returns)
        if generator is None:
            return mu
        return mu + log_std.exp() * torch.randn(mu.shape, generator=generator)

    @torch.no_grad()
    def plan_actions(self, history: torch.Tensor, lengths: torch.Tensor, target_return: float,
                     guidance_weight: float, generator: torch.Generator, sampler: str, ddim_steps: int
                     ) -> torch.Tensor:
        """Algorithm 1, lines 9-16, for a batch of envs.

        ``history`` (n, history, state_dim) holds each env's past s rows, its
        first ``lengths[i]`` valid. They are in-painted at rows 0..len-1, so the
        current step is row len-1, and the action is f(x_0[len-1], x_0[len]).
        """
        cfg = self.config
        n = history.shape[0]
        shape = (n, cfg.horizon, self.state_dim)
        known = torch.zeros(shape)
        known[:, : cfg.history] = history
        known_rows = (torch.arange(cfg.horizon)[None] < lengths[:, None])[..., None]
        returns = torch.full((2 * n, 1), float(target_return))
        use_returns = torch.cat([torch.ones(n), torch.zeros(n)])

        def inpaint(x):
            return torch.where(known_rows, known, x)

        def clip(x0):
            if not cfg.clip_denoised:
                return x0
            bound = cfg.latent_clip
            return torch.cat([x0[..., : self.obs_dim].clamp(-1, 1), x0[..., self.obs_dim:].clamp(-bound, bound)], -1)

        def denoise(x, k):
            eps = self.unet(torch.cat([x, x]), torch.cat([k, k]), returns, use_returns)
            return guided_epsilon(eps[:n], eps[n:], guidance_weight)

        x0 = self.diffusion.sample(denoise, shape, inpaint, clip, cfg.temperature, generator, sampler, ddim_steps)
        rows = torch.arange(n)
        return self.inverse(x0[rows, lengths - 1], x0[rows, lengths])
