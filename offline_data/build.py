"""Collect and write a task's datasets in one call: what ``scripts/collect_datasets.py``,
the benchmark's ``--collect-missing`` and the quickstart use."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offline_data.checkpoints import dataset_version, task_selection
from offline_data.collect import collect_kind, dataset_id, default_steps, segments, source_env_id
from offline_data.minari_write import check_absent, datasets_root, write_dataset
from offline_data.references import normalized_score, reference_scores


@dataclass(frozen=True)
class BuiltDataset:
    dataset_id: str
    episodes: int
    steps: int
    mean_return: float
    normalized: float
    seconds: float
    megabytes: float  # on disk


def describe(task: str, kind: str, steps: int, version: int | None = None) -> str:
    parts = ", ".join(f"{s.name} {100 * s.share:.1f}%" for s in segments(task, kind, version))
    return (f"{task} {kind}, about {steps} steps of complete episodes of the full-state {source_env_id(task)}, "
            f"by offline_data (D4RL's recipe). Acting: {parts}.")


def check_ids_absent(tasks: Sequence[str], kinds: Sequence[str], root: Path, force: bool,
                     version: int | None = None) -> None:
    """Every id of ``tasks`` x ``kinds`` (at dataset ``version``; None: each task's current one) before anything
    is collected: an existing one is a ``FileExistsError`` unless ``force``."""
    for task in tasks:
        if version is not None:
            task_selection(task, version)  # an unknown version is an error before anything is collected
        task_version = dataset_version(task) if version is None else version
        for kind in kinds:
            check_absent(dataset_id(task, kind, task_version), root, force)


def build_datasets(task: str, kinds: Sequence[str], steps: int | None = None, *, d4rl_sizes: bool = False,
                   root: str | Path | None = None, force: bool = False, num_envs: int = 16, seed: int = 0,
                   vector_mode: str = "sync", workers: int = 1, progress: bool = True,
                   version: int | None = None) -> list[BuiltDataset]:
    """Collect each kind and write it as ``pomdp/<task>/<kind>-v<version>`` under ``root``, from the checkpoints
    of that dataset version (None: the task's current one, ``checkpoints.dataset_version``).

    Every id is checked first (``check_ids_absent``). medium-expert reuses the medium and
    expert episodes of this call when their sizes match (the same episodes by design).
    """
    root = datasets_root(root)
    version = dataset_version(task) if version is None else version
    check_ids_absent([task], kinds, root, force, version)
    low, high = reference_scores(task)
    built, kept = [], {}
    for kind in kinds:
        name, n_steps = dataset_id(task, kind, version), default_steps(task, kind, steps, d4rl_sizes, version)
        start = time.perf_counter()
        halves = [kept.get((k, n_steps // 2)) for k in ("medium", "expert")]
        if kind == "medium-expert" and all(h is not None for h in halves):
            episodes = halves[0] + halves[1]
        else:
            episodes = collect_kind(task, kind, n_steps, num_envs, seed, vector_mode, progress=progress,
                                    workers=workers, version=version)
        if kind in ("medium", "expert"):
            kept[(kind, n_steps)] = episodes
        write_dataset(name, episodes, source_env_id(task), ref_scores=(low, high), root=root, force=force,
                      algorithm_name=f"SB3 SAC checkpoints ({kind})",
                      description=describe(task, kind, n_steps, version))
        mean_return = float(np.mean([ep.episode_return for ep in episodes]))
        seconds = time.perf_counter() - start
        size = sum(f.stat().st_size for f in (root / name).rglob("*") if f.is_file()) / 1e6
        built.append(BuiltDataset(name, len(episodes), sum(ep.steps for ep in episodes), mean_return,
                                  normalized_score(task, mean_return), seconds, size))
    return built


def format_built(built: Sequence[BuiltDataset]) -> str:
    lines = [f"{'dataset':<36}{'episodes':>9}{'steps':>10}{'return':>10}{'normalized':>12}{'seconds':>9}{'MB':>7}"]
    lines += [f"{b.dataset_id:<36}{b.episodes:>9}{b.steps:>10}{b.mean_return:>10.1f}{b.normalized:>12.1f}"
              f"{b.seconds:>9.1f}{b.megabytes:>7.1f}" for b in built]
    return "\n".join(lines)
