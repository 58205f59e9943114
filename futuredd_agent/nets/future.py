"""The future encoder q(z | tau_future) and the prior p(z | o, R), both diagonal Gaussians."""

from __future__ import annotations

import torch
from torch import nn


def gaussian_kl(mu_q, log_std_q, mu_p=None, log_std_p=None) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over the last axis; p defaults to N(0, I)."""
    if mu_p is None:
        mu_p, log_std_p = torch.zeros_like(mu_q), torch.zeros_like(log_std_q)
    var_ratio = torch.exp(2 * (log_std_q - log_std_p))
    mean_term = (mu_q - mu_p) ** 2 * torch.exp(-2 * log_std_p)
    return 0.5 * (var_ratio + mean_term - 1).sum(-1) + (log_std_p - log_std_q).sum(-1)


class _GaussianHead(nn.Linear):
    def __init__(self, in_features: int, latent_dim: int, log_std_range: tuple[float, float]):
        super().__init__(in_features, 2 * latent_dim)
        self.log_std_range = log_std_range

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        mu, log_std = super().forward(h).chunk(2, dim=-1)
        return mu, log_std.clamp(*self.log_std_range)


class FutureEncoder(nn.Module):
    """A causal transformer over [start, o_1, a_1, ..., o_L, a_L]; the output at
    the last valid token parameterizes q(z).

    Past an episode's end, tokens are padding. Valid tokens always form a prefix
    (observations run one step longer than actions), so causal attention alone
    keeps the padding out of the chosen output. The learned start token makes a
    window with no future at all still well defined.
    """

    def __init__(self, obs_dim: int, action_dim: int, latent_dim: int, future_length: int, embed: int = 64,
                 layers: int = 2, heads: int = 4, dropout: float = 0.1, log_std_range=(-10.0, 2.0)):
        super().__init__()
        self.obs_embed = nn.Linear(obs_dim, embed)
        self.action_embed = nn.Linear(action_dim, embed)
        self.start = nn.Parameter(torch.zeros(1, 1, embed))
        self.position = nn.Parameter(torch.zeros(1, 2 * future_length + 1, embed))
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.start, std=0.02)
        layer = nn.TransformerEncoderLayer(embed, heads, 4 * embed, dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(embed)
        self.head = _GaussianHead(embed, latent_dim, log_std_range)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(2 * future_length + 1),
                             persistent=False)

    def forward(self, observations, actions, n_valid_obs, n_valid_actions):
        """observations (B, L, obs_dim), actions (B, L, act_dim), counts (B,) -> (mu, log_std) (B, latent)."""
        batch, length, _ = observations.shape
        pairs = torch.stack([self.obs_embed(observations), self.action_embed(actions)], dim=2)
        tokens = torch.cat([self.start.expand(batch, -1, -1), pairs.reshape(batch, 2 * length, -1)], dim=1)
        h = self.transformer(tokens + self.position, mask=self.causal_mask, is_causal=True)
        last = (n_valid_obs + n_valid_actions).long()  # index of the last valid token (start is 0)
        h = self.norm(h[torch.arange(batch, device=h.device), last])
        return self.head(h)


class Prior(nn.Module):
    """p(z | o, R): an embedding of o (and R), then a single linear layer."""

    def __init__(self, obs_dim: int, latent_dim: int, use_return: bool, hidden: int = 128,
                 log_std_range=(-10.0, 2.0)):
        super().__init__()
        self.use_return = use_return
        self.embed = nn.Sequential(nn.Linear(obs_dim + int(use_return), hidden), nn.Mish())
        self.head = _GaussianHead(hidden, latent_dim, log_std_range)

    def forward(self, obs: torch.Tensor, returns: torch.Tensor):
        """obs (..., obs_dim), returns (..., 1)."""
        x = torch.cat([obs, returns], dim=-1) if self.use_return else obs
        return self.head(self.embed(x))
