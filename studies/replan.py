"""Re-evaluate saved FutureDD/DD agents with planning changed, not training: which part of a failure is planning's?

    python studies/replan.py --agents runs/figure2/agents/hopper-medium-expert-v1-D2/futuredd/seed0 \
        --env pomdp_envs/Hopper-D2-v0 --plan "" plan_latent=sample start_padding=first \
        "start_padding=first,plan_latent=sample" --out studies/results/replan

Each ``--plan`` item is one setting: config fields that act at planning (``PLANNING_FIELDS``) or the agent's
inference settings (target_return, guidance_weight, sampler, sampling_steps), as key=value pairs; "" is the
agent as saved. Every agent plays the same ``--episodes`` episodes (seeds ``--seed`` + i) under every setting.
Prints a table of normalized scores and episode lengths and writes one JSON per agent and setting under ``--out``.

    python studies/replan.py --agents ... --env pomdp_envs/Hopper-D2-v0 --plan "" --trace 6

``--trace N`` plays episode ``--seed`` alone for N steps instead, step by step: each action, the observation the
plan put next (the plan's row after the current one) and the one that came, and the largest gap between them
over the observed dims; one ``.trace.json`` per agent and setting.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import pomdp_envs  # noqa: F401  (registers the ids)
from benchmarking import evaluate
from futuredd_agent import FutureDD
from futuredd_agent.agent import INFERENCE_SETTINGS
from pomdp_envs.cli import HelpFormatter, parse_overrides, positive_int
from rl_common.io import write_json

#: Config fields that planning reads and a trained agent's weights do not fix. start_padding changes training
#: windows too: set after training, it asks how an agent trained without it plans with it.
PLANNING_FIELDS = ("start_padding", "plan_latent")


def replanned(agent: FutureDD, setting: dict) -> FutureDD:
    """``agent`` with ``setting`` applied: planning fields into its config, inference settings as attributes."""
    unknown = set(setting) - set(PLANNING_FIELDS) - set(INFERENCE_SETTINGS)
    if unknown:
        raise ValueError(f"{sorted(unknown)} are not planning settings; use {PLANNING_FIELDS + INFERENCE_SETTINGS}")
    fields = {k: v for k, v in setting.items() if k in PLANNING_FIELDS}
    if fields:
        agent.config = dataclasses.replace(agent.config, **fields)  # validates the values
    for name in set(setting) & set(INFERENCE_SETTINGS):
        setattr(agent, name, setting[name])
    return agent


def trace(agent: FutureDD, env_id: str, seed: int, steps: int) -> list[dict]:
    """Episode ``seed``'s first ``steps`` steps: the action, the planned next observation and the real one."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    state, rows = None, []
    for step in range(steps):
        action, state = agent.predict(obs[None], state=state, episode_start=np.array([step == 0]))
        nxt = int(state.lengths[0])  # the current step is row lengths-1 of the plan
        planned = agent.obs_normalizer.unnormalize(state.plans[0, nxt, : obs.shape[0]])
        obs, _, terminated, truncated, _ = env.step(action[0])
        rows.append({"step": step, "action": action[0].tolist(), "planned_next": planned.tolist(),
                     "next": obs.tolist(), "gap": float(np.max(np.abs(planned - obs)))})
        if terminated or truncated:
            break
    env.close()
    return rows


def print_trace(rows: list[dict]) -> None:
    print("| step | action | planned next obs[0] | next obs[0] | max gap over observed dims |")
    print("|---|---|---|---|---|")
    for row in rows:
        action = ", ".join(f"{a:+.2f}" for a in row["action"])
        print(f"| {row['step']} | ({action}) | {row['planned_next'][0]:.3f} | {row['next'][0]:.3f} | "
              f"{row['gap']:.3f} |")


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", text) or "as_saved"


def agent_name(path: str) -> str:
    """<dataset>/<method>/<seed>: an agent's folder under ``--out``."""
    return "/".join(slug(part) for part in Path(path).resolve().parts[-3:])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--agents", nargs="+", required=True, help="saved agent directories")
    parser.add_argument("--env", required=True, help="the masked pomdp_envs id to play")
    parser.add_argument("--plan", nargs="+", default=[""], help='settings, each "key=value,key=value"; "" as saved')
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000, help="episode i plays seed SEED + i")
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--trace", type=int, default=None, metavar="N",
                        help="play episode --seed for N steps and print each step's plan against what came")
    parser.add_argument("--out", default="runs/replan")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    settings = [parse_overrides(text) for text in args.plan]
    for setting in settings:  # a bad key fails before any episode is played
        replanned(FutureDD.load(args.agents[0]), setting)
    if args.trace is not None:
        for path in args.agents:
            for text, setting in zip(args.plan, settings, strict=True):
                rows = trace(replanned(FutureDD.load(path), setting), args.env, args.seed, args.trace)
                print(f"\n{path}, {text or 'as saved'}, episode seed {args.seed}:")
                print_trace(rows)
                record = {"agent": path, "env": args.env, "setting": setting, "seed": args.seed, "steps": rows}
                write_json(Path(args.out) / agent_name(path) / f"{slug(text)}.trace.json", record)
        return
    print(f"| agent | {' | '.join(text or 'as saved' for text in args.plan)} |")
    print("|---|" + "---|" * len(settings))
    for path in args.agents:
        cells = []
        for text, setting in zip(args.plan, settings, strict=True):
            agent = replanned(FutureDD.load(path), setting)
            result = evaluate(agent, args.env, args.episodes, seed=args.seed)
            record = {"agent": path, "env": args.env, "setting": setting, "config": agent.config.to_dict(),
                      "scores": result.to_dict()}
            write_json(Path(args.out) / agent_name(path) / f"{slug(text)}.json", record)
            score = "–" if result.mean_normalized is None else f"{result.mean_normalized:.1f}"  # no reference scores
            cells.append(f"{score} (lengths {int(np.min(result.lengths))}–{int(np.max(result.lengths))})")
        print(f"| {path} | {' | '.join(cells)} |", flush=True)


if __name__ == "__main__":
    main()
