"""Runs compared cell by cell: is a change (a config override, a new preset) better, or one method than another?

    python scripts/compare_runs.py results/figure2 runs/benchmark --out runs/benchmark/compare.md
    python scripts/compare_runs.py results/figure2 --methods dd futuredd --seeds 1 2 3 4
    python scripts/compare_runs.py results/figure2 --methods bc bc_stack4   # BC on 1 frame against BC on 4

A cell is a dataset row and a method; the runs of folder B are set against folder A's runs of the same row, method
and steps, whatever config overrides either has (so ``results/figure2``'s DD, with none, meets
``obs_normalization=cdf``'s DD), on the seeds both have: the benchmark's episode seeds follow the run's seed, so
both sides play the same episodes. ``--methods A B`` sets method B's runs (in folder B, by default folder A itself)
against method A's of the same row instead; ``--any-steps`` also sets runs of different step counts against each
other, for methods with budgets of their own (BC's 100k gradient steps against DD's 10k). ``--seeds`` keeps only
those seeds. Each row gives both sides' mean ± std over the seeds they share, B − A, and the one-sided Welch t-test
p-values of B above A and of B below A, and the seeds whose two runs trained on different data (their recorded
dataset fingerprints differ: collected on another machine). Cells that B lacks, or that share fewer than
``--min-seeds`` seeds, are left out.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarking.methods import METHODS
from benchmarking.report import KIND_ORDER, format_cell, format_p, load_results, welch_p
from benchmarking.runs import RunSpec
from pomdp_envs.cli import HelpFormatter
from rl_common.io import atomic_path

#: A cell: (task, the paper's kind order, dataset row), which sorts as the Figure-2 table does.
Key = tuple[str, int, str]
#: A side of a cell: (the method's place in METHODS, method, config override string, steps).
Side = tuple[int, str, str, int]


def seed_scores(results: Path) -> dict[Key, dict[Side, dict[int, tuple[float, str | None]]]]:
    """Per cell, per method, config and steps, each seed's mean normalized score and dataset fingerprint (None where the
    run predates it); two runs of one cell, method, config, steps and seed (a folder holding copies) are an error."""
    cells: dict[Key, dict[Side, dict[int, tuple[float, str | None]]]] = defaultdict(lambda: defaultdict(dict))
    for record in load_results(results):
        spec = RunSpec(**record["spec"])
        key = (spec.task, KIND_ORDER.get(spec.kind, len(KIND_ORDER)), spec.row)
        by_seed = cells[key][(list(METHODS).index(spec.method), spec.method, spec.config, spec.steps)]
        if spec.seed in by_seed:
            raise ValueError(f"{results} holds two runs of {spec.run_id}")
        by_seed[spec.seed] = (float(record["scores"]["mean_normalized"]),
                              (record.get("dataset") or {}).get("sha256"))
    return cells


def comparisons(a: Path, b: Path | None = None, min_seeds: int = 2, seeds: list[int] | None = None,
                methods: tuple[str, str] | None = None, any_steps: bool = False) -> list[dict]:
    """One dict per cell and pair of sides (method, config and steps) that both folders ran on at least
    ``min_seeds`` common seeds (among ``seeds`` where given). ``methods``: (A's, B's) to set two methods against each
    other; by default each method meets itself. Sides meet only at equal steps unless ``any_steps``. ``b`` defaults
    to ``a``."""
    b = a if b is None else b
    if methods is not None:
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown}; valid methods are {sorted(METHODS)}")
    left, right = seed_scores(a), seed_scores(b)
    rows = []
    for key in sorted(set(left) & set(right)):
        for side_a, seeds_a in sorted(left[key].items()):
            for side_b, seeds_b in sorted(right[key].items()):
                paired = side_a[1] == side_b[1] if methods is None else (side_a[1], side_b[1]) == tuple(methods)
                if not paired or (side_a[3] != side_b[3] and not any_steps):
                    continue
                if side_a == side_b and a.resolve() == b.resolve():
                    continue
                common = sorted(set(seeds_a) & set(seeds_b) & (set(seeds) if seeds is not None else set(seeds_a)))
                if len(common) < min_seeds:
                    continue
                va, vb = [seeds_a[s][0] for s in common], [seeds_b[s][0] for s in common]
                other_data = [s for s in common if None not in (seeds_a[s][1], seeds_b[s][1])
                              and seeds_a[s][1] != seeds_b[s][1]]
                rows.append({"row": key[2], "steps_a": side_a[3], "steps_b": side_b[3],
                             "method_a": side_a[1], "method_b": side_b[1],
                             "config_a": side_a[2], "config_b": side_b[2], "seeds": common, "a": va, "b": vb,
                             "other_data": other_data, "diff": float(np.mean(vb) - np.mean(va)),
                             "p_b_above": welch_p(vb, va, "greater"), "p_b_below": welch_p(vb, va, "less")})
    return rows


def markdown(rows: list[dict], a: Path, b: Path | None = None) -> str:
    b = a if b is None else b
    if not rows:
        raise ValueError(f"{b} and {a} share no cell with enough common seeds")
    lines = [f"| dataset | method | A: {a} | B: {b} | B − A | p (B above A) | p (B below A) | seeds on other data |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        label_a, label_b = METHODS[r["method_a"]].label, METHODS[r["method_b"]].label
        label = label_a if label_a == label_b else f"A: {label_a}, B: {label_b}"
        side_a = format_cell(r["a"], count=True) + (f" [{r['config_a']}]" if r["config_a"] else "")
        side_b = format_cell(r["b"], count=True) + (f" [{r['config_b']}]" if r["config_b"] else "")
        p_above, p_below = (format_p(p) for p in (r["p_b_above"], r["p_b_below"]))
        steps = (f"{r['steps_a']} steps" if r["steps_a"] == r["steps_b"]
                 else f"A {r['steps_a']} steps, B {r['steps_b']} steps")
        lines.append(f"| {r['row']} | {label} ({steps}) | {side_a} | {side_b} | {r['diff']:+.1f} | "
                     f"{p_above} | {p_below} | {', '.join(map(str, r['other_data'])) or 'none'} |")
    lines += ["", "Normalized score (D4RL, x100): mean ± std (ddof=1) over the seeds both sides ran (n), each "
              "seed's mean over its evaluation episodes; p: one-sided Welch t-tests; seeds on other data: those whose "
              "two runs' datasets differ (`dataset.sha256`), as where the datasets were collected again on another "
              "machine."]
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("a", type=Path, help="the reference results folder")
    parser.add_argument("b", type=Path, nargs="?", default=None,
                        help="the results folder compared with it (default: A itself, for --methods)")
    parser.add_argument("--min-seeds", type=int, default=2, help="the fewest common seeds a compared cell needs")
    parser.add_argument("--methods", nargs=2, metavar=("A", "B"), default=None, choices=sorted(METHODS),
                        help="set method B's runs against method A's, cell by cell")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="compare only these seeds")
    parser.add_argument("--any-steps", action="store_true",
                        help="also set runs of different step counts against each other (methods with budgets of "
                             "their own, such as BC's 100k gradient steps against DD's 10k)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this file")
    args = parser.parse_args(argv)
    if args.b is None and args.methods is None:
        parser.error("give a second results folder, or --methods to compare two methods within one")
    for folder in (args.a, args.b or args.a):
        if not folder.is_dir():
            parser.error(f"{folder} is not a results folder")
    if args.min_seeds < 1:
        parser.error(f"--min-seeds must be at least 1; got {args.min_seeds}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        rows = comparisons(args.a, args.b, args.min_seeds, args.seeds, args.methods, args.any_steps)
        table = markdown(rows, args.a, args.b)
    except ValueError as err:  # nothing to compare, or a folder with two runs of a cell: a message, no traceback
        raise SystemExit(f"compare_runs.py: error: {err}") from None
    print(table)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
