"""The base tasks, and the entry point that builds a masked env from one.

Every registered id points at the string entry point
``pomdp_envs.tasks:make_pomdp_env`` so that ``EnvSpec.to_json()`` works
(Minari serializes the spec). dm_control and Gymnasium-Robotics are imported
only when one of their tasks is made.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from pomdp_envs.corruptions import ObservationCorruption
from pomdp_envs.ids import env_id
from pomdp_envs.layouts import (
    ObservationLayout,
    ant_maze_layout,
    dict_layout,
    inverted_double_pendulum_layout,
    mujoco_layout,
    point_maze_layout,
)
from pomdp_envs.masks import ObservationMask
from pomdp_envs.notices import import_without_notice, quiet_asset_deprecations
from pomdp_envs.wrappers import CorruptObservation, MaskObservation

MUJOCO, DM_CONTROL, ROBOTICS = "mujoco", "dm_control", "robotics"
EXTRAS = {MUJOCO: None, DM_CONTROL: "dm_control", ROBOTICS: "robotics"}


@dataclass(frozen=True)
class BaseTask:
    """A fully observed task that masks are applied to.

    ``source`` is the Gymnasium id (MuJoCo, Robotics) or ``domain-task``
    (dm_control). For dm_control, ``position_keys`` and ``velocity_keys`` name
    the observation keys (or split parts) that the P and V presets keep; the
    first velocity group must start with the root's linear velocities (D2).
    """

    name: str
    family: str
    source: str
    max_episode_steps: int
    source_kwargs: dict[str, Any] = field(default_factory=dict)
    position_keys: tuple[str, ...] = ()
    velocity_keys: tuple[str, ...] = ()


def _mujoco(name, source, **kwargs):
    return BaseTask(name, MUJOCO, source, 1000, kwargs)


def _dm(domain_task, position_keys, velocity_keys=("velocity",)):
    # Every suite task listed here has dm_control's default 1000-step limit;
    # tests check it against the env's own step limit.
    return BaseTask(domain_task, DM_CONTROL, domain_task, 1000, {}, position_keys, velocity_keys)


def _maze(name, max_steps):
    return BaseTask(name, ROBOTICS, f"{name}-v3" if name.startswith("Point") else f"{name}-v5", max_steps)


BASE_TASKS: dict[str, BaseTask] = {
    task.name: task
    for task in [
        _mujoco("Hopper", "Hopper-v5"),
        _mujoco("HalfCheetah", "HalfCheetah-v5"),
        _mujoco("Walker2d", "Walker2d-v5"),
        _mujoco("Ant", "Ant-v5"),
        _mujoco("Ant27", "Ant-v5", include_cfrc_ext_in_observation=False),
        _mujoco("Swimmer", "Swimmer-v5"),
        _mujoco("Humanoid", "Humanoid-v5"),
        _mujoco("InvertedPendulum", "InvertedPendulum-v5"),
        _mujoco("InvertedDoublePendulum", "InvertedDoublePendulum-v5"),
        _dm("cheetah-run", ("position",)),
        _dm("walker-walk", ("orientations", "height")),
        _dm("walker-run", ("orientations", "height")),
        _dm("hopper-stand", ("position",)),
        _dm("hopper-hop", ("position",)),
        _dm("cartpole-swingup", ("position",)),
        _dm("reacher-easy", ("position", "to_target")),
        _dm("finger-spin", ("position",)),
        _dm("ball_in_cup-catch", ("position",)),
        # egocentric_state is hinge angles, hinge velocities and actuator
        # state in one key: it is split (see _quadruped_splits).
        _dm(
            "quadruped-run",
            ("egocentric_state.hinge_qpos", "torso_upright"),
            ("torso_velocity", "egocentric_state.hinge_qvel"),
        ),
        _maze("PointMaze_UMaze", 300),
        _maze("PointMaze_Medium", 600),
        _maze("PointMaze_Large", 800),
        _maze("AntMaze_UMaze", 700),
        _maze("AntMaze_Medium", 1000),
    ]
}


def _require(family: str):
    try:
        if family == DM_CONTROL:
            import dm_control.suite  # noqa: F401
            import shimmy  # noqa: F401
        elif family == ROBOTICS:
            gym.register_envs(import_without_notice("gymnasium_robotics"))
    except ImportError as err:
        raise ImportError(
            f"{family} tasks need the '{EXTRAS[family]}' extra: pip install 'futuredd[{EXTRAS[family]}]'"
        ) from err


def _make_mujoco(task: BaseTask, render_mode):
    env = gym.make(task.source, render_mode=render_mode, disable_env_checker=True, **task.source_kwargs)
    env = env.unwrapped
    if task.source.startswith("InvertedDoublePendulum"):
        return env, inverted_double_pendulum_layout(env)
    return env, mujoco_layout(env)


def _make_dm_control(task: BaseTask, render_mode):
    from dm_control import suite
    from gymnasium.wrappers import FlattenObservation
    from shimmy import DmControlCompatibilityV0

    domain, name = task.source.split("-")
    # Built directly rather than through Shimmy's registered ids, whose
    # entry points are partials that EnvSpec.to_json() cannot serialize.
    dm_env = suite.load(domain, name)
    dict_env = DmControlCompatibilityV0(dm_env, render_mode=render_mode)
    splits = _quadruped_splits(dm_env.physics) if domain == "quadruped" else None
    layout = dict_layout(dict_env.observation_space, task.position_keys, task.velocity_keys, splits)
    return FlattenObservation(dict_env), layout


def _quadruped_splits(physics) -> dict[str, dict[str, int]]:
    """dm_control's quadruped stacks hinge qpos, hinge qvel and ``act``."""
    n_hinges = int((physics.model.jnt_type == 3).sum())  # mjJNT_HINGE
    return {
        "egocentric_state": {"hinge_qpos": n_hinges, "hinge_qvel": n_hinges, "act": int(physics.model.na)}
    }


def _make_robotics(task: BaseTask, render_mode):
    env = gym.make(task.source, render_mode=render_mode, disable_env_checker=True).unwrapped
    layout = point_maze_layout(env) if task.name.startswith("Point") else ant_maze_layout(env)
    return env, layout


_BUILDERS: dict[str, Callable] = {MUJOCO: _make_mujoco, DM_CONTROL: _make_dm_control, ROBOTICS: _make_robotics}


def base_task(name: str) -> BaseTask:
    try:
        return BASE_TASKS[name]
    except KeyError:
        raise ValueError(f"unknown base task {name!r}; valid tasks are {sorted(BASE_TASKS)}") from None


def make_base_env(name: str, render_mode: str | None = None) -> tuple[gym.Env, ObservationLayout]:
    """The fully observed env of a base task, without a time limit, and its layout."""
    task = base_task(name)
    _require(task.family)
    with quiet_asset_deprecations():
        return _BUILDERS[task.family](task, render_mode)


def make_pomdp_env(
    task: str,
    mask: str | None = None,
    mask_seed: int = 0,
    noise_std: float = 0.0,
    dropout_prob: float = 0.0,
    flicker_prob: float = 0.0,
    render_mode: str | None = None,
    preset: str | None = None,
) -> gym.Env:
    """Entry point of every ``pomdp_envs/`` id. Bad configuration raises ``ValueError`` here.

    ``mask`` is a preset, ``keep:…``, ``drop:…`` or ``random:K`` (see
    :class:`~pomdp_envs.masks.ObservationMask`; F, the full state, by default);
    ``mask_seed`` picks the dims of ``random:K`` once, so that the same mask can be
    rebuilt offline. ``preset`` is the mask a preset's id fixes (its registered
    kwargs): such an id takes no ``mask``, which would contradict its name.
    """
    if preset is not None and mask is not None:
        raise ValueError(f"{env_id(task, preset)} fixes the mask {preset}; for mask={mask!r}, make the configurable "
                         f"id {env_id(task)}")
    mask = preset or mask or "F"
    corruption = ObservationCorruption(noise_std=noise_std, dropout_prob=dropout_prob, flicker_prob=flicker_prob)
    env, layout = make_base_env(task, render_mode)
    try:
        observation_mask = ObservationMask.resolve(mask, layout, seed=mask_seed, task=task)
    except ValueError:
        env.close()
        raise
    env = MaskObservation(env, observation_mask)
    if corruption.active:
        env = CorruptObservation(env, corruption, key=observation_mask.key)
    return env
