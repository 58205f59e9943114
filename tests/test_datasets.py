"""Dataset collection (offline_data.collect / rollout / minari_write) and masked loading (offline_data.loading)."""

import itertools
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

import pomdp_envs
from conftest import HOPPER_FULL_DIM
from offline_data import minari_write
from offline_data.checkpoints import dataset_version, shipped_manifest
from offline_data.collect import (
    ActorPolicy,
    collect_kind,
    dataset_id,
    medium_replay_segments,
    segments,
    source_env_id,
)
from offline_data.loading import load_masked
from offline_data.minari_write import PARTIAL_DIR, write_dataset
from offline_data.references import D4RL_REF_SCORES, reference_scores
from offline_data.rollout import RandomPolicy, collect_episodes, episode_seeds, make_vector_env

TASK = "Hopper"
ENV_ID = source_env_id(TASK)
MASKED_ID = pomdp_envs.env_id(TASK, "D2")
# Tests never read ~/.minari: the hosted-dataset test runs only on a root given explicitly.
HOSTED_ROOT = os.environ.get("FUTUREDD_TEST_HOSTED_MINARI_ROOT", "")
LIMIT = 80  # the time limit of the test datasets (a truncation, as Hopper's 1000)
needs_checkpoint = pytest.mark.skipif(TASK not in shipped_manifest(), reason="no shipped Hopper checkpoint")


@pytest.fixture
def root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    """A tiny medium dataset: 2 sub-envs and a short time limit, so that both are reset into new episodes
    whatever the shipped checkpoint's skill."""
    with pytest.MonkeyPatch.context() as mp:
        tmp = tmp_path_factory.mktemp("minari")
        mp.setenv("MINARI_DATASETS_PATH", str(tmp))
        episodes = collect_kind(TASK, "medium", steps=240, num_envs=2, seed=3, progress=False,
                                max_episode_steps=LIMIT)
        write_dataset(dataset_id(TASK, "medium"), episodes, ENV_ID, ref_scores=reference_scores(TASK))
        yield episodes, minari.load_dataset(dataset_id(TASK, "medium"))


def stored_seeds(dataset):
    return [int(m["seed"]) for m in dataset.storage.get_episode_metadata(range(dataset.total_episodes))]


def replay(env_id, seed, actions):
    """Observations, rewards, terminations, truncations of ``actions`` played from ``reset(seed)``."""
    env = gym.make(env_id, max_episode_steps=LIMIT)
    obs, _ = env.reset(seed=seed)
    out = [[obs], [], [], []]
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        for part, value in zip(out, (obs, reward, terminated, truncated), strict=True):
            part.append(value)
    env.close()
    return tuple(np.array(part) for part in out)


def buffers_from_env(n_episodes, seed=0, poison=False):
    """EpisodeBuffers built the way a Minari user would, without our collector."""
    env = gym.make(ENV_ID)
    env.action_space.seed(seed)
    buffers = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(("observations", "actions", "rewards", "terminations", "truncations"),
                                  (obs, action, reward, terminated, truncated), strict=True):
                ep[key].append(value)
            done = terminated or truncated
        if poison and i == 1:
            ep["rewards"][0] = float("nan")
        buffers.append(EpisodeBuffer(id=i, observations=np.array(ep["observations"]),
                                     actions=np.array(ep["actions"]), rewards=ep["rewards"],
                                     terminations=ep["terminations"], truncations=ep["truncations"]))
    env.close()
    return buffers


def minari_create(name, buffers):
    """Minari's own API, with no reference scores (as most hosted datasets)."""
    minari.create_dataset_from_buffers(name, buffer=buffers, env=ENV_ID, eval_env=ENV_ID, data_format="hdf5",
                                       algorithm_name="random", author="test", author_email="-",
                                       code_permalink="-", description="-")


@needs_checkpoint
def test_collected_dataset_loads_with_minari(medium):
    episodes, dataset = medium
    assert dataset.total_episodes == len(episodes) > 2  # more episodes than sub-envs: resets happened
    assert dataset.total_steps == sum(ep.steps for ep in episodes) >= 240
    assert dataset.spec.env_spec.id == ENV_ID
    assert dataset.recover_environment().spec.id == ENV_ID
    for ep, stored in zip(episodes, dataset.iterate_episodes(), strict=True):
        assert stored.observations.shape == (len(stored.rewards) + 1, HOPPER_FULL_DIM)
        np.testing.assert_array_equal(stored.observations, ep.observations)
        np.testing.assert_array_equal(stored.actions, ep.actions)


@needs_checkpoint
def test_normalized_score_uses_d4rl_constants(medium):
    _, dataset = medium
    low, high = D4RL_REF_SCORES[TASK]
    returns = np.array([low, high, low + 0.25 * (high - low)])
    np.testing.assert_allclose(minari.get_normalized_score(dataset, returns), [0.0, 1.0, 0.25], rtol=1e-6)
    masked = load_masked(dataset)
    np.testing.assert_allclose(masked.normalized_scores(returns), [0.0, 100.0, 25.0], rtol=1e-6)


@pytest.mark.parametrize("task", ["Swimmer", "Ant27", "cheetah-run"])
def test_a_task_without_d4rl_scores_or_with_extra_kwargs_is_refused_before_any_training(task):
    from offline_data.behavior import make_sac

    with pytest.raises(ValueError, match=rf"for {', '.join(sorted(D4RL_REF_SCORES))} only.*not '{task}'"):
        make_sac(task, seed=0)


@needs_checkpoint
def test_episodes_match_seeded_rerollout(medium):
    """Stored actions replayed from the stored seed give the stored data exactly, and
    the policy rerun closed-loop on one env gives the same actions and returns."""
    episodes, dataset = medium
    segment = segments(TASK, "medium")[0]
    env = gym.make(ENV_ID, max_episode_steps=LIMIT)
    policy = ActorPolicy(segment.checkpoint, env.observation_space, env.action_space, deterministic=True)
    seeds = stored_seeds(dataset)
    assert len(set(seeds)) == len(seeds)
    for seed, ep in zip(seeds, dataset.iterate_episodes(), strict=True):
        obs, rewards, terms, truncs = replay(ENV_ID, seed, ep.actions)
        np.testing.assert_array_equal(obs, ep.observations)
        np.testing.assert_array_equal(rewards, ep.rewards)
        np.testing.assert_array_equal(terms, ep.terminations)
        np.testing.assert_array_equal(truncs, ep.truncations)
        if len(ep.rewards) == LIMIT:
            assert truncs[-1]  # the time limit is a truncation
        else:
            assert terms[-1] and not truncs[-1]
        assert not (terms[:-1] | truncs[:-1]).any()  # nothing crosses an episode end
        np.testing.assert_allclose(policy(ep.observations[:-1]), ep.actions, atol=1e-5)
        o, _ = env.reset(seed=seed)
        ret, done = 0.0, False
        while not done:
            o, r, te, tr, _ = env.step(policy(o[None])[0])
            ret, done = ret + r, te or tr
        assert ret == pytest.approx(float(np.sum(ep.rewards)), rel=1e-3)


@needs_checkpoint
def test_masked_loading_equals_masked_env(medium):
    _, dataset = medium
    mask = pomdp_envs.get_mask(MASKED_ID)
    data = load_masked(dataset_id(TASK, "medium"), MASKED_ID)
    assert data.observations.shape == (dataset.total_steps, len(mask.kept)) and len(mask.kept) < HOPPER_FULL_DIM
    assert data.episode_starts[0] == 0 and data.episode_ends[-1] == data.num_steps
    np.testing.assert_array_equal(data.episode_starts[1:], data.episode_ends[:-1])
    for i, (seed, ep) in enumerate(zip(stored_seeds(dataset), dataset.iterate_episodes(), strict=True)):
        env_obs, rewards, _, _ = replay(MASKED_ID, seed, ep.actions)
        np.testing.assert_array_equal(data.episode_observations(i), env_obs)
        s, e = data.episode_starts[i], data.episode_ends[i]
        np.testing.assert_array_equal(data.rewards[s:e], rewards)
        np.testing.assert_array_equal(data.next_observations()[s:e], env_obs[1:])
    assert (data.ref_min_score, data.ref_max_score) == reference_scores(TASK)


def test_timeouts_are_truncations_and_budget_holds():
    envs = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="sync", max_episode_steps=6,
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED})
    reported = []  # a worker's progress, as a function: it counts to the budget, never past it
    episodes = collect_episodes(envs, RandomPolicy(envs.single_action_space, 0), 40, episode_seeds(0),
                                reported.append)
    envs.close()
    total = sum(ep.steps for ep in episodes)
    assert 40 <= total < 40 + 6  # less than one full-length episode over, whatever the number of sub-envs
    assert total > 40 and sum(reported) == 40
    timed_out = [ep for ep in episodes if ep.truncations[-1]]
    assert len(timed_out) >= 3 and all(ep.steps == 6 and not ep.terminations.any() for ep in timed_out)
    for ep in episodes:
        assert ep.observations.shape == (ep.steps + 1, HOPPER_FULL_DIM) and ep.steps <= 6
        assert ep.terminations[-1] or ep.truncations[-1]
        assert not ep.terminations[:-1].any() and not ep.truncations[:-1].any()


@pytest.mark.parametrize("num_envs", [1, 4, 16])
def test_fixed_length_episodes_fill_exactly_a_budget_of_whole_episodes(num_envs):
    """Episodes that all run to the time limit (as HalfCheetah's do) fill a budget of whole episodes exactly: no more
    episodes start than the steps left can hold, so 16 sub-envs do not start 16 of them on a 10-episode budget."""
    envs = make_vector_env("Pendulum-v1", num_envs, max_episode_steps=20)
    episodes = collect_episodes(envs, RandomPolicy(envs.single_action_space, 0), 200, episode_seeds(0), False)
    envs.close()
    assert [ep.steps for ep in episodes] == [20] * 10
    assert [ep.seed for ep in episodes] == list(itertools.islice(episode_seeds(0), 10))  # the stream, in order
    envs = make_vector_env("Pendulum-v1", num_envs, max_episode_steps=20)
    assert sum(ep.steps for ep in collect_episodes(envs, RandomPolicy(envs.single_action_space, 0), 210,
                                                   episode_seeds(0), False)) == 220
    envs.close()


@needs_checkpoint
def test_medium_expert_is_medium_then_expert():
    both = collect_kind(TASK, "medium-expert", steps=120, num_envs=2, progress=False, max_episode_steps=40)
    parts = [collect_kind(TASK, k, steps=60, num_envs=2, progress=False, max_episode_steps=40)
             for k in ("medium", "expert")]
    assert len(both) == len(parts[0]) + len(parts[1])
    for a, b in zip(both, parts[0] + parts[1], strict=True):
        assert a.seed == b.seed
        np.testing.assert_array_equal(a.observations, b.observations)


def test_async_vector_env_gives_the_same_episodes():
    sync, asyn = (collect_kind(TASK, "random", steps=60, num_envs=2, mode=m, progress=False) for m in ("sync", "async"))
    assert len(sync) == len(asyn) > 2
    for a, b in zip(sync, asyn, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)


def test_medium_replay_shares_follow_training_steps():
    records = [{"steps": s, "file": f"Hopper/step_{s}.safetensors"} for s in (40_000, 20_000, 60_000)]
    parts = medium_replay_segments(records, warmup=10_000)
    assert [p.checkpoint is None for p in parts] == [True, False, False, False]
    assert [p.name for p in parts[1:]] == ["step_20000", "step_40000", "step_60000"]
    np.testing.assert_allclose([p.share for p in parts], [1 / 6, 1 / 6, 2 / 6, 2 / 6])
    assert not any(p.deterministic for p in parts)


@needs_checkpoint
def test_actor_policy_matches_sb3_and_samples_reproducibly():
    env = gym.make(ENV_ID)
    segment = segments(TASK, "medium")[0]
    obs = np.stack([env.reset(seed=i)[0] for i in range(5)])
    det = ActorPolicy(segment.checkpoint, env.observation_space, env.action_space, deterministic=True)
    import torch

    with torch.no_grad():
        sb3 = det.actor(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).numpy()
    np.testing.assert_allclose(det(obs), sb3, atol=1e-6)  # Hopper's bounds are [-1, 1]
    a = ActorPolicy(segment.checkpoint, env.observation_space, env.action_space, deterministic=False, seed=1)
    b = ActorPolicy(segment.checkpoint, env.observation_space, env.action_space, deterministic=False, seed=1)
    sample = a(obs)
    np.testing.assert_array_equal(sample, b(obs))
    assert np.abs(sample - det(obs)).max() > 1e-3 and np.all(np.abs(sample) <= 1)


def test_existing_id_needs_force(root):
    episodes = collect_kind(TASK, "random", steps=30, num_envs=2, progress=False)
    name = dataset_id(TASK, "random")
    write_dataset(name, episodes, ENV_ID, ref_scores=reference_scores(TASK))
    with pytest.raises(FileExistsError, match="force"):
        write_dataset(name, episodes, ENV_ID, ref_scores=reference_scores(TASK))
    write_dataset(name, episodes[:2], ENV_ID, ref_scores=reference_scores(TASK), force=True)
    assert minari.load_dataset(name).total_episodes == 2
    assert list(minari.list_local_datasets()) == [name]


def test_interrupted_write_leaves_no_dataset(root, monkeypatch):
    episodes = collect_kind(TASK, "random", steps=30, num_envs=2, progress=False)
    name = dataset_id(TASK, "random")

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(minari_write, "_replace_dir", interrupt)  # all data written, not yet renamed
    with pytest.raises(KeyboardInterrupt):
        write_dataset(name, episodes, ENV_ID, ref_scores=reference_scores(TASK))
    with pytest.raises(FileNotFoundError):
        minari.load_dataset(name)
    assert not (root / PARTIAL_DIR).exists()  # no empty folder left behind either
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    write_dataset(name, episodes, ENV_ID, ref_scores=reference_scores(TASK))
    assert minari.load_dataset(name).total_episodes == len(episodes)


def test_killed_write_leaves_no_dataset_and_rerun_works(root):
    """kill -9 once the hdf5 file is complete but before the rename: no cleanup code runs."""
    script = textwrap.dedent(f"""
        import os, signal
        from offline_data import minari_write
        from offline_data.collect import collect_kind
        def die(*args, **kwargs):
            os.kill(os.getpid(), signal.SIGKILL)
        minari_write._replace_dir = die
        episodes = collect_kind("{TASK}", "random", steps=30, num_envs=2, progress=False)
        minari_write.write_dataset("{dataset_id(TASK, 'random')}", episodes, "{ENV_ID}", ref_scores=(0.0, 1.0))
    """)
    env = {**os.environ, "MINARI_DATASETS_PATH": str(root)}
    proc = subprocess.run([sys.executable, "-c", script], env=env, cwd=Path(__file__).parents[1],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    stale = list((root / PARTIAL_DIR).iterdir())
    assert len(stale) == 1 and list(stale[0].rglob("main_data.hdf5"))  # the data was written...
    name = dataset_id(TASK, "random")
    with pytest.raises(FileNotFoundError):  # ...but nothing loads as complete
        minari.load_dataset(name)
    assert name not in minari.list_local_datasets()
    episodes = collect_kind(TASK, "random", steps=30, num_envs=2, progress=False)
    write_dataset(name, episodes, ENV_ID, ref_scores=reference_scores(TASK))
    assert minari.load_dataset(name).total_steps == sum(ep.steps for ep in episodes)
    assert not (root / PARTIAL_DIR).exists()  # the dead run's leftovers are gone, and the folder


def test_a_truncated_dataset_file_is_an_error_naming_the_dataset_and_the_file(root):
    """A copy or download cut off: h5py's own error names neither."""
    name = dataset_id(TASK, "random")
    write_dataset(name, collect_kind(TASK, "random", steps=30, num_envs=2, progress=False), ENV_ID,
                  ref_scores=reference_scores(TASK))
    file = root / name / "data" / "main_data.hdf5"
    data = file.read_bytes()
    for size in (0, len(data) // 2):
        file.write_bytes(data[:size])
        with pytest.raises(ValueError, match="truncated or corrupt") as caught:
            load_masked(name)
        assert repr(name) in str(caught.value) and str(file) in str(caught.value)


def test_minari_built_dataset_loads_through_load_masked(root):
    name = "mujoco/hopper/medium-v0"  # the hosted id, built here with Minari's own API
    buffers = buffers_from_env(3)
    minari_create(name, buffers)
    mask = pomdp_envs.get_mask(MASKED_ID)
    data = load_masked(name, mask)
    expected = np.concatenate([mask.apply(b.observations[:-1]) for b in buffers])
    np.testing.assert_array_equal(data.observations, expected)
    np.testing.assert_array_equal(data.final_observations, np.stack([mask.apply(b.observations[-1]) for b in buffers]))
    np.testing.assert_array_equal(data.actions, np.concatenate([b.actions for b in buffers]))
    np.testing.assert_array_equal(data.rewards, np.concatenate([b.rewards for b in buffers]))
    np.testing.assert_array_equal(data.terminations, np.concatenate([b.terminations for b in buffers]))
    np.testing.assert_array_equal(data.episode_ends, np.cumsum([len(b.rewards) for b in buffers]))
    assert data.ref_min_score is None and data.ref_max_score is None
    with pytest.raises(ValueError, match="no reference scores"):
        data.normalized_scores([1.0])
    full = load_masked(minari.load_dataset(name))
    assert full.observations.shape[1] == HOPPER_FULL_DIM and full.mask is None


def test_load_masked_rejects_bad_input(root):
    minari_create("test/hopper/nan-v0", buffers_from_env(2, poison=True))
    with pytest.raises(ValueError, match=r"'test/hopper/nan-v0' episode 1 has NaN.*rewards"):
        load_masked("test/hopper/nan-v0")
    walker_mask = pomdp_envs.get_mask(pomdp_envs.env_id("Walker2d", "D2"))
    with pytest.raises(ValueError, match=rf"{walker_mask.size}-dim.*'test/hopper/nan-v0' has {HOPPER_FULL_DIM}-dim"):
        load_masked("test/hopper/nan-v0", walker_mask)
    with pytest.raises(ValueError, match="ObservationMask"):
        load_masked("test/hopper/nan-v0", 3)
    with pytest.raises(FileNotFoundError, match=r"pomdp/ datasets are not hosted: collect it with "
                                                r"scripts/collect_datasets.py"):
        load_masked("pomdp/hopper/nothing-v0")
    with pytest.raises(FileNotFoundError,
                       match=r"download it first, minari.download_dataset\('mujoco/hopper/nothing-v0'\)"):
        load_masked("mujoco/hopper/nothing-v0")


@pytest.mark.skipif(not HOSTED_ROOT or not (Path(HOSTED_ROOT) / "mujoco/hopper/medium-v0/data").exists(),
                    reason="set FUTUREDD_TEST_HOSTED_MINARI_ROOT to a root holding mujoco/hopper/medium-v0")
def test_hosted_hopper_medium_loads_masked(monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", HOSTED_ROOT)
    data = load_masked("mujoco/hopper/medium-v0", MASKED_ID)
    assert data.observations.shape[1] == len(pomdp_envs.get_mask(MASKED_ID).kept)
    assert data.num_steps >= 100_000 and data.truncations.any()


def test_worker_processes_give_reproducible_distinct_episodes():
    first = collect_kind(TASK, "medium", steps=160, num_envs=4, seed=2, progress=False, max_episode_steps=40,
                         workers=2)
    again = collect_kind(TASK, "medium", steps=160, num_envs=4, seed=2, progress=False, max_episode_steps=40,
                         workers=2)
    assert [e.seed for e in first] == [e.seed for e in again]
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(first, again, strict=True))
    assert len({e.seed for e in first}) == len(first)  # the parts draw from different seed streams
    assert sum(e.steps for e in first) >= 160
    replayed = replay(ENV_ID, first[-1].seed, first[-1].actions)  # an episode of the second process replays alone
    np.testing.assert_allclose(replayed[1], first[-1].rewards)


def test_collect_script_builds_several_tasks_and_checks_every_id_first(tmp_path, capsys):
    import runpy

    main = runpy.run_path(str(Path(__file__).parents[1] / "scripts" / "collect_datasets.py"))["main"]
    args = ["--kinds", "random", "medium", "--steps", "40", "--num-envs", "2", "--root", str(tmp_path),
            "--no-progress"]
    main(["--tasks", "Hopper", *args])
    printed = capsys.readouterr().out
    assert dataset_id("Hopper", "medium", dataset_version("Hopper")) in printed and "MB" in printed
    with pytest.raises(SystemExit) as stop:  # Hopper's ids exist: nothing is collected, Walker2d's included
        main(["--tasks", "Walker2d", "Hopper", *args])
    hopper = dataset_id("Hopper", "random", dataset_version("Hopper"))
    assert stop.value.code == 2 and f"error: dataset {hopper!r} already exists" in capsys.readouterr().err
    assert not (tmp_path / "pomdp" / "walker2d").exists()
    main(["--tasks", "Walker2d", "Hopper", *args, "--force"])
    with minari_write.minari_root(tmp_path):
        for task in ("Hopper", "Walker2d"):
            assert minari.load_dataset(dataset_id(task, "medium", dataset_version(task))).total_steps >= 40
