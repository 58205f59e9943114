"""Our collector against Minari's DataCollector: the same shipped actor, the same env, one run.

    pip install -e ".[bench]"   # Minari's DataCollector needs jax
    python studies/bench_collect.py --task Hopper --kind medium --steps 20000 --out runs/bench/collect.json

Each side collects about ``--steps`` steps and writes an hdf5 dataset into a
temporary root; steps/s counts collection and writing together, and each is
also timed alone. Minari's side steps one env with the actor on one observation
at a time (its DataCollector wraps a single env); ours steps a vector env with
one batched forward per step, in one process and (``--workers``, default one per
core) in several, each with its own vector env. The last row replays our
episodes' actions on one bare env: no collector in one process can beat it.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from offline_data.checkpoints import dataset_version
from offline_data.collect import ActorPolicy, collect_kind, dataset_id, segments, source_env_id
from offline_data.minari_write import minari_root, write_dataset
from offline_data.references import reference_scores
from pomdp_envs.cli import HelpFormatter, positive_int


def bench_minari(task: str, kind: str, steps: int, seed: int, root: Path) -> dict:
    from minari import DataCollector

    (segment,) = segments(task, kind)
    env = DataCollector(gym.make(source_env_id(task)), record_infos=False, data_format="hdf5")
    policy = ActorPolicy(segment.checkpoint, env.observation_space, env.action_space, segment.deterministic, seed)
    start = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(policy(obs[None])[0])
        if terminated or truncated:
            obs, _ = env.reset()
    collected = time.perf_counter()
    low, high = reference_scores(task)
    with minari_root(root):
        dataset = env.create_dataset(dataset_id=f"bench/{task.lower()}/minari-v0", algorithm_name="bench",
                                     author="bench", author_email="-", code_permalink="-", description="-",
                                     eval_env=source_env_id(task), ref_min_score=low, ref_max_score=high)
    written = time.perf_counter()
    env.close()
    return {"steps": int(dataset.total_steps), "episodes": int(dataset.total_episodes),
            "collect_s": collected - start, "write_s": written - collected}


def bench_ours(task: str, kind: str, steps: int, seed: int, num_envs: int, mode: str, root: Path,
               workers: int = 1) -> tuple[dict, list]:
    start = time.perf_counter()
    version = dataset_version(task)
    episodes = collect_kind(task, kind, steps, num_envs=num_envs, seed=seed, mode=mode, progress=False,
                            workers=workers, version=version)
    collected = time.perf_counter()
    write_dataset(dataset_id(task, kind, version), episodes, source_env_id(task), ref_scores=reference_scores(task),
                  root=root)
    written = time.perf_counter()
    return {"steps": int(sum(e.steps for e in episodes)), "episodes": len(episodes),
            "collect_s": collected - start, "write_s": written - collected}, episodes


def bench_env_only(task: str, episodes: list) -> dict:
    """The bare env replaying our episodes' actions: the ceiling of any one-process collector."""
    env = gym.make(source_env_id(task))
    start = time.perf_counter()
    for episode in episodes:
        env.reset(seed=episode.seed)
        for action in episode.actions:
            env.step(action)
    return {"steps": int(sum(e.steps for e in episodes)), "episodes": len(episodes),
            "collect_s": time.perf_counter() - start, "write_s": 0.0}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--task", default="Hopper")
    parser.add_argument("--kind", default="medium", choices=["medium", "expert"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--vector-mode", default="sync", choices=["sync", "async"],
                        help="async (one process per env) pays off only with free cores")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count(),
                        help="processes of the multi-process row (default: one per core)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench/collect.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        results["minari_datacollector"] = bench_minari(args.task, args.kind, args.steps, args.seed, Path(tmp) / "m")
        results["ours"], episodes = bench_ours(args.task, args.kind, args.steps, args.seed, args.num_envs,
                                               args.vector_mode, Path(tmp) / "o")
        if args.workers > 1:
            results[f"ours_{args.workers}_processes"], _ = bench_ours(
                args.task, args.kind, args.steps, args.seed, args.num_envs, args.vector_mode, Path(tmp) / "p",
                args.workers)
    results["env_only_ceiling"] = bench_env_only(args.task, episodes)
    for row in results.values():
        row["total_s"] = row["collect_s"] + row["write_s"]
        row["steps_per_s"] = row["steps"] / row["total_s"]
        row["collect_steps_per_s"] = row["steps"] / row["collect_s"]
    ratio = results["ours"]["steps_per_s"] / results["minari_datacollector"]["steps_per_s"]
    parallel = f"ours_{args.workers}_processes"
    parallel_ratio = (results[parallel]["steps_per_s"] / results["minari_datacollector"]["steps_per_s"]
                      if parallel in results else None)
    collect_ratio = results["ours"]["collect_steps_per_s"] / results["minari_datacollector"]["collect_steps_per_s"]
    print(f"{'collector':<22}{'steps':>8}{'episodes':>10}{'collect s':>11}{'write s':>9}{'steps/s':>10}")
    for name, row in results.items():
        print(f"{name:<22}{row['steps']:>8}{row['episodes']:>10}{row['collect_s']:>11.2f}{row['write_s']:>9.2f}"
              f"{row['steps_per_s']:>10.0f}")
    ceiling = results["env_only_ceiling"]["steps_per_s"] / results["minari_datacollector"]["steps_per_s"]
    if parallel_ratio is not None:
        print(f"ratio ours with {args.workers} processes/minari: {parallel_ratio:.1f}x")
    print(f"ratio ours/minari: {ratio:.1f}x (collection alone {collect_ratio:.1f}x); "
          f"bare env stepping (one process, no policy, no storage) would be {ceiling:.1f}x")
    report = {"task": args.task, "kind": args.kind, "num_envs": args.num_envs, "vector_mode": args.vector_mode,
              "torch_threads": 1,
              "results": results, "ratio": ratio, "workers": args.workers, "parallel_ratio": parallel_ratio,
              "collect_ratio": collect_ratio, "env_only_ratio": ceiling,
              "cpu_count": os.cpu_count(), "numpy": np.__version__}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
