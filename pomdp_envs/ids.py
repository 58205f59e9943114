"""The ``pomdp_envs/`` ids: what both the registry and the tasks' entry point name an env by."""

from __future__ import annotations

NAMESPACE = "pomdp_envs"
VERSION = 0


def env_id(task: str, preset: str | None = None) -> str:
    """The id of a base task with a preset mask, or its configurable id."""
    middle = f"{task}-{preset}" if preset else task
    return f"{NAMESPACE}/{middle}-v{VERSION}"
