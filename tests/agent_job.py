"""A tiny FutureDD training run in its own process, for the kill-and-resume test.

    python tests/agent_job.py CHECKPOINT_DIR TOTAL_STEPS [--resume] [--seed S] [--wait-after N]

It prints ``start N`` when training starts (N: the step it starts from, after any
resume) and ``checkpoint N`` after each checkpoint is written. With
``--wait-after N`` it then waits for a line on stdin after checkpoint N, so that a
test can kill it at a known step without sleeping or polling.
"""

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's conftest.py

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from conftest import random_episodes  # noqa: E402
from futuredd_agent import FutureDD  # noqa: E402

#: Small enough that a step takes milliseconds on the CPU.
TINY = dict(horizon=8, history=2, future_length=4, unet_dim=8, unet_mults=(1, 2), encoder_embed=16,
            encoder_heads=2, prior_hidden=16, inverse_hidden=32, batch_size=8, diffusion_steps=5, ema_start=4,
            ema_every=2)
#: The tiny runs' checkpoint interval (``learn(checkpoint_every=...)``).
CHECKPOINT_EVERY = 5


def tiny_agent(seed: int = 0, variant: str = "futuredd", cls: type[FutureDD] = FutureDD, **overrides) -> FutureDD:
    env = gym.make("pomdp_envs/Hopper-D2-v0")
    mask = env.get_wrapper_attr("observation_mask")
    agent = cls(env.observation_space, env.action_space, config="cpu", variant=variant, seed=seed,
                     mask=mask, **{**TINY, **overrides})
    agent.default_checkpoint_every = CHECKPOINT_EVERY  # learn's interval when a test gives none
    return agent


def tiny_episodes():
    return random_episodes(n_episodes=4)


class Handshake(BaseCallback):
    """Prints where training starts and each checkpoint it has written; touches no RNG."""

    def __init__(self, wait_after: int | None):
        super().__init__()
        self.wait_after = wait_after

    def _on_training_start(self) -> None:
        print(f"start {self.model.num_timesteps}", flush=True)

    def _on_step(self) -> bool:
        step = self.model.num_timesteps
        if step % CHECKPOINT_EVERY == 0:  # learn writes the checkpoint before it calls back
            print(f"checkpoint {step}", flush=True)
            if step == self.wait_after:
                sys.stdin.readline()
        return True


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("checkpoint_dir")
    parser.add_argument("total", type=int)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wait-after", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = tiny_agent(seed=args.seed)
    agent.learn(tiny_episodes(), total_steps=args.total, progress_bar=False, checkpoint_dir=args.checkpoint_dir,
                checkpoint_every=CHECKPOINT_EVERY, resume=args.resume, callback=Handshake(args.wait_after))
    print(f"done {agent.num_timesteps}", flush=True)
