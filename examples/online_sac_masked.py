"""Online SAC (Stable-Baselines3) on a masked env: Hopper without its root's two linear velocities.

    python examples/online_sac_masked.py                 # 100k env steps, as Figure 2's online rows
    python examples/online_sac_masked.py --tiny          # a few hundred steps: checks that it runs

The pomdp_envs ids are ordinary Gymnasium envs, so any SB3 algorithm trains on them as it is.
"""

import argparse
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import pomdp_envs  # noqa: F401  (registers the pomdp_envs/ ids)

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tiny", action="store_true", help="a few hundred steps and short episodes")
parser.add_argument("--out", default="runs/examples/sac-hopper-d2", help="where the model is saved")
args = parser.parse_args()
torch.set_num_threads(1)  # small networks: one thread is fastest, and a busy machine's cores stay free

env_id = "pomdp_envs/Hopper-D2-v0"
steps, episode_steps = (300, 50) if args.tiny else (100_000, None)
env = gym.make(env_id, max_episode_steps=episode_steps)
print(f"{env_id}: observations {env.observation_space.shape} (the full Hopper state has 11 dims)")

model = SAC("MlpPolicy", env, learning_starts=100 if args.tiny else 10_000, seed=0, verbose=0)
model.learn(total_timesteps=steps)
Path(args.out).parent.mkdir(parents=True, exist_ok=True)
model.save(args.out)

eval_env = Monitor(gym.make(env_id, max_episode_steps=episode_steps))
mean, std = evaluate_policy(SAC.load(args.out), eval_env, n_eval_episodes=2 if args.tiny else 10)
print(f"SAC after {steps} env steps: return {mean:.1f} ± {std:.1f}; saved to {args.out}.zip")
