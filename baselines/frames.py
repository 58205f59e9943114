"""Frame stacking, one definition for the env, the dataset and ``predict``: an observation becomes the last k
masked observations, flattened oldest first, with the episode's first observation repeated before it (Gymnasium's
``FrameStackObservation`` with ``padding_type="reset"``, the planners' ``start_padding="first"``).

- ``stacked_env``: the masked env behind Gymnasium's own wrappers, for training online.
- ``stacked_dataset``: the same stacking of a ``MaskedDataset``, for training offline.
- ``push_frame``: the stack a model's ``predict`` keeps in SB3's ``state``, so that a stacked model plays the plain
  masked env like every other method.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers import FlattenObservation, FrameStackObservation

from offline_data.loading import MaskedDataset


def check_frame_stack(frame_stack) -> int:
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise ValueError(f"frame_stack must be a positive integer; got {frame_stack!r}")
    return frame_stack


def stacked_env(env_id: str, frame_stack: int, **kwargs) -> gym.Env:
    env = gym.make(env_id, **kwargs)
    if frame_stack == 1:
        return env
    return FlattenObservation(FrameStackObservation(env, frame_stack, padding_type="reset"))


def stacked_space(frame: gym.spaces.Box, frame_stack: int) -> gym.spaces.Box:
    """The observation space of ``stacked_env`` over an env whose observations are ``frame``."""
    if frame_stack == 1:
        return frame
    return gym.spaces.flatten_space(batch_space(frame, frame_stack))


def frame_space(stacked: gym.spaces.Box, frame_stack: int) -> gym.spaces.Box:
    """The space of one frame of ``stacked`` (the inverse of ``stacked_space``)."""
    if frame_stack == 1:
        return stacked
    if stacked.shape[0] % frame_stack:
        raise ValueError(f"an observation of {stacked.shape[0]} dims is not {frame_stack} frames")
    dims = stacked.shape[0] // frame_stack
    return gym.spaces.Box(stacked.low[:dims], stacked.high[:dims], dtype=stacked.dtype)


def push_frame(stack, observation, episode_start, frame_stack: int) -> tuple[np.ndarray, np.ndarray]:
    """``(stack, flat)`` after ``observation`` (one frame, or a batch of them): ``stack`` (batch, frames, dims), the
    state to pass back with the next observation (None at the first); ``flat``, the stacked observation to act on,
    shaped as ``observation`` with ``frames * dims`` last. Where ``episode_start`` is true, or ``stack`` is None,
    the frames before ``observation`` are ``observation`` repeated."""
    observation = np.asarray(observation, dtype=np.float64)
    frames = observation.reshape(-1, observation.shape[-1])
    if stack is None:
        stack = np.repeat(frames[:, None], frame_stack, axis=1)
    else:
        stack = np.roll(np.asarray(stack, dtype=np.float64), -1, axis=1)
        stack[:, -1] = frames
    if episode_start is not None:
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        stack[starts] = frames[starts, None]
    return stack, stack.reshape(*observation.shape[:-1], -1)


def stacked_dataset(data: MaskedDataset, frame_stack: int) -> MaskedDataset:
    """``data`` with each step's observation o_{t-k+1..t} flattened, oldest first, the episode's first observation
    repeated before it, and each final observation stacked likewise, so that ``next_observations()`` is stacked too.
    ``mask`` stays the mask of one frame."""
    if frame_stack == 1:
        return data
    lengths = data.episode_ends - data.episode_starts
    starts = np.repeat(data.episode_starts, lengths)[:, None]
    offsets = np.arange(1 - frame_stack, 1)
    steps = np.maximum(np.arange(data.num_steps)[:, None] + offsets, starts)  # (T, k) indices into observations
    before_final = np.maximum(data.episode_ends[:, None] + offsets[:-1], data.episode_starts[:, None])  # (E, k - 1)
    finals = np.concatenate([data.observations[before_final], data.final_observations[:, None]], axis=1)
    return dataclasses.replace(data, observations=data.observations[steps].reshape(data.num_steps, -1),
                               final_observations=finals.reshape(data.num_episodes, -1))
