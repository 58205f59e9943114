import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # headless machines: no display for dm_control to probe
# Tests never read the user's datasets (~/.minari, or a MINARI_DATASETS_PATH of theirs): Minari's root is a fresh
# folder for the test run (one per xdist worker), inherited by subprocesses; tests that write datasets use their own.
_MINARI_ROOT = tempfile.mkdtemp(prefix="futuredd-tests-minari-")
os.environ["MINARI_DATASETS_PATH"] = _MINARI_ROOT
atexit.register(shutil.rmtree, _MINARI_ROOT, ignore_errors=True)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import pomdp_envs  # noqa: E402

try:  # one torch thread per test process: pytest-xdist runs one process per core
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass

ALL_IDS = [row[0] for row in pomdp_envs.registered_ids()]
BASE_TASKS = list(pomdp_envs.BASE_TASKS)
_HOPPER_D2 = pomdp_envs.get_mask("pomdp_envs/Hopper-D2-v0")
#: Hopper's widths, read from the package's own layout and D2 mask so that no test restates them.
HOPPER_FULL_DIM = _HOPPER_D2.size
HOPPER_D2_DIM = len(_HOPPER_D2.kept)


def rollout(env: gym.Env, seed: int, n_steps: int, action_seed: int = 0) -> list:
    """Observations of a seeded rollout with seeded random actions, resetting on episode end."""
    env.action_space.seed(action_seed)
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    for _ in range(n_steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        observations.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return observations


def stack(observations: list):
    """Stack a list of observations (arrays or dicts of arrays) along a new first axis."""
    if isinstance(observations[0], dict):
        return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return np.stack(observations)


@pytest.fixture
def make():
    """gym.make that closes what it made at the end of the test."""
    made = []

    def _make(env_id, **kwargs):
        env = gym.make(env_id, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


def random_episodes(env_id: str = "Hopper-v5", n_episodes: int = 12, seed: int = 0) -> list[dict]:
    """Full-state episodes of a uniform-random policy, as Minari-style dicts."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terminations = [obs], [], [], []
        while True:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            if terminated or truncated:
                break
        episodes.append({"observations": np.array(observations), "actions": np.array(actions),
                         "rewards": np.array(rewards), "terminations": np.array(terminations)})
    env.close()
    return episodes


@pytest.fixture(scope="session")
def hopper_random_episodes():
    return random_episodes()


@pytest.fixture(scope="session")
def tiny_hopper(tmp_path_factory):
    """A small medium Hopper dataset (Minari, in a temporary root) from the shipped
    checkpoint, loaded with the D2 mask: (MaskedDataset, env id, Minari root)."""
    from offline_data.collect import collect_kind, dataset_id
    from offline_data.loading import load_masked
    from offline_data.minari_write import write_dataset
    from offline_data.references import reference_scores

    root = tmp_path_factory.mktemp("minari")
    name = dataset_id("Hopper", "medium")
    episodes = collect_kind("Hopper", "medium", steps=600, num_envs=2, seed=1, progress=False, version=0)
    write_dataset(name, episodes, "Hopper-v5", ref_scores=reference_scores("Hopper"), root=root)
    env_id = "pomdp_envs/Hopper-D2-v0"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        data = load_masked(name, env_id)
    return data, env_id, root
