"""A tiny FutureDD training run in its own process, for the kill-and-resume test.

    python tests/agent_job.py CHECKPOINT_DIR TOTAL_STEPS [--resume]
"""

import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).parent))

from conftest import random_episodes  # noqa: E402

from futuredd_agent import FutureDD  # noqa: E402

#: Small enough that a step takes milliseconds on the CPU.
TINY = dict(horizon=8, history=2, future_length=4, unet_dim=8, unet_mults=(1, 2), encoder_embed=16,
            encoder_heads=2, prior_hidden=16, inverse_hidden=32, batch_size=8, diffusion_steps=5, ddim_steps=2,
            checkpoint_every=5, ema_start=4, ema_every=2)


def tiny_agent(seed: int = 0, variant: str = "futuredd") -> FutureDD:
    env = gym.make("pomdp_envs/Hopper-D2-v0")
    mask = env.get_wrapper_attr("observation_mask")
    return FutureDD(env.observation_space, env.action_space, config="cpu", variant=variant, seed=seed,
                    mask=mask, **TINY)


def tiny_episodes():
    return random_episodes(n_episodes=4)


if __name__ == "__main__":
    torch.set_num_threads(1)
    checkpoint_dir, total = sys.argv[1], int(sys.argv[2])
    delay = float(os.environ.get("FUTUREDD_TEST_STEP_DELAY", 0))

    def slow_down(_locals, _globals):  # touches no RNG: the run stays the same, only slower
        time.sleep(delay)
        return True

    agent = tiny_agent()
    agent.learn(tiny_episodes(), total_steps=total, progress_bar=False, checkpoint_dir=checkpoint_dir,
                resume="--resume" in sys.argv, callback=slow_down if delay else None)
    print(f"done {agent.num_timesteps}", flush=True)
