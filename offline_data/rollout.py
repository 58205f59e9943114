"""Fast rollouts: a Gymnasium vector env of the full-state base env and one
batched policy call per step, into whole episodes of numpy arrays.

Autoreset is DISABLED: the collector resets a finished sub-env itself, with a
seed of its own, so that no transition crosses two episodes and every episode
can be replayed alone from its seed (Gymnasium asserts if a finished sub-env is
stepped without a reset).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

#: A batched policy: full-state observations (num_envs, obs_dim) -> actions (num_envs, *action_shape).
Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Episode:
    """One complete episode: ``observations`` has one row more than the steps.

    ``metadata`` (str, int, float or bool values) is stored with the episode beside its seed: the collector
    names the dataset part and the policy that played it (``offline_data.collect``)."""

    seed: int
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    metadata: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


class RandomPolicy:
    """Uniform actions in the action space's bounds, from a seeded generator."""

    def __init__(self, action_space: gym.spaces.Box, seed: int):
        self.low, self.high = action_space.low, action_space.high
        self.dtype = action_space.dtype
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        shape = (len(observations), *self.low.shape)
        return self.rng.uniform(self.low, self.high, size=shape).astype(self.dtype)


def episode_seeds(*key: int) -> Iterator[int]:
    """An endless, reproducible stream of reset seeds for the episodes of one collection."""
    rng = np.random.default_rng(list(key))
    while True:
        yield int(rng.integers(2**31 - 1))


class WithoutStepInfo(gym.Wrapper):
    """Drops the step's info dict. Datasets store no infos, and a vector env merges every sub-env's
    info into arrays at every step: about a tenth of Hopper's vector stepping time on 2 cores."""

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated, {}


def make_vector_env(env_id: str, num_envs: int, mode: str = "sync",
                    max_episode_steps: int | None = None) -> gym.vector.VectorEnv:
    """``mode`` "sync" by default: faster than "async", whose worker processes cost more than they save on 2 cores.
    ``max_episode_steps`` overrides the env's time limit (short episodes for tests)."""
    limit = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, disable_env_checker=True,
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED},
                        wrappers=[WithoutStepInfo], **limit)


def _time_limit(envs: gym.vector.VectorEnv) -> int:
    """The sub-envs' max_episode_steps (their own spec holds one given to make_vec); collection needs one."""
    spec = envs.get_attr("spec")[0]
    horizon = spec.max_episode_steps if spec is not None else None
    if horizon is None:
        raise ValueError(f"{spec and spec.id!r} has no max_episode_steps; collection needs a time limit")
    return horizon


class _EpisodeBuffers:
    """Each sub-env's running episode, row by row, up to the time limit."""

    def __init__(self, envs: gym.vector.VectorEnv, horizon: int):
        n = envs.num_envs
        obs_space, act_space = envs.single_observation_space, envs.single_action_space
        self.observations = np.zeros((n, horizon + 1, *obs_space.shape), dtype=obs_space.dtype)
        self.actions = np.zeros((n, horizon, *act_space.shape), dtype=act_space.dtype)
        self.rewards = np.zeros((n, horizon), dtype=np.float64)
        self.terminations = np.zeros((n, horizon), dtype=bool)
        self.truncations = np.zeros((n, horizon), dtype=bool)
        self.t = np.zeros(n, dtype=np.int64)  # steps so far in each sub-env's running episode
        self.rows = np.arange(n)

    def record(self, actions, rewards, terminations, truncations, obs) -> None:
        """One step of every sub-env: its action, reward and flags at its episode's step, then the next row."""
        rows, t = self.rows, self.t
        self.actions[rows, t] = actions
        self.rewards[rows, t] = rewards
        self.terminations[rows, t] = terminations
        self.truncations[rows, t] = truncations
        t += 1
        self.observations[rows, t] = obs

    def episode(self, i: int, seed: int) -> Episode:
        """A copy of sub-env ``i``'s episode so far."""
        k = self.t[i]
        return Episode(seed=seed, observations=self.observations[i, : k + 1].copy(), actions=self.actions[i, :k].copy(),
                       rewards=self.rewards[i, :k].copy(), terminations=self.terminations[i, :k].copy(),
                       truncations=self.truncations[i, :k].copy())


class _Schedule:
    """Which sub-envs' running episodes are kept under the step budget, with their seeds and start order.

    ``running`` is the buffers' count of each running episode's steps so far, read as it changes."""

    def __init__(self, steps: int, horizon: int, seeds: Iterator[int], running: np.ndarray):
        self.steps, self.horizon, self.seeds, self.running = steps, horizon, seeds, running
        n = len(running)
        self.done_steps = 0
        self.active = np.zeros(n, dtype=bool)  # the running episode will be kept
        for i in range(n):
            self.active[i] = self.may_start(self.active)
        self.started = int(self.active.sum())
        self.slot_seed: list[int | None] = [next(seeds) if on else None for on in self.active]
        self.slot_order = list(range(n))  # start order of each sub-env's episode (for sorting)

    def may_start(self, others_active: np.ndarray) -> bool:
        """Whether a new episode may start beside the ``others_active`` ones: steps are left beyond the finished
        and running episodes, and fewer episodes run than those steps could hold at full length."""
        left = self.steps - self.done_steps - int(self.running[others_active].sum())
        return left > 0 and int(others_active.sum()) < -(-left // self.horizon)

    def restart(self, i: int) -> int | None:
        """Sub-env ``i``'s episode has ended and its count is reset: the seed of the kept episode it starts next, or
        None where none may start (the sub-env steps on, its data dropped)."""
        self.active[i] = False
        self.active[i] = self.may_start(self.active)
        if not self.active[i]:
            return None
        self.slot_seed[i], self.slot_order[i] = next(self.seeds), self.started
        self.started += 1
        return self.slot_seed[i]


class _Progress:
    """The bar, or the caller's function, given each step's count of new steps, up to the budget and no further
    (a disabled tqdm bar counts nothing itself)."""

    def __init__(self, steps: int, progress: bool | Callable[[int], None], desc: str):
        self.bar = tqdm(total=steps, desc=desc, unit="step", disable=progress is not True, smoothing=0.05)
        self.report = progress if callable(progress) else None
        self.steps = steps
        self.counted = 0

    def update(self, running: int) -> None:
        new = min(running, max(self.steps - self.counted, 0))
        self.counted += new
        self.bar.update(new)
        if self.report:
            self.report(new)


def _end_episodes(ended: np.ndarray, buffers: _EpisodeBuffers, schedule: _Schedule,
                  finished: list[tuple[int, Episode]]) -> list[int | None]:
    """Keeps the ended episodes that count, in ``finished`` with their start order, and schedules each ended
    sub-env's next episode: the reset seeds, None where a sub-env's next episode is not kept."""
    reset_seeds: list[int | None] = [None] * len(ended)
    for i in np.flatnonzero(ended):
        if schedule.active[i]:
            finished.append((schedule.slot_order[i], buffers.episode(i, schedule.slot_seed[i])))
            schedule.done_steps += buffers.t[i]
        buffers.t[i] = 0
        reset_seeds[i] = schedule.restart(i)
    return reset_seeds


def collect_episodes(envs: gym.vector.VectorEnv, policy: Policy, steps: int, seeds: Iterator[int],
                     progress: bool | Callable[[int], None] = True, desc: str = "collect") -> list[Episode]:
    """Complete episodes, in the order they started, with at least ``steps`` steps in all.

    A new episode starts only while the finished and running episodes hold fewer
    than ``steps`` steps, and while fewer episodes run than the steps left could
    hold at full length (``ceil(left / max_episode_steps)``); the episodes running
    then are played to their end. So the total is at least ``steps`` and overshoots
    it by less than one full-length episode, however many sub-envs there are. Sub-envs
    that are not needed any more keep stepping (a vector env steps all of them)
    and their data is dropped. ``progress`` is a bar, or a function given each step's count of new steps.
    """
    if steps <= 0:
        raise ValueError(f"steps must be positive; got {steps}")
    horizon = _time_limit(envs)
    buffers = _EpisodeBuffers(envs, horizon)
    schedule = _Schedule(steps, horizon, seeds, buffers.t)
    finished: list[tuple[int, Episode]] = []
    obs, _ = envs.reset(seed=schedule.slot_seed)
    buffers.observations[:, 0] = obs
    meter = _Progress(steps, progress, desc)
    while schedule.active.any():
        actions = policy(obs)
        obs, rewards, terminations, truncations, _ = envs.step(actions)
        buffers.record(actions, rewards, terminations, truncations, obs)
        meter.update(int(schedule.active.sum()))
        ended = terminations | truncations
        if not ended.any():
            continue
        reset_seeds = _end_episodes(ended, buffers, schedule, finished)
        obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": ended})
        buffers.observations[ended, 0] = obs[ended]
    meter.bar.close()
    return [episode for _, episode in sorted(finished, key=lambda item: item[0])]
