"""Collect Minari datasets (hdf5) from the shipped behaviour checkpoints.

    python scripts/collect_datasets.py --task Hopper
    python scripts/collect_datasets.py --tasks Hopper Walker2d HalfCheetah    # every dataset, 100k steps each
    python scripts/collect_datasets.py --task Hopper --kinds medium expert --steps 100000 --force
    python scripts/collect_datasets.py --task Hopper --d4rl-sizes --root /data/minari

Ids are pomdp/<task>/<kind>-v<N>, N the task's dataset version: the shipped manifest's current
selection of checkpoints unless --version names an earlier one. The root is --root, else $MINARI_DATASETS_PATH,
else Minari's default. See offline_data/collect.py for what each kind holds.
"""

from __future__ import annotations

import argparse

import torch

from offline_data.build import build_datasets, check_ids_absent, format_built
from offline_data.checkpoints import shipped_manifest
from offline_data.collect import KINDS
from offline_data.minari_write import datasets_root
from pomdp_envs.cli import HelpFormatter, positive_int


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--tasks", "--task", nargs="+", default=["Hopper"], choices=sorted(shipped_manifest()),
                        metavar="TASK", help="base tasks with shipped behaviour checkpoints: "
                        f"{', '.join(sorted(shipped_manifest()))}")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="steps per dataset (medium-expert gets twice: medium + expert); default 100000")
    parser.add_argument("--d4rl-sizes", action="store_true",
                        help="D4RL's sizes: 1M steps, 2M for medium-expert, medium's training steps for medium-replay")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--vector-mode", default="sync", choices=["sync", "async"])
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="collection processes (one per core); the episodes depend on this number")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--version", type=int, default=None,
                        help="dataset version: its checkpoints and id suffix (default: each task's current one)")
    parser.add_argument("--root", default=None, help="datasets root (default: $MINARI_DATASETS_PATH or ~/.minari)")
    parser.add_argument("--force", action="store_true", help="replace datasets that already exist")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.d4rl_sizes and args.steps is not None:
        parser.error("give --steps or --d4rl-sizes, not both")
    torch.set_num_threads(1)
    root = datasets_root(args.root)
    try:  # every task's ids first: a clash is found before anything is collected
        check_ids_absent(args.tasks, args.kinds, root, args.force, args.version)
    except (FileExistsError, ValueError) as err:
        parser.error(str(err))
    built = [dataset for task in args.tasks for dataset in build_datasets(
        task, args.kinds, args.steps, d4rl_sizes=args.d4rl_sizes, root=root, force=args.force, num_envs=args.num_envs,
        seed=args.seed, vector_mode=args.vector_mode, workers=args.workers, progress=not args.no_progress,
        version=args.version)]
    print(f"\nroot: {root}")
    print(format_built(built))


if __name__ == "__main__":
    main()
