"""Is a FutureDD agent's future latent collapsed, or does the prior fall short of the encoder?

    python studies/diagnose_latent.py --model runs/futuredd-model --dataset pomdp/hopper/medium-v0 \
        --env pomdp_envs/Hopper-D2-v0
    python studies/diagnose_latent.py --train-steps 2000 --set beta=0.001 --save runs/beta0001 \
        --dataset pomdp/hopper/medium-v0 --env pomdp_envs/Hopper-D2-v0 --episodes 5

Prints the statistics of ``futuredd_agent.diagnostics.latent_diagnostics`` (see
its docstring for how to read them; a DD agent has none) and of
``planning_diagnostics`` (for DD too), both on ``--windows`` training windows,
and, with ``--episodes``, the agent's normalized score on the masked env; writes
them all to ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import pomdp_envs  # noqa: F401  (registers the ids)
from futuredd_agent import FutureDD
from futuredd_agent.experimental.diagnostics import latent_diagnostics, planning_diagnostics
from offline_data.loading import load_masked
from offline_data.minari_write import minari_root
from pomdp_envs.cli import HelpFormatter, parse_overrides, positive_int
from rl_common.io import write_json


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--dataset", required=True, help="a Minari id with full-state observations")
    parser.add_argument("--env", required=True, help="the masked pomdp_envs id the agent acts on")
    parser.add_argument("--mask", default=None,
                        help="a mask for a configurable --env id, e.g. drop:8 with pomdp_envs/HalfCheetah-v0")
    parser.add_argument("--root", default=None, help="Minari datasets root")
    parser.add_argument("--model", default=None, help="a saved FutureDD agent; else one is trained")
    parser.add_argument("--train-steps", type=int, default=2000)
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="FutureDD config overrides")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default=None, help="where to save a trained agent")
    parser.add_argument("--windows", type=int, default=512)
    parser.add_argument("--episodes", type=int, default=0, help="evaluation episodes (0: none)")
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--device", default="cpu", help="torch device to load or train the agent on")
    parser.add_argument("--out", default="runs/diagnose_latent.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    report: dict = {"dataset": args.dataset}
    env_kwargs = {} if args.mask is None else {"mask": args.mask}
    mask = pomdp_envs.get_mask(args.env, **env_kwargs)
    if args.model is not None:
        agent = FutureDD.load(args.model, device=args.device)
        report["model"] = args.model
    else:
        env = gym.make(args.env, **env_kwargs)
        agent = FutureDD(env.observation_space, env.action_space, config=args.preset, seed=args.seed,
                         device=args.device, mask=mask, **parse_overrides(args.set))
        env.close()
    with minari_root(args.root):
        data = load_masked(args.dataset, mask)
    if args.model is None:
        start = time.perf_counter()
        agent.learn(data, args.train_steps, progress_bar=True)
        report["train_s"] = time.perf_counter() - start
        if args.save:
            agent.save(args.save)
    report.update(env=args.env, **({"mask": args.mask} if args.mask else {}), config=agent.config.to_dict())
    if agent.config.uses_latent:
        report["latent"] = stats = latent_diagnostics(agent, data, args.windows)
        print(f"KL(q || N(0, I)) {stats['kl_standard']:.3f} nats   KL(q || prior) {stats['kl_prior']:.3f} nats")
        for name in ("encoder_mu_std", "encoder_sigma", "prior_mu_std", "prior_sigma"):
            print(f"{name:<16}" + " ".join(f"{v:6.3f}" for v in stats[name]))
        print("inverse-dynamics MSE with z = " + ", ".join(f"{k} {v:.4f}" for k, v in stats["inverse_mse"].items()))
    report["planning"] = plan = planning_diagnostics(agent, data, args.windows)
    print(f"plan: next-observation MSE {plan['plan_next_obs_mse']:.4f}, action MSE {plan['plan_action_mse']:.4f} "
          f"(the inverse dynamics on the data's next observation: {plan['inverse_on_data_mse']:.4f})")
    for name, label in (("plan_with_encoder_z", "the encoder's z (an oracle: it has seen the next steps)"),
                        ("plan_with_past_encoder_z", "the encoder's z from what planning knows")):
        if name in plan:
            print(f"plan with {label}: next-observation MSE {plan[name]['next_obs_mse']:.4f}, action MSE "
                  f"{plan[name]['action_mse']:.4f}")
    noisiest = max(plan["obs_eps_mse_per_dim"], key=int)
    print(f"eps MSE at k={noisiest} per kept dim: " + " ".join(
        f"{d}:{v:.3f}" for d, v in zip(mask.kept, plan["obs_eps_mse_per_dim"][noisiest], strict=True)))
    print("plan action MSE with one dim's next value from the data: " + " ".join(
        f"{d}:{v:.3f}" for d, v in zip(mask.kept, plan["plan_action_mse_with_true_dim"], strict=True)))
    if args.episodes:
        from benchmarking.harness import evaluate

        result = evaluate(agent, args.env, args.episodes, seed=1000, env_kwargs=env_kwargs)
        report["evaluation"] = result.to_dict()
        print(f"normalized score {result.mean_normalized:.1f} over {args.episodes} episodes "
              f"(lengths {int(np.mean(result.lengths))} on average)")
    write_json(Path(args.out), report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
