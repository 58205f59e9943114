"""Collect D4RL-style datasets from the shipped behaviour checkpoints.

Kinds (D4RL's recipe; docs/datasets.md):

- ``random``: uniform actions;
- ``medium`` / ``expert``: the shipped checkpoint's deterministic (mean) action;
- ``medium-replay``: an approximation of the SAC replay buffer up to the medium
  checkpoint, which was not kept. The first ``learning_starts`` training steps
  were uniform random actions, so that share is collected with random actions;
  every later checkpoint, from the first to medium, acts with training-time
  exploration (a sample from its squashed Gaussian) for a share of the steps
  equal to the env steps it was trained for since the previous checkpoint. The
  real buffer came from a policy that changed at every gradient step; here each
  stretch of it is played by the checkpoint that ends the stretch.
- ``medium-expert``: the medium and expert datasets' episodes, concatenated (so
  it has twice the steps, as D4RL's 2M).

Every episode is complete and reset with its own seed (stored in the dataset),
so that it can be replayed alone. Each part's episodes are reset from their own
seed stream, ``episode_seeds(seed, kind code, part index)``, and its policy has
its own seed; the seeds, the part and its policy are stored with every
episode (``part_metadata``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np

from offline_data import source_env_id
from offline_data.checkpoints import SHIPPED_DIR, task_selection
from offline_data.rollout import Episode, Policy, RandomPolicy, collect_episodes, episode_seeds, make_vector_env

KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")
DEFAULT_STEPS = 100_000
#: D4RL's sizes; medium-replay's is the medium checkpoint's training steps (the replay buffer up to medium).
D4RL_STEPS = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000, "medium-expert": 2_000_000}
_KIND_CODES = {kind: i for i, kind in enumerate(KINDS)}


def dataset_id(task: str, kind: str, version: int = 0) -> str:
    """Our Minari id, e.g. ``pomdp/hopper/medium-v0``."""
    check_kind(kind)
    return f"pomdp/{task.lower()}/{kind}-v{version}"


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {', '.join(KINDS)}")


class ActorPolicy:
    """A shipped SB3 SAC actor, one batched forward per step on 1-row-per-env observations.

    ``deterministic`` gives tanh(mean), SB3's deterministic action; otherwise a
    sample tanh(mean + std * eps) as during training, from a private seeded
    generator. Actions are rescaled from [-1, 1] to the action space as SB3 does.
    """

    def __init__(self, path: str | Path, observation_space: gym.Space, action_space: gym.spaces.Box,
                 deterministic: bool = True, seed: int = 0):
        import torch

        from offline_data.behavior import load_actor

        self.torch = torch
        self.actor = load_actor(path, observation_space, action_space)
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(seed)
        self.low, self.high = action_space.low, action_space.high
        self.dtype = action_space.dtype

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            obs = torch.as_tensor(observations, dtype=torch.float32)
            mean, log_std, _ = self.actor.get_action_dist_params(obs)
            if not self.deterministic:
                mean = mean + log_std.exp() * torch.randn(mean.shape, generator=self.generator)
            squashed = torch.tanh(mean).numpy()
        return (self.low + 0.5 * (squashed + 1.0) * (self.high - self.low)).astype(self.dtype)


@dataclass(frozen=True)
class Segment:
    """A part of a dataset: who acts, and for which share of its steps."""

    name: str
    share: float
    checkpoint: Path | None  # None: uniform random actions
    deterministic: bool


def learning_starts() -> int:
    from offline_data.behavior import SAC_KWARGS

    return SAC_KWARGS["learning_starts"]


def medium_replay_segments(records: list[dict], warmup: int) -> list[Segment]:
    """Shares of the replay buffer up to medium: ``warmup`` random steps, then
    each checkpoint for the steps it was trained for since the previous one."""
    records = sorted(records, key=lambda r: r["steps"])
    total = records[-1]["steps"]
    segments = [Segment("random-warmup", min(warmup, total) / total, None, False)]
    previous = warmup
    for record in records:
        trained = record["steps"] - max(previous, 0)
        if trained > 0:
            segments.append(Segment(f"step_{record['steps']}", trained / total, SHIPPED_DIR / record["file"], False))
        previous = max(previous, record["steps"])
    return [s for s in segments if s.share > 0]


def segments(task: str, kind: str, version: int | None = None) -> list[Segment]:
    """The parts of ``task``'s ``kind`` dataset of ``version`` (None: the current dataset version)."""
    check_kind(kind)
    if kind == "random":
        return [Segment("random", 1.0, None, False)]
    if kind == "medium-replay":
        return medium_replay_segments(task_selection(task, version)["medium_replay"], learning_starts())
    if kind == "medium-expert":
        return [s for k in ("medium", "expert") for s in segments(task, k, version)]
    return [Segment(kind, 1.0, SHIPPED_DIR / task_selection(task, version)[kind]["file"], True)]


def default_steps(task: str, kind: str, steps: int | None, d4rl_sizes: bool, version: int | None = None) -> int:
    """Steps of one dataset: ``steps``, or D4RL's size; medium-expert holds two datasets' worth."""
    if d4rl_sizes:
        if kind == "medium-replay":
            return int(task_selection(task, version)["medium"]["steps"])
        return D4RL_STEPS[kind]
    steps = DEFAULT_STEPS if steps is None else steps
    return 2 * steps if kind == "medium-expert" else steps


def make_policy(segment: Segment, observation_space, action_space, seed: int) -> Policy:
    if segment.checkpoint is None:
        return RandomPolicy(action_space, seed)
    return ActorPolicy(segment.checkpoint, observation_space, action_space, segment.deterministic, seed)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """A few-row MLP forward is slower with more threads, badly so on a busy machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def collect_kind(task: str, kind: str, steps: int, num_envs: int = 16, seed: int = 0, mode: str = "sync",
                 progress: bool = True, max_episode_steps: int | None = None, workers: int = 1,
                 version: int | None = None) -> list[Episode]:
    """The episodes of one dataset kind, about ``steps`` steps in all (see ``collect_episodes``), from the
    checkpoints of dataset ``version`` (None: the current one).

    medium-expert collects medium and expert with their own seeds, so that its
    episodes are exactly those of the medium and expert datasets of half its size.
    ``workers`` > 1 splits every segment's steps over that many processes, each
    with its own vector env of ``num_envs // workers`` sub-envs and its own seed
    stream: the episodes depend on ``workers``, and are the same for the same value.
    """
    if kind == "medium-expert":
        return [ep for k in ("medium", "expert")
                for ep in collect_kind(task, k, steps // 2, num_envs, seed, mode, progress, max_episode_steps,
                                       workers, version)]
    if workers < 1:
        raise ValueError(f"workers must be positive; got {workers}")
    if workers == 1:
        return _collect(task, kind, steps, num_envs, seed, mode, progress, max_episode_steps, version=version)
    return _collect_in_processes(task, kind, steps, num_envs, seed, mode, progress, max_episode_steps, workers,
                                 version)


def _collect(task: str, kind: str, steps: int, num_envs: int, seed: int, mode: str, progress,
             max_episode_steps: int | None, part: int | None = None, version: int | None = None) -> list[Episode]:
    parts = segments(task, kind, version)
    envs = make_vector_env(source_env_id(task), num_envs, mode, max_episode_steps)
    with closing(envs), one_torch_thread():
        episodes: list[Episode] = []
        for index, segment in enumerate(parts):
            key = (seed, _KIND_CODES[kind], index) + (() if part is None else (part,))
            policy_seed = int(np.random.default_rng(key).integers(2**31 - 1))
            policy = make_policy(segment, envs.single_observation_space, envs.single_action_space, policy_seed)
            budget = max(1, round(steps * segment.share))
            desc = f"{task} {kind}" + (f" [{segment.name}]" if len(parts) > 1 else "")
            played = collect_episodes(envs, policy, budget, episode_seeds(*key), progress, desc)
            metadata = part_metadata(segment, index, policy_seed, part)
            episodes += [replace(episode, metadata={**episode.metadata, **metadata}) for episode in played]
        return episodes


def part_metadata(segment: Segment, index: int, policy_seed: int, worker: int | None = None) -> dict:
    """What is stored with each episode of a part (beside its reset seed): the part, the policy that played it
    (a shipped checkpoint's path under ``offline_data/checkpoints``, or ``uniform-random``), whether its
    actions were deterministic, and the policy's seed; ``worker`` with ``workers`` > 1."""
    if segment.checkpoint is None:
        policy = "uniform-random"
    elif segment.checkpoint.is_relative_to(SHIPPED_DIR):
        policy = segment.checkpoint.relative_to(SHIPPED_DIR).as_posix()
    else:
        policy = str(segment.checkpoint)
    metadata = {"part": segment.name, "part_index": index, "policy": policy,
                "deterministic": segment.deterministic, "policy_seed": policy_seed}
    return metadata if worker is None else {**metadata, "worker": worker}


_steps_done = None  # a worker's shared step counter (set by _init_worker)


def _init_worker(counter) -> None:
    global _steps_done
    _steps_done = counter
    import torch

    torch.set_num_threads(1)  # see _collect_in_processes: a forked worker never starts a torch thread pool


def _count(new: int) -> None:
    with _steps_done.get_lock():
        _steps_done.value += new


def _collect_part(task, kind, steps, num_envs, seed, mode, max_episode_steps, part, version) -> list[Episode]:
    return _collect(task, kind, steps, num_envs, seed, mode, _count, max_episode_steps, part, version)


def _collect_in_processes(task, kind, steps, num_envs, seed, mode, progress, max_episode_steps,
                          workers, version=None) -> list[Episode]:
    """One process per worker, episodes in part order.

    Workers are forked where the OS allows, which saves each one re-importing torch, SB3 and MuJoCo (seconds).
    Forking after torch is imported is safe here because a worker never uses torch's intra-op (OpenMP) thread
    pool, the state that does not survive a fork: it runs at one torch thread from its initializer on, and its
    only torch work is the actor's batched forward (also run at one thread by ``_collect``). Its MuJoCo envs are
    made after the fork."""
    import multiprocessing as mp
    import time
    from concurrent.futures import ProcessPoolExecutor

    from tqdm.auto import tqdm

    context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    counter = context.Value("q", 0)
    share, envs_each = -(-steps // workers), max(1, num_envs // workers)
    jobs = [(task, kind, share, envs_each, seed, mode, max_episode_steps, part, version) for part in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(counter,)) as pool, \
            tqdm(total=share * workers, desc=f"{task} {kind} ({workers} processes)", unit="step",
                 disable=not progress, smoothing=0.05) as bar:
        futures = [pool.submit(_collect_part, *job) for job in jobs]
        while not all(f.done() for f in futures):
            time.sleep(0.2)
            bar.update(counter.value - bar.n)
        bar.update(counter.value - bar.n)
        return [episode for future in futures for episode in future.result()]
