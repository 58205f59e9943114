"""Offline datasets by D4RL's recipe: SB3 behaviour policies, collection into
Minari datasets, and loading with a ``pomdp_envs`` mask."""

from pomdp_envs.tasks import base_task


def source_env_id(task: str) -> str:
    """The Gymnasium id of a base task's full-state env (e.g. Hopper-v5): what
    behaviour policies train on and datasets record."""
    return base_task(task).source
