"""Registers every ``pomdp_envs/`` id with Gymnasium.

For each base task: one id per preset (``pomdp_envs/Hopper-D2-v0``) and one
configurable id (``pomdp_envs/Hopper-v0``, full observation unless ``mask=`` is
given).
"""

from __future__ import annotations

import gymnasium as gym

from pomdp_envs.ids import env_id
from pomdp_envs.masks import PRESETS
from pomdp_envs.tasks import BASE_TASKS

ENTRY_POINT = "pomdp_envs.tasks:make_pomdp_env"


def registered_ids() -> list[tuple[str, str, str]]:
    """``(id, base task, mask)`` for every id this package registers."""
    rows = []
    for name in BASE_TASKS:
        rows.extend((env_id(name, preset), name, preset) for preset in PRESETS)
        rows.append((env_id(name), name, "F (configurable)"))
    return rows


def register_envs() -> None:
    for name, task in BASE_TASKS.items():
        for preset in [*PRESETS, None]:
            kwargs = {"task": name} if preset is None else {"task": name, "preset": preset}
            gym.register(
                id=env_id(name, preset),
                entry_point=ENTRY_POINT,
                kwargs=kwargs,
                max_episode_steps=task.max_episode_steps,
            )


def env_for_mask(mask) -> tuple[str, dict]:
    """The id, and ``gym.make`` kwargs, of the env whose observations ``mask`` (an ``ObservationMask`` that records
    its base task) gives: the task's preset id for a preset, else its configurable id with the mask's kept dims.
    Corruptions (noise, dropout, flicker) are not part of a mask."""
    if mask.task is None:
        raise ValueError(f"mask {mask.spec!r} records no base task (saved before tasks were recorded); "
                         f"name the env instead")
    if mask.spec in PRESETS:
        return env_id(mask.task, mask.spec), {}
    return env_id(mask.task), {"mask": "keep:" + ",".join(str(i) for i in mask.kept)}
