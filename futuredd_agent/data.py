"""Training windows: H consecutive rows of one episode, the first ``history`` in-painted (row history-1 is the
current step). Rows past the episode's end are zero padding, masked out of every loss; with
``start_padding="first"`` rows before the episode repeat its first row (``row_padding``), as planning does."""

from __future__ import annotations

import numpy as np
import torch

from futuredd_agent.config import FUTURE_OFFSET, FutureDDConfig
from offline_data.episodes import Episodes, episodes_from
from offline_data.normalizers import OBS_NORMALIZERS, CDFNormalizer, LimitsNormalizer, normalizer_from_dict

__all__ = ["CDFNormalizer", "Episodes", "LimitsNormalizer", "OBS_NORMALIZERS", "WindowSampler", "episodes_from",
           "normalizer_from_dict", "returns_to_go"]


def returns_to_go(rewards: np.ndarray, terminated: bool, config: FutureDDConfig) -> np.ndarray:
    """Discounted return from each step to the episode's end, for N+1 rows (0 at
    the last observation), with DD's termination penalty, over returns_scale."""
    rewards = rewards.astype(np.float64).copy()
    if terminated and len(rewards):
        rewards[-1] += config.termination_penalty
    rtg = np.zeros(len(rewards) + 1)
    for t in reversed(range(len(rewards))):
        rtg[t] = rewards[t] + config.discount * rtg[t + 1]
    return (rtg / config.returns_scale).astype(np.float32)


class WindowSampler:
    """Samples training windows from episodes, all in numpy, as torch batches."""

    def __init__(self, episodes: Episodes, config: FutureDDConfig, obs_normalizer: LimitsNormalizer | CDFNormalizer,
                 action_normalizer: LimitsNormalizer, past: int = 0):
        self.config, self.past = config, past  # past: observations before each window that a batch carries
        lengths = np.array([len(a) for a in episodes.actions])  # N_i; each has N_i + 1 rows
        self.offsets = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
        self.n_actions = lengths
        self.obs = obs_normalizer.normalize(np.concatenate(episodes.observations).astype(np.float32))
        padded_actions = [np.vstack([a, np.zeros((1, a.shape[1]))]) for a in episodes.actions]
        self.actions = action_normalizer.normalize(np.concatenate(padded_actions).astype(np.float32))
        self.rtg = np.concatenate([returns_to_go(r, d, config) for r, d in
                                   zip(episodes.rewards, episodes.terminated, strict=True)])
        # The current row (t0 + history - 1) must have an action and a next observation.
        first = -(config.history - 1) if config.start_padding == "first" else 0
        starts = [(i, t0) for i, n in enumerate(lengths) for t0 in range(first, n - config.history + 1)]
        if not starts:
            raise ValueError(f"no episode is longer than history={config.history} steps")
        self.starts = np.array(starts)

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def best_return(self) -> float:
        """The highest return-to-go of any step, in units of returns_scale."""
        return float(self.rtg.max())

    def sample(self, batch_size: int, rng: np.random.Generator,
               device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
        """``batch_size`` windows drawn with ``rng``, as tensors on ``device`` (the CPU by default)."""
        cfg = self.config
        episode, t0 = self.starts[rng.integers(len(self.starts), size=batch_size)].T
        n = self.n_actions[episode][:, None]  # last row index of each episode
        offset = self.offsets[episode][:, None]
        rows = t0[:, None] + np.arange(cfg.horizon)  # (B, H) time index in the episode
        row_valid = rows <= n  # rows before the episode (start_padding) hold its first row: valid, and padding
        action_valid = (rows < n) & (rows >= 0)
        index = offset + np.clip(rows, 0, n)
        batch = {
            "obs": self.obs[index] * row_valid[..., None],
            "actions": self.actions[index] * action_valid[..., None],
            "row_valid": row_valid,
            "row_padding": rows < 0,
            "action_valid": action_valid,
            "row_returns": self.rtg[index] * row_valid,
            # the return-to-go from the current row (history - 1), not the window's first: planning's target is the
            # return from now on, and the window's first rows are the past
            "returns": self.rtg[index[:, cfg.history - 1]][:, None],
        }
        if self.past:  # the ``past`` observations before the window: its first rows' past (the first row, repeated,
            # before the episode, as planning has it)
            before = t0[:, None] + np.arange(-self.past, 0)
            batch["obs_before"] = self.obs[offset + np.clip(before, 0, n)]
        if cfg.uses_latent:
            # One stream of future steps for the whole window: t0+u .. t0+H-1+u+L-1 (row t's future is a band of it).
            # Bands of padding rows reach before the episode; their z is the first row's (FutureDDModel.loss).
            steps = t0[:, None] + FUTURE_OFFSET + np.arange(cfg.horizon + cfg.future_length - 1)
            stream_index = offset + np.clip(steps, 0, n)
            batch["stream_obs_valid"] = (steps <= n) & (steps >= 0)
            batch["stream_action_valid"] = (steps < n) & (steps >= 0)
            batch["stream_obs"] = self.obs[stream_index] * batch["stream_obs_valid"][..., None]
            batch["stream_actions"] = self.actions[stream_index] * batch["stream_action_valid"][..., None]
        return {k: torch.as_tensor(np.ascontiguousarray(v), device=device) for k, v in batch.items()}
