"""How an agent is built: from its spaces or a dataset, with a mask given as an ObservationMask or a pomdp_envs id
(or learned from the data), and through the fixed-variant classes, whose load reads as SB3's ``TD3.load``."""

import gymnasium as gym
import minari
import pytest
import torch
from agent_job import TINY, tiny_episodes

import pomdp_envs  # noqa: F401  (registers the ids)
from baselines import TD3BC, OfflineSAC
from conftest import HOPPER_D2_DIM, HOPPER_FULL_DIM
from futuredd_agent import DecisionDiffuser, FutureDD, FutureDDWithoutReturn
from pomdp_envs import as_mask, get_mask

D2 = "pomdp_envs/Hopper-D2-v0"
#: Hopper without its first two dims: as many dims as D2, other ones.
OTHER = {"id": "pomdp_envs/Hopper-v0", "mask": "drop:0,1"}


@pytest.fixture
def hopper_dataset(tiny_hopper, monkeypatch):
    """The tiny full-state Hopper dataset, as a MinariDataset."""
    masked, _, root = tiny_hopper
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(masked.dataset_id)


def test_from_dataset_takes_a_pomdp_envs_id_as_the_mask_and_refuses_one_of_another_size(hopper_dataset):
    agent = FutureDD.from_dataset(hopper_dataset, mask=D2, config="cpu", **TINY)
    assert agent.mask == get_mask(D2) and agent.observation_space.shape == (len(get_mask(D2).kept),)
    assert agent.observation_space == gym.make(D2).observation_space
    walker = "pomdp_envs/Walker2d-D2-v0"
    with pytest.raises(ValueError, match=rf"mask 'D2' of Walker2d .* is for {get_mask(walker).size}-dim "
                                         rf"observations, but dataset .* has observation space"):
        FutureDD.from_dataset(hopper_dataset, mask=walker, config="cpu", **TINY)
    for not_an_id in ("D2", "pomdp/hopper/medium-v1"):  # a preset alone, a dataset's id
        with pytest.raises(ValueError, match=f"mask '{not_an_id}' is not a pomdp_envs id: pass an id whose mask"):
            FutureDD.from_dataset(hopper_dataset, mask=not_an_id, config="cpu", **TINY)


def test_a_mask_given_as_an_id_is_resolved_and_one_of_another_size_refused():
    env = gym.make(D2)
    agent = FutureDD(env.observation_space, env.action_space, mask=D2, **TINY)
    assert agent.mask == get_mask(D2)
    sizes = f"mask keeps {HOPPER_FULL_DIM} dims but observation_space has {HOPPER_D2_DIM}"
    with pytest.raises(ValueError, match=sizes):
        FutureDD(env.observation_space, env.action_space, mask="pomdp_envs/Hopper-F-v0", **TINY)
    with pytest.raises(ValueError, match="mask must be an ObservationMask, a pomdp_envs env id or None; got int"):
        as_mask(2)


def test_an_agent_built_from_spaces_records_the_mask_its_data_was_masked_with(tmp_path):
    """Else its checkpoint has no mask, and load(env=) could not refuse an env masked otherwise."""
    env = gym.make(D2)
    agent = FutureDD(env.observation_space, env.action_space, **TINY)
    assert agent.mask is None
    agent.learn(tiny_episodes(), total_steps=1, progress_bar=False, mask=D2)
    assert agent.mask == get_mask(D2)
    agent.save(tmp_path / "agent")
    other = gym.make(OTHER["id"], mask=OTHER["mask"])
    assert other.observation_space.shape == env.observation_space.shape
    with pytest.raises(ValueError, match="masked 'D2' of Hopper"):
        FutureDD.load(tmp_path / "agent", env=other)
    failed = FutureDD(env.observation_space, env.action_space, **TINY)
    with pytest.raises(ValueError, match="is inside checkpoint_dir"):
        failed.learn(tiny_episodes(), total_steps=1, progress_bar=False, mask=D2, checkpoint_dir=tmp_path / "c",
                     log_dir=tmp_path / "c" / "log")
    assert failed.mask is None  # a learn that trained nothing records nothing
    unmasked = FutureDD(gym.make("pomdp_envs/Hopper-F-v0").observation_space, env.action_space, **TINY)
    unmasked.learn(tiny_episodes(), total_steps=1, progress_bar=False)  # full states, no mask: nothing to record
    assert unmasked.mask is None


@pytest.mark.parametrize("total_steps", [-5, 2.5, True])
def test_learn_refuses_a_step_count_that_is_no_count(total_steps):
    env = gym.make(D2)
    agent = FutureDD(env.observation_space, env.action_space, mask=D2, **TINY)
    with pytest.raises(ValueError, match="total_timesteps must be an int >= 0"):
        agent.learn(tiny_episodes(), total_steps=total_steps, progress_bar=False)
    assert agent.num_timesteps == 0


def test_learn_takes_sb3s_total_timesteps_for_its_step_count():
    env = gym.make(D2)
    agent = FutureDD(env.observation_space, env.action_space, mask=D2, **TINY)
    agent.learn(tiny_episodes(), total_timesteps=2, progress_bar=False)  # as SB3's learn is called
    assert agent.num_timesteps == 2
    with pytest.raises(TypeError, match="total_steps=3 and total_timesteps=4 name the same count"):
        agent.learn(tiny_episodes(), total_steps=3, total_timesteps=4, progress_bar=False)
    with pytest.raises(TypeError, match=r"learn needs the number of gradient steps: total_timesteps"):
        agent.learn(tiny_episodes(), progress_bar=False)
    assert agent.num_timesteps == 2


def test_a_config_that_is_no_preset_says_what_config_takes():
    env = gym.make(D2)
    with pytest.raises(TypeError, match=r"config is a preset's name .* pass overrides as keywords"):
        FutureDD(env.observation_space, env.action_space, config={"horizon": 32})
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        FutureDD(env.observation_space, env.action_space, config="gpu")


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True, None])
def test_a_seed_that_is_no_seed_is_refused_by_name(seed):
    env = gym.make(D2)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):  # not numpy's SeedSequence, frames deep
        FutureDD(env.observation_space, env.action_space, seed=seed, **TINY)


def test_the_fixed_variant_classes_build_save_and_load_as_their_variant(tmp_path):
    env = gym.make(D2)
    dd = DecisionDiffuser(env.observation_space, env.action_space, mask=D2, **TINY)
    assert isinstance(dd, FutureDD) and dd.variant == "dd" and dd.config.latent_dim == 0
    dd.learn(tiny_episodes(), total_steps=1, progress_bar=False)
    dd.save(tmp_path / "dd")
    loaded = DecisionDiffuser.load(tmp_path / "dd", env=env)
    assert type(loaded) is DecisionDiffuser and loaded.variant == "dd"
    assert FutureDD.load(tmp_path / "dd").variant == "dd"  # FutureDD loads every variant
    wor = FutureDDWithoutReturn(env.observation_space, env.action_space, mask=D2, **TINY)
    assert wor.variant == "futuredd_wor" and wor.config.prior_condition == "obs"
    with pytest.raises(ValueError, match="FutureDDWithoutReturn is FutureDD's 'futuredd_wor' variant, not 'dd'"):
        FutureDDWithoutReturn.load(tmp_path / "dd")
    with pytest.raises(ValueError, match="DecisionDiffuser is FutureDD's 'dd' variant, not 'futuredd'"):
        DecisionDiffuser(env.observation_space, env.action_space, variant="futuredd", **TINY)


def test_sb3_habits_get_errors_that_say_what_to_do_instead(tmp_path):
    env = gym.make(D2)
    with pytest.raises(TypeError, match=r"TD3BC learns offline, from data: it takes the masked observation space"):
        TD3BC("MlpPolicy", env)
    for call in (lambda: FutureDD(env), lambda: FutureDD("MlpPolicy", env), lambda: TD3BC(env),
                 lambda: OfflineSAC(env)):
        with pytest.raises(TypeError, match=r"\.from_env\(env\)"):
            call()
    TD3BC(env.observation_space, env.action_space, batch_size=16).save(tmp_path / "td3bc")
    with pytest.raises(ValueError, match=r"is not a saved FutureDD agent: it holds baseline.json \(a baseline\), "
                                         r"not agent.json; benchmarking.saved.load_model loads either"):
        FutureDD.load(tmp_path / "td3bc")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "index.json").write_text("{}")  # e.g. the export root: no model at all
    with pytest.raises(FileNotFoundError, match="missing agent.json"):
        FutureDD.load(tmp_path / "other")
    assert TD3BC(env.observation_space, env.action_space, mask=D2).mask == get_mask(D2)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a torch without CUDA")
def test_a_cuda_device_without_cuda_is_a_clear_error():
    env = gym.make(D2)
    with pytest.raises(ValueError, match=r"device 'cuda', but torch.cuda.is_available\(\) is False"):
        FutureDD(env.observation_space, env.action_space, device="cuda", **TINY)


def test_from_env_takes_the_spaces_and_the_mask_the_env_applies():
    masked, full = gym.make(D2), gym.make("pomdp_envs/Hopper-v0", mask="drop:0,1")
    for cls in (FutureDD, DecisionDiffuser, TD3BC):
        kwargs = TINY if cls is not TD3BC else {"batch_size": 16}
        agent = cls.from_env(masked, **kwargs)
        assert agent.mask == get_mask(D2) and agent.observation_space == masked.observation_space
        assert agent.action_space == masked.action_space
        assert cls.from_env(full, **kwargs).mask == full.get_wrapper_attr("observation_mask") != get_mask(D2)
    unmasked = gym.make("Hopper-v5")
    assert FutureDD.from_env(unmasked, **TINY).mask is None
    vector = FutureDD.from_env(gym.make_vec(D2, num_envs=2), **TINY)
    assert vector.mask == get_mask(D2) and vector.observation_space == masked.observation_space
    with pytest.raises(TypeError, match="expected a gymnasium env or a vector env; got str"):
        FutureDD.from_env(D2, **TINY)
    with pytest.raises(TypeError, match="from_env takes mask from the env"):
        TD3BC.from_env(masked, mask=OTHER["mask"])


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_from_env_asks_a_vector_env_for_its_mask_and_leaves_it_working(mode):
    """A get_attr that fails would shut an async vector env's workers down: the env is asked first."""
    for env_id, expected in ((D2, get_mask(D2)), ("Hopper-v5", None)):
        envs = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode)
        assert FutureDD.from_env(envs, **TINY).mask == expected
        envs.reset(seed=0)
        envs.step(envs.action_space.sample())  # still steps
        envs.close()
