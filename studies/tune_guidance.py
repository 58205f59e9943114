"""Tune the planner's inference settings (guidance weight, target return) on saved agents, the same way for every
method, on validation episodes; then re-evaluate every run at its method's chosen setting on the test episodes.

    python studies/tune_guidance.py --results studies/results/latent_study --agents runs/latent_study/agents \\
        --configs dd futuredd --kinds medium-expert --seeds 0 1 --out studies/results/guidance_tuning
    python studies/tune_guidance.py ... --apply studies/results/latent_study_tuned     # then the tuned table:
    python studies/latent_study.py --out studies/results/latent_study_tuned --report-only

Neither setting enters training (``target_return`` is the data's best
return-to-go unless set, ``guidance_weight`` only weighs the two denoiser
passes of planning), so a saved agent evaluated at another setting is what
training with that setting would give. The grid is ``--weights`` ×
``--targets`` (multiples of the agent's own target return). Tuning plays the
validation episodes (seeds from ``VALIDATION_SEED``, never the benchmark's);
the setting with the best mean normalized score over the tuning agents wins,
per configuration and dataset. ``--apply`` writes each run again in the
benchmark's format, under the same spec (so ``latent_study.py --report-only``
tabulates it), on the benchmark's test episodes, with the setting and where it
was chosen under ``"tuning"``. Everything finished is skipped on a rerun.
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from latent_study import CONFIGS, config_name

from benchmarking.report import load_results
from benchmarking.runs import RunSpec
from offline_data.minari_write import minari_root
from pomdp_envs.cli import HelpFormatter, positive_int
from rl_common.io import write_json

#: Validation episodes of a run: VALIDATION_SEED + its test episodes' seeds (``RunSpec.episode_seed`` + i), so
#: the two never meet.
VALIDATION_SEED = 10_000_000


def _point_name(weight: float, target: float) -> str:
    return f"w{weight:g}_t{target:g}"


def _evaluate(spec: RunSpec, agents: Path, weight: float, target: float, episodes: int, seed: int, root):
    import time

    import torch

    from benchmarking.harness import evaluate
    from futuredd_agent.experimental import StudyFutureDD as FutureDD  # loads core and study agents alike

    torch.set_num_threads(1)
    agent = FutureDD.load(agents / spec.run_id)
    with minari_root(root):
        data = spec.load_dataset()
    agent.guidance_weight = weight
    agent.target_return = target * agent.target_return
    start = time.perf_counter()
    result = evaluate(agent, spec.env_id, episodes, seed=seed, ref_scores=data,
                      max_episode_steps=spec.max_episode_steps, env_kwargs=spec.env_kwargs)
    return agent.target_return, result.to_dict(), time.perf_counter() - start


def tune_one(spec: RunSpec, agents: Path, out: Path, weight: float, target: float, episodes: int, root) -> None:
    path = out / spec.run_id / f"{_point_name(weight, target)}.json"
    if path.exists():
        return
    seed = VALIDATION_SEED + spec.episode_seed
    target_return, scores, seconds = _evaluate(spec, agents, weight, target, episodes, seed, root)
    write_json(path, {"run_id": spec.run_id, "guidance_weight": weight, "target_fraction": target,
                      "target_return": target_return, "episode_seed": seed, "scores": scores,
                      "wall_time_s": seconds})


def grid_scores(out: Path, runs: dict[str, dict]) -> dict[tuple[str, str], dict[tuple[float, float], list[float]]]:
    """(dataset row, configuration) -> (weight, target fraction) -> the validation scores of the tuning agents
    among ``runs`` (run id -> its benchmark record)."""
    table: dict = {}
    for path in sorted(out.rglob("w*_t*.json")):
        record = json.loads(path.read_text())
        run = runs.get(record["run_id"])
        if run is None:
            continue
        key = (RunSpec(**run["spec"]).row, config_name(run))
        point = (record["guidance_weight"], record["target_fraction"])
        table.setdefault(key, {}).setdefault(point, []).append(record["scores"]["mean_normalized"])
    return table


def every_tuned_point(results: Path, out: Path, seeds) -> dict:
    """``grid_scores`` of every run in ``results`` with one of ``seeds``, whatever this call's kinds and
    configurations: table.md keeps the rows that earlier calls tuned."""
    return grid_scores(out, {r["run_id"]: r for r in load_results(results) if r["spec"]["seed"] in seeds})


def best_points(table) -> dict[tuple[str, str], tuple[float, float]]:
    """The setting with the highest mean validation score, for every (dataset, configuration) whose grid points
    all have the same number of agents."""
    best = {}
    for key, points in table.items():
        if len({len(v) for v in points.values()}) == 1:
            best[key] = max(points, key=lambda p: np.mean(points[p]))
    return best


def apply_one(record: dict, agents: Path, apply_dir: Path, point: tuple[float, float], chosen_on: list[int],
              root) -> None:
    """Re-evaluate one run at ``point``; at the agent's own setting, reuse its benchmark scores, which
    re-evaluation reproduces exactly (the same agent, episodes and seeds)."""
    from futuredd_agent.experimental import StudyFutureDD as FutureDD  # loads core and study agents alike

    spec = RunSpec(**record["spec"])
    path = spec.result_path(apply_dir)
    if path.exists():
        return
    saved = FutureDD.load(agents / spec.run_id)
    if point == (saved.guidance_weight, 1.0):
        target_return, scores, seconds, reused = saved.target_return, record["scores"], 0.0, True
    else:
        target_return, scores, seconds = _evaluate(spec, agents, *point, spec.eval_episodes, spec.episode_seed, root)
        reused = False
    tuning = {"guidance_weight": point[0], "target_fraction": point[1], "target_return": target_return,
              "chosen_on_seeds": chosen_on, "validation_seed": VALIDATION_SEED, "evaluate_wall_time_s": seconds,
              "reused_benchmark_scores": reused}
    write_json(path, {**record, "scores": scores, "tuning": tuning})


def table_text(table, best) -> str:
    lines = ["| dataset | configuration | guidance weight | target (x the agent's) | validation score | agents |",
             "|---|---|---|---|---|---|"]
    for (row, name), points in sorted(table.items()):
        for point in sorted(points):
            values = points[point]
            mark = "**" if best.get((row, name)) == point else ""
            lines.append(f"| {row} | {name} | {point[0]:g} | {point[1]:g} | "
                         f"{mark}{np.mean(values):.1f} ± {np.std(values):.1f}{mark} | {len(values)} |")
    lines += ["", "Validation score: mean ± std over the tuning agents of each agent's mean normalized score on "
              "its validation episodes; in bold, the setting each configuration is re-evaluated with.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--results", default="studies/results/latent_study", help="the study's run JSONs")
    parser.add_argument("--agents", default="runs/latent_study/agents", help="the study's saved agents")
    parser.add_argument("--configs", nargs="+", default=["dd", "futuredd"], choices=list(CONFIGS))
    parser.add_argument("--kinds", nargs="+", default=["medium-replay", "medium", "medium-expert"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="the training seeds tuned on")
    parser.add_argument("--weights", nargs="+", type=float, default=[1.2, 1.6, 2.0])
    parser.add_argument("--targets", nargs="+", type=float, default=[0.8, 1.0])
    parser.add_argument("--episodes", type=int, default=5, help="validation episodes per agent and setting")
    parser.add_argument("--out", default="studies/results/guidance_tuning")
    parser.add_argument("--apply", default=None, help="re-evaluate every run at its chosen setting, into here")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--workers", type=positive_int, default=1)
    args = parser.parse_args(argv)
    results, agents, out = Path(args.results), Path(args.agents), Path(args.out)
    records = [r for r in load_results(results) if config_name(r) in args.configs and r["spec"]["kind"] in args.kinds]
    tuning = [r for r in records if r["spec"]["seed"] in args.seeds and (agents / r["run_id"]).exists()]
    if not tuning:
        raise SystemExit(f"no saved agents of {args.configs} with seeds {args.seeds} in {agents} and {results}")
    pool = ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"))
    with pool:
        jobs = [pool.submit(tune_one, RunSpec(**r["spec"]), agents, out, w, t, args.episodes, args.root)
                for r, w, t in itertools.product(tuning, args.weights, args.targets)]
        for job in jobs:
            job.result()
        table = every_tuned_point(results, out, args.seeds)
        best = best_points(table)
        (out / "table.md").write_text(table_text(table, best))
        print(table_text(table, best))
        if args.apply:
            chosen_on = sorted(args.seeds)
            jobs = []
            for record in records:
                key = (RunSpec(**record["spec"]).row, config_name(record))
                if key in best and (agents / record["run_id"]).exists():
                    jobs.append(pool.submit(apply_one, record, agents, Path(args.apply), best[key], chosen_on,
                                            args.root))
            for job in jobs:
                job.result()
            print(f"{len(jobs)} runs re-evaluated at their tuned settings under {args.apply}")


if __name__ == "__main__":
    main()
