"""The mask: resolution from layouts, offline/online equality, and bad configuration."""

import gymnasium as gym
import numpy as np
import pytest
from conftest import BASE_TASKS, rollout, stack

import pomdp_envs
from pomdp_envs import PRESETS, ObservationMask
from pomdp_envs.tasks import MUJOCO

OFFLINE_CHECKED_MASKS = [*PRESETS, "random:2", "keep:0-1", "drop:0"]


@pytest.mark.parametrize("task", BASE_TASKS)
def test_offline_mask_equals_the_masked_env_on_real_rollouts(task, make):
    """Record full states from the F env, mask them as a dataset would, compare bytes."""
    n_steps = 60
    full = stack(rollout(make(pomdp_envs.env_id(task, "F")), seed=7, n_steps=n_steps))
    for spec in OFFLINE_CHECKED_MASKS:
        env = make(pomdp_envs.env_id(task), mask=spec)
        mask = env.get_wrapper_attr("observation_mask")
        online = stack(rollout(env, seed=7, n_steps=n_steps))
        offline = mask.apply(full)
        if isinstance(online, dict):
            assert online.keys() == offline.keys()
            for key in online:
                assert online[key].dtype == offline[key].dtype
                assert online[key].tobytes() == offline[key].tobytes(), (spec, key)
        else:
            assert online.dtype == offline.dtype
            assert online.tobytes() == offline.tobytes(), spec


@pytest.mark.parametrize("task", ["Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid", "Swimmer"])
def test_d2_drops_exactly_the_root_linear_velocities(task):
    """Set one root translational velocity at a time in the simulator and find it in the observation."""
    env, layout = pomdp_envs.make_base_env(task)
    try:
        env.reset(seed=0)
        model, data = env.model, env.data
        dropped = ObservationMask.resolve("D2", layout).dropped
        assert len(dropped) == 2
        for dof, obs_index in enumerate(dropped):
            joint = model.dof_jntid[dof]
            assert model.jnt_type[joint] in (0, 2)  # free or slide: a translation of the root
            assert model.jnt_bodyid[joint] == model.body_rootid[model.jnt_bodyid[joint]]
            qvel = np.zeros(model.nv)
            qvel[dof] = 0.5
            env.set_state(data.qpos.copy(), qvel)
            observation = env._get_obs()
            assert observation[obs_index] == pytest.approx(0.5)
            assert np.count_nonzero(np.isclose(observation[list(layout.velocity)], 0.5)) == 1
    finally:
        env.close()


@pytest.mark.parametrize("task", [t for t, b in pomdp_envs.BASE_TASKS.items() if b.family == MUJOCO])
def test_position_and_velocity_presets_partition_the_joint_state(task):
    _, layout = pomdp_envs.make_base_env(task)
    p = set(ObservationMask.resolve("P", layout).kept)
    v = set(ObservationMask.resolve("V", layout).kept)
    assert p and v and not p & v


def test_mask_forms_resolve_as_documented():
    _, layout = pomdp_envs.make_base_env("Hopper")
    assert ObservationMask.resolve("keep:0-2,7", layout).kept == (0, 1, 2, 7)
    assert ObservationMask.resolve("drop:qvel", layout).kept == layout.position
    assert ObservationMask.resolve("keep:qvel", layout).kept == layout.velocity
    a = ObservationMask.resolve("random:4", layout, seed=3)
    assert len(a.dropped) == 4
    assert a == ObservationMask.resolve("random:4", layout, seed=3)
    others = {ObservationMask.resolve("random:4", layout, seed=s).dropped for s in range(10)}
    assert len(others) > 1


def test_random_mask_is_fixed_by_mask_seed_through_gym_make(make):
    masks = [make("pomdp_envs/Hopper-v0", mask="random:3", mask_seed=s).get_wrapper_attr("observation_mask")
             for s in (5, 5, 6)]
    assert masks[0] == masks[1]
    assert masks[0].dropped != masks[2].dropped


def test_mask_round_trips_through_json_dict():
    mask = pomdp_envs.get_mask("pomdp_envs/AntMaze_UMaze-D2-v0")
    assert ObservationMask.from_dict(mask.to_dict()) == mask
    assert mask.key == "observation"


def test_apply_rejects_states_of_the_wrong_size():
    mask = pomdp_envs.get_mask("pomdp_envs/Hopper-D2-v0")
    with pytest.raises(ValueError, match="11 dims"):
        mask.apply(np.zeros((4, 17)))
    with pytest.raises(ValueError, match="dict observation with key 'observation'"):
        pomdp_envs.get_mask("pomdp_envs/PointMaze_UMaze-D2-v0").apply(np.zeros(4))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mask": "D3"}, r"unknown mask 'D3'.*F, P, V, D2"),
        ({"mask": "keep:0,11"}, r"out of range: valid indices are 0\.\.10"),
        ({"mask": "keep:height"}, r"groups are \['qpos', 'qvel'\]"),
        ({"mask": "drop:0-10"}, r"keeps no dims"),
        ({"mask": "random:11"}, r"0 <= K < 11"),
        ({"flicker_prob": 1.5}, r"flicker_prob must be a probability in \[0, 1\]"),
        ({"dropout_prob": -0.1}, r"dropout_prob must be a probability in \[0, 1\]"),
        ({"dropout_prob": float("nan")}, r"dropout_prob must be a probability"),
        ({"noise_std": -1.0}, r"noise_std must be a finite number >= 0"),
        ({"task": "Hopperr"}, r"unknown base task 'Hopperr'.*'Hopper'"),
    ],
)
def test_bad_configuration_fails_at_make_time(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("pomdp_envs/Hopper-v0", **kwargs)
