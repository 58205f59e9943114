"""Train FutureDD on a masked dataset, evaluate it with SB3's evaluate_policy, save it and load it back.

    python scripts/collect_datasets.py --task Hopper --kinds medium     # once: pomdp/hopper/medium-v1
    python examples/train_futuredd.py                                  # 10k gradient steps, Figure 2's budget
    python examples/train_futuredd.py --tiny                           # a tiny dataset, net and run

The agent plans under the mask it was trained with: FutureDD.load(path, env=env) refuses an env that masks
other dims. variant="dd" gives Decision Diffuser, the same model without the latent.
"""

import argparse
import os
import tempfile

import gymnasium as gym
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import pomdp_envs  # noqa: F401  (registers the pomdp_envs/ ids)
from futuredd_agent import FutureDD

#: A network small enough to train in seconds (--tiny): any config field can be overridden like this.
TINY = dict(horizon=8, history=2, future_length=4, unet_dim=8, unet_mults=(1, 2), encoder_embed=16, encoder_heads=2,
            prior_hidden=16, inverse_hidden=32, batch_size=8, diffusion_steps=5, ema_start=4)

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tiny", action="store_true", help="collect a tiny dataset and train a tiny net briefly")
parser.add_argument("--dataset", default="pomdp/hopper/medium-v1")
parser.add_argument("--out", default="runs/examples/futuredd-hopper-d2")
args = parser.parse_args()
torch.set_num_threads(1)  # these models plan fastest on one thread

env_id = "pomdp_envs/Hopper-D2-v0"
if args.tiny:  # a few episodes of the shipped medium checkpoint, in a temporary Minari root
    from offline_data.build import build_datasets

    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="minari-")
    args.dataset = build_datasets("Hopper", ["medium"], 600, num_envs=2, progress=False)[0].dataset_id

agent = FutureDD.from_dataset(args.dataset, mask=env_id, config="cpu", seed=0, **(TINY if args.tiny else {}))
agent.learn(args.dataset, total_steps=20 if args.tiny else 10_000, progress_bar=not args.tiny)
agent.save(args.out)

episode_steps = 30 if args.tiny else None
vec_env = DummyVecEnv([lambda: Monitor(gym.make(env_id, max_episode_steps=episode_steps))] * 2)
loaded = FutureDD.load(args.out, env=vec_env)  # checks the env's spaces and mask against the checkpoint's
mean, std = evaluate_policy(loaded, vec_env, n_eval_episodes=2 if args.tiny else 10)  # batches across the envs
print(f"FutureDD after {loaded.num_timesteps} gradient steps: return {mean:.1f} ± {std:.1f}; saved to {args.out}")
