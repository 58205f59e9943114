"""Offline datasets by D4RL's recipe: SB3 behaviour policies, collection into
Minari datasets, and loading with a ``pomdp_envs`` mask."""

from offline_data.references import D4RL_REF_SCORES
from pomdp_envs.tasks import base_task


def source_env_id(task: str) -> str:
    """The Gymnasium id of a base task's full-state env (e.g. Hopper-v5): what
    behaviour policies train on and datasets record. Only the tasks with D4RL's
    reference scores have datasets: a score needs them, and a task built with
    extra kwargs (Ant27) is not the env that its id makes; others fail here,
    before any training, rather than at the first checkpoint."""
    source = base_task(task)
    if task not in D4RL_REF_SCORES or source.source_kwargs:
        raise ValueError(f"offline_data trains behaviour policies and collects datasets for "
                         f"{', '.join(sorted(D4RL_REF_SCORES))} only (the tasks with D4RL's reference scores), "
                         f"not {task!r}")
    return source.source
