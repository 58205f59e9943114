"""FutureDD's four networks, its training loss and Algorithm 1's planning step."""

from __future__ import annotations

import torch
from torch import nn

from futuredd_agent.config import FutureDDConfig
from futuredd_agent.diffusion import Draw, GaussianDiffusion, guided_epsilon
from futuredd_agent.nets import FutureEncoder, InverseDynamics, Prior, ReturnHead, TemporalUnet
from futuredd_agent.nets.future import gaussian_kl
from futuredd_agent.nets.unet import conv_backend_for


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

    def __init__(self, obs_dim: int, action_dim: int, config: FutureDDConfig):
        super().__init__()
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        self.state_dim = obs_dim + config.latent_dim
        log_std_range = (config.log_std_min, config.log_std_max)
        if config.uses_latent:
            self.encoder = FutureEncoder(obs_dim, action_dim, config.latent_dim, config.future_length,
                                         config.encoder_embed, config.encoder_layers, config.encoder_heads,
                                         config.encoder_dropout, log_std_range, config.encoder_token_mlp)
            self.prior = self.make_prior(config)
            if config.select_samples:
                self.return_head = ReturnHead(obs_dim, config.latent_dim, config.value_hidden)
        self.unet = TemporalUnet(self.state_dim, config.unet_dim, config.unet_mults, config.unet_full_skip)
        self.inverse = InverseDynamics(self.state_dim if config.inverse_latent else obs_dim, action_dim,
                                       config.inverse_hidden, config.inverse_history * (obs_dim + 1))
        self.diffusion = GaussianDiffusion(config.diffusion_steps)
        # Which channels of a known (history) row are in-painted: all, or the observation's only.
        channels = torch.arange(self.state_dim) < (self.state_dim if config.inpaints_latent or not config.uses_latent
                                                   else obs_dim)
        self.register_buffer("inpainted_channels", channels, persistent=False)

    def make_prior(self, config: FutureDDConfig) -> Prior:
        """A fresh p(z | o_{t-k..t}, R) of ``config``'s shape (k = ``prior_history``)."""
        return Prior((config.prior_history + 1) * self.obs_dim, config.latent_dim,
                     config.prior_condition == "obs_return", config.prior_hidden,
                     (config.log_std_min, config.log_std_max), config.prior_layers)

    def window_past(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """(B, H, k, obs_dim): each window row's k observations before it (k = ``prior_history``), taken from the
        window and the batch's ``obs_before``, the k before the window; None without a history prior."""
        k = self.config.prior_history
        if not k:
            return None
        obs = batch["obs"]
        before = batch.get("obs_before")
        if before is None or before.shape != (obs.shape[0], k, obs.shape[2]):
            raise ValueError(f"a prior_history={k} prior needs the batch's obs_before, the {k} observations before "
                             f"each window: ({obs.shape[0]}, {k}, {obs.shape[2]}); got "
                             f"{None if before is None else tuple(before.shape)}")
        rows = torch.arange(obs.shape[1], device=obs.device)[:, None] + torch.arange(k, device=obs.device)
        return torch.cat([before, obs], dim=1)[:, rows]  # row t: o_{t-k} .. o_{t-1}

    def prior_input(self, obs: torch.Tensor, past: torch.Tensor | None = None) -> torch.Tensor:
        """What the prior reads: o_{t-k..t}, flattened oldest first; ``past`` (..., k, obs_dim) the k before o."""
        if not self.config.prior_history:
            return obs
        if past is None or past.shape[-2:] != (self.config.prior_history, self.obs_dim):
            raise ValueError(f"the prior reads the {self.config.prior_history} observations before o_t "
                             f"(prior_history): past must be (..., {self.config.prior_history}, {self.obs_dim}); "
                             f"got {None if past is None else tuple(past.shape)}")
        return torch.cat([past.flatten(-2), obs], dim=-1)

    def window_prior(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """p(z_t | ...) for every row of the batch's windows, (mu, log_std) each (B, H, latent_dim), and (B, H)
        the real rows, which train and measure it: valid, and no padding before the episode (whose z is the first
        row's). A ``prior_history`` prior reads each row's true past (``window_past``)."""
        obs = batch["obs"]
        mu, log_std = self.prior(self.prior_input(obs, self.window_past(batch)), batch["row_returns"][..., None])
        return mu, log_std, batch["row_valid"] & ~batch["row_padding"]

    def prior_kl(self, batch, mu_q: torch.Tensor, log_std_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """KL(q || p) over the rows ``window_prior`` names, with q held fixed (the prior chases the encoder,
        never the reverse), and the prior's means (B, H, latent_dim)."""
        mu_p, log_std_p, rows = self.window_prior(batch)
        kl = gaussian_kl(mu_q.detach(), log_std_q.detach(), mu_p, log_std_p).sum(-1)
        return masked_mean(kl, rows), mu_p

    def known(self, rows: torch.Tensor) -> torch.Tensor:
        """(..., H) bool rows that are history -> (..., H, state_dim) bool entries that are in-painted."""
        return rows[..., None] & self.inpainted_channels

    def diffusion_targets(self, row_valid: torch.Tensor) -> torch.Tensor:
        """(B, H) valid rows -> (B, H, state_dim) entries in the diffusion loss: valid and not in-painted."""
        history_rows = torch.arange(row_valid.shape[1], device=row_valid.device) < self.config.history
        return ~self.known(history_rows) & row_valid[..., None]

    def encode(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z_t | future) for every row of the batch's windows: (mu, log_std), each (B, H, latent_dim)."""
        return self.encoder(batch["stream_obs"], batch["stream_actions"], batch["stream_obs_valid"],
                            batch["stream_action_valid"])

    def inverse_actions(self, states: torch.Tensor, past_valid: torch.Tensor) -> torch.Tensor:
        """f on every pair of adjacent rows: (B, R, state_dim) rows -> (B, R-1, action_dim) actions a_0..a_{R-2}.

        ``past_valid`` (B, R): which rows are real observations that may serve as a later row's past
        (``inverse_history``); rows before the first have no past, and f is told so by a flag."""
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

    # ----------------------------------------------------------------- training
    def diffusion_loss(self, errors: torch.Tensor, targets: torch.Tensor, logs: dict) -> torch.Tensor:
        """L_diff from the squared eps errors (B, H, state_dim) on the ``targets`` entries; see
        ``latent_loss_weight``. The observations' and z's means go to ``logs`` either way."""
        if not self.config.uses_latent:
            return masked_mean(errors, targets)
        logs["diffusion_obs"] = masked_mean(errors[..., : self.obs_dim], targets[..., : self.obs_dim])
        logs["diffusion_z"] = masked_mean(errors[..., self.obs_dim:], targets[..., self.obs_dim:])
        if self.config.latent_loss_weight is None:
            return masked_mean(errors, targets)
        return logs["diffusion_obs"] + self.config.latent_loss_weight * logs["diffusion_z"]

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.config
        obs, row_valid = batch["obs"], batch["row_valid"]
        b, h, _ = obs.shape
        device = obs.device
        history_rows = (torch.arange(h, device=device) < cfg.history).expand(b, h)
        logs: dict[str, torch.Tensor] = {}
        extra_loss = obs.new_zeros(())
        if cfg.uses_latent:
            mu_q, log_std_q = self.encode(batch)
            z = mu_q + log_std_q.exp() * torch.randn_like(mu_q)
            padding = batch["row_padding"]
            real = row_valid & ~padding
            z = first_row_on_padding(z, padding)
            valid = real[..., None].to(obs.dtype)
            kl_per_dim = (gaussian_kl(mu_q, log_std_q) * valid).sum((0, 1)) / valid.sum().clamp_min(1.0)
            logs["kl_standard"] = kl_per_dim.sum()
            kl_penalized = kl_per_dim.clamp_min(cfg.free_bits).sum() if cfg.free_bits else logs["kl_standard"]
            logs["kl_prior"], mu_p = self.prior_kl(batch, mu_q, log_std_q)
            future_loss = cfg.beta * kl_penalized + logs["kl_prior"]
            z = z.detach() if cfg.detach_latent else z
            if cfg.inpaints_latent and cfg.prior_history_prob:
                # Planning in-paints the prior's mean on history rows: train some windows on what it will see.
                swap = (torch.rand(b, device=device) < cfg.prior_history_prob)[:, None, None] & history_rows[..., None]
                z = torch.where(swap, mu_p.detach(), z)
            if cfg.select_samples:
                predicted_return = self.return_head(obs, z.detach())
                logs["return_head"] = masked_mean((predicted_return - batch["row_returns"]) ** 2, real)
                extra_loss = logs["return_head"]
            states = torch.cat([obs, z], dim=-1)
        else:
            future_loss = obs.new_zeros(())
            states = obs

        k = torch.randint(0, cfg.diffusion_steps, (b,), device=device)
        noise = torch.randn_like(states)
        known = self.known(history_rows)
        x_k = torch.where(known, states, self.diffusion.q_sample(states, k, noise))
        x_k = x_k * row_valid[..., None]  # rows past the episode's end are zeros: padding moves no loss
        use_returns = (torch.rand(b, device=device) >= cfg.condition_dropout).to(obs.dtype)
        eps = self.unet(x_k, k, batch["returns"], use_returns)
        diffusion_loss = self.diffusion_loss((eps - noise) ** 2, self.diffusion_targets(row_valid), logs)

        predicted = self.inverse_actions(states, row_valid)
        pair_valid = batch["action_valid"][:, :-1] & row_valid[:, 1:]
        inverse_loss = masked_mean((predicted - batch["actions"][:, :-1]) ** 2, pair_valid[..., None])

        total = future_loss + cfg.lambda_diff * diffusion_loss + cfg.lambda_inv * inverse_loss + extra_loss
        logs.update(future=future_loss, diffusion=diffusion_loss, inverse=inverse_loss, total=total)
        return total, {name: float(value.detach()) for name, value in logs.items()}

    # ---------------------------------------------------------------- inference
    def latent(self, obs: torch.Tensor, target_return: float, draw: Draw, sample: bool = False,
               past: torch.Tensor | None = None) -> torch.Tensor:
        """z_t for the current row: the prior's mean, or a sample with ``sample``; with ``select_samples``,
        the best of N samples by the return head. Zeros where z is not in-painted (latent_inpaint="obs").
        ``past`` (n, prior_history, obs_dim): the observations before ``obs``, which a prior_history prior reads."""
        cfg = self.config
        if not cfg.inpaints_latent:
            return obs.new_zeros(obs.shape[0], cfg.latent_dim)
        returns = obs.new_full((obs.shape[0], 1), target_return)
        mu, log_std = self.prior(self.prior_input(obs, past), returns)
        if cfg.select_samples:
            n, count = obs.shape[0], cfg.select_samples
            samples = mu[:, None] + log_std.exp()[:, None] * draw((n, count, cfg.latent_dim))
            scores = self.return_head(obs[:, None].expand(-1, count, -1), samples)
            return samples[torch.arange(n, device=obs.device), scores.argmax(1)]
        if not sample:
            return mu
        return mu + log_std.exp() * draw(tuple(mu.shape))

    @torch.no_grad()
    def plan(self, history: torch.Tensor, lengths: torch.Tensor, target_return: float, guidance_weight: float,
             draw: Draw, sampler: str, steps: int, previous: torch.Tensor | None = None,
             shift: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Algorithm 1, lines 9-16, for a batch of envs: (actions (n, act_dim), the denoised plans x_0).

        ``history`` (n, history, state_dim) holds each env's past s rows, its
        first ``lengths[i]`` valid. They are in-painted at rows 0..len-1, so the
        current step is row len-1, and the action is f(x_0[len-1], x_0[len]).
        ``sampler="warm"`` starts from ``previous``, each env's last plan
        shifted by one row, re-noised to step ``steps`` and denoised in ``steps``;
        ``shift`` (n,) says which envs' plans to shift: those whose window moved
        on, not those whose history was still filling (``start_padding="none"``),
        whose window still starts at the episode's first step (default: all).
        """
        cfg = self.config
        n, device = history.shape[0], history.device
        shape = (n, cfg.horizon, self.state_dim)
        known_values = history.new_zeros(shape)
        known_values[:, : cfg.history] = history
        known = self.known(torch.arange(cfg.horizon, device=device)[None] < lengths[:, None])
        returns = history.new_full((2 * n, 1), float(target_return))
        use_returns = torch.cat([history.new_ones(n), history.new_zeros(n)])

        def inpaint(x):
            return torch.where(known, known_values, x)

        def clip(x0):
            if not cfg.clip_denoised:
                return x0
            bound = cfg.latent_clip
            return torch.cat([x0[..., : self.obs_dim].clamp(-1, 1), x0[..., self.obs_dim:].clamp(-bound, bound)], -1)

        def denoise(x, k):
            eps = self.unet(torch.cat([x, x]), torch.cat([k, k]), returns, use_returns)
            return guided_epsilon(eps[:n], eps[n:], guidance_weight)

        with conv_backend_for(2 * n * cfg.horizon, device):
            x0 = self._sample(denoise, shape, inpaint, clip, draw, sampler, steps, previous, shift)
        return self.plan_actions(x0, lengths), x0

    def plan_actions(self, x0: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """The actions f(x_0[len-1], x_0[len]) of denoised plans (n, horizon, state_dim) whose first ``lengths``
        rows are the in-painted history."""
        n, history = x0.shape[0], self.config.history
        rows = torch.arange(n, device=x0.device)
        if not self.config.inverse_history:
            pair = torch.stack([x0[rows, lengths - 1], x0[rows, lengths]], dim=1)
            return self.inverse_actions(pair, pair.new_ones(n, 2, dtype=torch.bool))[:, 0]
        # f on rows 0..len of x_0: the history rows hold the in-painted observations, so row len-1's past is the
        # env's real past. Only row len-1's action is kept.
        real = torch.arange(history + 1, device=x0.device)[None] < lengths[:, None]
        return self.inverse_actions(x0[:, : history + 1], real)[rows, lengths - 1]

    def _sample(self, denoise, shape, inpaint, clip, draw, sampler, steps, previous, shift=None):
        cfg, diffusion = self.config, self.diffusion
        if sampler == "warm":
            if previous is None:
                raise ValueError("sampler='warm' needs the previous plans")
            shifted = torch.cat([previous[:, 1:], previous[:, -1:]], dim=1)
            if shift is not None:
                shifted = torch.where(shift[:, None, None], shifted, previous)
            x0 = diffusion.ddpm(denoise, shifted, steps, inpaint, clip, cfg.temperature, draw)
        elif sampler == "ddpm":
            x0 = diffusion.ddpm(denoise, None, steps, inpaint, clip, cfg.temperature, draw, shape)
        elif sampler == "ddim":
            x0 = diffusion.ddim(denoise, shape, steps, inpaint, clip, cfg.temperature, draw)
        else:
            raise ValueError(f"sampler must be 'ddpm', 'ddim' or 'warm', not {sampler!r}")
        return x0
