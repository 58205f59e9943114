"""``python -m pomdp_envs``: list every registered id with its mask and dims
(``--markdown``: one line per base task, as in the README)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: keeps dm_control from probing for a display

import sys  # noqa: E402

from pomdp_envs.catalog import catalog, format_catalog, format_markdown  # noqa: E402

if __name__ == "__main__":
    rows = catalog()
    print(format_markdown(rows) if "--markdown" in sys.argv[1:] else format_catalog(rows))
