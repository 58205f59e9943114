"""Behaviour policies: SB3 SAC on the full-state base env, as D4RL did.

Training writes, every ``checkpoint_every`` env steps, the actor's weights
(safetensors, a few hundred kB: what collection ships) with their deterministic
evaluation return, and a resumable training state (weights, optimizer states,
replay buffer) that never needs unpickling.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save_file as save_numpy
from safetensors.torch import load_file, save_file
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.sac.policies import SACPolicy

from offline_data import source_env_id
from offline_data.references import normalized_score
from rl_common.io import atomic_path, write_json
from rl_common.state import restore_sb3_state, sb3_state, unflatten_state

#: SAC's SB3 defaults, with the 10k random warm-up steps RL Zoo uses on MuJoCo.
SAC_KWARGS = {"learning_starts": 10_000, "buffer_size": 1_000_000, "batch_size": 256}
EVAL_EPISODES = 10
_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


@dataclass(frozen=True)
class CheckpointRecord:
    steps: int
    file: str
    return_mean: float
    return_std: float
    n_episodes: int
    normalized: float
    seed: int
    command: str


def make_sac(task: str, seed: int) -> SAC:
    env = make_vec_env(source_env_id(task), n_envs=1, seed=seed)
    return SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **SAC_KWARGS)


def save_actor(model: SAC, path: Path) -> None:
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in model.actor.state_dict().items()}, str(tmp))


def load_actor(path: str | Path, observation_space, action_space) -> torch.nn.Module:
    """An SB3 SAC actor with the saved weights, ready for batched inference."""
    policy = SACPolicy(observation_space, action_space, lr_schedule=lambda _: 0.0)
    policy.actor.load_state_dict(load_file(str(path)))
    policy.actor.eval()
    return policy.actor


def save_training_state(model: SAC, directory: Path) -> None:
    """Everything needed to resume: weights, optimizers, replay buffer, counters."""
    structure, tensors = sb3_state(model)
    buffer = model.replay_buffer
    size = buffer.buffer_size if buffer.full else buffer.pos
    with atomic_path(directory) as tmp:
        tmp.mkdir()
        save_file(tensors, str(tmp / "parameters.safetensors"))
        save_numpy({name: np.ascontiguousarray(getattr(buffer, name)[:size]) for name in _BUFFER_FIELDS},
                   str(tmp / "replay_buffer.safetensors"))
        counters = {"num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
                    "episode_num": model._episode_num, "buffer_pos": buffer.pos, "buffer_full": buffer.full}
        (tmp / "state.json").write_text(json.dumps({"state": structure, "counters": counters}))


def load_training_state(model: SAC, directory: Path) -> bool:
    """Restore a training state; returns whether it held the replay buffer.

    The shipped copy of a state (offline_data/checkpoints/<task>/resume/) has
    no buffer, which is too large for the repository: see ``refill_replay_buffer``.
    """
    state = json.loads((directory / "state.json").read_text())
    tensors = load_file(str(directory / "parameters.safetensors"))
    if "state" in state:
        restore_sb3_state(model, state["state"], tensors)
    else:  # written before the entropy coefficient was saved
        model.set_parameters(unflatten_state(state["parameters"], tensors), exact_match=True, device="cpu")
        print(f"{directory} has no entropy coefficient (an older format): it restarts at its initial value")
    counters = state["counters"]
    model.num_timesteps = counters["num_timesteps"]
    model._n_updates = counters["n_updates"]
    model._episode_num = counters["episode_num"]
    buffer_file = directory / "replay_buffer.safetensors"
    if not buffer_file.exists():
        return False
    arrays = load_numpy(str(buffer_file))
    buffer = model.replay_buffer
    for name in _BUFFER_FIELDS:
        getattr(buffer, name)[: len(arrays[name])] = arrays[name]
    buffer.pos, buffer.full = counters["buffer_pos"], counters["buffer_full"]
    return True


def refill_replay_buffer(model: SAC, steps: int, seed: int) -> None:
    """Fill an empty replay buffer with ``steps`` transitions of the current
    policy with its training-time exploration, so that training can go on
    from a state shipped without its buffer (the old buffer's older, weaker
    transitions are lost: resuming this way is not bit-exact)."""
    env = model.get_env()
    env.seed(seed)
    obs = env.reset()
    for _ in range(steps):
        action, _ = model.predict(obs, deterministic=False)
        next_obs, reward, done, infos = env.step(action)
        real_next = next_obs.copy()
        for i, info in enumerate(infos):
            if done[i] and info.get("terminal_observation") is not None:
                real_next[i] = info["terminal_observation"]
        model.replay_buffer.add(obs, real_next, model.policy.scale_action(action), reward, done, infos)
        obs = next_obs


class CheckpointCallback(BaseCallback):
    """Every ``every`` env steps: evaluate, save the actor, record it in the
    manifest, and save the training state."""

    def __init__(self, task: str, run_dir: Path, every: int, seed: int, eval_seed: int = 10_000):
        super().__init__()
        self.task, self.run_dir, self.every, self.seed, self.eval_seed = task, run_dir, every, seed, eval_seed
        self.eval_env = make_vec_env(source_env_id(task), n_envs=EVAL_EPISODES, seed=eval_seed)
        self.manifest_path = run_dir / "manifest.json"
        self.records = read_manifest(self.manifest_path)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self.checkpoint()
        return True

    def checkpoint(self) -> CheckpointRecord:
        # The same episodes for every checkpoint: without reseeding, which episodes a checkpoint met
        # would depend on how many evaluations came before it (on --checkpoint-every).
        self.eval_env.seed(self.eval_seed)
        returns, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=EVAL_EPISODES,
                                     deterministic=True, return_episode_rewards=True)
        steps = self.num_timesteps
        actor_file = f"actors/step_{steps:09d}.safetensors"
        save_actor(self.model, self.run_dir / actor_file)
        record = CheckpointRecord(
            steps=steps, file=actor_file, return_mean=float(np.mean(returns)), return_std=float(np.std(returns)),
            n_episodes=len(returns), normalized=normalized_score(self.task, float(np.mean(returns))),
            seed=self.seed, command=" ".join(["python", *sys.argv]),
        )
        self.records = [r for r in self.records if r.steps != steps] + [record]
        write_json(self.manifest_path, [asdict(r) for r in self.records])
        self.logger.record("eval/return_mean", record.return_mean)
        self.logger.record("eval/normalized", record.normalized)
        self.logger.dump(steps)
        save_training_state(self.model, self.run_dir / "resume")
        return record


def read_manifest(path: Path) -> list[CheckpointRecord]:
    if not path.exists():
        return []
    return [CheckpointRecord(**row) for row in json.loads(path.read_text())]


def merge_rerun(run_dir: Path, rerun_dir: Path) -> list[CheckpointRecord]:
    """Add to ``run_dir``'s manifest the checkpoints of ``rerun_dir``: a rerun of the same task and
    seed with denser checkpoints (say every 5k steps where the medium policy lies). Refused unless
    the two runs saved byte-identical actors at every step they share, that is unless the rerun
    retraced the run (SAC with one torch thread on the CPU is deterministic for a seed)."""
    records = {r.steps: r for r in read_manifest(run_dir / "manifest.json")}
    extra = read_manifest(rerun_dir / "manifest.json")
    shared = [r for r in extra if r.steps in records]
    if not shared:
        raise ValueError(f"{rerun_dir} and {run_dir} share no checkpoint step: nothing shows that they are one run")
    for r in shared:
        if (rerun_dir / r.file).read_bytes() != (run_dir / records[r.steps].file).read_bytes():
            raise ValueError(f"the actors at {r.steps} steps differ between {run_dir} and {rerun_dir}: "
                             f"the rerun did not retrace the run, so its checkpoints are not the run's")
    for r in extra:
        if r.steps not in records:
            (run_dir / r.file).parent.mkdir(parents=True, exist_ok=True)
            (run_dir / r.file).write_bytes((rerun_dir / r.file).read_bytes())
            records[r.steps] = r
    merged = sorted(records.values(), key=lambda r: r.steps)
    write_json(run_dir / "manifest.json", [asdict(r) for r in merged])
    return merged
