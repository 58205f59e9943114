"""Stage diagnostics of the two-stage latent: train stage 1 (the future VAE), check gate 1 on held-out episodes,
and only if it passes train stage 2 (a mixture prior over the frozen codes) and check gate 2.

    MINARI_DATASETS_PATH=/work/minari OMP_NUM_THREADS=1 PYTHONPATH=. python studies/two_stage_gates.py --steps 3000

Writes ``stage1_<variant>.json`` (and ``stage2_<variant>.json``) under ``--out`` and rebuilds ``table.md`` there
from every JSON in it. ``--variant NAME --set key=value ...`` names a run with ``TwoStageConfig`` overrides.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from futuredd_agent.data import CDFNormalizer, LimitsNormalizer, episodes_from
from futuredd_agent.experimental import two_stage as ts
from offline_data.loading import load_masked


def parse_sets(pairs: list[str]) -> dict:
    """``key=value`` pairs, each value read as JSON where it parses, else kept as text."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set takes key=value; got {pair!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def load(dataset_id: str, mask: str):
    """Masked episodes, the dataset's fingerprint and its action normalizer (the action space's limits)."""
    import minari

    raw = minari.load_dataset(dataset_id)
    masked = load_masked(raw, mask)
    space = raw.action_space
    action_normalizer = LimitsNormalizer(space.low.astype(np.float32), space.high.astype(np.float32))
    return episodes_from(masked), masked.fingerprint(), action_normalizer


def _json(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")


def _thin(curve: list[dict], points: int = 30) -> list[dict]:
    """About ``points`` entries of a training curve, its last always among them."""
    kept = curve[:: max(1, len(curve) // points)]
    return kept if kept[-1] is curve[-1] else kept + curve[-1:]


def _fmt(value, digits=4) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def write_table(out: Path) -> str:
    """``table.md`` from every stage JSON under ``out``."""
    records = [json.loads(p.read_text()) for p in sorted(out.glob("stage*_*.json"))]
    lines = ["# Two-stage latent: gate diagnostics (held-out episodes)", "",
             "## Stage 1: future VAE", "",
             "| variant | overrides | steps | seed | final KL weight | info (nats) | KL(q‖p) | KL(q‖N(0,I)) | "
             "MSE decode μ_q | MSE decode μ_p | MSE regression | gate 1 | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r["stage"] != 1:
            continue
        m = r["metrics"]
        lines.append(f"| {r['variant']} | {json.dumps(r['overrides']) if r['overrides'] else '—'} | {r['steps']} | "
                     f"{r['seed']} | {m['kl_weight_final']:.2f} | {m['gaussian_information']:.2f} | "
                     f"{m['kl_prior']:.2f} | {m['kl_standard']:.2f} | "
                     f"{m['mse_encoder_mean']:.4f} | {m['mse_prior_mean']:.4f} | "
                     f"{_fmt(r['metrics'].get('mse_regression'))} | {'pass' if r['gate']['passed'] else 'FAIL'} | "
                     f"{r['wall_s']:.0f} |")
    stage2 = [r for r in records if r["stage"] == 2]
    if stage2:
        lines += ["", "## Stage 2: mixture prior over the frozen codes", "",
                  "| variant | steps | K | MSE regression | MSE decode mean of 8 z | MSE mean of 8 decodings | "
                  "MSE one draw | MSE best of 8 (likelihood) | MSE best of 8 (MSE) | MSE decode μ_q | "
                  "NLL z mixture | NLL z Gaussian | gate 2 | wall (s) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in stage2:
            m = r["metrics"]
            lines.append(f"| {r['variant']} | {r['steps']} | {r['config']['mixture_components']} | "
                         f"{m['mse_regression']:.4f} | {m['mse_mixture_mean_z']:.4f} | "
                         f"{m['mse_mixture_mean_decoded']:.4f} | {m['mse_mixture_single']:.4f} | "
                         f"{m['mse_mixture_best_by_likelihood']:.4f} | {m['mse_mixture_best_by_mse']:.4f} | "
                         f"{m['mse_encoder_mean']:.4f} | {m['nll_z_mixture']:.2f} | {m['nll_z_gaussian_prior']:.2f} | "
                         f"{'pass' if r['gate']['passed'] else 'FAIL'} | {r['wall_s']:.0f} |")
    lines += ["", "MSE: the future observations o_{t+1..t+8}, CDF-normalized units, over valid entries. "
              "Gate 1: info ≥ 3 nats and KL(q‖p) ≤ 2 nats. Gate 2: decode(mean of 8 z) ≤ regression and best of 8 "
              "by the decoder's likelihood ≤ 0.8 × regression.", ""]
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="pomdp/hopper/medium-expert-v1")
    parser.add_argument("--mask", default="pomdp_envs/Hopper-D2-v0")
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps of stage 1 and of the regression")
    parser.add_argument("--stage2-steps", type=int, default=None, help="steps of the mixture (default: --steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--held-out", type=float, default=0.1, help="share of episodes held out")
    parser.add_argument("--split-seed", type=int, default=0)
    parser.add_argument("--eval-windows", type=int, default=512, help="held-out windows (16 rows each) measured")
    parser.add_argument("--variant", default="base", help="the run's name in the JSON files")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TwoStageConfig overrides")
    parser.add_argument("--out", default="results/two_stage")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    overrides = parse_sets(args.set)
    config = replace(ts.TwoStageConfig(), **overrides)
    out = Path(args.out)
    progress = not args.no_progress
    common = {"variant": args.variant, "overrides": overrides, "config": config.to_dict(), "seed": args.seed,
              "dataset_id": args.dataset, "mask": args.mask, "held_out": args.held_out,
              "split_seed": args.split_seed, "eval_windows": args.eval_windows, "eval_seed": args.split_seed + 1,
              "command": "python studies/two_stage_gates.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "torch_threads": torch.get_num_threads(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}

    episodes, fingerprint, action_normalizer = load(args.dataset, args.mask)
    train, test = ts.split_episodes(episodes, args.held_out, args.split_seed)
    obs_normalizer = CDFNormalizer.fit(np.concatenate(train.observations))
    train_sampler = config.window_sampler(train, obs_normalizer, action_normalizer)
    test_sampler = config.window_sampler(test, obs_normalizer, action_normalizer)
    # one held-out set for every training seed
    batches = ts.fixed_batches(test_sampler, args.eval_windows, args.split_seed + 1)
    common.update(fingerprint=fingerprint, train_episodes=len(train.actions), test_episodes=len(test.actions),
                  train_transitions=train.n_transitions, test_transitions=test.n_transitions)
    obs_dim, action_dim = episodes.obs_dim, episodes.action_dim
    in_dim = (config.prior_history + 1) * obs_dim

    start = time.time()
    torch.manual_seed(args.seed)
    vae = ts.FutureVAE(obs_dim, action_dim, config)
    curve = ts.train_vae(vae, train_sampler, args.steps, args.seed, progress)
    torch.manual_seed(args.seed)
    regression = ts.HistoryRegression(in_dim, obs_dim, config.future_length, config.hidden)
    regression_curve = ts.train_regression(regression, train_sampler, args.steps, args.seed, config, progress)
    metrics = ts.evaluate_vae(vae, batches, args.seed)
    metrics["mse_regression"] = ts.evaluate_regression(regression, batches, config)
    metrics["kl_weight_final"] = float(vae.log_kl_weight.exp())
    gate = ts.gate1(metrics)
    record = {**common, "stage": 1, "steps": args.steps, "metrics": metrics, "gate": gate,
              "curve": _thin(curve),
              "regression_curve": regression_curve[-1:], "wall_s": time.time() - start}
    _json(out / f"stage1_{args.variant}.json", record)
    print(f"stage 1 [{args.variant}]: info {metrics['gaussian_information']:.2f} nats, KL(q||p) "
          f"{metrics['kl_prior']:.2f}, KL(q||N) {metrics['kl_standard']:.2f}, MSE mu_q "
          f"{metrics['mse_encoder_mean']:.4f}, mu_p {metrics['mse_prior_mean']:.4f}, regression "
          f"{metrics['mse_regression']:.4f}: gate 1 "
          f"{'pass' if gate['passed'] else 'FAIL'} {gate['checks']}")
    stale = out / f"stage2_{args.variant}.json"
    if not gate["passed"]:
        stale.unlink(missing_ok=True)  # a stage 2 of an earlier run of this variant would no longer stand on it
        print(write_table(out))
        return 1

    start = time.time()
    steps2 = args.stage2_steps or args.steps
    torch.manual_seed(args.seed)
    mixture = ts.MixturePrior(in_dim, config.latent_dim, config.mixture_components, config.hidden)
    mixture_curve = ts.train_mixture(mixture, vae, train_sampler, steps2, args.seed, progress)
    metrics2 = ts.evaluate_stage2(vae, mixture, regression, batches, config.samples, args.seed)
    gate_2 = ts.gate2(metrics2)
    _json(stale, {**common, "stage": 2, "steps": steps2, "stage1_steps": args.steps, "metrics": metrics2,
                  "gate": gate_2, "curve": _thin(mixture_curve),
                  "wall_s": time.time() - start})
    print(f"stage 2 [{args.variant}]: {json.dumps({k: round(v, 5) for k, v in metrics2.items()})}: gate 2 "
          f"{'pass' if gate_2['passed'] else 'FAIL'} {gate_2['checks']}")
    print(write_table(out))
    return 0 if gate_2["passed"] else 2


if __name__ == "__main__":
    sys.exit(main())
