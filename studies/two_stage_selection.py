"""Does choosing z by the return head help the two-stage planner? Each saved ``futuredd_2stage`` agent of a
finished sweep, evaluated again with N mixture draws per planning step on the run's own episode seeds.

    python studies/two_stage_selection.py --results results/two_stage_sweep --samples 1 32 \
        --out studies/results/two_stage_selection
    python studies/two_stage_selection.py --results results/two_stage_sweep \
        --out studies/results/two_stage_selection --report-only

The run's own evaluation (its JSON under ``--results``) is its config's N (``select_samples``, 8 by default).
N = 1 plans with one unselected draw, so N = 1 against the run says what the head's choice is worth; a larger N
says whether more choice helps. Only ``select_samples`` changes: the same trained weights, sampler and episodes.
Agents are read from each run's recorded ``model_dir`` (the sweep's ``--save-agents``) or from ``--agents``.
One JSON per run and N under ``--out``; finished ones are skipped, so a cut-off study resumes. ``table.md``
gives, per dataset, each N's normalized score (mean ± std over seeds) and its change from the run's N with
one-sided Welch p-values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarking import evaluate
from benchmarking.report import KIND_ORDER, format_cell, format_p, load_results, welch_p
from benchmarking.runs import RunSpec
from offline_data.minari_write import minari_root
from pomdp_envs.cli import HelpFormatter, positive_int
from rl_common.io import write_json

METHOD = "futuredd_2stage"


def with_select_samples(agent, n: int):
    """``agent`` planning with ``n`` draws per step: the one field the study varies, in every copy of the config
    (planning reads the EMA model's)."""
    if n < 1:
        raise ValueError(f"select_samples must be >= 1; got {n}")
    for holder in (agent, agent.model, agent.ema):
        holder.config = dataclasses.replace(holder.config, select_samples=n)
    return agent


def agent_dir(record: dict, agents: Path | None) -> Path:
    """Where the run's agent is: under ``agents`` when given, else its result's ``model_dir``."""
    spec = RunSpec(**record["spec"])
    if agents is not None:
        path = agents / spec.run_id
    elif record.get("model_dir"):
        path = Path(record["model_dir"])
    else:
        raise FileNotFoundError(f"{spec.run_id} saved no agent (its result has no model_dir): pass --agents, the "
                                "folder the sweep's --save-agents saved it to")
    if not path.is_dir():
        raise FileNotFoundError(f"{spec.run_id}: no saved agent at {path} (a scratch folder lost since?): pass "
                                "--agents, or rerun the sweep with --save-agents")
    return path


def evaluate_selection(record: dict, samples: list[int], out: Path, agents: Path | None, datasets_root) -> None:
    """The run's agent with each N of ``samples`` (all but the run's own N), on its episode seeds."""
    import torch

    from benchmarking.saved import load_model

    torch.set_num_threads(1)
    spec = RunSpec(**record["spec"])
    agent = data = None
    for n in samples:
        path = out / spec.run_id / f"select{n}.json"
        if n == record["config"]["select_samples"] or path.exists():
            continue
        if agent is None:
            agent = load_model(agent_dir(record, agents))
            with minari_root(datasets_root):
                data = spec.load_dataset()
        with_select_samples(agent, n)
        start = time.perf_counter()
        result = evaluate(agent, spec.env_id, spec.eval_episodes, seed=spec.episode_seed, ref_scores=data,
                          max_episode_steps=spec.max_episode_steps, progress=False, env_kwargs=spec.env_kwargs)
        write_json(path, {"run_id": spec.run_id, "select_samples": n, "scores": result.to_dict(),
                          "evaluate_s": time.perf_counter() - start})
        print(f"{spec.run_id} N={n}: {result.mean_normalized:.1f}", flush=True)


def scores_by_row(results: Path, out: Path) -> tuple[dict[tuple, dict[int, dict[int, float]]], dict[tuple, int]]:
    """Per dataset row (sorted as the Figure-2 table: task, kind), N -> seed -> mean normalized score, the runs'
    own and the study's; and each row's run N (its runs' ``select_samples``)."""
    rows: dict[tuple, dict[int, dict[int, float]]] = {}
    run_n: dict[tuple, int] = {}
    row_and_seed: dict[str, tuple[tuple, int]] = {}  # run id -> (its row key, its seed)
    for record in load_results(results):
        if record["spec"]["method"] != METHOD:
            continue
        spec = RunSpec(**record["spec"])
        key, n = (spec.task, KIND_ORDER.get(spec.kind, len(KIND_ORDER)), spec.row), record["config"]["select_samples"]
        if run_n.setdefault(key, n) != n:
            raise ValueError(f"{results}: the {spec.row} runs plan with different select_samples ({run_n[key]}, {n})")
        row_and_seed[spec.run_id] = key, spec.seed
        rows.setdefault(key, {}).setdefault(n, {})[spec.seed] = float(record["scores"]["mean_normalized"])
    for path in sorted(out.rglob("select*.json")):
        record = json.loads(path.read_text())
        if record["run_id"] not in row_and_seed:
            raise ValueError(f"{path} evaluates {record['run_id']}, which has no {METHOD} result under {results}")
        key, seed = row_and_seed[record["run_id"]]
        rows[key].setdefault(int(record["select_samples"]), {})[seed] = float(record["scores"]["mean_normalized"])
    return rows, run_n


def table(results: Path, out: Path) -> str:
    rows, run_n = scores_by_row(results, out)
    lines = ["| dataset | N | score | vs the run's N | p (above) | p (below) |", "|---|---|---|---|---|---|"]
    for key in sorted(rows):
        base = rows[key][run_n[key]]
        for n, by_seed in sorted(rows[key].items()):
            if n == run_n[key]:
                lines.append(f"| {key[2]} | {n} (the run) | {format_cell(list(by_seed.values()), count=True)} "
                             "| – | – | – |")
                continue
            seeds = sorted(set(by_seed) & set(base))  # the same seeds on both sides, so the same episodes
            values, reference = [by_seed[s] for s in seeds], [base[s] for s in seeds]
            lines.append(f"| {key[2]} | {n} | {format_cell(values, count=True)} | "
                         f"{np.mean(values) - np.mean(reference):+.1f} | "
                         f"{format_p(welch_p(values, reference, 'greater'))} | "
                         f"{format_p(welch_p(values, reference, 'less'))} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--results", default="results/two_stage_sweep", help="the futuredd_2stage sweep's results")
    parser.add_argument("--samples", nargs="+", type=positive_int, default=[1, 32], help="the N to evaluate")
    parser.add_argument("--out", default="studies/results/two_stage_selection")
    parser.add_argument("--agents", default=None, help="the sweep's --save-agents (default: each run's model_dir)")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--workers", type=positive_int, default=2)
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    results, out = Path(args.results), Path(args.out)
    if not args.report_only:
        records = [r for r in load_results(results) if r["spec"]["method"] == METHOD]
        if not records:
            raise SystemExit(f"{results} holds no {METHOD} run")
        agents = Path(args.agents) if args.agents else None
        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
            for done in [pool.submit(evaluate_selection, r, args.samples, out, agents, args.root) for r in records]:
                done.result()
    text = table(results, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
