"""The benchmark's methods: one name per method, one way to build and train each.

Offline methods train for ``steps`` gradient steps on the masked dataset;
online methods (``sac_online*``) take ``steps`` env steps on the masked env and
never see the dataset. Names are what the table's columns and the result files use.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback

from benchmarking.harness import ProgressFn


@dataclass(frozen=True)
class Method:
    label: str  # the table's column header
    offline: bool
    build: Callable[..., Any]  # (observation_space, action_space, env_id, seed, mask) -> model with learn/predict


def futuredd_class(overrides: dict[str, Any], method: str = "futuredd"):
    """``TwoStageFutureDD`` for ``futuredd_2stage``; else ``FutureDD``, or ``StudyFutureDD`` where the overrides
    name a study mechanism's field."""
    from futuredd_agent import FutureDD
    from futuredd_agent.config import STUDY_DEFAULTS

    if method == "futuredd_2stage":
        from futuredd_agent.experimental import TwoStageFutureDD

        return TwoStageFutureDD
    if any(name in STUDY_DEFAULTS for name in overrides):
        from futuredd_agent.experimental import StudyFutureDD

        return StudyFutureDD
    return FutureDD


def futuredd_variant(method: str) -> str:
    """The ``futuredd_agent.config.VARIANTS`` entry a diffusion method's config is built with: its own name, but
    FutureDD's for the two-stage planner, whose differences are its class's."""
    return "futuredd" if method == "futuredd_2stage" else method


def _futuredd(method: str):
    def build(observation_space, action_space, env_id, seed, mask, preset="cpu", **overrides):
        return futuredd_class(overrides, method)(observation_space, action_space, config=preset,
                                                 variant=futuredd_variant(method), seed=seed, mask=mask, **overrides)

    return build


def _td3bc(**kwargs):
    def build(observation_space, action_space, env_id, seed, mask, preset="cpu"):
        from baselines import TD3BC

        return TD3BC(observation_space, action_space, seed=seed, mask=mask, **kwargs)

    return build


def _offline_sac(observation_space, action_space, env_id, seed, mask, preset="cpu"):
    from baselines import OfflineSAC

    return OfflineSAC(observation_space, action_space, seed=seed, mask=mask)


def _online_sac(frame_stack: int):
    def build(observation_space, action_space, env_id, seed, mask, preset="cpu"):
        from baselines import OnlineSAC

        return OnlineSAC(env_id, frame_stack=frame_stack, seed=seed)

    return build


METHODS: dict[str, Method] = {
    "futuredd": Method("FutureDD", True, _futuredd("futuredd")),
    "dd": Method("DD", True, _futuredd("dd")),
    "futuredd_wor": Method("FutureDD w/oR", True, _futuredd("futuredd_wor")),
    # Beyond the paper: a frozen future VAE and a mixture prior, z chosen among its draws by a return head.
    "futuredd_2stage": Method("FutureDD two-stage", True, _futuredd("futuredd_2stage")),
    "td3bc": Method("TD3+BC", True, _td3bc()),
    "td3": Method("TD3 (offline)", True, _td3bc(alpha=None)),
    "sac": Method("SAC (offline)", True, _offline_sac),
    "bc": Method("BC", True, _td3bc(alpha=0.0, policy_delay=1)),
    # TD3+BC and BC on the last 4 masked observations, the planners' history, padded as they pad it.
    "td3bc_stack4": Method("TD3+BC (4 frames)", True, _td3bc(frame_stack=4)),
    "bc_stack4": Method("BC (4 frames)", True, _td3bc(alpha=0.0, policy_delay=1, frame_stack=4)),
    "sac_online": Method("SAC (online)", False, _online_sac(1)),
    "sac_online_stack4": Method("SAC (online, 4 frames)", False, _online_sac(4)),
}
#: The diffusion planners: the paper's Figure 2 compares the first three. Their runs take FutureDD config
#: overrides and are checked against their preset.
DIFFUSION_METHODS = ("futuredd", "dd", "futuredd_wor", "futuredd_2stage")


def check_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None


def train_method(name: str, env_id: str, dataset, steps: int, seed: int, preset: str = "cpu",
                 progress: ProgressFn | None = None, progress_bar: bool = False, checkpoint_dir=None,
                 overrides: dict[str, Any] | None = None, env_kwargs: dict[str, Any] | None = None):
    """Build ``name`` for the masked ``env_id`` and train it: on ``dataset`` (a ``MaskedDataset``
    with the env's mask) for ``steps`` gradient steps, or online for ``steps`` env steps.

    With ``checkpoint_dir``, training checkpoints there and resumes from what it holds. ``overrides``: FutureDD
    config fields on top of ``preset`` (FutureDD's methods only). ``env_kwargs``: ``gym.make``'s for ``env_id``,
    e.g. a mask that is not the id's preset."""
    method = check_method(name)
    import pomdp_envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id, **(env_kwargs or {}))
    observation_space, action_space = env.observation_space, env.action_space
    mask = env.get_wrapper_attr("observation_mask")
    env.close()
    model = method.build(observation_space, action_space, env_id, seed, mask, preset=preset, **(overrides or {}))
    callback = None if progress is None else ProgressCallback(progress, steps)
    resuming = {"checkpoint_dir": checkpoint_dir, "resume": checkpoint_dir is not None}
    if method.offline:
        model.learn(dataset, steps, callback=callback, progress_bar=progress_bar, **resuming)
    else:
        model.learn(steps, callback=callback, progress_bar=progress_bar, **resuming)
    return model


def model_config(model) -> dict[str, Any]:
    """What a run's JSON records as its configuration: FutureDD's full config, or a baseline's
    constructor arguments (on top of its class's defaults)."""
    if hasattr(model, "config") and hasattr(model.config, "to_dict"):
        return {"class": type(model).__name__, "variant": model.variant, **model.config.to_dict()}
    return {"class": type(model).__name__, "batch_size": model.batch_size, "learning_rate": model.learning_rate,
            "gamma": model.gamma, **({"frame_stack": model.frame_stack} if hasattr(model, "frame_stack") else {}),
            **model._saved_kwargs()}


class ProgressCallback(BaseCallback):
    """Reports ``progress(done, total)`` when training starts and every ``every`` steps, for FutureDD and SB3
    models alike. ``done`` is the model's step count: a run resumed from its checkpoint starts there."""

    def __init__(self, progress: ProgressFn, total: int, every: int = 100):
        super().__init__()
        self.progress, self.total, self.every = progress, total, every

    def _on_training_start(self) -> None:
        self.progress(self.model.num_timesteps, self.total)

    def _on_step(self) -> bool:
        done = self.model.num_timesteps
        if done % self.every == 0 or done >= self.total:
            self.progress(done, self.total)
        return True
