"""The temporal U-Net denoiser of Diffuser / Decision Diffuser.

Conv1d over the horizon (kernel 5), GroupNorm(8), Mish; a sinusoidal time
embedding and a return embedding, concatenated, are added in every residual
block. The return embedding is multiplied by a 0/1 mask: 0 is the
unconditional (empty) condition of classifier-free guidance.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

#: Below this many (batch x horizon) rows, PyTorch's native convolution beats oneDNN's on the CPU: oneDNN has a
#: fixed cost per call (~0.18 ms here) that dominates tiny batches. Measured on the cpu preset, one torch thread:
#: a U-Net pass for one env (batch 2, both guidance passes) takes 4.6 ms native against 8.7 ms with oneDNN; the
#: two are even at batch 8 (128 rows).
NATIVE_CONV_ROWS = 100


@contextmanager
def conv_backend_for(rows: int, device: torch.device) -> Iterator[None]:
    """The faster CPU convolution for ``rows`` = batch x horizon (a no-op off the CPU)."""
    use_native = device.type == "cpu" and rows < NATIVE_CONV_ROWS and torch.backends.mkldnn.enabled
    if use_native:
        torch.backends.mkldnn.enabled = False
    try:
        yield
    finally:
        if use_native:
            torch.backends.mkldnn.enabled = True


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=k.device) / (half - 1))
        angles = k.float()[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 5):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(8, out_channels),
            nn.Mish(),
        )


class ResidualTemporalBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, embed_dim: int, kernel_size: int = 5):
        super().__init__()
        self.first = Conv1dBlock(in_channels, out_channels, kernel_size)
        self.second = Conv1dBlock(out_channels, out_channels, kernel_size)
        self.embed = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        h = self.first(x) + self.embed(embedding)[:, :, None]
        return self.second(h) + self.residual(x)


class TemporalUnet(nn.Module):
    """eps(x_k, k, R): x is (batch, horizon, channels).

    Diffuser's up path concatenates every stage's features but the first's, so all it outputs at full resolution
    has passed the down-sampled stages. ``full_skip`` concatenates those too, before the final block: at high noise
    eps is nearly x_k itself, white over the horizon, and a narrow U-Net cannot carry it through the bottleneck.
    """

    def __init__(self, channels: int, dim: int = 32, mults: tuple[int, ...] = (1, 2, 4), full_skip: bool = False):
        super().__init__()
        self.full_skip = full_skip
        widths = [channels, *(dim * m for m in mults)]
        stages = list(zip(widths[:-1], widths[1:], strict=True))
        embed_dim = 2 * dim
        self.time_mlp = nn.Sequential(
            SinusoidalEmbedding(dim), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim)
        )
        self.return_mlp = nn.Sequential(
            nn.Linear(1, dim), nn.Mish(), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim)
        )
        self.downs = nn.ModuleList()
        for i, (w_in, w_out) in enumerate(stages):
            last = i == len(stages) - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(w_in, w_out, embed_dim),
                ResidualTemporalBlock(w_out, w_out, embed_dim),
                nn.Conv1d(w_out, w_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = widths[-1]
        self.mid = nn.ModuleList([ResidualTemporalBlock(mid, mid, embed_dim) for _ in range(2)])
        self.ups = nn.ModuleList()
        for w_in, w_out in reversed(stages[1:]):  # every up stage up-samples, as in Diffuser
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * w_out, w_in, embed_dim),
                ResidualTemporalBlock(w_in, w_in, embed_dim),
                nn.ConvTranspose1d(w_in, w_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(2 * dim if full_skip else dim, dim), nn.Conv1d(dim, channels, 1))

    def forward(self, x: torch.Tensor, k: torch.Tensor, returns: torch.Tensor,
                use_returns: torch.Tensor) -> torch.Tensor:
        """``returns`` (batch, 1); ``use_returns`` (batch,) 1 for conditional, 0 for the empty condition."""
        embedding = torch.cat([self.time_mlp(k), self.return_mlp(returns) * use_returns[:, None]], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for first, second, down in self.downs:
            h = second(first(h, embedding), embedding)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, embedding)
        for first, second, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(second(first(h, embedding), embedding))
        if self.full_skip:
            h = torch.cat([h, skips.pop()], dim=1)
        return self.final(h).transpose(1, 2)
