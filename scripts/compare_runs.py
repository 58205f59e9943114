"""Two results folders' runs compared cell by cell: is a change (a config override, a new preset) better or worse?

    python scripts/compare_runs.py results/figure2 results/normalizer_study --out results/normalizer_study/compare.md

A cell is a dataset row and a method; the runs of folder B are set against folder A's runs of the same row,
method and steps, whatever config overrides either has (so ``results/figure2``'s DD, with none, meets
``obs_normalization=cdf``'s DD), on the seeds both have: the benchmark's episode seeds follow the run's seed, so
both sides play the same episodes. Each row gives both sides' mean ± std over those seeds, B − A, and the
one-sided Welch t-test p-values of B above A and of B below A, and the seeds whose two runs trained on
different data (their recorded dataset fingerprints differ: collected on another machine). Cells that B lacks, or
that share fewer than ``--min-seeds`` seeds, are left out.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarking.methods import METHODS
from benchmarking.report import KIND_ORDER, format_cell, format_p, load_results, welch_p
from benchmarking.runs import RunSpec
from offline_data.safe_io import atomic_path
from pomdp_envs.cli import HelpFormatter

#: A cell: (task, the paper's kind order, dataset row, the method's place in METHODS, method, steps), which sorts
#: as the Figure-2 table does.
Key = tuple[str, int, str, int, str, int]


def seed_scores(results: Path) -> dict[Key, dict[str, dict[int, tuple[float, str | None]]]]:
    """Per cell, per config override string, each seed's mean normalized score and dataset fingerprint (None
    where the run predates it); two runs of one cell, config and seed (a folder holding copies) are an error."""
    cells: dict[Key, dict[str, dict[int, tuple[float, str | None]]]] = defaultdict(lambda: defaultdict(dict))
    for record in load_results(results):
        spec = RunSpec(**record["spec"])
        key = (spec.task, KIND_ORDER.get(spec.kind, len(KIND_ORDER)), spec.row, list(METHODS).index(spec.method),
               spec.method, spec.steps)
        by_seed = cells[key][spec.config]
        if spec.seed in by_seed:
            raise ValueError(f"{results} holds two runs of {spec.run_id}")
        by_seed[spec.seed] = (float(record["scores"]["mean_normalized"]),
                              (record.get("dataset") or {}).get("sha256"))
    return cells


def comparisons(a: Path, b: Path, min_seeds: int = 2) -> list[dict]:
    """One dict per cell and pair of configs that both folders ran on at least ``min_seeds`` common seeds."""
    left, right = seed_scores(a), seed_scores(b)
    rows = []
    for key in sorted(set(left) & set(right)):
        for config_a, seeds_a in sorted(left[key].items()):
            for config_b, seeds_b in sorted(right[key].items()):
                seeds = sorted(set(seeds_a) & set(seeds_b))
                if len(seeds) < min_seeds or (config_a == config_b and a.resolve() == b.resolve()):
                    continue
                va, vb = [seeds_a[s][0] for s in seeds], [seeds_b[s][0] for s in seeds]
                other_data = [s for s in seeds if None not in (seeds_a[s][1], seeds_b[s][1])
                              and seeds_a[s][1] != seeds_b[s][1]]
                rows.append({"row": key[2], "method": key[4], "steps": key[5], "config_a": config_a,
                             "config_b": config_b, "seeds": seeds, "a": va, "b": vb, "other_data": other_data,
                             "diff": float(np.mean(vb) - np.mean(va)),
                             "p_b_above": welch_p(vb, va, "greater"), "p_b_below": welch_p(vb, va, "less")})
    return rows


def markdown(rows: list[dict], a: Path, b: Path) -> str:
    if not rows:
        raise ValueError(f"{b} and {a} share no cell with enough common seeds")
    lines = [f"| dataset | method | A: {a} | B: {b} | B − A | p (B above A) | p (B below A) | seeds on other data |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        label = METHODS[r["method"]].label
        side_a = format_cell(r["a"], count=True) + (f" [{r['config_a']}]" if r["config_a"] else "")
        side_b = format_cell(r["b"], count=True) + (f" [{r['config_b']}]" if r["config_b"] else "")
        p_above, p_below = (format_p(p) for p in (r["p_b_above"], r["p_b_below"]))
        lines.append(f"| {r['row']} | {label} ({r['steps']} steps) | {side_a} | {side_b} | {r['diff']:+.1f} | "
                     f"{p_above} | {p_below} | {', '.join(map(str, r['other_data'])) or 'none'} |")
    lines += ["", "Normalized score (D4RL, x100): mean ± std (ddof=1) over the seeds both folders ran (n), each "
              "seed's mean over its evaluation episodes; p: one-sided Welch t-tests; seeds on other data: those whose "
              "two runs' datasets differ (`dataset.sha256`), as where the datasets were collected again on another "
              "machine."]
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("a", type=Path, help="the reference results folder")
    parser.add_argument("b", type=Path, help="the results folder compared with it")
    parser.add_argument("--min-seeds", type=int, default=2, help="the fewest common seeds a compared cell needs")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this file")
    args = parser.parse_args(argv)
    for folder in (args.a, args.b):
        if not folder.is_dir():
            parser.error(f"{folder} is not a results folder")
    if args.min_seeds < 1:
        parser.error(f"--min-seeds must be at least 1; got {args.min_seeds}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    table = markdown(comparisons(args.a, args.b, args.min_seeds), args.a, args.b)
    print(table)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
