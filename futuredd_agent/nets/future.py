"""The future encoder q(z | tau_future) and the prior p(z | o, R), both diagonal Gaussians."""

from __future__ import annotations

import math

import torch
from torch import nn


def gaussian_kl(mu_q, log_std_q, mu_p=None, log_std_p=None) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians per dim (the last axis); p defaults to N(0, I).

    Sum over the last axis for the KL of the whole vector; per dim, free bits can floor it.
    """
    if mu_p is None:
        mu_p, log_std_p = torch.zeros_like(mu_q), torch.zeros_like(log_std_q)
    var_ratio = torch.exp(2 * (log_std_q - log_std_p))
    mean_term = (mu_q - mu_p) ** 2 * torch.exp(-2 * log_std_p)
    return 0.5 * (var_ratio + mean_term - 1) + (log_std_p - log_std_q)


class _GaussianHead(nn.Linear):
    def __init__(self, in_features: int, latent_dim: int, log_std_range: tuple[float, float]):
        super().__init__(in_features, 2 * latent_dim)
        self.log_std_range = log_std_range

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        mu, log_std = super().forward(h).chunk(2, dim=-1)
        return mu, log_std.clamp(*self.log_std_range)


def _mlp(embed: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.LayerNorm(embed), nn.Linear(embed, 4 * embed), nn.GELU(), nn.Linear(4 * embed, embed),
                         nn.Dropout(dropout))


def _band_index(rows: int, band: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Row t's future is stream tokens 2t .. 2t+band-1: their indices (rows, band), and every stream token's slot
    in row t's future, clamped (rows, 2 * (rows - 1) + band; tokens outside the band are masked anyway)."""
    t = torch.arange(rows, device=device)[:, None]
    columns = torch.arange(2 * (rows - 1) + band, device=device)[None]
    return 2 * t + torch.arange(band, device=device)[None], (columns - 2 * t).clamp(0, band - 1)


class _ReadoutLayer(nn.Module):
    """Each row's summary token attends to itself and its 2L future tokens; then an MLP on each (and on every
    stream token, but in the last layer).

    Scores are computed against the whole stream by one batched matmul and masked to each row's band: on the CPU
    that is faster than gathering each row's band (2S = 2(H+L-1) columns instead of 2L, but no copies).
    """

    def __init__(self, embed: int, heads: int, slots: int, dropout: float, token_mlp: bool = True):
        super().__init__()
        self.heads, self.head_dim = heads, embed // heads
        self.token_norm, self.summary_norm = nn.LayerNorm(embed), nn.LayerNorm(embed)
        self.query = nn.Linear(embed, embed)
        self.key_value = nn.Linear(embed, 2 * embed)
        self.out = nn.Linear(embed, embed)
        # Relative positions: slot 0 is the summary token itself, slots 1..2L the row's future tokens in order.
        self.rel_key = nn.Parameter(torch.zeros(slots, embed))
        self.rel_value = nn.Parameter(torch.zeros(slots, embed))
        nn.init.normal_(self.rel_key, std=0.02)
        nn.init.normal_(self.rel_value, std=0.02)
        self.dropout = nn.Dropout(dropout)
        self.summary_mlp = _mlp(embed, dropout)
        self.token_mlp = _mlp(embed, dropout) if token_mlp else None  # the last layer's tokens are read by no one

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, E) -> (B, heads, N, head_dim)
        return x.reshape(x.shape[0], x.shape[1], self.heads, self.head_dim).transpose(1, 2)

    def forward(self, summary: torch.Tensor, tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """summary (B, H, E) for H rows; tokens (B, 2S, E) and valid (B, 2S), S = H + L - 1 steps."""
        b, rows, embed = summary.shape
        band = self.rel_key.shape[0] - 1
        band_index, slot_index = _band_index(rows, band, summary.device)
        normed = self.summary_norm(summary)
        query = self._heads(self.query(normed))  # (B, n, H, d)
        self_key, self_value = (self._heads(x) for x in self.key_value(normed).chunk(2, dim=-1))
        keys, values = (self._heads(x) for x in self.key_value(self.token_norm(tokens)).chunk(2, dim=-1))
        rel_key, rel_value = (x.reshape(-1, self.heads, self.head_dim).transpose(0, 1)
                              for x in (self.rel_key, self.rel_value))  # (n, slots, d)
        rel_scores = query @ rel_key[:, 1:].transpose(-1, -2)  # (B, n, H, 2L)
        scores = query @ keys.transpose(-1, -2) + rel_scores.gather(-1, slot_index.expand(b, self.heads, -1, -1))
        in_band = torch.zeros_like(slot_index, dtype=torch.bool).scatter_(1, band_index, True)
        scores = scores.masked_fill(~(in_band & valid[:, None, None, :]), float("-inf"))
        self_score = (query * (self_key + rel_key[:, :1])).sum(-1, keepdim=True)
        weights = self.dropout((torch.cat([self_score, scores], dim=-1) / math.sqrt(self.head_dim)).softmax(-1))
        self_weight, token_weights = weights[..., :1], weights[..., 1:]
        band_weights = token_weights.gather(-1, band_index.expand(b, self.heads, -1, -1))  # (B, n, H, 2L)
        mixed = (self_weight * (self_value + rel_value[:, :1]) + token_weights @ values
                 + band_weights @ rel_value[:, 1:])
        summary = summary + self.dropout(self.out(mixed.transpose(1, 2).reshape(b, rows, embed)))
        return summary + self.summary_mlp(summary)


class FutureEncoder(nn.Module):
    """q(z_t | o_{t+u}, a_{t+u}, ..., o_{t+u+L-1}, a_{t+u+L-1}) for every row t of a window, in one pass.

    The window's future steps t0+u .. t0+H-1+u+L-1 form one token stream
    (o, a interleaved). In every layer, each row's summary token attends to
    itself and to the band of 2L stream tokens that are its own future, with
    learned relative positions (the slot in the row's future, the same for every
    row); stream tokens get an MLP of their own and never attend to each other.
    So z_t depends on exactly its own future tokens at any depth, and the heavy
    work (projections, MLPs) is O(H + L) tokens per window, not the O(H * L) of
    one sequence per row. ``forward_per_row`` computes the same function one
    sequence per row: the reference the banded pass is tested against.

    Past an episode's end tokens are padding, masked out of the attention; a
    row with no valid future attends to its summary token alone. Without
    ``token_mlp`` the stream tokens stay their linear embeddings in every layer
    (cheaper by about a third at the paper's size; a 1-layer encoder is the same
    either way, as the last layer's tokens are read by no one).
    """

    def __init__(self, obs_dim: int, action_dim: int, latent_dim: int, future_length: int, embed: int = 64,
                 layers: int = 2, heads: int = 4, dropout: float = 0.1, log_std_range=(-10.0, 2.0),
                 token_mlp: bool = True):
        super().__init__()
        self.future_length = future_length
        self.obs_embed = nn.Linear(obs_dim, embed)
        self.action_embed = nn.Linear(action_dim, embed)
        self.summary = nn.Parameter(torch.zeros(embed))
        nn.init.normal_(self.summary, std=0.02)
        self.layers = nn.ModuleList(_ReadoutLayer(embed, heads, 2 * future_length + 1, dropout,
                                                  token_mlp and i < layers - 1)
                                    for i in range(layers))
        self.norm = nn.LayerNorm(embed)
        self.head = _GaussianHead(embed, latent_dim, log_std_range)

    def _tokens(self, obs, actions, obs_valid, action_valid):
        """(B, S, .) steps -> (B, 2S, E) tokens o_0, a_0, o_1, ... and their validity (B, 2S); H = S - L + 1 rows."""
        b, s, _ = obs.shape
        if s < self.future_length:
            raise ValueError(f"the future stream has {s} steps; a row needs {self.future_length}")
        tokens = torch.stack([self.obs_embed(obs), self.action_embed(actions)], dim=2).reshape(b, 2 * s, -1)
        valid = torch.stack([obs_valid, action_valid], dim=2).reshape(b, 2 * s)
        return tokens, valid, s - self.future_length + 1

    def _run(self, summary, tokens, valid):
        for layer in self.layers:
            summary = layer(summary, tokens, valid)
            if layer.token_mlp is not None:
                tokens = tokens + layer.token_mlp(tokens)
        return self.head(self.norm(summary))

    def forward(self, obs, actions, obs_valid, action_valid):
        """The stream: obs (B, S, obs_dim), actions (B, S, act_dim), validity (B, S), S = H + L - 1 steps.

        Returns (mu, log_std), each (B, H, latent_dim).
        """
        tokens, valid, rows = self._tokens(obs, actions, obs_valid, action_valid)
        return self._run(self.summary.expand(obs.shape[0], rows, -1), tokens, valid)

    def forward_per_row(self, obs, actions, obs_valid, action_valid):
        """The same function as ``forward``, with each row's 2L tokens copied out and processed on their own."""
        tokens, valid, rows = self._tokens(obs, actions, obs_valid, action_valid)
        b, width = obs.shape[0], 2 * self.future_length
        band_index, _ = _band_index(rows, width, obs.device)
        tokens = tokens[:, band_index].reshape(b * rows, width, -1)
        valid = valid[:, band_index].reshape(b * rows, width)
        mu, log_std = self._run(self.summary.expand(b * rows, 1, -1), tokens, valid)
        return mu.reshape(b, rows, -1), log_std.reshape(b, rows, -1)


class Prior(nn.Module):
    """p(z | o, R): an embedding of o (and R), ``depth - 1`` further hidden layers, then a linear layer.

    The paper's prior has depth 1.
    """

    def __init__(self, obs_dim: int, latent_dim: int, use_return: bool, hidden: int = 128,
                 log_std_range=(-10.0, 2.0), depth: int = 1):
        super().__init__()
        self.use_return = use_return
        layers: list[nn.Module] = [nn.Linear(obs_dim + int(use_return), hidden), nn.Mish()]
        for _ in range(depth - 1):
            layers += [nn.Linear(hidden, hidden), nn.Mish()]
        self.embed = nn.Sequential(*layers)
        self.head = _GaussianHead(hidden, latent_dim, log_std_range)

    def forward(self, obs: torch.Tensor, returns: torch.Tensor):
        """obs (..., obs_dim), returns (..., 1)."""
        x = torch.cat([obs, returns], dim=-1) if self.use_return else obs
        return self.head(self.embed(x))
