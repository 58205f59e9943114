"""Baseline files, in the agent's format: ``weights.safetensors`` (the SB3
policy's state dict) and ``baseline.json`` (class, constructor arguments,
spaces, observation statistics). Loading rebuilds the algorithm from the JSON
and never unpickles, unlike SB3's own zip.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from futuredd_agent.checkpoint import (
    BASELINE_JSON,
    WEIGHTS,
    box_from_dict,
    box_to_dict,
    check_env_mask,
    load_state_strict,
    open_saved,
    read_json,
    read_tensors,
    same_box,
    versions,
    write_tensors,
)
from rl_common.io import atomic_path
from rl_common.state import restore_sb3_state, sb3_state

TRAINER_TENSORS, TRAINER_JSON = "trainer.safetensors", "trainer.json"
FORMAT_VERSION = 1


def save_baseline(model, path: str | Path, extra: dict[str, Any]) -> None:
    """Write ``model`` (an SB3 algorithm built from spaces) atomically as a directory."""
    meta = {
        "format_version": FORMAT_VERSION,
        "class": type(model).__name__,
        "seed": model.seed,
        "num_timesteps": int(model.num_timesteps),
        "observation_space": box_to_dict(model.observation_space),
        "action_space": box_to_dict(model.action_space),
        "versions": versions(),
        **extra,
    }
    with atomic_path(path) as tmp:
        tmp.mkdir()
        write_tensors(tmp / WEIGHTS, model.policy.state_dict())
        (tmp / BASELINE_JSON).write_text(json.dumps(meta, indent=2))


def read_baseline(path: str | Path, expected_class: str | None = None,
                  env: gym.Env | None = None) -> tuple[dict[str, Any], gym.spaces.Box, gym.spaces.Box]:
    """The JSON and spaces of a saved baseline, checked against ``expected_class`` and ``env``."""
    path, meta = open_saved(path, BASELINE_JSON, "baseline", FORMAT_VERSION)
    try:
        observation_space, action_space = box_from_dict(meta["observation_space"]), box_from_dict(meta["action_space"])
        saved_class = meta["class"]
    except (KeyError, TypeError) as err:
        raise ValueError(f"{path / BASELINE_JSON} is corrupt or not a saved baseline: {err!r}") from err
    if expected_class is not None and saved_class != expected_class:
        raise ValueError(f"{path} holds a {saved_class}, not a {expected_class}")
    if env is not None and not same_box(observation_space, env.observation_space):
        raise ValueError(f"the env's observation space {env.observation_space} does not match the "
                         f"checkpoint's {observation_space}")
    check_env_mask(saved_mask(meta), env, path)
    return meta, observation_space, action_space


def saved_mask(meta: dict[str, Any]):
    """The ``ObservationMask`` a baseline's JSON records (None for models saved without one)."""
    if meta.get("mask") is None:
        return None
    from pomdp_envs import ObservationMask

    return ObservationMask.from_dict(meta["mask"])


def load_weights(model, path: str | Path) -> None:
    path = Path(path)
    load_state_strict(model.policy, read_tensors(path / WEIGHTS), "", path / WEIGHTS)
    model.policy.set_training_mode(False)


def save_training_state(model, directory: str | Path, progress: dict[str, Any]) -> None:
    """Weights, optimizer states, SB3's variables and both RNGs (SB3's buffer samples with numpy's
    global one), written atomically: training resumed from them continues exactly."""
    structure, tensors = sb3_state(model)
    tensors["torch_rng"] = torch.get_rng_state()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    meta = {"format_version": FORMAT_VERSION, "class": type(model).__name__, "state": structure,
            "numpy_rng": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)], **progress}
    with atomic_path(directory) as tmp:
        tmp.mkdir()
        write_tensors(tmp / TRAINER_TENSORS, tensors)
        (tmp / TRAINER_JSON).write_text(json.dumps(meta))


def load_training_state(model, directory: str | Path) -> dict[str, Any]:
    """Restore what :func:`save_training_state` wrote into ``model``; returns its ``progress`` fields."""
    directory = Path(directory)
    meta = read_json(directory / TRAINER_JSON)
    if meta.get("format_version") != FORMAT_VERSION or meta.get("class") != type(model).__name__:
        raise ValueError(f"{directory} holds a training state of {meta.get('class')} (format "
                         f"{meta.get('format_version')}); expected {type(model).__name__} (format {FORMAT_VERSION})")
    tensors = read_tensors(directory / TRAINER_TENSORS)
    torch_rng = tensors.pop("torch_rng")
    restore_sb3_state(model, meta["state"], tensors)
    torch.set_rng_state(torch_rng)
    kind, keys, pos, has_gauss, cached = meta["numpy_rng"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    return {k: v for k, v in meta.items() if k not in ("format_version", "class", "state", "numpy_rng")}
