"""Load a Minari dataset, ours or any other of the same env (e.g. a hosted
``mujoco/hopper/medium-v0``), with a ``pomdp_envs`` mask applied offline.

Steps are concatenated over episodes into flat arrays, which is what a trainer
samples windows from; ``episode_starts``/``episode_ends`` delimit episodes, and
the observation after each episode's last step, which has no action, is kept
apart in ``final_observations``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import gymnasium as gym
import minari
import numpy as np

from pomdp_envs import ObservationMask, as_mask
from rl_common.io import fingerprint


@dataclass(frozen=True)
class MaskedDataset:
    """Flat per-step arrays over all episodes (T steps, E episodes).

    ``observations[t]`` is the masked observation the action ``actions[t]`` was
    taken in; episode ``i`` is ``episode_starts[i]:episode_ends[i]``, and its
    observation after the last step is ``final_observations[i]``.
    """

    dataset_id: str
    observations: np.ndarray  # (T, masked obs dims)
    actions: np.ndarray  # (T, action dims)
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    episode_starts: np.ndarray  # (E,) int64
    episode_ends: np.ndarray  # (E,) int64, exclusive
    final_observations: np.ndarray  # (E, masked obs dims)
    mask: ObservationMask | None
    ref_min_score: float | None
    ref_max_score: float | None

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts)

    @property
    def num_steps(self) -> int:
        return len(self.rewards)

    def fingerprint(self) -> str:
        """SHA-256 of every array, so that two runs can tell whether they trained on the same data (a dataset
        collected again on other software may differ in its values with the same episode and step counts)."""
        return fingerprint([self.observations, self.actions, self.rewards, self.terminations, self.truncations,
                            self.episode_ends, self.final_observations])

    def collection_fingerprint(self) -> str:
        """SHA-256 of what no mask changes (actions, rewards, ends): equal for every mask of one collection, so that
        runs under F and D2 can tell whether they trained on the same episodes."""
        return fingerprint([self.actions, self.rewards, self.terminations, self.truncations, self.episode_ends])

    def episode_observations(self, i: int) -> np.ndarray:
        """Episode ``i``'s N+1 masked observations, as Minari stores them."""
        start, end = self.episode_starts[i], self.episode_ends[i]
        return np.concatenate([self.observations[start:end], self.final_observations[i : i + 1]])

    def next_observations(self) -> np.ndarray:
        """The observation after each step (built on demand: it doubles the memory)."""
        nxt = np.empty_like(self.observations)
        nxt[:-1] = self.observations[1:]
        nxt[self.episode_ends - 1] = self.final_observations
        return nxt

    def episode_returns(self) -> np.ndarray:
        return np.add.reduceat(self.rewards, self.episode_starts) if self.num_steps else np.zeros(0)

    def normalized_scores(self, returns) -> np.ndarray:
        """D4RL-normalized scores, x100, from the dataset's stored reference scores."""
        if self.ref_min_score is None or self.ref_max_score is None:
            raise ValueError(f"dataset {self.dataset_id!r} stores no reference scores")
        return 100.0 * (np.asarray(returns) - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)


def load_masked(dataset: str | minari.MinariDataset, mask: ObservationMask | str | None = None) -> MaskedDataset:
    """Load ``dataset`` (a Minari id or a ``MinariDataset``) and mask its observations.

    ``mask`` is an ``ObservationMask``, a ``pomdp_envs`` id whose mask to use
    (e.g. ``pomdp_envs/Hopper-D2-v0``), or None for the full state.
    """
    if isinstance(dataset, str):
        try:
            dataset = minari.load_dataset(dataset)
        except FileNotFoundError as err:
            where = os.environ.get("MINARI_DATASETS_PATH", "unset, so ~/.minari/datasets")
            if not dataset.startswith("pomdp/"):  # a hosted id: Minari's advice (download=True) is not ours to take
                raise FileNotFoundError(
                    f"{dataset} is not among the local Minari datasets (MINARI_DATASETS_PATH: {where}): download "
                    f"it first, minari.download_dataset({dataset!r}), where a network is; Minari: {err}") from None
            raise FileNotFoundError(  # ours are made here, not downloaded: Minari's advice to download would fail
                f"{dataset} is not among the local Minari datasets (MINARI_DATASETS_PATH: {where}), and the pomdp/ "
                f"datasets are not hosted: collect it with scripts/collect_datasets.py (or benchmark.py "
                f"--collect-missing) under the same root") from None
    if not isinstance(dataset, minari.MinariDataset):
        raise ValueError(f"dataset must be a Minari id or a MinariDataset; got {type(dataset).__name__}")
    name = dataset.spec.dataset_id
    mask = as_mask(mask)
    space = dataset.observation_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"dataset {name!r} has observation space {space}; load_masked needs flat Box observations")
    if mask is not None and (mask.key is not None or mask.size != space.shape[0]):
        raise ValueError(f"mask {mask.spec!r} is for {mask.size}-dim observations"
                         f"{f' under key {mask.key!r}' if mask.key else ''}, but dataset {name!r} has "
                         f"{space.shape[0]}-dim observations")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "final", "act", "rew", "term", "trunc")}
    lengths = []
    for episode in _episodes(dataset, name):
        obs = np.asarray(episode.observations)
        n = len(episode.rewards)
        if n == 0 or obs.shape[0] != n + 1:
            raise ValueError(f"dataset {name!r} episode {episode.id} has {obs.shape[0]} observations for {n} steps; "
                             f"Minari episodes have N+1")
        for field in ("observations", "actions", "rewards"):
            if not np.all(np.isfinite(getattr(episode, field))):
                raise ValueError(f"dataset {name!r} episode {episode.id} has NaN or infinite {field}")
        obs = obs if mask is None else mask.apply(obs)
        parts["obs"].append(obs[:-1])
        parts["final"].append(obs[-1:])
        parts["act"].append(np.asarray(episode.actions))
        parts["rew"].append(np.asarray(episode.rewards, dtype=np.float64))
        parts["term"].append(np.asarray(episode.terminations, dtype=bool))
        parts["trunc"].append(np.asarray(episode.truncations, dtype=bool))
        lengths.append(n)
    if not lengths:
        raise ValueError(f"dataset {name!r} has no episodes")
    metadata = dataset.storage.metadata
    ends = np.cumsum(lengths, dtype=np.int64)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return MaskedDataset(
        dataset_id=name, observations=cat["obs"], actions=cat["act"], rewards=cat["rew"], terminations=cat["term"],
        truncations=cat["trunc"], episode_starts=ends - np.asarray(lengths, dtype=np.int64), episode_ends=ends,
        final_observations=cat["final"], mask=mask,
        ref_min_score=_optional_float(metadata.get("ref_min_score")),
        ref_max_score=_optional_float(metadata.get("ref_max_score")))


def _episodes(dataset: minari.MinariDataset, name: str):
    """``dataset``'s episodes; a file that cannot be read is an error that names the dataset and the file (h5py's
    names neither): an ``OSError`` where the system refused it, a ``ValueError`` where it is truncated or corrupt."""
    try:
        yield from dataset.iterate_episodes()
    except (OSError, KeyError, RuntimeError) as err:
        main = dataset.storage.data_path / "main_data.hdf5"  # Minari's hdf5 format; others are a folder of files
        where = main if main.is_file() else dataset.storage.data_path
        if isinstance(err, OSError) and err.errno is not None:
            raise OSError(err.errno, f"dataset {name!r} cannot be read from {where}: {err.strerror}") from err
        raise ValueError(f"dataset {name!r} cannot be read from {where}, which is truncated or corrupt: collect "
                         f"or download it again ({type(err).__name__}: {err})") from err


def _optional_float(value) -> float | None:
    return None if value is None else float(value)
