"""Partially observable MuJoCo, dm_control and Gymnasium-Robotics tasks.

``import pomdp_envs`` registers the ``pomdp_envs/`` ids with Gymnasium::

    env = gymnasium.make("pomdp_envs/Hopper-D2-v0")
    env = gymnasium.make("pomdp_envs/Hopper-v0", mask="drop:5,6", noise_std=0.1)
    mask = env.get_wrapper_attr("observation_mask")   # mask.apply(full_states)

On a machine without a display, importing it sets ``MUJOCO_GL`` (egl, else
osmesa) when unset, so that ``render_mode="rgb_array"`` works: see ``pomdp_envs.headless``.
"""

from pomdp_envs.headless import choose_mujoco_gl

choose_mujoco_gl()  # before anything loads MuJoCo's or dm_control's GL

from pomdp_envs.corruptions import ObservationCorruption  # noqa: E402
from pomdp_envs.layouts import ObservationLayout  # noqa: E402
from pomdp_envs.masks import PRESETS, ObservationMask  # noqa: E402
from pomdp_envs.registry import env_for_mask, env_id, register_envs, registered_ids  # noqa: E402
from pomdp_envs.tasks import BASE_TASKS, make_base_env, make_pomdp_env  # noqa: E402
from pomdp_envs.wrappers import CorruptObservation, MaskObservation  # noqa: E402

__all__ = [
    "BASE_TASKS",
    "as_mask",
    "PRESETS",
    "CorruptObservation",
    "MaskObservation",
    "ObservationCorruption",
    "ObservationLayout",
    "ObservationMask",
    "env_for_mask",
    "env_id",
    "get_mask",
    "make_base_env",
    "make_pomdp_env",
    "register_envs",
    "registered_ids",
]

__version__ = "0.1.0"


def get_mask(env_id: str, **kwargs) -> ObservationMask:
    """The mask of a registered id (with the same kwargs as ``gym.make``), for
    masking recorded full-state data offline."""
    import gymnasium as gym

    env = gym.make(env_id, disable_env_checker=True, **kwargs)
    try:
        return env.get_wrapper_attr("observation_mask")
    finally:
        env.close()


def as_mask(mask: ObservationMask | str | None) -> ObservationMask | None:
    """What every ``mask=`` argument accepts: an ``ObservationMask``, a ``pomdp_envs`` id (its mask), or None."""
    if mask is None or isinstance(mask, ObservationMask):
        return mask
    if isinstance(mask, str):
        if not mask.startswith("pomdp_envs/"):  # "D2" alone names no task; "pomdp/hopper/..." is a dataset
            raise ValueError(f"mask {mask!r} is not a pomdp_envs id: pass an id whose mask to use, such as "
                             f"'pomdp_envs/Hopper-D2-v0', or an ObservationMask")
        return get_mask(mask)
    raise ValueError(f"mask must be an ObservationMask, a pomdp_envs env id or None; got {type(mask).__name__}")


register_envs()
