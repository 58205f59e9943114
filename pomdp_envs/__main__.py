"""``python -m pomdp_envs``: list every registered id with its mask and dims
(``--markdown``: one line per base task, the table of docs/envs.md)."""

import argparse

from pomdp_envs.catalog import catalog, format_catalog, format_markdown

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m pomdp_envs", description=__doc__.replace("``", ""))
    parser.add_argument("--markdown", action="store_true", help="one line per base task, the table of docs/envs.md")
    args = parser.parse_args()
    rows = catalog()
    print(format_markdown(rows) if args.markdown else format_catalog(rows))
