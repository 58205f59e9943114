"""A mask of the same size that keeps other dims is refused: by FutureDD.load and the baselines' load with
``env=``, and by ``learn`` on data masked otherwise. The error names both masks."""

import re

import gymnasium as gym
import pytest

from baselines import TD3BC, OnlineSAC
from conftest import HOPPER_D2_DIM
from futuredd_agent import FutureDD
from offline_data.loading import load_masked
from offline_data.minari_write import minari_root
from pomdp_envs import get_mask

D2 = "pomdp_envs/Hopper-D2-v0"
#: Hopper without its first two dims: as many dims as D2, other dims.
OTHER = {"id": "pomdp_envs/Hopper-v0", "mask": "drop:0,1"}
#: Hopper's D2, written as the dims it drops: another spec of the same mask.
D2_AS_DROP = "drop:" + ",".join(map(str, get_mask(D2).dropped))


def _env(spec):
    return gym.make(spec["id"], mask=spec["mask"]) if isinstance(spec, dict) else gym.make(spec)


def _mask(spec):
    return get_mask(spec["id"], mask=spec["mask"]) if isinstance(spec, dict) else get_mask(spec)


class _NoMaskEnv(gym.Env):
    """An env with Hopper-D2's spaces that exposes no observation_mask: only the shapes can be checked."""

    def __init__(self, like: gym.Env):
        self.observation_space, self.action_space = like.observation_space, like.action_space


def _masked(tiny_hopper, spec):
    """The tiny Hopper dataset, masked as ``spec`` masks it."""
    data, _, root = tiny_hopper
    with minari_root(root):
        return load_masked(data.dataset_id, _mask(spec))


@pytest.fixture(scope="module")
def spaces():
    env = gym.make(D2)
    yield env.observation_space, env.action_space
    env.close()


@pytest.fixture(scope="module")
def saved_futuredd(spaces, tmp_path_factory):
    path = tmp_path_factory.mktemp("agents") / "futuredd"
    FutureDD(*spaces, config="cpu", mask=get_mask(D2), seed=0).save(path)
    return path


def test_futuredd_load_refuses_an_env_of_the_same_size_masked_otherwise(saved_futuredd):
    env = _env(OTHER)
    assert env.observation_space.shape == (HOPPER_D2_DIM,)
    with pytest.raises(ValueError, match=re.escape(f"the env is masked {_mask(OTHER).describe()}") + ", but .* "
                       + re.escape(f"masked {get_mask(D2).describe()}")):
        FutureDD.load(saved_futuredd, env=env)


def test_futuredd_load_accepts_the_same_dims_under_another_spec_and_an_env_without_a_mask(saved_futuredd):
    FutureDD.load(saved_futuredd, env=_env({"id": "pomdp_envs/Hopper-v0", "mask": D2_AS_DROP}))
    FutureDD.load(saved_futuredd, env=_NoMaskEnv(_env(D2)))  # shapes only


def test_futuredd_load_refuses_another_task_with_the_same_spaces_and_mask(spaces, tmp_path):
    """Walker2d and HalfCheetah: 17 dims, 6 actions in [-1, 1], D2 drops 8 and 9 of both."""
    walker = gym.make("pomdp_envs/Walker2d-D2-v0")
    FutureDD(walker.observation_space, walker.action_space, config="cpu",
             mask=get_mask("pomdp_envs/Walker2d-D2-v0")).save(tmp_path / "walker")
    with pytest.raises(ValueError, match="'D2' of HalfCheetah .* 'D2' of Walker2d"):
        FutureDD.load(tmp_path / "walker", env=gym.make("pomdp_envs/HalfCheetah-D2-v0"))


def test_futuredd_learn_refuses_data_masked_otherwise(spaces, tiny_hopper, hopper_random_episodes):
    agent = FutureDD(*spaces, config="cpu", mask=get_mask(D2), seed=0)
    with pytest.raises(ValueError, match="the dataset is masked 'drop:0,1' of Hopper .* masked 'D2' of Hopper"):
        agent.learn(_masked(tiny_hopper, OTHER), total_steps=1, progress_bar=False)
    with pytest.raises(ValueError, match="the dataset is masked 'drop:0,1'"):  # full-state data, another mask
        agent.learn(hopper_random_episodes[:4], total_steps=1, progress_bar=False, mask=_mask(OTHER))
    agent.learn(_masked(tiny_hopper, {"id": "pomdp_envs/Hopper-v0", "mask": D2_AS_DROP}), total_steps=1,
                progress_bar=False)


def test_baseline_learn_and_load_refuse_another_mask(spaces, tiny_hopper, tmp_path):
    with pytest.raises(ValueError, match="the dataset is masked 'drop:0,1' of Hopper .* masked 'D2' of Hopper"):
        TD3BC(*spaces, mask=get_mask(D2)).learn(_masked(tiny_hopper, OTHER), 1, progress_bar=False)
    model = TD3BC(*spaces, batch_size=16).learn(tiny_hopper[0], 1, progress_bar=False)  # masked with D2
    assert model.mask.matches(get_mask(D2))  # taken from the data
    model.save(tmp_path / "td3bc")
    with pytest.raises(ValueError, match="the env is masked 'drop:0,1' of Hopper .* masked 'D2' of Hopper"):
        TD3BC.load(tmp_path / "td3bc", env=_env(OTHER))
    assert TD3BC.load(tmp_path / "td3bc", env=_env(D2)).mask == get_mask(D2)
    TD3BC.load(tmp_path / "td3bc", env=_NoMaskEnv(_env(D2)))


def test_online_sac_load_refuses_an_env_masked_otherwise(tmp_path):
    OnlineSAC(D2, seed=0).save(tmp_path / "sac")
    with pytest.raises(ValueError, match="the env is masked 'drop:0,1' of Hopper .* masked 'D2' of Hopper"):
        OnlineSAC.load(tmp_path / "sac", env=_env(OTHER))
    OnlineSAC.load(tmp_path / "sac", env=_env(D2))
