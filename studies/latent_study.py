"""The latent study: which mechanisms make FutureDD's future latent help, against Decision Diffuser.

    python studies/latent_study.py --steps 10000 --seeds 0 1 2 3 4 --out studies/results/latent_study
    python studies/latent_study.py --configs dd fdd_obs --kinds medium-expert --seeds 0 --steps 4000 \\
        --out studies/results/latent_pilot                          # a scaled-down pilot
    python studies/latent_study.py --out studies/results/latent_study --report-only

Each configuration (``CONFIGS``: a method and FutureDD config overrides, one
source of truth) is trained on each dataset with each seed through the
benchmark (``benchmarking.run_sweep``: one JSON per run in the benchmark's
format, the same evaluation episodes for every method, resumable), its agent
saved under ``--agents``. Every FutureDD agent is then diagnosed
(``futuredd_agent.experimental.diagnostics.latent_diagnostics``, one JSON per run under
``--out/diagnostics``). ``table.md`` holds, per dataset and configuration, the
normalized score (mean ± std over seeds), the one-sided Welch t-test p-value of
the configuration against DD (H1: its mean is higher), and the diagnostics
averaged over the runs. Everything finished is skipped on a rerun.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarking.methods import DIFFUSION_METHODS
from benchmarking.report import format_cell, format_p, load_results, welch_p
from benchmarking.runs import RunSpec
from benchmarking.sweep import run_sweep
from offline_data.minari_write import minari_root
from pomdp_envs.cli import HelpFormatter, positive_int
from rl_common.io import write_json

#: name -> (benchmark method, FutureDD config overrides on top of the cpu preset). "futuredd" is the paper's
#: algorithm at the cpu preset; the others each add mechanisms that are off in the paper preset.
CONFIGS: dict[str, tuple[str, str]] = {
    "dd": ("dd", ""),
    "futuredd": ("futuredd", ""),
    "fdd_obs": ("futuredd", "latent_inpaint=obs"),
    "fdd_obs_b001": ("futuredd", "latent_inpaint=obs,beta=0.01"),
    "fdd_consistent_b001": ("futuredd", "prior_history_prob=0.5,beta=0.01"),
    "fdd_select_b001": ("futuredd", "select_samples=32,beta=0.01"),
    "fdd_freebits": ("futuredd", "free_bits=0.1"),
    "fdd_obs_freebits": ("futuredd", "latent_inpaint=obs,free_bits=0.1"),
    "fdd_deep_prior_b001": ("futuredd", "prior_layers=3,beta=0.01"),
    # The inverse dynamics without z: it cannot read the action off an encoder z that planning lacks.
    "fdd_noinvz_b001": ("futuredd", "inverse_latent=false,beta=0.01"),
    "fdd_obs_noinvz_b001": ("futuredd", "latent_inpaint=obs,inverse_latent=false,beta=0.01"),
    "fdd_select_noinvz_b001": ("futuredd", "select_samples=32,inverse_latent=false,beta=0.01"),
    # L_diff with z's mean weighted by 0.1: z's errors no longer take the U-Net from the observations.
    "fdd_lw01": ("futuredd", "latent_loss_weight=0.1"),
    "fdd_obs_noinvz_lw01_b001": ("futuredd", "latent_inpaint=obs,inverse_latent=false,beta=0.01,"
                                             "latent_loss_weight=0.1"),
    "fdd_noinvz_lw01_b001": ("futuredd", "inverse_latent=false,beta=0.01,latent_loss_weight=0.1"),
    # The same, with z made to carry the future: a KL floor of 0.5 nats per dim, or a tenth of the β.
    "fdd_noinvz_lw01_fb05": ("futuredd", "inverse_latent=false,latent_loss_weight=0.1,free_bits=0.5"),
    "fdd_noinvz_lw01_b0001": ("futuredd", "inverse_latent=false,beta=0.001,latent_loss_weight=0.1"),
    # The floor keeps z informative, and then the prior's z plans worse than the encoder's (the prior gap): half the
    # windows train on the prior's mean in history rows, as planning has; or the best of 32 prior samples by return.
    "fdd_consistent_noinvz_lw01_fb05": ("futuredd", "inverse_latent=false,latent_loss_weight=0.1,free_bits=0.5,"
                                                    "prior_history_prob=0.5"),
    "fdd_select_noinvz_lw01_fb05": ("futuredd", "inverse_latent=false,latent_loss_weight=0.1,free_bits=0.5,"
                                                "select_samples=32"),
    # History-conditioned inverse dynamics f(o_{t-3..t}, o_{t+1}): for both methods, as it is not about z.
    "dd_invhist": ("dd", "inverse_history=3"),
    "fdd_obs_noinvz_invhist_b001": ("futuredd", "latent_inpaint=obs,inverse_latent=false,inverse_history=3,"
                                                "beta=0.01"),
    # Behaviour cloning at the same gradient steps and episodes: the study's floor on medium-expert.
    "bc": ("bc", ""),
}
BASELINE = "dd"


def spec_of(name: str, task: str, kind: str, mask: str, seed: int, steps: int, episodes: int) -> RunSpec:
    method, config = CONFIGS[name]
    return RunSpec(method, task, kind, mask, seed, steps, episodes, config=config)


def config_name(record: dict) -> str:
    spec = record["spec"]
    for name, (method, config) in CONFIGS.items():
        if spec["method"] == method and spec.get("config", "") == config:
            return name
    return f"{spec['method']}[{spec.get('config', '')}]"


def diagnose(spec: RunSpec, out: Path, agents: Path, datasets_root) -> None:
    import torch

    from futuredd_agent.experimental import StudyFutureDD as FutureDD  # loads core and study agents alike
    from futuredd_agent.experimental.diagnostics import latent_diagnostics, planning_diagnostics

    path = out / "diagnostics" / f"{spec.run_id}.json"
    if path.exists():
        return
    torch.set_num_threads(1)
    agent = FutureDD.load(agents / spec.run_id)
    with minari_root(datasets_root):
        data = spec.load_dataset()
    record = {"run_id": spec.run_id, "planning": planning_diagnostics(agent, data)}
    if agent.config.uses_latent:
        record["latent"] = latent_diagnostics(agent, data)
    write_json(path, record)


def diagnosable(specs: list[RunSpec], out: Path, agents: Path) -> list[RunSpec]:
    """The finished diffusion runs with a saved agent: the diagnostics read a FutureDD (or DD) agent."""
    return [s for s in specs
            if s.method in DIFFUSION_METHODS and s.result_path(out).exists() and (agents / s.run_id).exists()]


def table(out: Path) -> str:
    scores: dict[tuple[str, str], list[float]] = {}
    for record in load_results(out):
        scores.setdefault((_row(record["spec"]), config_name(record)), []).append(record["scores"]["mean_normalized"])
    names = [n for n in CONFIGS if any(c == n for _, c in scores)]
    rows = list(dict.fromkeys(r for r, _ in scores))
    lines = ["| dataset | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for row in rows:
        cells = []
        for name in names:
            values = scores.get((row, name), [])
            if not values:
                cells.append("–")
                continue
            cell = format_cell(values, count=True)
            p = welch_p(values, scores.get((row, BASELINE), [])) if name != BASELINE else None
            cells.append(cell + (f", p={format_p(p)}" if p is not None else ""))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines += ["", "Normalized score: mean ± std (ddof=1) over seeds of each seed's mean over its evaluation episodes; "
              f"p: one-sided Welch t-test against {BASELINE} on the same dataset (H1: higher).", ""]
    lines += _diagnostics_table(out)
    return "\n".join(lines)


def _row(spec: dict) -> str:
    return RunSpec(**spec).row


def _diagnostics_table(out: Path) -> list[str]:
    """Diagnostics per dataset and configuration, averaged over its runs."""
    records = {r["run_id"]: r for r in load_results(out)}
    stats: dict[tuple[str, str], list[dict]] = {}
    planning: dict[tuple[str, str], list[dict]] = {}
    for path in sorted((out / "diagnostics").rglob("*.json")):
        diagnosis = json.loads(path.read_text())
        record = records.get(diagnosis["run_id"])
        if record is None:
            continue
        key = (_row(record["spec"]), config_name(record))
        if "latent" in diagnosis:
            stats.setdefault(key, []).append(diagnosis["latent"])
        if "planning" in diagnosis:  # diagnostics written before planning_diagnostics have none
            planning.setdefault(key, []).append(diagnosis["planning"])
    order = {name: i for i, name in enumerate(CONFIGS)}

    def ordered(keys):
        return sorted(keys, key=lambda k: (k[0], order.get(k[1], len(order))))

    lines = []
    if planning:
        lines += ["| dataset | configuration | runs | denoiser's eps MSE on planned observations, k = K/4 / K/2 / "
                  "K-1 | plan: next-observation MSE | plan: action MSE | inverse dynamics on the data's next "
                  "observation: action MSE | plan with the encoder's z: next-observation / action MSE |",
                  "|---|---|---|---|---|---|---|---|"]
        for row, name in ordered(planning):
            runs = planning[row, name]
            eps = " / ".join(f"{np.mean([r['obs_eps_mse'][k] for r in runs]):.4f}"
                             for k in sorted(runs[0]["obs_eps_mse"], key=int))
            means = [np.mean([r[key] for r in runs]) for key in
                     ("plan_next_obs_mse", "plan_action_mse", "inverse_on_data_mse")]
            oracle = [r["plan_with_encoder_z"] for r in runs if "plan_with_encoder_z" in r]
            encoder_z = "–"
            if oracle:
                encoder_z = " / ".join(f"{np.mean([r[k] for r in oracle]):.4f}" for k in ("next_obs_mse", "action_mse"))
                encoder_z += "" if len(oracle) == len(runs) else f" ({len(oracle)} runs)"
            lines.append(f"| {row} | {name} | {len(runs)} | {eps} | " + " | ".join(f"{m:.4f}" for m in means)
                         + f" | {encoder_z} |")
        lines += ["", "Planning diagnostics (`futuredd_agent.experimental.diagnostics.planning_diagnostics`) on 256 "
                  "training windows per run, planning (EMA) networks, normalized units, averaged over runs; the plans' "
                  "history rows hold the prior's z, as planning has, and in the last column the encoder's, which has "
                  "seen the future (the prior gap's cost; – where no history z is in-painted).", ""]
    if not stats:
        return lines
    lines += ["| dataset | configuration | runs | KL(q ‖ N(0, I)), nats | std of the encoder's mean | inverse MSE, "
              "z from encoder / prior / zeros |", "|---|---|---|---|---|---|"]
    for row, name in ordered(stats):
        runs = stats[row, name]
        kl = np.mean([r["kl_standard"] for r in runs])
        spread = np.mean([np.mean(r["encoder_mu_std"]) for r in runs])
        mse = [np.mean([r["inverse_mse"][k] for r in runs]) for k in ("encoder_mean", "prior_mean", "zeros")]
        lines.append(f"| {row} | {name} | {len(runs)} | {kl:.3f} | {spread:.3f} | "
                     + " / ".join(f"{m:.4f}" for m in mse) + " |")
    lines.append("")
    lines.append("Diagnostics on 512 training windows per run, with the planning (EMA) networks, averaged over runs "
                 "(the three inverse errors are equal by construction where the inverse dynamics does not see z).")
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--task", default="Hopper")
    parser.add_argument("--kinds", nargs="+", default=["medium-replay", "medium", "medium-expert"])
    parser.add_argument("--mask", default="D2")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=10_000, help="gradient steps per run")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per run")
    parser.add_argument("--out", default="studies/results/latent_study")
    parser.add_argument("--agents", default="runs/latent_study/agents", help="where the trained agents go")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--workers", type=positive_int, default=2)
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--diagnose-only", action="store_true",
                        help="train nothing: diagnose the listed runs that are finished and have a saved agent")
    args = parser.parse_args(argv)
    out, agents = Path(args.out), Path(args.agents)
    # Seed-major: a study cut off early has every cell, with fewer seeds.
    specs = [spec_of(name, args.task, kind, args.mask, seed, args.steps, args.episodes)
             for seed in args.seeds for kind in args.kinds for name in args.configs]
    if not args.report_only:
        if not args.diagnose_only:
            outcome = run_sweep(specs, out, args.root, workers=args.workers, progress=False,
                                model_dirs={s.run_id: agents / s.run_id for s in specs})
            print(f"{len(outcome.completed)} runs done, {len(outcome.skipped)} skipped, {len(outcome.failed)} "
                  f"failed", flush=True)
        done = diagnosable(specs, out, agents)
        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
            for future in [pool.submit(diagnose, s, out, agents, args.root) for s in done]:
                future.result()
    text = table(out)
    (out / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
