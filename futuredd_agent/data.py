"""Episodes, normalization and training windows.

A window is H consecutive rows of one episode starting at t0; its first
``history`` rows are in-painted and row history-1 is the current step. Rows
past the episode's last observation, and future tokens past it, are padding:
zeros, masked out of every loss, never another episode's data. With
``start_padding="first"`` a window may start up to history-1 steps before the
episode, and its rows before the episode repeat the episode's first row
(``row_padding``), as planning repeats it at an episode's first steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from futuredd_agent.config import FUTURE_OFFSET, FutureDDConfig


@dataclass(frozen=True)
class Episodes:
    """Masked episodes: observations (N_i + 1, obs_dim), actions (N_i, act_dim), rewards (N_i,)."""

    observations: list[np.ndarray]
    actions: list[np.ndarray]
    rewards: list[np.ndarray]
    terminated: list[bool]

    def __post_init__(self):
        if not self.observations:
            raise ValueError("the dataset has no episodes")
        obs_dim, act_dim = self.observations[0].shape[-1], self.actions[0].shape[-1]
        for i, (o, a, r) in enumerate(zip(self.observations, self.actions, self.rewards, strict=True)):
            n = len(a)
            if o.shape != (n + 1, obs_dim) or a.shape != (n, act_dim) or r.shape != (n,):
                raise ValueError(
                    f"episode {i}: expected observations ({n + 1}, {obs_dim}), actions ({n}, {act_dim}) and "
                    f"rewards ({n},); got {o.shape}, {a.shape}, {r.shape}"
                )
            for name, array in (("observations", o), ("actions", a), ("rewards", r)):
                if not np.isfinite(array).all():
                    raise ValueError(f"episode {i}: {name} contain NaN or inf")

    @property
    def obs_dim(self) -> int:
        return self.observations[0].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.actions[0].shape[-1]

    @property
    def n_transitions(self) -> int:
        return sum(len(a) for a in self.actions)


@dataclass(frozen=True)
class LimitsNormalizer:
    """Maps each dim's [low, high] to [-1, 1] (Diffuser's limits normalizer)."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> LimitsNormalizer:
        return cls(data.min(axis=0).astype(np.float32), data.max(axis=0).astype(np.float32))

    @property
    def _scale(self) -> np.ndarray:
        span = self.high - self.low
        return np.where(span > 1e-8, span, 1.0).astype(np.float32)

    def normalize(self, x):
        if isinstance(x, torch.Tensor):
            return 2 * (x - torch.as_tensor(self.low)) / torch.as_tensor(self._scale) - 1
        return (2 * (x - self.low) / self._scale - 1).astype(np.float32)

    def unnormalize(self, x):
        if isinstance(x, torch.Tensor):
            return (x + 1) / 2 * torch.as_tensor(self._scale) + torch.as_tensor(self.low)
        return ((x + 1) / 2 * self._scale + self.low).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "limits", "low": self.low.tolist(), "high": self.high.tolist()}

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def from_dict(cls, data) -> LimitsNormalizer:
        low, high = (np.asarray(data[k], dtype=np.float32) for k in ("low", "high"))
        if low.ndim != 1 or low.shape != high.shape or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("a limits normalizer needs finite low and high lists of one length")
        return cls(low, high)


#: Probabilities at which CDFNormalizer keeps each dim's quantiles: a piecewise-linear CDF of 1024 pieces.
CDF_KNOTS = 1025


@dataclass(frozen=True)
class CDFNormalizer:
    """Maps each dim through its empirical CDF onto [-1, 1], as Decision Diffuser's released code does. A rare
    tail takes only its share of [-1, 1]: under the limits normalizer a few flipped HalfCheetah episodes (root
    angle near pi) squeeze the upright angles into a sliver of it, where a small error is a large rotation.

    Each dim keeps its distinct quantiles (``values``) and the CDF there (``probs``), both increasing; ties (a
    dim's point masses) are merged at their mid probability, and a constant dim maps to 0."""

    values: tuple[np.ndarray, ...]
    probs: tuple[np.ndarray, ...]

    @classmethod
    def fit(cls, data: np.ndarray, n_knots: int = CDF_KNOTS) -> CDFNormalizer:
        grid = np.linspace(0.0, 1.0, n_knots)
        quantiles = np.quantile(np.asarray(data, dtype=np.float64), grid, axis=0)
        values, probs = [], []
        for q in quantiles.T:
            distinct, first, counts = np.unique(q, return_index=True, return_counts=True)
            values.append(distinct.astype(np.float32))
            probs.append(((grid[first] + grid[first + counts - 1]) / 2).astype(np.float32))
        return cls(tuple(values), tuple(probs))

    def normalize(self, x):
        return 2 * self._interp(x, self.values, self.probs) - 1

    def unnormalize(self, x):
        return self._interp((x + 1) / 2, self.probs, self.values)

    def _interp(self, x, xp, fp):
        """Each dim of ``x`` through np.interp(xp[d], fp[d]), clipped at the ends (a constant dim has one knot, at
        probability 1/2); a tensor comes back as one."""
        tensor = isinstance(x, torch.Tensor)
        arr = x.detach().cpu().numpy() if tensor else np.asarray(x, dtype=np.float32)
        if arr.shape[-1] != len(xp):
            raise ValueError(f"expected {len(xp)} dims in the last axis; got shape {arr.shape}")
        out = np.empty(arr.shape, dtype=np.float32)
        for d, (xd, fd) in enumerate(zip(xp, fp, strict=True)):
            out[..., d] = np.interp(arr[..., d], xd, fd)
        return torch.as_tensor(out, device=x.device) if tensor else out

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "cdf", "values": [v.tolist() for v in self.values], "probs": [p.tolist() for p in self.probs]}

    @classmethod
    def from_dict(cls, data) -> CDFNormalizer:
        values = tuple(np.asarray(v, dtype=np.float32) for v in data["values"])
        probs = tuple(np.asarray(p, dtype=np.float32) for p in data["probs"])
        if len(values) != len(probs) or any(v.shape != p.shape or v.ndim != 1 or not len(v)
                                            for v, p in zip(values, probs, strict=True)):
            raise ValueError("a CDF normalizer needs, per dim, equally long non-empty lists of values and probs")
        if not all(np.isfinite(v).all() and np.isfinite(p).all() for v, p in zip(values, probs, strict=True)):
            raise ValueError("a CDF normalizer's values and probs must be finite")
        return cls(values, probs)

    @property
    def dim(self) -> int:
        return len(self.values)


#: ``FutureDDConfig.obs_normalization`` -> the normalizer class it fits.
OBS_NORMALIZERS = {"limits": LimitsNormalizer, "cdf": CDFNormalizer}


def normalizer_from_dict(data, expected: str, dim: int) -> LimitsNormalizer | CDFNormalizer:
    """A saved observation normalizer, which must be of the ``expected`` kind (the config's
    ``obs_normalization``) and cover ``dim`` dims; one without a ``kind`` is a limits normalizer, as every one
    saved before the CDF's."""
    if not isinstance(data, dict):
        raise ValueError(f"a saved normalizer is a JSON object; got {type(data).__name__}")
    kind = data.get("kind", "limits")
    if kind != expected:
        raise ValueError(f"the saved observation normalizer is {kind!r} where the config's obs_normalization is "
                         f"{expected!r}")
    normalizer = OBS_NORMALIZERS[kind].from_dict(data)
    if normalizer.dim != dim:
        raise ValueError(f"it covers {normalizer.dim} dims; the observation space has {dim}")
    return normalizer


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


def episodes_from(dataset, mask=None) -> Episodes:
    """Masked episodes from what ``FutureDD.learn`` accepts.

    ``dataset`` is a Minari id or a ``MinariDataset`` (loaded with
    ``offline_data.loading.load_masked`` and ``mask``, a
    ``pomdp_envs.ObservationMask`` or env id), an already masked
    ``MaskedDataset`` or ``Episodes``, or a sequence of episode dicts with
    full-state observations (N+1), actions, rewards and terminations.
    """
    if isinstance(dataset, Episodes):
        _no_second_mask(mask)
        return dataset
    if isinstance(dataset, str) or hasattr(dataset, "iterate_episodes"):
        from offline_data.loading import load_masked

        dataset, mask = load_masked(dataset, mask), None
    if hasattr(dataset, "episode_starts"):  # offline_data.loading.MaskedDataset
        _no_second_mask(mask)
        return _from_masked_dataset(dataset)
    observations, actions, rewards, terminated = [], [], [], []
    for i, episode in enumerate(dataset):
        try:
            obs, act, rew, term = (episode[k] for k in ("observations", "actions", "rewards", "terminations"))
        except (KeyError, TypeError):
            raise ValueError(f"episode {i} must be a dict of observations, actions, rewards, terminations") from None
        if mask is not None:
            obs = mask.apply(obs)
        observations.append(np.asarray(obs, dtype=np.float32))
        actions.append(np.asarray(act, dtype=np.float32))
        rewards.append(np.asarray(rew, dtype=np.float32))
        terminated.append(bool(np.asarray(term)[-1]) if len(term) else False)
    return Episodes(observations, actions, rewards, terminated)


def _no_second_mask(mask) -> None:
    if mask is not None:
        raise ValueError("this data is already masked; pass mask=None")


def _from_masked_dataset(data) -> Episodes:
    spans = list(zip(data.episode_starts, data.episode_ends, strict=True))
    return Episodes(
        [np.vstack([data.observations[s:e], data.final_observations[i:i + 1]]).astype(np.float32)
         for i, (s, e) in enumerate(spans)],
        [data.actions[s:e].astype(np.float32) for s, e in spans],
        [data.rewards[s:e].astype(np.float32) for s, e in spans],
        [bool(data.terminations[e - 1]) for _, e in spans],
    )
