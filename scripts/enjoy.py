"""Watch a saved agent: play episodes with it, print their returns and normalized scores, record MP4s.

    python scripts/enjoy.py runs/quickstart/agents/futuredd                       # one episode
    python scripts/enjoy.py runs/quickstart/agents/dd --episodes 3 --video videos/dd
    python scripts/enjoy.py runs/td3bc --env pomdp_envs/Hopper-D2-v0 --max-steps 200

The model is a saved FutureDD agent (agent.json) or baseline (baseline.json).
The env defaults to the one it was trained for, read from the checkpoint (its
mask and base task, or OnlineSAC's env id); --env plays another id, whose spaces
and mask are checked against the checkpoint's. Episode i is reset with seed
--seed + i, as the evaluation harness does; each episode's line is printed as
it ends. Torch runs on --threads threads (default 1: these models plan fastest
on one, and more threads than free cores slow planning by orders of magnitude
on a busy machine). --video writes one MP4 per episode
through Gymnasium's RecordVideo (needs moviepy, in the benchmark extra, and an
OpenGL backend: see docs/install.md, "Rendering without a display").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import pomdp_envs  # noqa: F401  (registers the ids; picks a headless GL backend)
from benchmarking.harness import default_ref_scores
from benchmarking.saved import load_model, trained_env
from pomdp_envs.cli import HelpFormatter, positive_int


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("model", help="a saved agent's or baseline's directory")
    parser.add_argument("--env", help="env id to play (default: the one the model was trained for)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to play")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    parser.add_argument("--max-steps", type=int, help="cap each episode at this many steps (default: the env's "
                                                      "own time limit)")
    parser.add_argument("--video", metavar="DIR", help="record every episode as an MP4 in DIR")
    parser.add_argument("--stochastic", action="store_true",
                        help="predict with deterministic=False; for FutureDD this changes only how z is drawn under "
                             "plan_latent='mean' (the cpu preset always samples z, from the episode's seeded stream)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    parser.add_argument("--device", default="cpu", help="torch device to load the model on")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.threads < 1 or (args.max_steps is not None and args.max_steps < 1):
        parser.error("--episodes, --threads and --max-steps must be positive")
    return args


def make_env(env_id: str, kwargs: dict, max_steps: int | None, video: str | None) -> gym.Env:
    if max_steps is not None:
        kwargs = {**kwargs, "max_episode_steps": max_steps}
    env = gym.make(env_id, render_mode="rgb_array" if video else None, **kwargs)
    if video:
        from gymnasium.wrappers import RecordVideo

        env = RecordVideo(env, video, episode_trigger=lambda _: True, name_prefix=env_id.replace("/", "-"))
    return env


def play(model, env: gym.Env, episodes: int, seed: int, deterministic: bool = True,
         on_episode=None) -> tuple[list, list]:
    """Returns and lengths of ``episodes`` episodes, with SB3's recurrent ``predict`` arguments;
    ``on_episode(i, return, length)`` is called as each one ends."""
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        state, start, done, total, steps = None, True, False, 0.0, 0
        while not done:
            action, state = model.predict(obs, state=state, episode_start=np.array([start]),
                                          deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, steps, start, done = total + float(reward), steps + 1, False, terminated or truncated
        returns.append(total)
        lengths.append(steps)
        if on_episode is not None:
            on_episode(i, total, steps)
    return returns, lengths


def model_label(model) -> str:
    """``TD3BC``, or for a FutureDD agent its variant: ``FutureDD (variant 'dd')``."""
    variant = getattr(model, "variant", None)
    return type(model).__name__ + (f" (variant {variant!r})" if variant not in (None, "futuredd") else "")


def main(argv=None) -> int:
    import torch

    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    try:  # a wrong path, a mistyped id or an env the model was not trained for: a message, not a traceback
        env_id, kwargs = (args.env, {}) if args.env else trained_env(args.model)
        env = make_env(env_id, kwargs, args.max_steps, args.video)
    except (FileNotFoundError, ValueError, gym.error.Error) as err:
        raise SystemExit(f"enjoy.py: error: {err}") from None
    before = set(Path(args.video).glob("*.mp4")) if args.video else set()
    try:
        try:
            model = load_model(args.model, env=env, device=args.device)
        except (FileNotFoundError, ValueError) as err:
            raise SystemExit(f"enjoy.py: error: {err}") from None
        settings = ", ".join(f"{k}={v}" for k, v in kwargs.items())
        print(f"{model_label(model)} from {args.model} on {env_id}{f' ({settings})' if settings else ''}: "
              f"{args.episodes} episode(s) from seed {args.seed}", flush=True)
        config = getattr(model, "config", None)
        if args.stochastic and config is not None and (config.plan_latent != "mean" or not config.latent_dim):
            why = f"plan_latent={config.plan_latent!r}" if config.latent_dim else "it has no latent"
            print(f"  note: --stochastic changes nothing for this agent ({why})")
        refs = default_ref_scores(env_id)

        def normalize(ret: float) -> float | None:
            return None if refs is None else 100.0 * (ret - refs[0]) / (refs[1] - refs[0])

        def report(i: int, ret: float, length: int) -> None:
            score = "" if refs is None else f", normalized {normalize(ret):.1f}"
            print(f"  episode {i} (seed {args.seed + i}): return {ret:.1f}, {length} steps{score}", flush=True)

        returns, _ = play(model, env, args.episodes, args.seed, deterministic=not args.stochastic,
                          on_episode=report)
    finally:
        env.close()  # RecordVideo writes the last episode's file on close
    normalized = None if refs is None else [normalize(r) for r in returns]
    summary = f"mean return {np.mean(returns):.1f} ± {np.std(returns):.1f}"
    if normalized is not None:
        summary += f", mean normalized {np.mean(normalized):.1f} (D4RL reference {refs[0]:g} / {refs[1]:g})"
    print(summary)
    if args.video:
        print(f"videos: {', '.join(str(p) for p in sorted(set(Path(args.video).glob('*.mp4')) - before))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
