"""Collect a D4RL-style Minari dataset from the shipped behaviour checkpoints, and load it with a mask.

    python examples/collect_dataset.py                   # Hopper medium, 100k steps, into Minari's root
    python examples/collect_dataset.py --tiny            # about 600 steps into a temporary root

Datasets hold the full state; the mask is applied when they are loaded, so one dataset serves every mask.
"""

import argparse
import os
import tempfile

from offline_data.build import build_datasets, format_built
from offline_data.loading import load_masked

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tiny", action="store_true", help="a few episodes, into a temporary root")
parser.add_argument("--root", help="Minari's datasets root (default: $MINARI_DATASETS_PATH, else Minari's own)")
args = parser.parse_args()

root = args.root or (tempfile.mkdtemp(prefix="minari-") if args.tiny else None)
if root:
    os.environ["MINARI_DATASETS_PATH"] = root  # where minari.load_dataset, and so load_masked, look
built = build_datasets("Hopper", ["medium"], steps=600 if args.tiny else 100_000, root=root, force=args.tiny,
                       num_envs=2 if args.tiny else 16, progress=not args.tiny)
print(format_built(built))

data = load_masked(built[0].dataset_id, "pomdp_envs/Hopper-D2-v0")  # the D2 mask: 9 of Hopper's 11 dims
print(f"{data.dataset_id}: {data.num_episodes} episodes, {data.num_steps} steps, observations "
      f"{data.observations.shape}, mean normalized return {data.normalized_scores(data.episode_returns()).mean():.1f}")
