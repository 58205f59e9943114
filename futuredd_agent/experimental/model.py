"""``StudyModel``: the core model with the study mechanisms, each an override of one core method."""

from __future__ import annotations

import torch
from torch import nn

from futuredd_agent.config import LOG_STD_RANGE
from futuredd_agent.diffusion import Draw
from futuredd_agent.experimental.config import StudyConfig
from futuredd_agent.model import FutureDDModel, masked_mean
from futuredd_agent.nets import FutureEncoder, InverseDynamics, Prior


class ReturnHead(nn.Sequential):
    """g(o, z): the return-to-go a latent leads to, for choosing among prior samples (sample and select)."""

    def __init__(self, obs_dim: int, latent_dim: int, hidden: int = 128):
        super().__init__(nn.Linear(obs_dim + latent_dim, hidden), nn.Mish(), nn.Linear(hidden, hidden), nn.Mish(),
                         nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return super().forward(torch.cat([obs, z], dim=-1))[..., 0]


class StudyModel(FutureDDModel):
    config: StudyConfig

    def __init__(self, obs_dim: int, action_dim: int, config: StudyConfig):
        super().__init__(obs_dim, action_dim, config)
        self.planning_past = config.prior_history
        if config.uses_latent and config.select_samples:
            self.return_head = ReturnHead(obs_dim, config.latent_dim, config.value_hidden)

    # ------------------------------------------------------------ the networks
    def make_encoder(self) -> FutureEncoder:
        cfg = self.config
        return FutureEncoder(self.obs_dim, self.action_dim, cfg.latent_dim, cfg.future_length, cfg.encoder_embed,
                             cfg.encoder_layers, cfg.encoder_heads, cfg.encoder_dropout, LOG_STD_RANGE,
                             cfg.encoder_token_mlp)

    def make_prior(self, config: StudyConfig) -> Prior:
        """A fresh p(z | o_{t-k..t}, R) of ``config``'s shape (k = ``prior_history``, ``prior_layers`` deep)."""
        return Prior((config.prior_history + 1) * self.obs_dim, config.latent_dim,
                     config.prior_condition == "obs_return", config.prior_hidden, LOG_STD_RANGE, config.prior_layers)

    def make_inverse(self) -> InverseDynamics:
        cfg = self.config
        return InverseDynamics(self.state_dim if cfg.inverse_latent else self.obs_dim, self.action_dim,
                               cfg.inverse_hidden, cfg.inverse_history * (self.obs_dim + 1))

    def inpainted_channel_mask(self) -> torch.Tensor:
        """All channels, or with ``latent_inpaint="obs"`` the observation's only."""
        cfg = self.config
        return torch.arange(self.state_dim) < (self.obs_dim if cfg.uses_latent and not cfg.inpaints_latent
                                               else self.state_dim)

    # ------------------------------------------------------------ the prior's past
    def window_past(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """(B, H, k, obs_dim): each window row's k observations before it, from the window and the batch's
        ``obs_before``; None without a history prior."""
        k = self.config.prior_history
        if not k:
            return None
        obs, before = batch["obs"], batch.get("obs_before")
        if before is None or before.shape != (obs.shape[0], k, obs.shape[2]):
            raise ValueError(f"a prior_history={k} prior needs the batch's obs_before, the {k} observations before "
                             f"each window: ({obs.shape[0]}, {k}, {obs.shape[2]}); got "
                             f"{None if before is None else tuple(before.shape)}")
        rows = torch.arange(obs.shape[1], device=obs.device)[:, None] + torch.arange(k, device=obs.device)
        return torch.cat([before, obs], dim=1)[:, rows]  # row t: o_{t-k} .. o_{t-1}

    def prior_input(self, obs: torch.Tensor, past: torch.Tensor | None = None) -> torch.Tensor:
        """What the prior reads: o_{t-k..t}, flattened oldest first; ``past`` (..., k, obs_dim) the k before o."""
        k = self.config.prior_history
        if not k:
            return obs
        if past is None or past.shape[-2:] != (k, self.obs_dim):
            raise ValueError(f"the prior reads the {k} observations before o_t (prior_history): past must be "
                             f"(..., {k}, {self.obs_dim}); got {None if past is None else tuple(past.shape)}")
        return torch.cat([past.flatten(-2), obs], dim=-1)

    def window_prior(self, batch):
        obs = batch["obs"]
        mu, log_std = self.prior(self.prior_input(obs, self.window_past(batch)), batch["row_returns"][..., None])
        return mu, log_std, batch["row_valid"] & ~batch["row_padding"]

    # ---------------------------------------------------------------- training
    def future_term(self, batch, logs):
        """Free bits on KL(q || N(0, I)), a detached z, the prior's mean in-painted in some windows' history, and
        the return head's loss."""
        cfg = self.config
        z, _ = super().future_term(batch, logs)
        kl = logs["kl_per_dim"].clamp_min(cfg.free_bits).sum() if cfg.free_bits else logs["kl_standard"]
        future_loss = cfg.beta * kl + logs["kl_prior"]
        z = z.detach() if cfg.detach_latent else z
        if cfg.inpaints_latent and cfg.prior_history_prob:
            b, h = z.shape[:2]
            history_rows = torch.arange(h, device=z.device) < cfg.history
            swap = (torch.rand(b, device=z.device) < cfg.prior_history_prob)[:, None, None] & history_rows[:, None]
            z = torch.where(swap, logs["prior_mean"].detach(), z)
        if cfg.select_samples:
            predicted_return = self.return_head(batch["obs"], z.detach())
            real = batch["row_valid"] & ~batch["row_padding"]
            logs["return_head"] = masked_mean((predicted_return - batch["row_returns"]) ** 2, real)
            future_loss = future_loss + logs["return_head"]
        return z, future_loss

    def diffusion_loss(self, errors, targets, logs):
        """With ``latent_loss_weight`` w: the observations' mean plus w times z's."""
        loss = super().diffusion_loss(errors, targets, logs)
        if self.config.latent_loss_weight is None or not self.config.uses_latent:
            return loss
        return logs["diffusion_obs"] + self.config.latent_loss_weight * logs["diffusion_z"]

    def inverse_actions(self, states: torch.Tensor, past_valid: torch.Tensor) -> torch.Tensor:
        """f without z (``inverse_latent=False``), or with the k observations before row t as context."""
        cfg = self.config
        seen = states if cfg.inverse_latent else states[..., : self.obs_dim]
        context = None
        if cfg.inverse_history:
            obs, flags = states[..., : self.obs_dim], past_valid[..., None].to(states.dtype)
            parts = []
            for lag in range(1, cfg.inverse_history + 1):  # row t gets row t-lag, zeros before row 0
                parts += [nn.functional.pad(obs * flags, (0, 0, lag, 0))[:, :-lag],
                          nn.functional.pad(flags, (0, 0, lag, 0))[:, :-lag]]
            context = torch.cat(parts, dim=-1)[:, :-1]
        return self.inverse(seen[:, :-1], seen[:, 1:], context)

    # ---------------------------------------------------------------- planning
    def planning_latent(self, obs: torch.Tensor, target_return: float, draw: Draw, sample: bool,
                        past: torch.Tensor | None = None) -> torch.Tensor:
        """Zeros where z is not in-painted; with ``select_samples`` the best of N prior samples by the return
        head; a history prior reads ``past``."""
        cfg = self.config
        if not cfg.inpaints_latent:
            return obs.new_zeros(obs.shape[0], cfg.latent_dim)
        mu, log_std = self.prior(self.prior_input(obs, past), obs.new_full((obs.shape[0], 1), target_return))
        if cfg.select_samples:
            n, count = obs.shape[0], cfg.select_samples
            samples = mu[:, None] + log_std.exp()[:, None] * draw((n, count, cfg.latent_dim))
            scores = self.return_head(obs[:, None].expand(-1, count, -1), samples)
            return samples[torch.arange(n, device=obs.device), scores.argmax(1)]
        return mu + log_std.exp() * draw(tuple(mu.shape)) if sample else mu

    def plan_actions(self, x0: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """With ``inverse_history``: f on rows 0..len of x_0, whose history rows hold the env's real past; only
        row len-1's action is kept."""
        if not self.config.inverse_history:
            return super().plan_actions(x0, lengths)
        rows, history = torch.arange(x0.shape[0], device=x0.device), self.config.history
        real = torch.arange(history + 1, device=x0.device)[None] < lengths[:, None]
        return self.inverse_actions(x0[:, : history + 1], real)[rows, lengths - 1]
