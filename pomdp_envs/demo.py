"""A short seeded rollout on a masked task: what the agent sees against the full state.

    python -m pomdp_envs.demo --env pomdp_envs/Hopper-D2-v0 --steps 5
    python -m pomdp_envs.demo --env pomdp_envs/cheetah-run-v0 --mask random:4 --noise-std 0.1
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import pomdp_envs
from pomdp_envs.cli import HelpFormatter

MAX_COLUMNS = 14


def _flat(observation, key):
    return np.asarray(observation[key] if key else observation)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--env", default="pomdp_envs/Hopper-D2-v0", help="an id that python -m pomdp_envs lists")
    parser.add_argument("--mask", help="override the id's mask: a preset, keep:…, drop:… or random:K (on the "
                                       "task's configurable id, since a preset id fixes its mask)")
    parser.add_argument("--noise-std", type=float, default=0.0)
    parser.add_argument("--dropout-prob", type=float, default=0.0)
    parser.add_argument("--flicker-prob", type=float, default=0.0)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    return parser


def _make_envs(args) -> tuple[str, gym.Env, gym.Env, dict]:
    """The masked env the options ask for, its task's full-state env, and the id and corruption options used."""
    kwargs = {k: v for k, v in {"mask": args.mask, "noise_std": args.noise_std, "dropout_prob": args.dropout_prob,
                                "flicker_prob": args.flicker_prob}.items() if v}
    env_id = args.env
    if args.mask and gym.spec(env_id).kwargs.get("preset"):  # e.g. Hopper-D2-v0 with --mask P: Hopper-v0's P
        env_id = pomdp_envs.env_id(gym.spec(env_id).kwargs["task"])
    env = gym.make(env_id, **kwargs)
    full_env = gym.make(pomdp_envs.env_id(env.spec.kwargs["task"], "F"))
    return env_id, env, full_env, kwargs


def _print_header(env_id: str, task: str, mask: pomdp_envs.ObservationMask, names, corruption: dict):
    """What the mask keeps and drops, then the dims' header row; returns the dims shown and the row's suffix."""
    print(f"{env_id}: base task {task}, mask {mask.spec!r}, the agent sees {len(mask.kept)} of {mask.size} dims"
          + (f" of obs[{mask.key!r}]" if mask.key else ""))
    print("dropped: " + (", ".join(f"{i} ({names[i]})" for i in mask.dropped) or "nothing"))
    if corruption:
        print("corruption: " + ", ".join(f"{k}={v}" for k, v in corruption.items()))
    shown = sorted(set(range(min(mask.size, MAX_COLUMNS))) | set(mask.dropped[:MAX_COLUMNS]))
    more = " …" if mask.size > MAX_COLUMNS else ""
    print("\ndim        " + " ".join(f"{i:>7d}" for i in shown) + more)
    return shown, more


def _rollout(env, full_env, mask, shown, more, steps: int, seed: int) -> tuple[list, list]:
    """Random actions on both envs, printing each step's full and seen rows; returns the full states and what the
    agent saw."""
    env.action_space.seed(seed)
    seen, _ = env.reset(seed=seed)
    full, _ = full_env.reset(seed=seed)
    full_states, observations = [full], [seen]
    for step in range(steps + 1):
        full_row = _flat(full, mask.key)
        seen_by_dim = dict(zip(mask.kept, _flat(seen, mask.key), strict=True))
        print(f"t={step:<3d} full  " + " ".join(f"{full_row[i]:7.3f}" for i in shown) + more)
        print("      seen  " + " ".join(f"{seen_by_dim[i]:7.3f}" if i in seen_by_dim else "      ·" for i in shown))
        if step == steps:
            break
        action = env.action_space.sample()
        seen, _, terminated, truncated, _ = env.step(action)
        full, *_ = full_env.step(action)
        full_states.append(full)
        observations.append(seen)
        if terminated or truncated:
            print("episode ended")
            break
    return full_states, observations


def _print_mask_check(mask, full_states: list, observations: list) -> None:
    offline = [mask.apply(state) for state in full_states]
    same = all(np.array_equal(_flat(a, mask.key), _flat(b, mask.key)) for a, b in zip(offline, observations,
                                                                                      strict=True))
    print(f"\nmask.apply(full states) equals what the agent saw: {same}")


def main(argv=None) -> None:
    args = _parser().parse_args(argv)
    env_id, env, full_env, kwargs = _make_envs(args)
    task = env.spec.kwargs["task"]
    mask: pomdp_envs.ObservationMask = env.get_wrapper_attr("observation_mask")
    _, layout = pomdp_envs.make_base_env(task)
    corruption = kwargs.copy()
    corruption.pop("mask", None)
    shown, more = _print_header(env_id, task, mask, layout.dim_names(), corruption)
    full_states, observations = _rollout(env, full_env, mask, shown, more, args.steps, args.seed)
    if not corruption:
        _print_mask_check(mask, full_states, observations)
    env.close()
    full_env.close()


if __name__ == "__main__":
    main()
