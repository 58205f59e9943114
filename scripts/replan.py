"""Re-evaluate saved FutureDD/DD agents with planning changed, not training: which part of a failure is planning's?

    python scripts/replan.py --agents runs/figure2/agents/hopper-medium-expert-v1-D2/futuredd/seed0 \
        --env pomdp_envs/Hopper-D2-v0 --plan "" plan_latent=sample start_padding=first \
        "start_padding=first,plan_latent=sample" --out results/replan

Each ``--plan`` item is one setting: config fields that act at planning (``PLANNING_FIELDS``) or the agent's
inference settings (target_return, guidance_weight, sampler, sampling_steps), as key=value pairs; "" is the
agent as saved. Every agent plays the same ``--episodes`` episodes (seeds ``--seed`` + i) under every setting.
Prints a table of normalized scores and episode lengths and writes one JSON per agent and setting under ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import numpy as np
import torch

import pomdp_envs  # noqa: F401  (registers the ids)
from benchmarking import evaluate
from futuredd_agent import FutureDD
from futuredd_agent.agent import INFERENCE_SETTINGS
from futuredd_agent.config import parse_overrides
from offline_data.safe_io import write_json
from pomdp_envs.cli import HelpFormatter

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


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", text) or "as_saved"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--agents", nargs="+", required=True, help="saved agent directories")
    parser.add_argument("--env", required=True, help="the masked pomdp_envs id to play")
    parser.add_argument("--plan", nargs="+", default=[""], help='settings, each "key=value,key=value"; "" as saved')
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000, help="episode i plays seed SEED + i")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="runs/replan")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    settings = [parse_overrides(text) for text in args.plan]
    for setting in settings:  # a bad key fails before any episode is played
        replanned(FutureDD.load(args.agents[0]), setting)
    print(f"| agent | {' | '.join(text or 'as saved' for text in args.plan)} |")
    print("|---|" + "---|" * len(settings))
    for path in args.agents:
        cells = []
        for text, setting in zip(args.plan, settings, strict=True):
            agent = replanned(FutureDD.load(path), setting)
            result = evaluate(agent, args.env, args.episodes, seed=args.seed)
            record = {"agent": path, "env": args.env, "setting": setting, "config": agent.config.to_dict(),
                      "scores": result.to_dict()}
            name = "/".join(slug(part) for part in Path(path).resolve().parts[-3:])  # <dataset>/<method>/<seed>
            write_json(Path(args.out) / name / f"{slug(text)}.json", record)
            score = "–" if result.mean_normalized is None else f"{result.mean_normalized:.1f}"  # no reference scores
            cells.append(f"{score} (lengths {int(np.min(result.lengths))}–{int(np.max(result.lengths))})")
        print(f"| {path} | {' | '.join(cells)} |", flush=True)


if __name__ == "__main__":
    main()
