"""Inverse dynamics a_t = f(s_t, s_{t+1}), Decision Diffuser's MLP, optionally with past observations as context."""

from __future__ import annotations

import torch
from torch import nn


class InverseDynamics(nn.Sequential):
    """``state_dim``: what f sees of each of the two rows; ``context_dim``: extra inputs about row t
    (its past observations, built by ``FutureDDModel.inverse_actions``), 0 for Decision Diffuser's f."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int = 256, context_dim: int = 0):
        super().__init__(
            nn.Linear(2 * state_dim + context_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, action_dim),
        )

    def forward(self, state: torch.Tensor, next_state: torch.Tensor,  # type: ignore[override]
                context: torch.Tensor | None = None) -> torch.Tensor:
        parts = [state, next_state] if context is None else [state, next_state, context]
        return super().forward(torch.cat(parts, dim=-1))
