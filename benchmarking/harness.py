"""The evaluation harness: any object with SB3's ``predict`` on a vector env.

Every method (FutureDD, its variants and the SB3 baselines) is scored by this
one function, so that scores are comparable. Episode ``i`` is reset with seed
``seed + i``, whichever sub-env plays it, so every method meets the same
episodes. The planner sees all running envs in one batched ``predict``; a batched
matrix product rounds by the batch's size (about 3e-7 on a BC agent's actions here),
which MuJoCo's dynamics can grow, so an episode's return reproduces at the same
``n_envs`` (recorded with each result), not always at another.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import closing
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from offline_data.references import reference_scores
from rl_common.models import check_same_mask, env_mask

#: ``progress(done_episodes, n_episodes)``, called as episodes end.
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class EvaluationResult:
    env_id: str
    seed: int
    returns: list[float]
    lengths: list[int]
    normalized: list[float] | None  # 100 * (return - ref_min) / (ref_max - ref_min); None without reference scores
    ref_scores: tuple[float, float] | None
    n_envs: int | None = None  # the batch that played them: returns reproduce at the same n_envs

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def mean_normalized(self) -> float | None:
        return None if self.normalized is None else float(np.mean(self.normalized))

    def to_dict(self) -> dict:
        return {**asdict(self), "mean_return": self.mean_return, "std_return": float(np.std(self.returns)),
                "mean_normalized": self.mean_normalized,
                "std_normalized": None if self.normalized is None else float(np.std(self.normalized))}


def default_ref_scores(env_id: str) -> tuple[float, float] | None:
    """D4RL's reference scores for a ``pomdp_envs`` id or a Gymnasium MuJoCo id (None if it has none)."""
    spec = gym.spec(env_id)
    task = spec.kwargs.get("task") or spec.name
    try:
        return reference_scores(task)
    except ValueError:
        return None


def resolve_ref_scores(ref_scores, env_id: str) -> tuple[float, float] | None:
    """``ref_scores``: a (min, max) pair, a dataset that stores them (``MaskedDataset`` or
    ``MinariDataset``), or None for D4RL's constants of the env's task."""
    if ref_scores is None:
        return default_ref_scores(env_id)
    if hasattr(ref_scores, "ref_min_score"):  # offline_data.loading.MaskedDataset
        pair = (ref_scores.ref_min_score, ref_scores.ref_max_score)
    elif hasattr(ref_scores, "storage"):  # a MinariDataset
        metadata = ref_scores.storage.metadata
        pair = (metadata.get("ref_min_score"), metadata.get("ref_max_score"))
    else:
        pair = tuple(ref_scores)
    if len(pair) != 2 or any(v is None for v in pair) or not float(pair[1]) > float(pair[0]):
        raise ValueError(f"reference scores must be (min, max) with max > min; got {pair}")
    return float(pair[0]), float(pair[1])


def _check_arguments(agent_or_model, n_episodes: int, n_envs: int | None) -> int:
    """``n_envs``, defaulted to ``min(n_episodes, 10)``, once the arguments are known to be playable."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1; got {n_episodes}")
    if not callable(getattr(agent_or_model, "predict", None)):
        raise ValueError(f"{type(agent_or_model).__name__} has no predict(observation, state, episode_start, "
                         f"deterministic) method")
    n_envs = min(n_episodes, 10) if n_envs is None else n_envs
    if not 1 <= n_envs <= n_episodes:
        raise ValueError(f"n_envs must be between 1 and n_episodes ({n_episodes}); got {n_envs}")
    return n_envs


def _make_envs(agent_or_model, env_id: str, n_envs: int, max_episode_steps: int | None,
               env_kwargs: dict | None) -> gym.vector.VectorEnv:
    """The vector env, without autoreset, once its mask is known to be the one the model acts on."""
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    envs = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED}, **kwargs)
    try:  # a model trained on other dims of the same count would play without an error, and badly
        check_same_mask(getattr(agent_or_model, "mask", None), env_mask(envs), "the model acts on observations "
                        "masked", f"{env_id}")
    except ValueError:
        envs.close()
        raise
    return envs


def _play(agent_or_model, envs: gym.vector.VectorEnv, n_episodes: int, seed: int, deterministic: bool,
          episode_ended: Callable[[int], None]) -> tuple[np.ndarray, np.ndarray]:
    """The return and length of each of ``n_episodes`` episodes, episode ``i`` reset with seed ``seed + i`` in
    whichever sub-env is free; ``episode_ended(done)`` is called as each one ends."""
    n_envs = envs.num_envs
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    episode = np.arange(n_envs)  # the episode each sub-env plays; -1 once it has none left
    next_episode, done = n_envs, 0
    obs, _ = envs.reset(seed=[seed + int(i) for i in episode])
    state, starts = None, np.ones(n_envs, dtype=bool)
    running_return, running_length = np.zeros(n_envs), np.zeros(n_envs, dtype=np.int64)
    while done < n_episodes:
        actions, state = agent_or_model.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
        obs, rewards, terminations, truncations, _ = envs.step(actions)
        running_return += rewards
        running_length += 1
        ended = terminations | truncations
        starts = ended.copy()
        if not ended.any():
            continue
        reset_seeds: list[int | None] = [None] * n_envs
        for i in np.flatnonzero(ended):
            if episode[i] >= 0:
                returns[episode[i]], lengths[episode[i]] = running_return[i], running_length[i]
                done += 1
                episode_ended(done)
            episode[i] = next_episode if next_episode < n_episodes else -1
            next_episode += episode[i] >= 0
            reset_seeds[i] = seed + int(episode[i]) if episode[i] >= 0 else None
            running_return[i], running_length[i] = 0.0, 0
        obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": ended})
    return returns, lengths


def evaluate(agent_or_model, env_id: str, n_episodes: int = 10, seed: int = 0, *, n_envs: int | None = None,
             ref_scores=None, deterministic: bool = True, max_episode_steps: int | None = None,
             progress: bool | ProgressFn = False, env_kwargs: dict | None = None) -> EvaluationResult:
    """Play ``n_episodes`` episodes of ``env_id`` with ``agent_or_model.predict``.

    ``predict`` gets SB3's recurrent arguments (``state``, ``episode_start``), so
    stateful planners such as FutureDD keep a history per env. ``n_envs``
    defaults to ``min(n_episodes, 10)``, DD's evaluation setting.
    """
    n_envs = _check_arguments(agent_or_model, n_episodes, n_envs)
    refs = resolve_ref_scores(ref_scores, env_id)
    envs = _make_envs(agent_or_model, env_id, n_envs, max_episode_steps, env_kwargs)
    report = progress if callable(progress) else None
    bar = tqdm(total=n_episodes, desc=f"evaluate {env_id}", unit="ep", disable=progress is not True)

    def episode_ended(done: int) -> None:
        bar.update(1)
        if report:
            report(done, n_episodes)

    with closing(envs), closing(bar):
        returns, lengths = _play(agent_or_model, envs, n_episodes, seed, deterministic, episode_ended)
    normalized = None if refs is None else [100.0 * (r - refs[0]) / (refs[1] - refs[0]) for r in returns]
    return EvaluationResult(env_id=env_id, seed=seed, returns=[float(r) for r in returns],
                            lengths=[int(n) for n in lengths], normalized=normalized, ref_scores=refs, n_envs=n_envs)
