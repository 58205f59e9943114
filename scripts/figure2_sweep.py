"""Issue 12's Figure-2 sweep (``benchmarking.figure2``): Hopper, HalfCheetah and Walker2d x medium-replay,
medium and medium-expert under D2, in one seed-major sweep.

    nohup python scripts/figure2_sweep.py --save-agents runs/figure2/agents > figure2.log 2>&1 &
    python scripts/figure2_sweep.py --finish-by 17:40 ...   # start no run that would end after 17:40

Per seed and task: FutureDD, DD and FutureDD w/oR at 10k gradient steps (DDPM, all K steps: no faster sampler
cost <= 2 points for both methods in the sampler study), TD3+BC and BC at their own 100k, and for seeds 0-2 DD on
the full state (mask F), the reference the POMDP gap is measured against; then online SAC on the masked env,
100k env steps. Rerun the same line to resume: finished runs are skipped and a cut-off run resumes from its
checkpoint. Absent datasets are collected first; the table and plots are rendered at the end.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from benchmarking.figure2 import SEEDS, TASKS, figure2_specs
from benchmarking.report import render_results
from benchmarking.sweep import collect_missing, finish_time, run_sweep
from pomdp_envs.cli import HelpFormatter


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--out", default="results/figure2", help="results directory (one JSON per run)")
    parser.add_argument("--save-agents", default="runs/figure2/agents",
                        help="keep every run's trained agent under this folder, as <folder>/<run id>")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--finish-by", type=finish_time, default=None, metavar="TIME",
                        help="start no run that would end after TIME (as benchmark.py's --finish-by)")
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    specs = figure2_specs(args.tasks, args.seeds)
    collect_missing(specs, args.root)
    start = time.perf_counter()
    outcome = run_sweep(specs, args.out, args.root, workers=args.workers, torch_threads=args.threads,
                        progress=not args.no_progress, finish_by=args.finish_by,
                        model_dirs={s.run_id: Path(args.save_agents) / s.run_id for s in specs})
    print(f"{outcome.summary()}, in {time.perf_counter() - start:.0f} s")
    if outcome.failed:
        print("failed: " + ", ".join(outcome.failed), file=sys.stderr)
    print(render_results(args.out))
    return 1 if outcome.failed else 0


if __name__ == "__main__":
    sys.exit(main())
