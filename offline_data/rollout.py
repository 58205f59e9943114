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
    n = envs.num_envs
    spec = envs.get_attr("spec")[0]  # the sub-envs' own spec holds a max_episode_steps given to make_vec
    horizon = spec.max_episode_steps if spec is not None else None
    if horizon is None:
        raise ValueError(f"{spec and spec.id!r} has no max_episode_steps; collection needs a time limit")
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    obs_buf = np.zeros((n, horizon + 1, *obs_space.shape), dtype=obs_space.dtype)
    act_buf = np.zeros((n, horizon, *act_space.shape), dtype=act_space.dtype)
    rew_buf = np.zeros((n, horizon), dtype=np.float64)
    term_buf = np.zeros((n, horizon), dtype=bool)
    trunc_buf = np.zeros((n, horizon), dtype=bool)
    t = np.zeros(n, dtype=np.int64)  # steps so far in each sub-env's running episode
    done_steps = 0

    def may_start(others_active: np.ndarray) -> bool:
        left = steps - done_steps - int(t[others_active].sum())
        return left > 0 and int(others_active.sum()) < -(-left // horizon)

    active = np.zeros(n, dtype=bool)  # the running episode will be kept
    for i in range(n):
        active[i] = may_start(active)
    started = int(active.sum())
    slot_seed: list[int | None] = [next(seeds) if on else None for on in active]
    slot_order = list(range(n))  # start order of each sub-env's episode (for sorting)
    finished: list[tuple[int, Episode]] = []
    rows = np.arange(n)

    obs, _ = envs.reset(seed=slot_seed)
    obs_buf[:, 0] = obs
    bar = tqdm(total=steps, desc=desc, unit="step", disable=progress is not True, smoothing=0.05)
    report = progress if callable(progress) else None
    counted = 0  # steps counted on the bar, at most ``steps`` (a disabled tqdm bar counts nothing itself)
    while active.any():
        actions = policy(obs)
        obs, rewards, terminations, truncations, _ = envs.step(actions)
        act_buf[rows, t] = actions
        rew_buf[rows, t] = rewards
        term_buf[rows, t] = terminations
        trunc_buf[rows, t] = truncations
        t += 1
        obs_buf[rows, t] = obs
        new = min(int(active.sum()), max(steps - counted, 0))
        counted += new
        bar.update(new)
        if report:
            report(new)
        ended = terminations | truncations
        if not ended.any():
            continue
        reset_seeds: list[int | None] = [None] * n
        for i in np.flatnonzero(ended):
            k = t[i]
            if active[i]:
                finished.append((slot_order[i], Episode(
                    seed=slot_seed[i], observations=obs_buf[i, : k + 1].copy(), actions=act_buf[i, :k].copy(),
                    rewards=rew_buf[i, :k].copy(), terminations=term_buf[i, :k].copy(),
                    truncations=trunc_buf[i, :k].copy())))
                done_steps += k
            t[i] = 0
            active[i] = False
            active[i] = may_start(active)
            if active[i]:
                slot_seed[i], slot_order[i] = next(seeds), started
                reset_seeds[i] = slot_seed[i]
                started += 1
        obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": ended})
        obs_buf[ended, 0] = obs[ended]
    bar.close()
    return [episode for _, episode in sorted(finished, key=lambda item: item[0])]
