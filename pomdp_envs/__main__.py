"""``python -m pomdp_envs``: list every registered id with its mask and dims."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: keeps dm_control from probing for a display

from pomdp_envs.catalog import catalog, format_catalog  # noqa: E402

if __name__ == "__main__":
    print(format_catalog(catalog()))
