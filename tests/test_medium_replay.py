"""The composition of a real, small medium-replay dataset (docs/datasets.md, "`medium-replay` is an
approximation").

One Hopper medium-replay dataset of a few thousand steps is collected and written by ``build_datasets``, as
``scripts/collect_datasets.py`` does, and every check reads what Minari stored: the episodes' actions and
observations, their reset seeds and the per-episode metadata naming the part and the policy that played it.
The expected parts are derived here from the shipped manifest and SAC's warm-up, not from ``offline_data.collect``.
"""

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch

from offline_data.behavior import SAC_KWARGS, load_actor
from offline_data.build import build_datasets
from offline_data.checkpoints import SHIPPED_DIR, shipped_manifest, task_selection
from offline_data.collect import KINDS, dataset_id, source_env_id
from offline_data.minari_write import minari_root
from offline_data.rollout import episode_seeds

TASK = "Hopper"
ENV_ID = source_env_id(TASK)
# Version 0's checkpoints, 20k env steps apart, are far enough apart for each part's policy to be told from the
# others' by its actions (version 1's are 5k apart); the mechanism is the same for every version.
VERSION = 0
STEPS = 4200  # Hopper's 8 parts: 300 random steps, 300 for the first checkpoint, 600 for each of the 6 others
NUM_ENVS = 2  # few sub-envs, so that the whole-episode overshoot of each part stays small
SEED = 3
WARMUP = 10_000  # docs/datasets.md: "the first 10k steps (SAC's random warm-up) are uniform random actions"
pytestmark = pytest.mark.skipif(TASK not in shipped_manifest(), reason="no shipped Hopper checkpoints")


def expected_parts() -> list[dict]:
    """docs/datasets.md: the random warm-up, then each checkpoint up to medium for the env steps it was trained for
    since the previous one (the first since the warm-up), as shares of the medium checkpoint's steps. A checkpoint
    saved during the warm-up was trained for no steps since it, so it plays no part."""
    manifest = task_selection(TASK, VERSION)
    records = sorted(manifest["medium_replay"], key=lambda r: r["steps"])
    assert records[-1]["file"] == manifest["medium"]["file"]  # up to and including medium
    total = records[-1]["steps"]
    records = [r for r in records if r["steps"] > WARMUP]
    parts = [{"policy": "uniform-random", "share": WARMUP / total}]
    previous = WARMUP
    for record in records:
        parts.append({"policy": record["file"], "share": (record["steps"] - previous) / total})
        previous = record["steps"]
    assert all(p["share"] > 0 for p in parts) and sum(p["share"] for p in parts) == pytest.approx(1.0)
    return parts


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Per part, in order, the list of its episodes' (stored metadata, stored episode); in a temporary root."""
    root = tmp_path_factory.mktemp("minari")
    (built,) = build_datasets(TASK, ["medium-replay"], STEPS, root=root, num_envs=NUM_ENVS, seed=SEED,
                              version=VERSION, progress=False)
    with minari_root(root):
        data = minari.load_dataset(dataset_id(TASK, "medium-replay", VERSION))
        metadata = list(data.storage.get_episode_metadata(range(data.total_episodes)))
        episodes = list(data.iterate_episodes())
    assert built.steps == data.total_steps == sum(len(ep.rewards) for ep in episodes)
    parts: dict[int, list] = {}
    for meta, episode in zip(metadata, episodes, strict=True):
        parts.setdefault(int(meta["part_index"]), []).append((meta, episode))
    assert list(parts) == sorted(parts)  # the parts' episodes are stored in part order
    return [parts[i] for i in sorted(parts)]


@pytest.fixture(scope="module")
def spaces():
    env = gym.make(ENV_ID)
    yield env.observation_space, env.action_space
    env.close()


def squashed(actions, action_space):
    """Actions rescaled to tanh's [-1, 1], as before SB3's rescaling."""
    low, high = action_space.low, action_space.high
    return 2.0 * (actions - low) / (high - low) - 1.0


def gaussian_fit(path, observations, actions, spaces):
    """For a checkpoint: the standardized pre-tanh noise (atanh(action) - mean) / std of each action, its mean
    log-likelihood, and each action's distance from the deterministic action tanh(mean)."""
    actor = load_actor(SHIPPED_DIR / path, *spaces)
    with torch.no_grad():
        mean, log_std, _ = actor.get_action_dist_params(torch.as_tensor(observations, dtype=torch.float32))
    mean, log_std = mean.double().numpy(), log_std.double().numpy()
    a = squashed(actions.astype(np.float64), spaces[1])
    z = (np.arctanh(np.clip(a, -1 + 1e-7, 1 - 1e-7)) - mean) / np.exp(log_std)
    log_likelihood = float(np.mean(-0.5 * z**2 - log_std))
    return z.ravel(), log_likelihood, np.abs(a - np.tanh(mean))


def ks_distance(samples, cdf) -> float:
    """Kolmogorov-Smirnov distance of ``samples`` from a continuous CDF."""
    x = np.sort(samples)
    f = cdf(x)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n)))


def normal_cdf(x):
    return torch.special.ndtr(torch.as_tensor(x)).numpy()


def ks_bound(n: int) -> float:
    return 2.0 / np.sqrt(n)  # the KS test's critical value at p ~ 0.001 is 1.95 / sqrt(n)


def stacked(part):
    return (np.concatenate([ep.observations[:-1] for _, ep in part]),
            np.concatenate([ep.actions for _, ep in part]))


def test_parts_are_the_documented_policies_in_order(dataset):
    parts = expected_parts()
    assert SAC_KWARGS["learning_starts"] == WARMUP
    trained = [r for r in task_selection(TASK, VERSION)["medium_replay"] if r["steps"] > WARMUP]
    assert len(dataset) == len(parts) == len(trained) + 1
    for index, (expected, part) in enumerate(zip(parts, dataset, strict=True)):
        for meta, _ in part:
            assert meta["policy"] == expected["policy"], f"part {index}"
            assert not meta["deterministic"], f"part {index}: medium-replay acts with training-time exploration"
            assert (SHIPPED_DIR / meta["policy"]).is_file() or meta["policy"] == "uniform-random"
    assert dataset[0][0][0]["part"] == "random-warmup"


def test_first_part_is_uniform_random_actions(dataset, spaces):
    _, action_space = spaces
    observations, actions = stacked(dataset[0])
    assert np.all(actions >= action_space.low) and np.all(actions <= action_space.high)
    unit = (actions - action_space.low) / (action_space.high - action_space.low)  # uniform on [0, 1] per dim
    for dim in range(unit.shape[1]):
        assert ks_distance(unit[:, dim], lambda x: np.clip(x, 0, 1)) < ks_bound(len(unit)), f"dim {dim}"
    # no checkpoint's Gaussian explains them
    z, _, _ = gaussian_fit(expected_parts()[-1]["policy"], observations, actions, spaces)
    assert ks_distance(z, normal_cdf) > 3 * ks_bound(len(z))


def test_later_parts_are_samples_of_their_checkpoints_squashed_gaussian(dataset, spaces):
    """Each later part's actions are those of its checkpoint's training-time sampling: they differ from its
    deterministic action, their pre-tanh noise is a standard normal, and no other shipped checkpoint fits better."""
    parts = expected_parts()
    candidates = [p["policy"] for p in parts[1:]]
    for index, (expected, part) in enumerate(zip(parts[1:], dataset[1:], strict=True), start=1):
        observations, actions = stacked(part)
        assert np.all(np.abs(squashed(actions, spaces[1])) <= 1)
        fits = {path: gaussian_fit(path, observations, actions, spaces) for path in candidates}
        z, _, from_deterministic = fits[expected["policy"]]
        # near the bounds tanh squashes a sample onto the deterministic action, so most, not all, differ
        assert np.mean(from_deterministic < 1e-5) < 0.05 and np.median(from_deterministic) > 0.03, \
            f"part {index}: actions are the deterministic ones"
        assert abs(np.mean(z)) < 0.15 and 0.9 < np.std(z) < 1.1, f"part {index}: z {np.mean(z)}, {np.std(z)}"
        assert ks_distance(z, normal_cdf) < ks_bound(len(z)), f"part {index}: noise is not N(0, 1)"
        best = max(fits, key=lambda path: fits[path][1])
        assert best == expected["policy"], f"part {index} is best explained by {best}, not {expected['policy']}"


def test_part_steps_follow_the_training_steps(dataset):
    """Each part holds round(steps * share) steps plus whole-episode overshoot: a new episode starts only while
    the part holds fewer than its budget, so without its NUM_ENVS longest episodes it is under the budget."""
    total = sum(len(ep.rewards) for part in dataset for _, ep in part)
    assert total >= STEPS
    for index, (expected, part) in enumerate(zip(expected_parts(), dataset, strict=True)):
        budget = max(1, round(STEPS * expected["share"]))
        lengths = sorted(len(ep.rewards) for _, ep in part)
        assert budget <= sum(lengths), f"part {index}: {sum(lengths)} steps for a share of {budget}"
        assert sum(lengths[:-NUM_ENVS]) < budget, f"part {index}: {sum(lengths)} steps overshoot {budget}"
        assert sum(lengths) < budget + NUM_ENVS * max(lengths)


def test_seeds_are_per_part_and_episodes_replay_alone(dataset):
    """Reset seeds: part k's episodes, in start order, take the stream episode_seeds(seed, kind code, k); all
    of them differ, and so do the parts' policy seeds. Each episode replays alone from its stored seed."""
    code = KINDS.index("medium-replay")
    reset_seeds = [int(meta["seed"]) for part in dataset for meta, _ in part]
    assert len(set(reset_seeds)) == len(reset_seeds)
    policy_seeds = []
    for index, part in enumerate(dataset):
        stream = episode_seeds(SEED, code, index)
        assert [int(meta["seed"]) for meta, _ in part] == [next(stream) for _ in part], f"part {index}"
        seeds = {int(meta["policy_seed"]) for meta, _ in part}
        assert seeds == {int(np.random.default_rng((SEED, code, index)).integers(2**31 - 1))}
        policy_seeds += seeds
    assert len(set(policy_seeds)) == len(dataset)
    env = gym.make(ENV_ID)
    for meta, ep in (item for part in dataset for item in part):
        obs, _ = env.reset(seed=int(meta["seed"]))
        np.testing.assert_array_equal(obs, ep.observations[0])
        for t, action in enumerate(ep.actions):
            obs, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_array_equal(obs, ep.observations[t + 1])
            assert (reward, terminated, truncated) == (ep.rewards[t], ep.terminations[t], ep.truncations[t])
        assert terminated or truncated
    env.close()
