"""After a preset changes: move the grid's runs it no longer gives out of the way, and adopt the study runs it gives.

    python studies/adopt_runs.py results/figure2 --retire-to studies/results/figure2_grid \
        --adopt studies/results/unet_study --seeds 1 2 3 4

A diffusion run in the grid whose recorded config its preset no longer gives (``benchmarking.runs.preset_drift``)
moves to the same path under ``--retire-to``. A run of an ``--adopt`` folder trained with config overrides that
the preset now gives exactly is copied into the grid under the grid's run id, with ``adopted_from`` naming the
original, where the grid lacks that run. ``--seeds`` limits the adoption (e.g. to the seeds of one data
collection). ``--dry-run`` lists what would change. Then render the tables: ``benchmark.py --out <grid>
--report-only``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from adopt import adoptions, drifted, retire, write_adoptions

from pomdp_envs.cli import HelpFormatter


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("grid", type=Path, help="the results folder the preset's runs belong in")
    parser.add_argument("--retire-to", type=Path, default=None,
                        help="move the grid's runs that the preset no longer gives here")
    parser.add_argument("--adopt", type=Path, nargs="+", default=[], help="study folders to adopt runs from")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="adopt only these seeds")
    parser.add_argument("--dry-run", action="store_true", help="list what would change, and change nothing")
    args = parser.parse_args(argv)
    for folder in (args.grid, *args.adopt):
        if not folder.is_dir():
            parser.error(f"{folder} is not a results folder")
    if args.retire_to is None and not args.adopt:
        parser.error("nothing to do: give --retire-to, --adopt or both")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    stale = drifted(args.grid)
    if stale and args.retire_to is None:
        print(f"{len(stale)} runs in {args.grid} were trained under another preset; --retire-to moves them")
    elif args.retire_to is not None:
        for path, changed in stale:
            what = ", ".join(f"{name}: {old!r} -> {new!r}" for name, old, new in changed)
            print(f"retire {path.relative_to(args.grid)} ({what})")
        if not args.dry_run:
            retire(args.grid, args.retire_to)
    moving = frozenset(path for path, _ in stale) if args.retire_to is not None else frozenset()
    for study in args.adopt:
        found = adoptions(study, args.grid, args.seeds, free=moving)
        for source, target, record in found:
            print(f"adopt {source} as {target} ({record['scores']['mean_normalized']:.1f})")
        if not args.dry_run:
            write_adoptions(found)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
