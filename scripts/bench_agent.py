"""FutureDD's speed on this machine: training steps/s and decision latency.

    python scripts/bench_agent.py                      # both presets
    python scripts/bench_agent.py --presets cpu --out runs/bench/agent.json

Training uses random Hopper-shaped episodes (9-dim D2 observations, 3-dim
actions): speed does not depend on what the data says. Latency is the wall
time of one ``predict`` call (all denoising steps, both guidance passes),
for 1 and for 10 envs at once, with DDPM over all K steps and DDIM over fewer.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from futuredd_agent import FutureDD, make_config


def random_episodes(n_episodes: int, length: int, obs_dim: int, act_dim: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"observations": rng.normal(size=(length + 1, obs_dim)), "actions": rng.uniform(-1, 1, (length, act_dim)),
             "rewards": rng.normal(size=length), "terminations": np.zeros(length, bool)} for _ in range(n_episodes)]


def _timed(fn, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def bench(preset: str, variant: str, train_steps: int, latency_repeats: int, batch_size: int | None = None,
          obs_dim=9, act_dim=3) -> list[dict]:
    observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
    overrides = {} if batch_size is None else {"batch_size": batch_size}
    agent = FutureDD(observation_space, action_space, config=preset, variant=variant, seed=0, **overrides)
    episodes = random_episodes(8, 3 * agent.config.horizon, obs_dim, act_dim)
    agent.learn(episodes, total_steps=1, progress_bar=False)  # warm-up and normalizer
    start = time.perf_counter()
    agent.learn(episodes, total_steps=1 + train_steps, progress_bar=False)
    steps_per_s = train_steps / (time.perf_counter() - start)
    rows = []
    cfg = agent.config
    agent.predict(np.zeros((10, obs_dim)), sampler="ddim", sampling_steps=2)  # warm-up
    for sampler, steps in (("ddpm", cfg.diffusion_steps), ("ddim", cfg.ddim_steps)):
        for n_envs in (1, 10):
            obs = np.zeros((n_envs, obs_dim))
            seconds = _timed(lambda o=obs, s=sampler, k=steps: agent.predict(o, sampler=s, sampling_steps=k),
                             latency_repeats)
            rows.append({"preset": preset, "variant": variant, "train_steps_per_s": steps_per_s,
                         "batch_size": cfg.batch_size, "horizon": cfg.horizon, "sampler": sampler,
                         "denoising_steps": steps, "n_envs": n_envs, "ms_per_predict": 1000 * seconds,
                         "ms_per_env_action": 1000 * seconds / n_envs})
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--variants", nargs="+", default=["futuredd", "dd"])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--paper-batch", type=int, default=4,
                        help="training batch for the paper preset: its batch of 32 (H=100 rows, each with a "
                             "512-wide encoder pass) ran out of this machine's 24 GiB")
    parser.add_argument("--out", default="runs/bench/agent.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    for preset in args.presets:
        for variant in args.variants:
            cheap = preset == "cpu"
            rows += bench(preset, variant, train_steps=30 if cheap else 3, latency_repeats=3 if cheap else 1,
                          batch_size=None if cheap else args.paper_batch)
            _print(rows[-4:])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.processor() or platform.machine(), "threads": args.threads,
            "torch": torch.__version__, "configs": {p: make_config(p).to_dict() for p in args.presets}}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"\nwrote {out}")


def _print(rows: list[dict]) -> None:
    r0 = rows[0]
    print(f"\n{r0['preset']}/{r0['variant']}: {r0['train_steps_per_s']:.2f} training steps/s "
          f"(batch {r0['batch_size']}, H={r0['horizon']})")
    print(f"{'sampler':8} {'steps':>5} {'envs':>4} {'ms/predict':>11} {'ms/env-action':>14}")
    for r in rows:
        print(f"{r['sampler']:8} {r['denoising_steps']:5d} {r['n_envs']:4d} {r['ms_per_predict']:11.1f} "
              f"{r['ms_per_env_action']:14.1f}")


if __name__ == "__main__":
    main()
