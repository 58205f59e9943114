"""Inverse dynamics a_t = f(s_t, s_{t+1}), Decision Diffuser's MLP."""

from __future__ import annotations

import torch
from torch import nn


class InverseDynamics(nn.Sequential):
    def __init__(self, state_dim: int, action_dim: int, hidden: int = 256):
        super().__init__(
            nn.Linear(2 * state_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, action_dim),
        )

    def forward(self, state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return super().forward(torch.cat([state, next_state], dim=-1))
