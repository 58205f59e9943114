"""Collect Minari datasets (hdf5) from the shipped behaviour checkpoints.

    python scripts/collect_datasets.py --task Hopper
    python scripts/collect_datasets.py --task Hopper --kinds medium expert --steps 100000 --force
    python scripts/collect_datasets.py --task Hopper --d4rl-sizes --root /data/minari

Ids are pomdp/<task>/<kind>-v0; the root is --root, else $MINARI_DATASETS_PATH,
else Minari's default. See offline_data/collect.py for what each kind holds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from offline_data.collect import KINDS, collect_kind, dataset_id, default_steps, segments, source_env_id
from offline_data.minari_write import check_absent, datasets_root, write_dataset
from offline_data.references import normalized_score, reference_scores


def describe(task: str, kind: str, steps: int) -> str:
    parts = ", ".join(f"{s.name} {100 * s.share:.1f}%" for s in segments(task, kind))
    return (f"{task} {kind}, about {steps} steps of complete episodes of the full-state {source_env_id(task)}, "
            f"by offline_data (D4RL's recipe). Acting: {parts}.")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--steps", type=int, default=None,
                        help="steps per dataset (medium-expert gets twice: medium + expert); default 100000")
    parser.add_argument("--d4rl-sizes", action="store_true",
                        help="D4RL's sizes: 1M steps, 2M for medium-expert, medium's training steps for medium-replay")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--vector-mode", default="sync", choices=["sync", "async"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", default=None, help="datasets root (default: $MINARI_DATASETS_PATH or ~/.minari)")
    parser.add_argument("--force", action="store_true", help="replace datasets that already exist")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.d4rl_sizes and args.steps is not None:
        parser.error("give --steps or --d4rl-sizes, not both")
    torch.set_num_threads(1)
    root = datasets_root(args.root)
    try:  # fail before collecting anything
        for kind in args.kinds:
            check_absent(dataset_id(args.task, kind), root, args.force)
    except FileExistsError as err:
        parser.error(str(err))
    low, high = reference_scores(args.task)
    rows, kept = [], {}  # medium and expert episodes, reused by medium-expert (the same episodes by design)
    for kind in args.kinds:
        name, steps = dataset_id(args.task, kind), default_steps(args.task, kind, args.steps, args.d4rl_sizes)
        start = time.perf_counter()
        halves = [kept.get((k, steps // 2)) for k in ("medium", "expert")]
        if kind == "medium-expert" and all(h is not None for h in halves):
            episodes = halves[0] + halves[1]
        else:
            episodes = collect_kind(args.task, kind, steps, args.num_envs, args.seed, args.vector_mode,
                                    progress=not args.no_progress)
        if kind in ("medium", "expert"):
            kept[(kind, steps)] = episodes
        write_dataset(name, episodes, source_env_id(args.task), ref_scores=(low, high), root=root, force=args.force,
                      algorithm_name=f"SB3 SAC checkpoints ({kind})", description=describe(args.task, kind, steps))
        mean_return = float(np.mean([ep.episode_return for ep in episodes]))
        rows.append((name, len(episodes), sum(ep.steps for ep in episodes), mean_return,
                     normalized_score(args.task, mean_return), time.perf_counter() - start))
    print(f"\nroot: {root}")
    print(f"{'dataset':<32}{'episodes':>9}{'steps':>10}{'return':>10}{'normalized':>12}{'seconds':>9}")
    for name, n_ep, n_steps, ret, score, secs in rows:
        print(f"{name:<32}{n_ep:>9}{n_steps:>10}{ret:>10.1f}{score:>12.1f}{secs:>9.1f}")


if __name__ == "__main__":
    main()
