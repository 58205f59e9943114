"""TD3+BC (a Stable-Baselines3 TD3 subclass) on the same masked data as FutureDD, scored by the same harness.

    python examples/td3bc_same_data.py                 # 100k gradient steps, Figure 2's budget
    python examples/td3bc_same_data.py --tiny          # a tiny dataset and a short run

TD3BC(alpha=0) is behaviour cloning and TD3BC(alpha=None) plain offline TD3; benchmarking.evaluate scores any
model with SB3's predict on the same seeded episodes.
"""

import argparse
import os
import tempfile

import gymnasium as gym
import torch

import pomdp_envs  # noqa: F401  (registers the pomdp_envs/ ids)
from baselines import TD3BC
from benchmarking import evaluate
from offline_data.loading import load_masked

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tiny", action="store_true", help="collect a tiny dataset and train briefly")
parser.add_argument("--dataset", default="pomdp/hopper/medium-v1")
parser.add_argument("--out", default="runs/examples/td3bc-hopper-d2")
args = parser.parse_args()
torch.set_num_threads(1)

env_id = "pomdp_envs/Hopper-D2-v0"
if args.tiny:
    from offline_data.build import build_datasets

    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="minari-")
    args.dataset = build_datasets("Hopper", ["medium"], 600, num_envs=2, progress=False)[0].dataset_id

env = gym.make(env_id)
data = load_masked(args.dataset, env_id)  # the full states, masked as the env masks them
model = TD3BC.from_env(env, seed=0).learn(data, total_steps=200 if args.tiny else 100_000, progress_bar=False)
model.save(args.out)

result = evaluate(TD3BC.load(args.out, env=env), env_id, n_episodes=2 if args.tiny else 10, seed=0,
                  **({"max_episode_steps": 30} if args.tiny else {}))
print(f"TD3+BC: normalized score {result.mean_normalized:.1f} over {len(result.returns)} episodes; "
      f"saved to {args.out}")
