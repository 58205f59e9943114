"""After a preset changes: retire the runs it no longer gives, and adopt the study runs whose config it now gives.

A study trains with ``--config key=value``; when a preset takes that value, the study's runs are the preset's runs
(the same config, field for field), so they stand in the grid under the grid's run ids, each with an
``adopted_from`` naming the original. The grid's diffusion runs of the old preset cannot stay (``finished``
refuses them): they move, with their paths, to a folder of their own.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from benchmarking.report import load_results
from benchmarking.runs import RunSpec, preset_drift
from rl_common.io import write_json


def _records(results_dir: Path) -> list[tuple[Path, dict[str, Any]]]:
    """(path, record) of every result under ``results_dir``, each path where its spec puts it."""
    out = []
    for record in load_results(results_dir):
        spec = RunSpec(**record["spec"])
        path = spec.result_path(results_dir)
        if not path.exists():
            raise ValueError(f"{results_dir} holds {spec.run_id}'s result away from its run id's path {path}")
        out.append((path, record))
    return out


def drifted(results_dir: str | Path) -> list[tuple[Path, list[tuple[str, Any, Any]]]]:
    """The results whose recorded config their preset and overrides no longer give, with what changed."""
    found = []
    for path, record in _records(Path(results_dir)):
        changed = preset_drift(RunSpec(**record["spec"]), record.get("config"))
        if changed:
            found.append((path, changed))
    return found


def retire(results_dir: str | Path, to: str | Path) -> list[Path]:
    """Move every drifted result of ``results_dir`` to the same relative path under ``to``; returns the new paths.
    An existing file there is an error, raised before anything moves."""
    results_dir, to = Path(results_dir), Path(to)
    moves = [(path, to / path.relative_to(results_dir)) for path, _ in drifted(results_dir)]
    taken = [str(target) for _, target in moves if target.exists()]
    if taken:
        raise ValueError(f"{to} already holds {', '.join(taken)}; retire into an empty folder")
    for source, target in moves:
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(source, target)
    return [target for _, target in moves]


def adoptions(study_dir: str | Path, grid_dir: str | Path, seeds: list[int] | None = None,
              free: frozenset[Path] = frozenset()) -> list[tuple[Path, Path, dict[str, Any]]]:
    """(study path, grid path, the adopted record) for every study run with config overrides whose recorded config
    the same method's preset now gives exactly, and whose grid run has no result yet (among ``seeds`` if given).
    ``free``: grid paths to count as empty (the drifted results a ``retire`` is about to move)."""
    study_dir, grid_dir = Path(study_dir), Path(grid_dir)
    found = []
    for path, record in _records(study_dir):
        spec = RunSpec(**record["spec"])
        if not spec.config or (seeds is not None and spec.seed not in seeds):
            continue
        grid_spec = dataclasses.replace(spec, config="")
        if preset_drift(grid_spec, record.get("config")) or (
                grid_spec.result_path(grid_dir).exists() and grid_spec.result_path(grid_dir) not in free):
            continue
        adopted = {**record, "run_id": grid_spec.run_id, "spec": dataclasses.asdict(grid_spec),
                   "adopted_from": {"run_id": spec.run_id, "results": str(path),
                                    "why": f"trained with --config {spec.config}, which the {spec.preset!r} preset "
                                           "has given since: the same config, so it is this grid run"}}
        found.append((path, grid_spec.result_path(grid_dir), adopted))
    targets: dict[Path, list[Path]] = {}
    for path, target, _ in found:
        targets.setdefault(target, []).append(path)
    twice = {target: paths for target, paths in targets.items() if len(paths) > 1}
    if twice:  # two configs that the preset now gives alike: which one is the grid's run is not for us to pick
        raise ValueError("these study runs would each be adopted as the same grid run: " + "; ".join(
            f"{target}: {', '.join(map(str, paths))}" for target, paths in twice.items()) + " (pass --seeds, or "
            "move all but one out of the study folder)")
    return found


def adopt(study_dir: str | Path, grid_dir: str | Path, seeds: list[int] | None = None) -> list[Path]:
    """Write ``adoptions``' records into the grid; returns their paths."""
    return write_adoptions(adoptions(study_dir, grid_dir, seeds))


def write_adoptions(found: list[tuple[Path, Path, dict[str, Any]]]) -> list[Path]:
    """Write each adopted record at its grid path (atomically, one file each); returns the paths."""
    for _, target, record in found:
        write_json(target, record)
    return [target for _, target, _ in found]
