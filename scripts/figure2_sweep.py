"""The Figure-2 sweep, the grid of ``benchmarking.figure2`` (its methods, budgets and seeds), in one
seed-major sweep.

    nohup python scripts/figure2_sweep.py --save-agents runs/figure2/agents > figure2.log 2>&1 &
    python scripts/figure2_sweep.py --finish-by 17:40 ...   # start no run that would end after 17:40
    python scripts/figure2_sweep.py --left                   # what is left, by method and mask
    python scripts/figure2_sweep.py --methods futuredd --tasks HalfCheetah --kinds medium-expert --seeds 1 2 3 4
    python scripts/figure2_sweep.py --methods td3bc_stack4 bc_stack4   # the 4-frame TD3+BC and BC alone

Rerun the same line to resume: finished runs are skipped and a cut-off run resumes from its
checkpoint. Absent datasets are collected first; the table and plots are rendered at the end.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from benchmarking.figure2 import (
    BASELINES,
    DIFFUSION,
    KINDS,
    ONLINE_METHOD,
    SEEDS,
    STACKED_BASELINES,
    TASKS,
    figure2_specs,
)
from benchmarking.runs import finished
from benchmarking.sweep import BACKENDS, add_finish_by, collect_missing, sweep_and_report
from pomdp_envs.cli import HelpFormatter, positive_int


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    methods = (*DIFFUSION, *BASELINES, *STACKED_BASELINES, ONLINE_METHOD)
    parser.add_argument("--methods", nargs="+", default=list(methods), choices=methods,
                        help="only these methods' runs of the grid (DD on F with dd), e.g. the baselines alone "
                             "while a change to the diffusion methods is being decided")
    parser.add_argument("--kinds", nargs="+", default=None, choices=KINDS,
                        help="only the offline runs on these datasets, to fill one cell's seeds first; the online "
                             "runs, which have no dataset, are left out (default: every dataset and the online "
                             "runs)")
    parser.add_argument("--out", default="results/figure2", help="results directory (one JSON per run)")
    parser.add_argument("--save-agents", default="runs/figure2/agents",
                        help="keep every run's trained agent under this folder, as <folder>/<run id>")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--workers", type=positive_int, default=2)
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads per run")
    parser.add_argument("--backend", default="local", choices=BACKENDS)
    parser.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    add_finish_by(parser)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--left", action="store_true",
                        help="print the selected runs with no result in --out, by method and mask, and the next "
                             "ones in sweep order (marking those with a checkpoint to resume); run nothing")
    return parser.parse_args(argv)


def specs_of(args: argparse.Namespace):
    return [spec for spec in figure2_specs(args.tasks, args.seeds)
            if spec.method in args.methods and (args.kinds is None or spec.kind in args.kinds)]


def print_left(specs, out, shown: int = 10) -> None:
    left = [spec for spec in specs if not finished(spec, out)]
    counts = Counter(f"{spec.method} ({spec.mask})" for spec in left)
    print(f"{len(left)} of {len(specs)} runs left in {out}" + (": " if counts else "")
          + ", ".join(f"{name} {n}" for name, n in counts.items()))
    for spec in left[:shown]:
        print(f"  {spec.run_id}" + ("  (resumes from its checkpoint)" if spec.checkpoint_path(out).exists() else ""))
    if len(left) > shown:
        print(f"  ... and {len(left) - shown} more")


def main(argv=None) -> int:
    args = parse_args(argv)
    specs = specs_of(args)
    if args.left:
        print_left(specs, args.out)
        return 0
    collect_missing(specs, args.root)
    return sweep_and_report(specs, args)


if __name__ == "__main__":
    sys.exit(main())
