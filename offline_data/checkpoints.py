"""The shipped behaviour checkpoints and how they are chosen (D4RL's recipe).

- expert: the checkpoint with the best deterministic return. D4RL took the final policy of
  a finished run; ours are cut short by the CPU budget, and SAC's return dips between
  checkpoints (Hopper went from 2894 at 200k steps to 846 at 220k);
- medium: D4RL's early-stopped policy at "about a third" of the expert's return: of the
  checkpoints up to the first that reaches a third, the one whose return is closest to it
  (SAC's returns can jump past a third between two checkpoints);
- medium-replay: every checkpoint from the start of training up to medium (with ``replay_every``, those at
  multiples of it, and medium: a run checkpointed every 1k steps would make parts of about one episode each).

A task's datasets are versioned by this selection (``pomdp/<task>/<kind>-v<N>``): an export that chooses other
checkpoints makes a new dataset version and keeps the earlier selections in the manifest, so that an earlier
version's datasets, and every result measured on them, can still be collected again.
"""

from __future__ import annotations

import filecmp
import json
from dataclasses import asdict
from pathlib import Path

from offline_data.behavior import CheckpointRecord
from rl_common.io import write_json

SHIPPED_DIR = Path(__file__).parent / "checkpoints"
MANIFEST = SHIPPED_DIR / "manifest.json"
MEDIUM_FRACTION = 1 / 3


def select_checkpoints(records: list[CheckpointRecord], replay_every: int | None = None,
                       expert: CheckpointRecord | None = None) -> dict:
    """``expert``: another run's expert, kept, whose third medium is measured against (a rerun that trained only
    as far as medium; if none of its checkpoints reaches a third, medium is the nearest of all). D4RL's medium and
    expert policies were not one run either."""
    if replay_every is not None and replay_every < 1:
        raise ValueError(f"replay_every must be a positive number of env steps; got {replay_every}")
    if not records:
        raise ValueError("the run has no checkpoints yet")
    records = sorted(records, key=lambda r: r.steps)
    expert = max(records, key=lambda r: r.return_mean) if expert is None else expert
    target = MEDIUM_FRACTION * expert.return_mean
    first = next((i for i, r in enumerate(records) if r.return_mean >= target), len(records) - 1)
    medium = min(records[: first + 1], key=lambda r: abs(r.return_mean - target))
    replay = [r for r in records if r.steps <= medium.steps
              and (replay_every is None or r.steps % replay_every == 0 or r is medium)]
    return {"expert": expert, "medium": medium, "medium_replay": replay}


def shipped_manifest() -> dict:
    return json.loads(MANIFEST.read_text()) if MANIFEST.exists() else {}


SELECTION = ("medium", "expert", "medium_replay")


def dataset_version(task: str, manifest: dict | None = None) -> int:
    """The version of ``task``'s datasets that its current selection of checkpoints makes (0 for a task with no
    shipped checkpoints: its datasets, if any, were made elsewhere)."""
    manifest = shipped_manifest() if manifest is None else manifest
    return int(manifest.get(task, {}).get("dataset_version", 0))


def shipped_run_dir(task: str, manifest: dict | None = None) -> Path:
    """Where ``task``'s current behaviour run is shipped: ``<task>/`` or, for a run exported with a name (a
    retrain whose checkpoints would collide with an earlier run's), ``<task>/<name>/``."""
    manifest = shipped_manifest() if manifest is None else manifest
    return SHIPPED_DIR / manifest.get(task, {}).get("run", task)


def task_selection(task: str, version: int | None = None, manifest: dict | None = None) -> dict:
    """The checkpoints (``medium``, ``expert``, ``medium_replay``) of ``task``'s dataset ``version``
    (None: the current one)."""
    manifest = shipped_manifest() if manifest is None else manifest
    if task not in manifest:
        raise ValueError(f"no shipped checkpoints for {task!r} (have: {sorted(manifest)}); "
                         f"train and export them with scripts/train_behavior.py")
    current = dataset_version(task, manifest)
    if version is None or version == current:
        return {k: manifest[task][k] for k in SELECTION}
    earlier = manifest[task].get("earlier", {})
    if str(version) not in earlier:
        known = sorted([current, *map(int, earlier)])
        raise ValueError(f"{task} has no dataset version {version}; the shipped manifest has {known}")
    return earlier[str(version)]


def _files(selection: dict) -> list[str]:
    return [selection["medium"]["file"], selection["expert"]["file"], *(r["file"] for r in selection["medium_replay"])]


def check_versions_unchanged(task: str, sources: dict[str, Path]) -> None:
    """Refuse to overwrite a shipped checkpoint that a dataset version acts with by other bytes (a retrain that
    came out otherwise): that version's datasets would change under its id. ``sources``: shipped file path under
    ``<task>/`` (``step_*.safetensors``, ``<run>/step_*.safetensors``) -> the file an export would copy there."""
    manifest = shipped_manifest()
    if task not in manifest:
        return
    selections = [manifest[task], *manifest[task].get("earlier", {}).values()]
    used = {file for selection in selections for file in _files(selection)}
    changed = [name for name, source in sorted(sources.items())
               if f"{task}/{name}" in used and (SHIPPED_DIR / task / name).exists()
               and not filecmp.cmp(source, SHIPPED_DIR / task / name, shallow=False)]
    if changed:
        raise ValueError(f"exporting would change {task}'s shipped checkpoints {changed}, which its dataset versions "
                         f"act with; export this run as another task's, or restore the run that made them")


def update_shipped_manifest(task: str, chosen: dict, run: str | None = None, keep_expert: bool = False) -> None:
    """Ship ``chosen``, the selection of a run shipped under ``<task>/`` or, named, under ``<task>/<run>/``
    (with ``keep_expert``, its medium and medium-replay beside the current expert). Other checkpoints than the
    current selection's are a new dataset version; the current selection is kept under ``earlier``."""
    manifest = shipped_manifest()
    folder = task if run is None else f"{task}/{run}"
    if keep_expert and task not in manifest:
        raise ValueError(f"{task} has no shipped expert to keep")

    def shipped(record: CheckpointRecord) -> dict:
        return {**asdict(record), "file": f"{folder}/{Path(record.file).name}"}

    selection = {
        "medium": shipped(chosen["medium"]),
        "expert": manifest[task]["expert"] if keep_expert else shipped(chosen["expert"]),
        "medium_replay": [shipped(r) for r in chosen["medium_replay"]],
    }
    entry = {**selection, "dataset_version": 0, **({"run": folder} if run else {})}
    if task in manifest:
        version, earlier = dataset_version(task, manifest), dict(manifest[task].get("earlier", {}))
        if _files(selection) != _files(manifest[task]):
            earlier[str(version)] = task_selection(task, version, manifest)
            version += 1
        entry = {**selection, "dataset_version": version, **({"run": folder} if run else {}),
                 **({"earlier": earlier} if earlier else {})}
    manifest[task] = entry
    write_json(MANIFEST, manifest)


def markdown_table(manifest: dict | None = None) -> str:
    """The table of the shipped checkpoints (docs/datasets.md), from the manifest (the one source of these numbers)."""
    from offline_data.references import reference_scores

    manifest = shipped_manifest() if manifest is None else manifest
    lines = ["| task | checkpoint | SAC env steps | deterministic return (10 episodes) | D4RL-normalized "
             "| D4RL reference (random / expert) |", "|---|---|---|---|---|---|"]
    for task, chosen in manifest.items():
        low, high = reference_scores(task)
        for name in ("medium", "expert"):
            r = chosen[name]
            lines.append(f"| {task} | {name} | {r['steps']:,} | {r['return_mean']:.0f} ± {r['return_std']:.0f} "
                         f"| {r['normalized']:.1f} | {low:.0f} / {high:.0f} |")
        replay = chosen["medium_replay"]
        lines.append(f"| {task} | medium-replay | {len(replay)} checkpoints up to {replay[-1]['steps']:,} | | | |")
    return "\n".join(lines)
