"""Gymnasium wrappers that mask and corrupt observations.

Both act on the whole observation, or on one key of a dict observation (the
mazes keep their goal keys); spaces are computed once in ``__init__``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pomdp_envs.corruptions import ObservationCorruption
from pomdp_envs.masks import ObservationMask


def _box_of(space: spaces.Space, key: str | None) -> spaces.Box:
    box = space[key] if key is not None else space
    if not isinstance(box, spaces.Box) or len(box.shape) != 1:
        raise ValueError(f"expected a flat Box observation{f' at key {key!r}' if key else ''}; got {box}")
    return box


def _with_box(space: spaces.Space, key: str | None, box: spaces.Box) -> spaces.Space:
    if key is None:
        return box
    return spaces.Dict({**space.spaces, key: box})


class MaskObservation(gym.ObservationWrapper):
    """Keep only the dims an :class:`ObservationMask` keeps."""

    def __init__(self, env: gym.Env, mask: ObservationMask):
        super().__init__(env)
        box = _box_of(env.observation_space, mask.key)
        if box.shape[0] != mask.size:
            raise ValueError(f"mask is for {mask.size}-dim observations; the env's has {box.shape[0]}")
        self.observation_mask = mask
        kept = list(mask.kept)
        masked = spaces.Box(box.low[kept], box.high[kept], dtype=box.dtype)
        self.observation_space = _with_box(env.observation_space, mask.key, masked)

    def observation(self, observation):
        return self.observation_mask.apply(observation)


#: The spawn key of the corruption's generator: a stream of its own beside the env's ``np_random`` of the same seed.
CORRUPTION_STREAM = 1


class CorruptObservation(gym.ObservationWrapper):
    """Apply an :class:`ObservationCorruption`, drawing from a generator of its own that
    ``reset(seed=...)`` seeds, so that the seed reproduces every draw and the draws leave
    the env's ``np_random`` (its initial states) as the uncorrupted env's."""

    def __init__(self, env: gym.Env, corruption: ObservationCorruption, key: str | None = None):
        super().__init__(env)
        self.corruption = corruption
        self._key = key
        box = _box_of(env.observation_space, key)
        low, high = box.low, box.high
        if corruption.noise_std:
            low, high = np.full_like(low, -np.inf), np.full_like(high, np.inf)
        if corruption.zeroes:
            low, high = np.minimum(low, 0), np.maximum(high, 0)
        corrupted = spaces.Box(low, high, dtype=box.dtype)
        self.observation_space = _with_box(env.observation_space, key, corrupted)
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(CORRUPTION_STREAM,)))
        elif self._rng is None:  # never seeded: fresh entropy, as Gymnasium's own np_random
            self._rng = np.random.default_rng()
        return super().reset(seed=seed, options=options)

    def observation(self, observation):
        if self._rng is None:
            raise gym.error.ResetNeeded("call reset before step: the corruption's generator is seeded there")
        if self._key is None:
            return self.corruption.apply(observation, self._rng)
        return {**observation, self._key: self.corruption.apply(observation[self._key], self._rng)}
