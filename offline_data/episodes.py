"""Masked episodes as one array per episode, the form a window sampler reads, from any form of offline data:
a Minari id or dataset, the flat arrays of ``load_masked``, or episode dicts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
