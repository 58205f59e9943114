"""The sweep's results as the paper's Figure 2: a markdown table (rows are
datasets, columns are methods, cells are mean ± std over seeds of each seed's
mean normalized score, the best of a row in bold), a bar chart per task (a group
per dataset, every seed a dot) and a plot of the POMDP gap and its shares closed.
"""

from __future__ import annotations

import contextlib
import json
import warnings
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np

from benchmarking.methods import METHODS
from benchmarking.runs import ONLINE, RunSpec
from rl_common.io import atomic_path

#: The paper's row order within an env.
KIND_ORDER = {"medium-replay": 0, "medium": 1, "medium-expert": 2, "online": 3}
#: The tasks' order in the Figure-2 table (others after them, by name).
TASK_ORDER = {"Hopper": 0, "Walker2d": 1, "HalfCheetah": 2}


def welch_p(values, baseline, alternative: str = "greater") -> float | None:
    """One-sided Welch t-test of ``values`` against ``baseline`` (H1: its mean is greater, or ``"less"``);
    None with fewer than 2 of either."""
    if len(values) < 2 or len(baseline) < 2:
        return None
    from scipy.stats import ttest_ind

    with warnings.catch_warnings():  # constant samples: scipy warns, and gives NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        p = float(ttest_ind(values, baseline, equal_var=False, alternative=alternative).pvalue)
    return p if np.isfinite(p) else None  # both samples constant: no variance to test against


def format_p(p: float | None) -> str:
    """A p-value as every table prints it: 3 decimals, ``<0.001`` below that, ``–`` where no test ran."""
    return "–" if p is None else "<0.001" if p < 0.001 else f"{p:.3f}"


def load_results(results_dir: str | Path) -> list[dict]:
    """Every run's record under ``results_dir``; hidden folders (a running sweep's ``.checkpoints``, the
    temporary folders of atomic writes) are not read, so a sweep writing there is no reader's concern."""
    records = []
    root = Path(results_dir)
    for path in sorted(root.rglob("*.json")):
        if any(part.startswith(".") for part in path.relative_to(root).parts):
            continue
        try:
            record = json.loads(path.read_text())
        except FileNotFoundError:  # replaced by an atomic write while listed
            continue
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not a valid result file: {err}") from err
        if "spec" in record and "scores" in record:
            records.append(record)
    return records


def column_method(col: str) -> str:
    """The method of a column (``dd`` for ``dd[unet_dim=64]``)."""
    return col.partition("[")[0]


def column_label(col: str) -> str:
    """A column's header: the method's label, with the column's config overrides after it."""
    overrides = col.partition("[")[2][:-1]
    return METHODS[column_method(col)].label + (f" [{overrides}]" if overrides else "")


def score_cells(records: list[dict]) -> tuple[list[str], list[str], dict[tuple[str, str], list[float]]]:
    """Rows (datasets, by task then the paper's kind order), columns (methods in ``METHODS`` order, each one's
    plain runs before its config overrides'; see ``RunSpec.column``) and each cell's per-seed scores."""
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    cell_specs: dict[tuple[str, str], tuple[str, dict]] = {}  # a cell's first run, its spec less the seed
    row_keys: dict[str, tuple] = {}
    seen: set[str] = set()
    for record in records:
        spec = record["spec"]
        run = RunSpec(**spec)
        if run.run_id in seen:  # a copy of a result under another folder of the results would count twice
            raise ValueError(f"the results hold {run.run_id} twice: one result per run, or a cell counts a seed "
                             f"twice")
        seen.add(run.run_id)
        score = record["scores"]["mean_normalized"]
        if score is None or not np.isfinite(score):
            raise ValueError(f"{run.run_id} has the score {score}: a result's score must be a finite number")
        row = run.row
        unseeded = {k: v for k, v in asdict(run).items() if k != "seed"}
        first_id, first = cell_specs.setdefault((row, run.column), (run.run_id, unseeded))
        differ = sorted(k for k in unseeded if unseeded[k] != first[k])
        if differ:  # steps, episodes, preset or time limit: a cell's mean would mix budgets
            raise ValueError(f"{run.run_id} and {first_id} share a cell but differ in "
                             + ", ".join(f"{k} ({unseeded[k]} and {first[k]})" for k in differ)
                             + ": one cell, one budget; put them in different results folders")
        row_keys[row] = (TASK_ORDER.get(spec["task"], len(TASK_ORDER)), spec["task"],
                         KIND_ORDER.get(spec["kind"], len(KIND_ORDER)), spec["kind"],
                         spec.get("dataset_version", 0), spec["mask"])
        cells[(row, run.column)].append(score)
    order = list(METHODS)
    methods = sorted({col for _, col in cells}, key=lambda col: (order.index(column_method(col)), col))
    return sorted(row_keys, key=row_keys.get), methods, cells


#: What ``_mixed`` gives: group -> digest -> (column, mask) -> the seeds of that column and mask trained on it;
#: the digest ``NOT_RECORDED`` holds a mixed group's runs written before the field was recorded.
MixedRuns = dict[str, dict[str, dict[tuple[str, str], list[int]]]]
NOT_RECORDED = ""


def _mixed(records: list[dict], field: str, group) -> MixedRuns:
    """Groups (``group(spec)``) whose runs recorded more than one ``dataset.<field>``, with the seeds of each column
    and mask that trained on each digest, so that a reader sees which runs a mean mixes."""
    seen: MixedRuns = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for record in records:
        spec = RunSpec(**record["spec"])
        digest = (record.get("dataset") or {}).get(field) or NOT_RECORDED
        seen[group(spec)][digest][spec.column, spec.mask].append(spec.seed)
    return {name: {digest: {who: sorted(seeds) for who, seeds in runs.items()}
                   for digest, runs in sorted(digests.items(), key=lambda item: (not item[0], item[0]))}
            for name, digests in sorted(seen.items()) if len(digests.keys() - {NOT_RECORDED}) > 1}


def mixed_datasets(records: list[dict]) -> MixedRuns:
    """Rows whose runs recorded more than one dataset fingerprint (``dataset.sha256``): their cells do not compare
    runs on the same data."""
    return _mixed(records, "sha256", lambda spec: spec.row)


def mixed_collections(records: list[dict]) -> MixedRuns:
    """Datasets whose runs, under any mask, recorded more than one collection fingerprint
    (``dataset.collection_sha256``, which no mask changes): their POMDP gap compares runs on different episodes."""
    return _mixed(records, "collection_sha256", lambda spec: spec.dataset)


def seed_ranges(seeds: list[int]) -> str:
    """``[0, 1, 2, 4]`` as ``0–2, 4``."""
    runs: list[list[int]] = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][-1] + 1:
            runs[-1].append(seed)
        else:
            runs.append([seed])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}{'–' if len(r) > 2 else ', '}{r[-1]}" for r in runs)


def describe_mixed(mixed: MixedRuns) -> str:
    """A markdown list, an item per group: each digest's first 12 hex digits with the methods and seeds that trained
    on it (and their mask, where the group's runs have several)."""
    order = list(METHODS)
    parts = []
    for name, digests in mixed.items():
        several_masks = len({mask for runs in digests.values() for _, mask in runs}) > 1
        clauses = []
        for digest, runs in digests.items():
            ranked = sorted(runs.items(), key=lambda item: (order.index(column_method(item[0][0])), item[0]))
            listed = ", ".join(column_label(column) + (f" on {mask}" if several_masks else "")
                               + f" seed{'s' if len(seeds) > 1 else ''} {seed_ranges(seeds)}"
                               for (column, mask), seeds in ranked)
            clauses.append(f"`{digest[:12]}` ({listed})" if digest else f"not recorded ({listed})")
        parts.append(f"- {name}: " + "; ".join(clauses))
    return "\n".join(parts)


def unchecked_collections(records: list[dict], full: str = "F") -> dict[str, int]:
    """Datasets with runs on the full state whose runs, under any mask, include some that recorded no collection
    fingerprint (written before it was), with their count: ``mixed_collections`` cannot vouch for their gap."""
    gap_datasets = {RunSpec(**r["spec"]).dataset for r in records if r["spec"]["mask"] == full}
    missing: dict[str, int] = defaultdict(int)
    for record in records:
        spec = RunSpec(**record["spec"])
        if spec.dataset in gap_datasets and not (record.get("dataset") or {}).get("collection_sha256"):
            missing[spec.dataset] += 1
    return dict(sorted(missing.items()))


#: The comparison the table marks: FutureDD's cell gets a dagger where it beats DD's with p < SIGNIFICANCE.
MARKED = ("futuredd", "dd")
SIGNIFICANCE = 0.05


def format_cell(scores: list[float], count: bool = False) -> str:
    """mean ± std (ddof=1) over seeds, or the one value and n=1; ``count`` adds n to a cell of several too."""
    if len(scores) == 1:  # one seed has no spread to show: "± 0.0" would read as a measured std
        return f"{scores[0]:.1f} (n=1)"
    return f"{np.mean(scores):.1f} ± {np.std(scores, ddof=1):.1f}" + (f" (n={len(scores)})" if count else "")


def markdown_table(records: list[dict]) -> str:
    rows, methods, cells = score_cells(records)
    if not rows:
        raise ValueError("no results to tabulate")
    header = "| dataset | " + " | ".join(column_label(m) for m in methods) + " |"
    lines = [header, "|---|" + "---|" * len(methods)]
    marked = False
    counts = sorted({len(v) for v in cells.values()})
    for row in rows:
        # As printed, so that equal cells are both bold; a row of one method has no best.
        means = {m: round(float(np.mean(cells[(row, m)])), 1) for m in methods if cells.get((row, m))}
        best = max(means.values()) if len(means) > 1 else None
        out = []
        for m in methods:
            scores = cells.get((row, m))
            if not scores:
                out.append("–")
                continue
            text = format_cell(scores, count=len(counts) > 1)  # n in every cell where cells' n differ
            text = f"**{text}**" if means[m] == best else text
            if m == MARKED[0]:
                p = welch_p(scores, cells.get((row, MARKED[1]), []))
                if p is not None and p < SIGNIFICANCE:
                    text, marked = f"{text} †", True
            out.append(text)
        lines.append(f"| {row} | " + " | ".join(out) + " |")
    seeds = "/".join(str(c) for c in counts) + (" seed" if counts == [1] else " seeds")
    lines.append("")
    single = " (n=1: a single seed, no std)" if 1 in counts else ""
    dagger = (f" †: {METHODS[MARKED[0]].label} above {METHODS[MARKED[1]].label}, one-sided Welch t-test "
              f"p < {SIGNIFICANCE}." if marked else "")
    lines.append(f"Normalized score (D4RL, x100): mean ± std (ddof=1) over {seeds}{single} of each seed's mean over "
                 f"its evaluation episodes; the best of each row in bold (a row of one method has none).{dagger} "
                 f"Training budget: {budgets(records, methods)}.")
    return "\n".join(lines)


def latent_table(records: list[dict]) -> str | None:
    """Each latent method's KL(q || N(0, I)) at the end of training (``train_losses.kl_standard``), by the score
    table's rows and columns: near 0, the latent collapsed. None where no run recorded one (runs written
    before the KL was recorded, and DD and the baselines, which have no latent)."""
    kls: dict[tuple[str, str], list[float]] = defaultdict(list)
    for record in records:
        kl = (record.get("train_losses") or {}).get("kl_standard")
        if kl is not None:
            run = RunSpec(**record["spec"])
            kls[(run.row, run.column)].append(kl)
    if not kls:
        return None
    rows, methods, _ = score_cells(records)  # the score table's order, kept to the cells with a KL
    methods = [m for m in methods if m in {col for _, col in kls}]
    rows = [row for row in rows if row in {r for r, _ in kls}]
    lines = ["| dataset | " + " | ".join(f"KL, {column_label(m)}" for m in methods) + " |",
             "|---|" + "---|" * len(methods)]
    for row in rows:
        cells = [kls.get((row, m)) for m in methods]
        lines.append(f"| {row} | " + " | ".join(
            f"{np.mean(c):.3f} (n={len(c)})" if c else "–" for c in cells) + " |")
    return ("\n".join(lines) + "\n\nKL(q ‖ N(0, I)) in nats, averaged over each run's last training steps "
            "(`train_losses`), then over the seeds that recorded it (n): near 0, the latent collapsed and z is noise "
            "the denoiser has to model.")


def budgets(records: list[dict], methods: list[str]) -> str:
    """Each column's training steps as the table's note states them: gradient steps offline, env steps online."""
    steps: dict[str, set[int]] = defaultdict(set)
    for record in records:
        steps[RunSpec(**record["spec"]).column].add(int(record["spec"]["steps"]))
    return "; ".join(f"{column_label(m)} " + " or ".join(f"{n:,}" for n in sorted(steps[m]))
                     + (" gradient steps" if METHODS[column_method(m)].offline else " env steps") for m in methods)


#: The smallest POMDP gap (normalized points) whose shares the gap table shows: below it the mask costs the
#: reference nothing measurable, and a share of a near-zero gap is noise in the hundreds of percent. A gap must
#: also be significant (the reference higher on the full state, one-sided Welch p < ``SIGNIFICANCE``): a share
#: of a gap smaller than its seeds' spread is that spread's noise (1.4 points over a std of 7.9 read 3264%).
MIN_GAP = 1.0


def pomdp_gap_table(records: list[dict], partial: str = "D2", full: str = "F", reference: str = "dd") -> str:
    """The POMDP gap per dataset: ``reference`` on the full state minus ``reference`` under the ``partial`` mask,
    and the share of it each method closes under the mask, (method - reference) / gap, where the gap is measured
    (``MIN_GAP``)."""
    rows, methods, cells = score_cells(records)
    specs = {RunSpec(**record["spec"]).row: RunSpec(**record["spec"]) for record in records}
    by_dataset: dict[str, dict[str, str]] = {}
    for row in rows:  # in the score table's order
        spec = specs[row]
        if spec.kind != ONLINE:
            by_dataset.setdefault(spec.dataset, {})[spec.mask] = row
    others = [m for m in methods if m != reference and METHODS[column_method(m)].offline]  # online: no dataset row
    lines = [f"| dataset | {METHODS[reference].label} on {full} | {METHODS[reference].label} on {partial} | gap | "
             "p (gap > 0) | " + " | ".join(f"share closed: {column_label(m)}" for m in others) + " |",
             "|---|---|---|---|---|" + "---|" * len(others)]
    for dataset, rows in by_dataset.items():
        full_scores = cells.get((rows.get(full), reference))
        partial_scores = cells.get((rows.get(partial), reference))
        if not full_scores or not partial_scores:
            continue
        gap, p, measured = measure_gap(full_scores, partial_scores)
        shares = [share_cell(cells.get((rows[partial], m)), partial_scores, gap) if measured else "–"
                  for m in others]
        lines.append(f"| {dataset} | {format_cell(full_scores)} | {format_cell(partial_scores)} | {gap:.1f} | "
                     f"{format_p(p)} | " + " | ".join(shares) + " |")
    if len(lines) == 2:
        raise ValueError(f"no dataset has {METHODS[reference].label} results under both {full} and {partial}")
    lines += ["", f"Gap: the mean normalized score of {METHODS[reference].label} on the full state ({full}) minus "
              f"under {partial}. Share closed: (method − {METHODS[reference].label}) / gap, both under {partial}; "
              f"negative where the method scores below it. p: one-sided Welch t-test, H1: {METHODS[reference].label} "
              f"scores higher on {full} (– with fewer than 2 seeds on a side). Shares are shown only where the gap "
              f"is measured: at least {MIN_GAP:g} point and p < {SIGNIFICANCE}; elsewhere (–) there is no gap "
              "to close that its seeds can tell from noise. The p after a share: one-sided Welch t-test that the "
              f"method scores above {METHODS[reference].label} under {partial} (below, for a negative share; none "
              f"with fewer than 2 seeds on a side); a share whose p is not below {SIGNIFICANCE} is a difference its "
              "seeds cannot tell from noise."]
    return "\n".join(lines)


def share_cell(scores: list[float] | None, reference_scores: list[float], gap: float) -> str:
    """``(method - reference) / gap`` in percent, with the p that the method differs from the reference that way
    (a share is only as sure as that difference); ``–`` without scores."""
    if not scores:
        return "–"
    share, p = gap_share(scores, reference_scores, gap)
    return f"{share:.0f}%" if p is None else f"{share:.0f}% (p {format_p(p)})"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    plt = _pyplot()
    path = Path(path)
    with atomic_path(path) as tmp:  # tmp keeps the name, so the format follows its extension
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def method_colors(columns: list[str]) -> dict[str, tuple]:
    """A colour per column, by its place in ``columns``: the plots of one report share a mapping, so a method has
    one colour in all of them."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(columns) <= 10 else "tab20"]
    return {column: cmap(i % cmap.N) for i, column in enumerate(columns)}


def _row_specs(records: list[dict]) -> dict[str, RunSpec]:
    """A run of each row (task, kind, mask and dataset version are a row's, the seed is any one's)."""
    return {run.row: run for run in (RunSpec(**record["spec"]) for record in records)}


def _seed_offsets(n: int, width: float) -> np.ndarray:
    """Where a bar's seed dots sit across it: evenly over its middle half, so that dots of equal scores stay apart
    and a render is the same every time."""
    return np.linspace(-width / 4, width / 4, n) if n > 1 else np.zeros(1)


def _mask_label(label: str, mask: str, full: str) -> str:
    return f"{label} on {mask}" + (" (full state)" if mask == full else "")


#: The hatches of bars under the other masks than a score plot's main one, in its masks' order (the full state first).
HATCHES = ("///", "xxx", "...", "\\\\\\", "+++")


def _score_groups(records: list[dict], partial: str, full: str):
    """The table's rows, columns and cells, a run of each row, the masks (``partial`` first, then ``full``, then
    the others) and each dataset's rows by mask, in the table's row order."""
    rows, columns, cells = score_cells(records)
    if not rows:
        raise ValueError("no results to plot")
    specs = _row_specs(records)
    masks = sorted({spec.mask for spec in specs.values()}, key=lambda m: (m != partial, m != full, m))
    groups: dict[str, dict[str, str]] = {}  # dataset -> mask -> row, in the table's row order
    for row in rows:
        groups.setdefault(specs[row].dataset, {})[specs[row].mask] = row
    return rows, columns, cells, specs, masks, groups


def _score_bars(groups: dict[str, dict[str, str]], columns: list[str], masks: list[str], cells: dict):
    """Each (method, mask)'s bars: their x (a slot per method and mask with runs, within its dataset's group),
    their means and their seeds' scores; and the bars' width."""
    slots = {dataset: [(column, mask) for column in columns for mask in masks
                       if cells.get((by_mask.get(mask), column))] for dataset, by_mask in groups.items()}
    width = 0.8 / max(len(s) for s in slots.values())
    bars: dict[tuple[str, str], tuple[list[float], list[float], list[list[float]]]] = {}
    for x, (dataset, group) in enumerate(slots.items()):
        for j, (column, mask) in enumerate(group):
            scores = cells[(groups[dataset][mask], column)]
            xs, means, seeds = bars.setdefault((column, mask), ([], [], []))
            xs.append(x + (j - (len(group) - 1) / 2) * width)
            means.append(float(np.mean(scores)))
            seeds.append(scores)
    return bars, width


def _draw_score_bars(ax, bars: dict, width: float, columns: list[str], masks: list[str], colors: dict[str, tuple],
                     full: str) -> None:
    """The bars, solid under the main mask and hatched under the others, each with its seeds as dots."""
    hatches = {mask: HATCHES[(i - 1) % len(HATCHES)] for i, mask in enumerate(masks) if i}
    for column, mask in sorted(bars, key=lambda key: (columns.index(key[0]), masks.index(key[1]))):
        xs, means, seeds = bars[(column, mask)]
        color = colors[column]
        if mask == masks[0]:
            ax.bar(xs, means, width, color=color, label=column_label(column), zorder=2)
        else:
            ax.bar(xs, means, width, facecolor=(*color[:3], 0.2), edgecolor=color, hatch=hatches[mask],
                   linewidth=1.2, label=_mask_label(column_label(column), mask, full), zorder=2)
        dot_x = np.concatenate([x + _seed_offsets(len(s), width) for x, s in zip(xs, seeds, strict=True)])
        ax.scatter(dot_x, np.concatenate(seeds), s=14, color="black", alpha=0.75, linewidths=0, zorder=3,
                   gid=f"seeds:{column}:{mask}")


def _score_tick_labels(groups: dict[str, dict[str, str]], rows: list[str],
                       specs: dict[str, RunSpec]) -> tuple[list[str], list[int]]:
    """A label per dataset group (its kind, the task where there are several, the version where a task's datasets
    have several) and the groups of online rows."""
    several_tasks = len({spec.task for spec in specs.values()}) > 1
    labels, online = [], []
    for x, dataset in enumerate(groups):
        spec = specs[next(iter(groups[dataset].values()))]
        kind = "online\n(on the env)" if spec.kind == ONLINE else spec.kind
        versions = {specs[r].dataset_version for r in rows if specs[r].task == spec.task and specs[r].kind != ONLINE}
        if spec.kind != ONLINE and len(versions) > 1:  # one version throughout: the axis label names it
            kind += f" (v{spec.dataset_version})"
        labels.append(f"{spec.task}\n{kind}" if several_tasks else kind)
        if spec.kind == ONLINE:
            online.append(x)
    return labels, online


def _score_frame(ax, n_groups: int, labels: list[str], online: list[int], specs: dict[str, RunSpec],
                 masks: list[str]) -> None:
    """The dotted line before the online group, the ticks, the axis labels, the grid and the legend."""
    for x in online:
        if x:
            ax.axvline(x - 0.5, color="0.6", linestyle=":", linewidth=1)
    ax.set_xticks(range(n_groups), labels)
    ax.set_xlim(-0.5, n_groups - 0.5)
    versions = {spec.dataset_version for spec in specs.values() if spec.kind != ONLINE}
    ax.set_xlabel("dataset" + (f" (version {versions.pop()})" if len(versions) == 1 and min(versions) else ""))
    ax.set_ylabel("normalized score (D4RL, ×100)")
    ax.axhline(0, color="black", linewidth=0.5)
    ax.grid(axis="y", color="0.9", zorder=0)
    ax.set_axisbelow(True)
    from matplotlib.lines import Line2D

    handles, names = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], marker="o", linestyle="", color="black", alpha=0.75, markersize=4))
    names.append("a seed (bar: the seeds' mean)")
    ax.legend(handles, names, title=f"under mask {masks[0]}", fontsize="small", title_fontsize="small",
              loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False)


def score_axes(records: list[dict], ax, partial: str = "D2", full: str = "F",
               colors: dict[str, tuple] | None = None):
    """Draw the scores of ``records`` on ``ax``: a group per dataset (the online methods' row its own group, last,
    past a dotted line), in each a bar per method under the main mask (``partial`` where runs have it), its mean
    over seeds, with the method's runs under another mask (``full``: DD on the full state) as a hatched bar right
    beside it, and every seed's score as a dot over its bar. A method draws bars only where it has runs. The bars
    of a method under a mask are one ``BarContainer`` labelled as the legend shows it, their seeds one scatter
    whose gid is ``seeds:<column>:<mask>``. Returns ``ax``."""
    rows, columns, cells, specs, masks, groups = _score_groups(records, partial, full)
    colors = colors or method_colors(columns)
    bars, width = _score_bars(groups, columns, masks, cells)
    _draw_score_bars(ax, bars, width, columns, masks, colors, full)
    labels, online = _score_tick_labels(groups, rows, specs)
    _score_frame(ax, len(groups), labels, online, specs, masks)
    return ax


def bar_chart(records: list[dict], path: str | Path, title: str = "", colors: dict[str, tuple] | None = None) -> Path:
    """The scores of ``records`` as ``score_axes`` draws them, saved to ``path`` (its extension picks the format)."""
    plt = _pyplot()
    rows, _, _ = score_cells(records)
    specs = _row_specs(records)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len({specs[r].dataset for r in rows}) + 2.5), 4))
    score_axes(records, ax, colors=colors)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def measure_gap(full_scores: list[float], partial_scores: list[float]) -> tuple[float, float | None, bool]:
    """The POMDP gap, mean(full) - mean(partial); its p (one-sided Welch, H1: higher on the full state); and whether
    it is measured: at least ``MIN_GAP`` and p < ``SIGNIFICANCE``."""
    gap = float(np.mean(full_scores) - np.mean(partial_scores))
    p = welch_p(full_scores, partial_scores)
    return gap, p, gap >= MIN_GAP and p is not None and p < SIGNIFICANCE


def gap_share(scores: list[float], reference_scores: list[float], gap: float) -> tuple[float, float | None]:
    """The share of ``gap`` a method closes, 100 * (method - reference) / gap in percent, and the p (one-sided
    Welch) that the method differs from the reference that way; None with fewer than 2 seeds on a side."""
    share = float(100 * (np.mean(scores) - np.mean(reference_scores)) / gap)
    return share, welch_p(scores, reference_scores, "greater" if share >= 0 else "less")


def _gap_datasets(records: list[dict], partial: str, full: str, reference: str):
    """The table's columns and cells, a run of each row, each offline dataset's rows by mask, ``reference``'s
    scores (full, partial) by dataset, and the datasets that have both; ValueError where none has."""
    rows, columns, cells = score_cells(records)
    specs = _row_specs(records)
    by_dataset: dict[str, dict[str, str]] = {}
    for row in rows:
        if specs[row].kind != ONLINE:
            by_dataset.setdefault(specs[row].dataset, {})[specs[row].mask] = row
    pairs = {dataset: (cells.get((rows_.get(full), reference)), cells.get((rows_.get(partial), reference)))
             for dataset, rows_ in by_dataset.items()}
    datasets = [dataset for dataset, (f, p) in pairs.items() if f and p]
    if not datasets:
        raise ValueError(f"no dataset has {METHODS[reference].label} results under both {full} and {partial}")
    return columns, cells, specs, by_dataset, pairs, datasets


def _draw_gap(ax_gap, x: int, dataset: str, full_scores: list[float], partial_scores: list[float]):
    """The dataset's gap bar, with ±1 standard error from the seeds and its p over it; returns ``measure_gap``'s
    gap and whether it is measured."""
    gap, p, measured = measure_gap(full_scores, partial_scores)
    spread = (np.sqrt(np.var(full_scores, ddof=1) / len(full_scores)
                      + np.var(partial_scores, ddof=1) / len(partial_scores))
              if min(len(full_scores), len(partial_scores)) > 1 else None)
    ax_gap.bar(x, gap, 0.5, yerr=spread, capsize=4, color="0.3" if measured else "white", edgecolor="0.3",
               linewidth=1.2, zorder=2, label=dataset)
    ax_gap.annotate(f"p {format_p(p)}", (x, max(gap, 0) + (spread or 0)), xytext=(0, 3),
                    textcoords="offset points", ha="center", va="bottom", fontsize="x-small")
    return gap, measured


def _add_shares(ax_share, x: int, gap: float, measured: bool, present: list[str], method_scores: dict,
                partial_scores: list[float], width: float, shares: dict) -> None:
    """Adds each present method's share of the dataset's gap to ``shares`` (x, share, whether its p is below
    ``SIGNIFICANCE``), or says on ``ax_share`` why the dataset has none."""
    if not measured or not present:
        ax_share.text(x, 0.5, "no measured gap" if not measured else "no other method", rotation=90,
                      ha="center", va="center", color="0.45", fontsize="small",
                      bbox={"facecolor": "white", "edgecolor": "none", "pad": 1},
                      transform=ax_share.get_xaxis_transform())
        return
    for j, m in enumerate(present):
        share, share_p = gap_share(method_scores[m], partial_scores, gap)
        xs, values, sure = shares[m]
        xs.append(x + (j - (len(present) - 1) / 2) * width)
        values.append(share)
        sure.append(share_p is not None and share_p < SIGNIFICANCE)


def _draw_shares(ax_share, shares: dict, width: float, colors: dict[str, tuple]) -> None:
    """A method's share bars, pale where its p is not below ``SIGNIFICANCE``, each with its percentage."""
    for m, (xs, values, sure) in shares.items():
        if not xs:
            continue
        color = colors[m]
        bars = ax_share.bar(xs, values, width, color=[(*color[:3], 1.0 if s else 0.35) for s in sure],
                            edgecolor=color, linewidth=1, label=column_label(m), zorder=2)
        for bar, value in zip(bars, values, strict=True):
            ax_share.annotate(f"{value:.0f}%", (bar.get_x() + bar.get_width() / 2, value),
                              xytext=(0, 2 if value >= 0 else -2), textcoords="offset points", ha="center",
                              va="bottom" if value >= 0 else "top", fontsize="xx-small")


def _gap_frame(ax_gap, ax_share, datasets: list[str], specs: dict[str, RunSpec], by_dataset: dict,
               partial: str) -> None:
    """Both axes' zero line, grid and dotted lines between tasks; the datasets' ticks, and over them each task's
    name (with its datasets' version where they share one)."""
    tasks = [specs[by_dataset[d][partial]].task for d in datasets]
    versions = {task: {specs[by_dataset[d][partial]].dataset_version for d, t in zip(datasets, tasks, strict=True)
                       if t == task} for task in tasks}
    labels = []  # the kind, and the version where a task's datasets have several; one version: the task's header
    for dataset, task in zip(datasets, tasks, strict=True):
        spec = specs[by_dataset[dataset][partial]]
        labels.append(spec.kind + (f" (v{spec.dataset_version})" if len(versions[task]) > 1 else ""))
    for ax in (ax_gap, ax_share):
        ax.axhline(0, color="black", linewidth=0.5)
        ax.grid(axis="y", color="0.9", zorder=0)
        ax.set_axisbelow(True)
        ax.set_xlim(-0.5, len(datasets) - 0.5)
        for x in range(1, len(datasets)):
            if tasks[x] != tasks[x - 1]:
                ax.axvline(x - 0.5, color="0.6", linestyle=":", linewidth=1)
    ax_share.axhline(100, color="0.4", linestyle="--", linewidth=0.8)
    ax_share.set_xticks(range(len(datasets)), labels, fontsize="small")
    ax_gap.margins(y=0.15)  # room for the p over the highest bar
    for task in dict.fromkeys(tasks):  # each task's name (and its datasets' one version) over its datasets
        xs = [x for x, t in enumerate(tasks) if t == task]
        version = next(iter(versions[task])) if len(versions[task]) == 1 else 0
        header = task + (f" (datasets v{version})" if version else "")
        ax_gap.text((xs[0] + xs[-1]) / 2, 1.02, header, ha="center", va="bottom", fontweight="bold",
                    transform=ax_gap.get_xaxis_transform())


def _gap_legends(ax_gap, ax_share, ref: str, partial: str, full: str) -> None:
    """Both axes' y labels and legends."""
    ax_gap.set_ylabel(f"gap: {ref} on {full} − on {partial}\n(normalized points)")
    ax_share.set_ylabel(f"share of the gap closed\nunder {partial} (%)")
    from matplotlib.patches import Patch

    ax_gap.legend([Patch(facecolor="0.3", edgecolor="0.3"), Patch(facecolor="white", edgecolor="0.3")],
                  [f"measured: ≥ {MIN_GAP:g} point, p < {SIGNIFICANCE}", "not measured (no shares)"],
                  fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False,
                  title=f"error bar: ±1 standard error, from the seeds\np: one-sided Welch t-test, {ref} higher "
                        f"on {full}", title_fontsize="small")
    handles, names = ax_share.get_legend_handles_labels()
    handles += [Patch(facecolor=(0.5, 0.5, 0.5, 0.35), edgecolor="0.5")]
    names += [f"pale: seeds cannot tell it from {ref} (p ≥ {SIGNIFICANCE})"]
    ax_share.legend(handles, names, fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False,
                    title="dashed line: closes the whole gap", title_fontsize="small")


def gap_axes(records: list[dict], ax_gap, ax_share, partial: str = "D2", full: str = "F", reference: str = "dd",
             colors: dict[str, tuple] | None = None) -> list[str]:
    """Draw the POMDP gap table's content on two axes that share x, a slot per dataset with ``reference`` on both
    masks: on ``ax_gap`` the gap (``measure_gap``; ±1 standard error of the difference of the two means, from the
    seeds; solid where measured), on ``ax_share`` each offline method's share of it (``gap_share``) where it is
    measured, pale where its p is not below ``SIGNIFICANCE``. A method's share bars are one ``BarContainer``
    labelled with the method. Returns the datasets, in the order drawn; raises ValueError where none has
    ``reference`` under both masks."""
    columns, cells, specs, by_dataset, pairs, datasets = _gap_datasets(records, partial, full, reference)
    colors = colors or method_colors(columns)
    others = [m for m in columns if m != reference and METHODS[column_method(m)].offline]
    shares: dict[str, tuple[list[float], list[float], list[bool]]] = {m: ([], [], []) for m in others}
    width = 0.8 / max(len(others), 1)
    for x, dataset in enumerate(datasets):
        full_scores, partial_scores = pairs[dataset]
        gap, measured = _draw_gap(ax_gap, x, dataset, full_scores, partial_scores)
        row = by_dataset[dataset][partial]
        present = [m for m in others if cells.get((row, m))]
        _add_shares(ax_share, x, gap, measured, present, {m: cells[(row, m)] for m in present}, partial_scores,
                    width, shares)
    _draw_shares(ax_share, shares, width, colors)
    _gap_frame(ax_gap, ax_share, datasets, specs, by_dataset, partial)
    _gap_legends(ax_gap, ax_share, METHODS[reference].label, partial, full)
    return datasets


def gap_chart(records: list[dict], path: str | Path, partial: str = "D2", full: str = "F", reference: str = "dd",
              colors: dict[str, tuple] | None = None) -> Path | None:
    """The POMDP gap and the shares of it closed, as ``gap_axes`` draws them, saved to ``path``; None where no
    dataset has ``reference`` under both masks."""
    plt = _pyplot()
    fig, (ax_gap, ax_share) = plt.subplots(2, 1, sharex=True, figsize=(12, 6.5), height_ratios=(1, 1.4))
    try:
        datasets = gap_axes(records, ax_gap, ax_share, partial, full, reference, colors)
    except ValueError:
        plt.close(fig)
        return None
    fig.set_figwidth(max(6.0, 1.4 * len(datasets) + 2))
    ref = METHODS[reference].label
    fig.suptitle(f"The POMDP gap ({ref} on the full state {full} minus {ref} under {partial}) and the share of it "
                 f"each method closes under {partial}", fontsize="medium")
    fig.tight_layout()
    return _save(fig, path)


def render_results(out: str | Path) -> str:
    """table.md: the scores, then the POMDP gap where DD ran on the full state (mask F) too; a score plot per task
    (``scores_<task>.png``) and, with that gap, ``pomdp_gap.png``."""
    out = Path(out)
    records = load_results(out)
    if not records:
        raise FileNotFoundError(f"no run results (<dataset>/<method>/seed<N>.json) under {out}")
    parts = [markdown_table(records)]
    mixed = mixed_datasets(records)
    if mixed:  # said in the table, where a reader of the numbers sees it
        parts.append("**Warning: runs of these rows trained on different data** (their datasets' fingerprints "
                     "differ; collected again on other software, or on a CPU of another SIMD level, the runs' "
                     "`machine.cpu_capability`?), each fingerprint with the runs that trained on it:\n\n"
                     + describe_mixed(mixed))
    with contextlib.suppress(ValueError):  # no DD on F yet: no gap to show
        parts.append(pomdp_gap_table(records))
        collections = mixed_collections(records)
        if collections:
            parts.append("**Warning: runs of these datasets trained on different collections** (under F and D2 "
                         "alike; `dataset.collection_sha256`), each with the runs that trained on it:\n\n"
                         + describe_mixed(collections))
        unchecked = unchecked_collections(records)
        if unchecked:
            parts.append("Collections unchecked: these datasets' runs include some that recorded no "
                         "`dataset.collection_sha256` (written before it was), so whether F and D2 trained on the "
                         "same episodes is not known: " + ", ".join(f"{name} ({n} runs)"
                                                                    for name, n in unchecked.items()))
    latents = latent_table(records)
    if latents:
        parts.append(latents)
    with atomic_path(out / "table.md") as tmp:
        tmp.write_text("\n\n".join(parts) + "\n")
    tasks = sorted({r["spec"]["task"] for r in records})
    colors = method_colors(score_cells(records)[1])  # a method's colour is the same in every plot
    plots = [bar_chart([r for r in records if r["spec"]["task"] == task], out / f"scores_{task.lower()}.png",
                       title=task, colors=colors) for task in tasks]
    gap = gap_chart(records, out / "pomdp_gap.png", colors=colors)
    plots += [gap] if gap else []
    return "\n\n".join(parts) + f"\n\ntable: {out / 'table.md'}\nplots: " + ", ".join(map(str, plots))
