"""FutureDD's four networks, its training loss and Algorithm 1's planning step.

The loss is the paper's L = L_future + lambda_diff * L_diff + lambda_inv * L_inv; each term is one method, so that a
study mechanism (``futuredd_agent.experimental``) overrides one method instead of branching here.
"""

from __future__ import annotations

import torch
from torch import nn

from futuredd_agent.config import LATENT_CLIP, LOG_STD_RANGE, FutureDDConfig
from futuredd_agent.diffusion import Draw, GaussianDiffusion, Plan, guided_epsilon
from futuredd_agent.nets import FutureEncoder, InverseDynamics, Prior, TemporalUnet
from futuredd_agent.nets.future import gaussian_kl
from futuredd_agent.nets.unet import conv_backend_for
from futuredd_agent.samplers import Sampler


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the positions where ``mask`` (broadcast) is true."""
    mask = mask.to(values.dtype).expand_as(values)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def first_row_on_padding(values: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
    """(B, H, d) per-row values with the rows before the episode (``padding``, start_padding="first") set to
    the episode's first row's, as planning repeats that row's s = (o, z)."""
    if not padding.any():
        return values
    first = values[torch.arange(values.shape[0], device=values.device), padding.sum(1)]
    return torch.where(padding[..., None], first[:, None], values)


class FutureDDModel(nn.Module):
    """With ``latent_dim == 0`` this is Decision Diffuser: s = o, no encoder, no prior."""

    #: How many observations before o_t ``planning_latent`` reads (``past``); the paper's prior reads o_t alone.
    planning_past = 0

    def __init__(self, obs_dim: int, action_dim: int, config: FutureDDConfig):
        super().__init__()
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        self.state_dim = obs_dim + config.latent_dim
        if config.uses_latent:
            self.encoder = self.make_encoder()
            self.prior = self.make_prior(config)
        self.unet = TemporalUnet(self.state_dim, config.unet_dim, config.unet_mults, config.unet_full_skip)
        self.inverse = self.make_inverse()
        self.diffusion = GaussianDiffusion(config.diffusion_steps)
        self.register_buffer("inpainted_channels", self.inpainted_channel_mask(), persistent=False)

    # ------------------------------------------------------------ the networks
    def make_encoder(self) -> FutureEncoder:
        cfg = self.config
        return FutureEncoder(self.obs_dim, self.action_dim, cfg.latent_dim, cfg.future_length, cfg.encoder_embed,
                             cfg.encoder_layers, cfg.encoder_heads, cfg.encoder_dropout, LOG_STD_RANGE)

    def make_prior(self, config: FutureDDConfig) -> Prior:
        """A fresh p(z | o, R) of ``config``'s shape."""
        return Prior(self.obs_dim, config.latent_dim, config.prior_condition == "obs_return", config.prior_hidden,
                     LOG_STD_RANGE)

    def make_inverse(self) -> InverseDynamics:
        return InverseDynamics(self.state_dim, self.action_dim, self.config.inverse_hidden)

    def inpainted_channel_mask(self) -> torch.Tensor:
        """(state_dim,) bool: which channels of a history row are in-painted (all of s = (o, z))."""
        return torch.ones(self.state_dim, dtype=torch.bool)

    def inpainted(self, rows: torch.Tensor) -> torch.Tensor:
        """(..., H) bool history rows -> (..., H, state_dim) bool entries that are in-painted."""
        return rows[..., None] & self.inpainted_channels

    def diffusion_targets(self, row_valid: torch.Tensor) -> torch.Tensor:
        """(B, H) valid rows -> (B, H, state_dim) entries in the diffusion loss: valid and not in-painted."""
        history_rows = torch.arange(row_valid.shape[1], device=row_valid.device) < self.config.history
        return ~self.inpainted(history_rows) & row_valid[..., None]

    def encode(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z_t | future) for every row of the batch's windows: (mu, log_std), each (B, H, latent_dim)."""
        return self.encoder(batch["stream_obs"], batch["stream_actions"], batch["stream_obs_valid"],
                            batch["stream_action_valid"])

    def window_prior(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """p(z_t | o_t, R_t) for every row of the batch's windows, (mu, log_std) each (B, H, latent_dim), and (B, H)
        the real rows, which train and measure it: valid, and no padding before the episode."""
        mu, log_std = self.prior(batch["obs"], batch["row_returns"][..., None])
        return mu, log_std, batch["row_valid"] & ~batch["row_padding"]

    def prior_kl(self, batch, mu_q: torch.Tensor, log_std_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """KL(sg(q) || p) over the rows ``window_prior`` names (the prior chases the encoder, never the reverse),
        and the prior's means (B, H, latent_dim)."""
        mu_p, log_std_p, rows = self.window_prior(batch)
        kl = gaussian_kl(mu_q.detach(), log_std_q.detach(), mu_p, log_std_p).sum(-1)
        return masked_mean(kl, rows), mu_p

    def inverse_actions(self, states: torch.Tensor, past_valid: torch.Tensor) -> torch.Tensor:
        """f on every pair of adjacent rows: (B, R, state_dim) rows -> (B, R-1, action_dim) actions a_0..a_{R-2}.
        ``past_valid`` (B, R): which rows are real (the paper's f reads two rows and needs it not)."""
        return self.inverse(states[:, :-1], states[:, 1:])

    # ---------------------------------------------------------------- training
    def future_term(self, batch: dict[str, torch.Tensor], logs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """z ~ q(z | future) for every row (the rows before an episode get its first row's) and
        L_future = beta * KL(q || N(0, I)) + KL(sg(q) || p)."""
        mu_q, log_std_q = self.encode(batch)
        z = first_row_on_padding(mu_q + log_std_q.exp() * torch.randn_like(mu_q), batch["row_padding"])
        real = (batch["row_valid"] & ~batch["row_padding"])[..., None].to(z.dtype)
        logs["kl_per_dim"] = (gaussian_kl(mu_q, log_std_q) * real).sum((0, 1)) / real.sum().clamp_min(1.0)
        logs["kl_standard"] = logs["kl_per_dim"].sum()
        logs["kl_prior"], logs["prior_mean"] = self.prior_kl(batch, mu_q, log_std_q)
        return z, self.config.beta * logs["kl_standard"] + logs["kl_prior"]

    def diffusion_loss(self, errors: torch.Tensor, targets: torch.Tensor, logs: dict) -> torch.Tensor:
        """L_diff: the mean squared eps error over the ``targets`` entries (the observations' and z's parts are
        logged apart)."""
        if self.config.uses_latent:
            logs["diffusion_obs"] = masked_mean(errors[..., : self.obs_dim], targets[..., : self.obs_dim])
            logs["diffusion_z"] = masked_mean(errors[..., self.obs_dim:], targets[..., self.obs_dim:])
        return masked_mean(errors, targets)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.config
        obs, row_valid = batch["obs"], batch["row_valid"]
        b, h, _ = obs.shape
        logs: dict[str, torch.Tensor] = {}
        if cfg.uses_latent:
            z, future_loss = self.future_term(batch, logs)
            states = torch.cat([obs, z], dim=-1)
        else:
            future_loss, states = obs.new_zeros(()), obs
        k = torch.randint(0, cfg.diffusion_steps, (b,), device=obs.device)
        noise = torch.randn_like(states)
        known = self.inpainted(torch.arange(h, device=obs.device) < cfg.history).expand(b, -1, -1)
        x_k = torch.where(known, states, self.diffusion.q_sample(states, k, noise))
        x_k = x_k * row_valid[..., None]  # rows past the episode's end are zeros: padding moves no loss
        use_returns = (torch.rand(b, device=obs.device) >= cfg.condition_dropout).to(obs.dtype)
        eps = self.unet(x_k, k, batch["returns"], use_returns)
        diffusion_loss = self.diffusion_loss((eps - noise) ** 2, self.diffusion_targets(row_valid), logs)

        predicted = self.inverse_actions(states, row_valid)
        pair_valid = batch["action_valid"][:, :-1] & row_valid[:, 1:]
        inverse_loss = masked_mean((predicted - batch["actions"][:, :-1]) ** 2, pair_valid[..., None])

        total = future_loss + cfg.lambda_diff * diffusion_loss + cfg.lambda_inv * inverse_loss
        logs.update(future=future_loss, diffusion=diffusion_loss, inverse=inverse_loss, total=total)
        return total, {name: float(value.detach()) for name, value in logs.items() if value.ndim == 0}

    # ---------------------------------------------------------------- planning
    def planning_latent(self, obs: torch.Tensor, target_return: float, draw: Draw, sample: bool,
                        past: torch.Tensor | None = None) -> torch.Tensor:
        """z_t for the current row, from p(z | o_t, R): its mean, or a sample with ``sample`` (no columns for DD)."""
        if not self.config.uses_latent:
            return obs.new_zeros(obs.shape[0], 0)
        mu, log_std = self.prior(obs, obs.new_full((obs.shape[0], 1), target_return))
        return mu + log_std.exp() * draw(tuple(mu.shape)) if sample else mu

    @torch.no_grad()
    def plan(self, history: torch.Tensor, lengths: torch.Tensor, target_return: float, guidance_weight: float,
             draw: Draw, sampler: Sampler, previous: torch.Tensor | None = None,
             shift: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Algorithm 1, lines 9-16, for a batch of envs: (actions (n, act_dim), the denoised plans x_0).

        ``history`` (n, history, state_dim) holds each env's past s rows, its first ``lengths[i]`` valid. They are
        in-painted at rows 0..len-1, so the current step is row len-1, and the action is f(x_0[len-1], x_0[len]).
        A warm sampler starts from ``previous``, each env's last plan, shifted one row where ``shift`` (n,) says
        the window moved on.
        """
        cfg = self.config
        n, device = history.shape[0], history.device
        shape = (n, cfg.horizon, self.state_dim)
        known_values = history.new_zeros(shape)
        known_values[:, : cfg.history] = history
        known = self.inpainted(torch.arange(cfg.horizon, device=device)[None] < lengths[:, None])
        returns = history.new_full((2 * n, 1), float(target_return))
        use_returns = torch.cat([history.new_ones(n), history.new_zeros(n)])

        def denoise(x, k):
            eps = self.unet(torch.cat([x, x]), torch.cat([k, k]), returns, use_returns)
            return guided_epsilon(eps[:n], eps[n:], guidance_weight)

        request = Plan(denoise, lambda x: torch.where(known, known_values, x), self.clip_plan, draw, shape,
                                cfg.temperature)
        with conv_backend_for(2 * n * cfg.horizon, device):
            x0 = sampler.sample(self.diffusion, request, previous, shift)
        return self.plan_actions(x0, lengths), x0

    def clip_plan(self, x0: torch.Tensor) -> torch.Tensor:
        """Predicted x_0 clipped: observations to the normalizer's [-1, 1], z to +-LATENT_CLIP."""
        obs, z = x0[..., : self.obs_dim], x0[..., self.obs_dim:]
        return torch.cat([obs.clamp(-1, 1), z.clamp(-LATENT_CLIP, LATENT_CLIP)], -1)

    def plan_actions(self, x0: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """The actions f(x_0[len-1], x_0[len]) of denoised plans (n, horizon, state_dim) whose first ``lengths``
        rows are the in-painted history."""
        rows = torch.arange(x0.shape[0], device=x0.device)
        pair = torch.stack([x0[rows, lengths - 1], x0[rows, lengths]], dim=1)
        return self.inverse_actions(pair, pair.new_ones(x0.shape[0], 2, dtype=torch.bool))[:, 0]
