"""The sweep's results as the paper's Figure 2: a markdown table (rows are
datasets, columns are methods, cells are mean ± std over seeds of each seed's
mean normalized score, the best of a row in bold) and a grouped bar chart.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarking.methods import METHODS
from benchmarking.runs import RunSpec

#: The paper's row order within an env.
KIND_ORDER = {"medium-replay": 0, "medium": 1, "medium-expert": 2, "online": 3}


def welch_p(values, baseline, alternative: str = "greater") -> float | None:
    """One-sided Welch t-test of ``values`` against ``baseline`` (H1: its mean is greater, or ``"less"``);
    None with fewer than 2 of either."""
    if len(values) < 2 or len(baseline) < 2:
        return None
    from scipy.stats import ttest_ind

    return float(ttest_ind(values, baseline, equal_var=False, alternative=alternative).pvalue)


def load_results(results_dir: str | Path) -> list[dict]:
    records = []
    for path in sorted(Path(results_dir).rglob("*.json")):
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not a valid result file: {err}") from err
        if "spec" in record and "scores" in record:
            records.append(record)
    return records


def score_cells(records: list[dict]) -> tuple[list[str], list[str], dict[tuple[str, str], list[float]]]:
    """Rows (datasets, by task then the paper's kind order), methods (in ``METHODS`` order) and each cell's
    per-seed scores."""
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    row_keys: dict[str, tuple] = {}
    for record in records:
        spec = record["spec"]
        row = RunSpec(**spec).row
        row_keys[row] = (spec["task"], KIND_ORDER.get(spec["kind"], len(KIND_ORDER)), spec["kind"], spec["mask"])
        cells[(row, spec["method"])].append(record["scores"]["mean_normalized"])
    methods = [m for m in METHODS if any(method == m for _, method in cells)]
    return sorted(row_keys, key=row_keys.get), methods, cells


def markdown_table(records: list[dict]) -> str:
    rows, methods, cells = score_cells(records)
    if not rows:
        raise ValueError("no results to tabulate")
    header = "| dataset | " + " | ".join(METHODS[m].label for m in methods) + " |"
    lines = [header, "|---|" + "---|" * len(methods)]
    for row in rows:
        means = {m: float(np.mean(cells[(row, m)])) for m in methods if cells.get((row, m))}
        best = max(means.values())
        out = []
        for m in methods:
            scores = cells.get((row, m))
            if not scores:
                out.append("–")
                continue
            # One seed has no spread to show: "± 0.0" would read as a measured std.
            text = f"{np.mean(scores):.1f} ± {np.std(scores):.1f}" if len(scores) > 1 else f"{scores[0]:.1f} (n=1)"
            out.append(f"**{text}**" if means[m] == best else text)
        lines.append(f"| {row} | " + " | ".join(out) + " |")
    counts = sorted({len(v) for v in cells.values()})
    seeds = "/".join(str(c) for c in counts) + (" seed" if counts == [1] else " seeds")
    lines.append("")
    single = " (n=1: a single seed, no std)" if 1 in counts else ""
    lines.append(f"Normalized score (D4RL, x100): mean ± std over {seeds}{single} of each seed's mean over its "
                 f"evaluation episodes; the best of each row in bold.")
    return "\n".join(lines)


def bar_chart(records: list[dict], path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, methods, cells = score_cells(records)
    x = np.arange(len(rows))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(rows) + 2), 4))
    for i, m in enumerate(methods):
        means = [np.mean(cells[(r, m)]) if cells.get((r, m)) else np.nan for r in rows]
        stds = [np.std(cells[(r, m)]) if cells.get((r, m)) else 0.0 for r in rows]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=METHODS[m].label)
    ax.set_xticks(x, rows)
    ax.set_ylabel("normalized score")
    ax.axhline(0, color="black", linewidth=0.5)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
