"""A check for a CUDA machine: the paper preset end to end on the GPU, figures to JSON.

    python scripts/gpu_check.py --out runs/gpu_check.json            # about two minutes on one GPU
    python scripts/gpu_check.py --device cpu --config cpu --seconds 2   # the same path on the CPU (a smoke run)

It trains FutureDD and Decision Diffuser at the ``paper`` preset for ``--seconds`` each on random Hopper-shaped
episodes, checkpoints and resumes the FutureDD run, saves and reloads the agent onto the device, checks that
the reloaded agent plans the same actions, and times ``predict`` for 1 and 10 envs with DDIM-20 and warm-5 (and
DDPM-200 with ``--ddpm``). Every figure, the device's name and its peak memory go to ``--out``. Nothing in the
project depends on this script: it is for the users the paper preset is for.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))

from bench_agent import random_episodes  # noqa: E402

from futuredd_agent import FutureDD  # noqa: E402
from futuredd_agent.persistence import weights  # noqa: E402
from pomdp_envs.cli import HelpFormatter  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_for(agent: FutureDD, episodes, seconds: float, checkpoint_dir: Path | None = None) -> dict:
    agent.learn(episodes, total_steps=agent.num_timesteps + 2, progress_bar=False)  # warm-up
    _sync(agent.device)
    start, steps = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        agent.learn(episodes, total_steps=agent.num_timesteps + 10, progress_bar=False, checkpoint_dir=checkpoint_dir)
        steps += 10
    _sync(agent.device)
    return {"steps": steps, "steps_per_s": steps / (time.perf_counter() - start)}


def time_predict(agent: FutureDD, samplers, repeats: int = 3) -> list[dict]:
    rows = []
    for sampler, steps in samplers:
        for n_envs in (1, 10):
            obs = np.random.default_rng(0).normal(size=(n_envs, agent.observation_space.shape[0]))
            _, state = agent.predict(obs, episode_start=np.ones(n_envs, bool), sampler=sampler, sampling_steps=steps)
            _sync(agent.device)
            start = time.perf_counter()
            for _ in range(repeats):
                agent.predict(obs, state=state, sampler=sampler, sampling_steps=steps)
            _sync(agent.device)
            seconds = (time.perf_counter() - start) / repeats
            rows.append({"sampler": sampler, "steps": steps, "n_envs": n_envs, "ms_per_predict": 1000 * seconds,
                         "env_actions_per_s": n_envs / seconds})
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--config", default="paper", help="FutureDD preset (cpu: a fast smoke run)")
    parser.add_argument("--seconds", type=float, default=60.0, help="training time per variant")
    parser.add_argument("--batch", type=int, default=None, help="training batch (default: the paper's, 32)")
    parser.add_argument("--ddpm", action="store_true", help="also time DDPM over all 200 steps")
    parser.add_argument("--out", default="runs/gpu_check.json")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here: run with --device cpu for a smoke run")
    observation_space = gym.spaces.Box(-np.inf, np.inf, (9,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    overrides = {} if args.batch is None else {"batch_size": args.batch}
    from futuredd_agent import make_config

    steps = make_config(args.config).diffusion_steps
    samplers = [("ddim", min(20, steps)), ("warm", 5)] + ([("ddpm", steps)] if args.ddpm else [])
    report: dict = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor(),
                    "torch": torch.__version__, "variants": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for variant in ("futuredd", "dd"):
            agent = FutureDD(observation_space, action_space, config=args.config, variant=variant, seed=0,
                             device=str(device), **overrides)
            episodes = random_episodes(8, 3 * agent.config.horizon, 9, 3)
            checkpoints = tmp / f"{variant}-ckpt"
            figures = train_for(agent, episodes, args.seconds, checkpoints)
            resumed = FutureDD(observation_space, action_space, config=args.config, variant=variant, seed=1,
                               device=str(device), **overrides)
            resumed.learn(episodes, total_steps=agent.num_timesteps, progress_bar=False, checkpoint_dir=checkpoints,
                          resume=True)
            figures["resumed_at_step"] = resumed.num_timesteps
            # resume trained no step more: it holds the checkpoint's weights (model and EMA, as save writes them)
            trained, restored = weights(agent), weights(resumed)
            figures["resumed_weights_match"] = trained.keys() == restored.keys() and all(
                torch.equal(trained[k], restored[k]) for k in trained)
            agent.save(tmp / variant)
            loaded = FutureDD.load(tmp / variant, device=str(device))
            obs = np.zeros((2, 9))
            fresh = np.ones(len(obs), bool)
            same = bool(np.array_equal(agent.predict(obs, episode_start=fresh)[0],
                                       loaded.predict(obs, episode_start=fresh)[0]))
            figures.update(reloaded_plans_the_same=same, planning=time_predict(loaded, samplers))
            if device.type == "cuda":
                figures["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
                torch.cuda.reset_peak_memory_stats(device)
            report["variants"][variant] = figures
            print(variant, json.dumps(figures, indent=1), flush=True)
    futuredd, dd = report["variants"]["futuredd"], report["variants"]["dd"]
    report["futuredd_over_dd_training"] = futuredd["steps_per_s"] / dd["steps_per_s"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"FutureDD/DD training: {report['futuredd_over_dd_training']:.2f}; wrote {out}")
    return report


if __name__ == "__main__":
    main()
