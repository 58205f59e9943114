"""The shipped behaviour checkpoints and how they are chosen (D4RL's recipe).

- expert: the checkpoint with the best deterministic return. D4RL took the final policy of
  a finished run; ours are cut short by the CPU budget, and SAC's return dips between
  checkpoints (Hopper went from 2894 at 200k steps to 846 at 220k);
- medium: D4RL's early-stopped policy at "about a third" of the expert's return: of the
  checkpoints up to the first that reaches a third, the one whose return is closest to it
  (SAC's returns can jump past a third between two checkpoints);
- medium-replay: every checkpoint from the start of training up to medium.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from offline_data.behavior import CheckpointRecord
from offline_data.safe_io import write_json

SHIPPED_DIR = Path(__file__).parent / "checkpoints"
MANIFEST = SHIPPED_DIR / "manifest.json"
MEDIUM_FRACTION = 1 / 3


def select_checkpoints(records: list[CheckpointRecord]) -> dict:
    if not records:
        raise ValueError("the run has no checkpoints yet")
    records = sorted(records, key=lambda r: r.steps)
    expert = max(records, key=lambda r: r.return_mean)
    target = MEDIUM_FRACTION * expert.return_mean
    first = next(i for i, r in enumerate(records) if r.return_mean >= target)
    medium = min(records[: first + 1], key=lambda r: abs(r.return_mean - target))
    return {"expert": expert, "medium": medium, "medium_replay": [r for r in records if r.steps <= medium.steps]}


def shipped_manifest() -> dict:
    return json.loads(MANIFEST.read_text()) if MANIFEST.exists() else {}


def update_shipped_manifest(task: str, chosen: dict) -> None:
    manifest = shipped_manifest()

    def shipped(record: CheckpointRecord) -> dict:
        return {**asdict(record), "file": f"{task}/{Path(record.file).name}"}

    manifest[task] = {
        "medium": shipped(chosen["medium"]),
        "expert": shipped(chosen["expert"]),
        "medium_replay": [shipped(r) for r in chosen["medium_replay"]],
    }
    write_json(MANIFEST, manifest)


def markdown_table(manifest: dict | None = None) -> str:
    """The README's table of the shipped checkpoints, from the manifest (the one source of these numbers)."""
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
