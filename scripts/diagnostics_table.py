"""Tabulate ``diagnose_latent.py`` reports: per configuration, the range over seeds and the mean of each plan's
next-observation and action errors, and of KL(q || prior).

    python scripts/diagnostics_table.py results/figure2_diagnostics/walker2d-medium-D2_*.json
    python scripts/diagnostics_table.py results/prior_refit/diagnostics/*.json --out table.md --json summary.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarking.diagnostics_table import group_reports, markdown_table, summarize
from pomdp_envs.cli import HelpFormatter
from rl_common.io import atomic_path, write_json


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("reports", nargs="+", help="diagnose_latent.py --out files")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    parser.add_argument("--json", default=None, help="write each group's summary here")
    args = parser.parse_args(argv)
    groups = group_reports(args.reports)
    table = markdown_table(groups)
    print(table)
    if args.out:
        with atomic_path(args.out) as tmp:
            tmp.write_text(table + "\n")
    if args.json:
        write_json(Path(args.json), {label: summarize(reports) for label, reports in groups.items()})


if __name__ == "__main__":
    main()
