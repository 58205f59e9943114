"""The table of registered ids that ``python -m pomdp_envs`` prints."""

from __future__ import annotations

from dataclasses import dataclass

from pomdp_envs.masks import ObservationMask
from pomdp_envs.registry import registered_ids
from pomdp_envs.tasks import BASE_TASKS, EXTRAS, make_base_env


@dataclass(frozen=True)
class CatalogRow:
    env_id: str
    family: str
    task: str
    mask: str
    kept: int | None  # None when the family's extra is not installed
    total: int | None
    dropped: tuple[str, ...] = ()  # names of the dropped dims, e.g. qvel[0]


def catalog() -> list[CatalogRow]:
    """One row per registered id; builds each base env once to size its masks."""
    layouts = {}
    for name in BASE_TASKS:
        try:
            env, layouts[name] = make_base_env(name)
            env.close()
        except ImportError:
            layouts[name] = None
    rows = []
    for env_id, name, mask in registered_ids():
        layout = layouts[name]
        if layout is None:
            rows.append(CatalogRow(env_id, BASE_TASKS[name].family, name, mask, None, None))
            continue
        resolved = ObservationMask.resolve(mask.split()[0], layout)
        names = layout.dim_names()
        dropped = tuple(names[i] for i in resolved.dropped)
        rows.append(CatalogRow(env_id, BASE_TASKS[name].family, name, mask, len(resolved.kept), layout.size, dropped))
    return rows


def format_markdown(rows: list[CatalogRow]) -> str:
    """One line per base task: the table of docs/envs.md (``python -m pomdp_envs --markdown``)."""
    by_task: dict[str, dict[str, CatalogRow]] = {}
    for row in rows:
        by_task.setdefault(row.task, {})[row.mask] = row
    lines = [
        "| base task | family | source | dims | kept by P | kept by V | D2 drops |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, masks in by_task.items():
        full = masks["F"]
        lines.append(
            f"| {task} | {full.family} | {BASE_TASKS[task].source} | {full.total} | {masks['P'].kept} | "
            f"{masks['V'].kept} | {', '.join(masks['D2'].dropped)} |"
        )
    return "\n".join(lines)


def format_catalog(rows: list[CatalogRow]) -> str:
    header = ("id", "family", "base task", "mask", "kept/total")
    body = [
        (
            r.env_id,
            r.family,
            r.task,
            r.mask,
            f"{r.kept}/{r.total}" if r.kept is not None else f"needs extra '{EXTRAS[r.family]}'",
        )
        for r in rows
    ]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(f"\n{len(rows)} ids over {len(BASE_TASKS)} base tasks")
    return "\n".join(lines)
