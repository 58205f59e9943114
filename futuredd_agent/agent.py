"""``FutureDD``: learn / predict / save / load in the Stable-Baselines3 manner."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger, configure

from futuredd_agent.checkpoint import (
    AGENT_JSON,
    FORMAT_VERSION,
    TRAINER_JSON,
    TRAINER_WEIGHTS,
    WEIGHTS,
    box_from_dict,
    box_to_dict,
    load_state_strict,
    read_json,
    read_tensors,
    same_box,
    versions,
    write_tensors,
)
from futuredd_agent.config import FutureDDConfig, make_config
from futuredd_agent.data import Episodes, Normalizer, WindowSampler, episodes_from
from futuredd_agent.model import FutureDDModel
from offline_data.fingerprint import fingerprint
from offline_data.safe_io import atomic_path, recover
from offline_data.torch_state import flatten_state, unflatten_state

#: predict's defaults that an agent carries, and saves; each can be overridden per call.
INFERENCE_SETTINGS = ("target_return", "guidance_weight", "sampler", "sampling_steps")
AgentState = tuple[np.ndarray, np.ndarray]  # per env: (history rows (c, state_dim), number of valid rows)


class FutureDD:
    """FutureDD (Decision Diffuser with ``variant="dd"``, w/oR with ``variant="futuredd_wor"``).

    ``observation_space`` is the *masked* observation space the agent acts on;
    ``mask`` (a ``pomdp_envs.ObservationMask``) is how full-state datasets are
    masked for it, recorded in the checkpoint.
    """

    def __init__(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box,
                 config: str | FutureDDConfig = "cpu", variant: str = "futuredd", seed: int = 0,
                 device: str = "cpu", mask=None, **overrides):
        box_to_dict(observation_space), box_to_dict(action_space)  # validates both
        self.observation_space, self.action_space = observation_space, action_space
        self.config = make_config(config, variant, **overrides)
        self.variant, self.mask, self.seed = variant, mask, seed
        self.device = torch.device(device)
        if mask is not None and len(mask.kept) != observation_space.shape[0]:
            raise ValueError(f"mask keeps {len(mask.kept)} dims but observation_space has {observation_space.shape[0]}")
        torch.manual_seed(seed)
        self.model = FutureDDModel(observation_space.shape[0], action_space.shape[0], self.config).to(self.device)
        self.ema = copy.deepcopy(self.model).requires_grad_(False).eval()
        self.obs_normalizer: Normalizer | None = None
        self.action_normalizer = self._action_normalizer(action_space)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.learning_rate)
        self.num_timesteps = 0
        self.logger = Logger(folder=None, output_formats=[])
        self._data_rng = np.random.default_rng(seed)
        self.set_random_seed(seed)
        # Per-call defaults of predict; set them on the agent or override per call.
        self.target_return = self.config.target_return
        self.guidance_weight = self.config.guidance_weight
        self.sampler = self.config.sampler
        self.sampling_steps = self.config.ddim_steps if self.sampler == "ddim" else self.config.diffusion_steps

    @staticmethod
    def _action_normalizer(space: gym.spaces.Box) -> Normalizer:
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"FutureDD needs a bounded action space; got {space}")
        return Normalizer(space.low.astype(np.float32), space.high.astype(np.float32))

    @classmethod
    def from_dataset(cls, dataset, mask=None, config: str | FutureDDConfig = "cpu", variant: str = "futuredd",
                     seed: int = 0, **kwargs) -> FutureDD:
        """An agent whose spaces come from a Minari dataset (the mask sets the observation space)."""
        import minari

        if isinstance(dataset, str):
            dataset = minari.load_dataset(dataset)
        space = dataset.observation_space
        if mask is not None:
            if isinstance(space, gym.spaces.Dict):
                space = space[mask.key]
            kept = list(mask.kept)
            space = gym.spaces.Box(space.low[kept], space.high[kept], dtype=space.dtype)
        return cls(space, dataset.action_space, config=config, variant=variant, seed=seed, mask=mask, **kwargs)

    def set_random_seed(self, seed: int) -> None:
        """Seeds the sampler that predict draws from; same seed, same actions."""
        self._sample_generator = torch.Generator().manual_seed(seed)

    def set_logger(self, logger: Logger) -> None:
        """SB3's convention: e.g. ``configure("runs/x", ["stdout", "csv", "tensorboard"])``."""
        self.logger = logger

    def get_env(self):
        """SB3 callbacks ask for the training env; offline training has none."""
        return None

    # ----------------------------------------------------------------- learning
    def masked_episodes(self, dataset, mask=None) -> Episodes:
        """``dataset`` (what ``learn`` accepts) as episodes of the observations this agent acts on: full-state
        data is masked with ``mask``, by default the agent's own; already masked data is taken as it is."""
        from futuredd_agent.checkpoint import check_same_mask
        from pomdp_envs import get_mask

        already_masked = isinstance(dataset, Episodes) or hasattr(dataset, "episode_starts")
        # A MaskedDataset records its mask (Episodes do not); full-state data gets ``mask`` or the agent's.
        data_mask = getattr(dataset, "mask", None) if already_masked else (mask if mask is not None else self.mask)
        episodes = episodes_from(dataset, None if already_masked else data_mask)
        if episodes.obs_dim != self.observation_space.shape[0] or episodes.action_dim != self.action_space.shape[0]:
            raise ValueError(f"dataset gives observations of {episodes.obs_dim} dims and actions of "
                             f"{episodes.action_dim}; the agent expects {self.observation_space.shape[0]} and "
                             f"{self.action_space.shape[0]} (is the mask right?)")
        check_same_mask(self.mask, get_mask(data_mask) if isinstance(data_mask, str) else data_mask,
                        "the agent acts on observations masked", "the dataset")  # same size, other dims?
        return episodes

    def learn(self, dataset, total_steps: int, callback=None, progress_bar: bool = True, mask=None,
              checkpoint_dir: str | Path | None = None, resume: bool = False, log_dir: str | Path | None = None,
              log_formats: tuple[str, ...] = ("csv",), log_interval: int = 100) -> FutureDD:
        """Train until ``total_steps`` gradient steps in all (``resume`` continues the last checkpoint).

        Losses go to SB3's logger: to ``log_dir`` in ``log_formats`` (stdout, csv,
        tensorboard, ...), or to a logger given by ``set_logger``. With
        ``checkpoint_dir``, a training checkpoint is written there atomically every
        ``config.checkpoint_every`` steps and at the end.

        ``dataset``: a Minari id or ``MinariDataset`` (full-state observations,
        masked with ``mask``, by default the agent's own), the arrays of
        ``offline_data.loading.load_masked`` (already masked), or a list of
        full-state episode dicts.
        """
        episodes = self.masked_episodes(dataset, mask)
        self._dataset_fingerprint = episodes_fingerprint(episodes)  # a training state records it
        checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        if resume:
            if checkpoint_dir is None:
                raise ValueError("resume=True needs the checkpoint_dir to resume from")
            if (recover(checkpoint_dir) / TRAINER_JSON).exists():
                self._load_training_state(checkpoint_dir)
        if self.obs_normalizer is None:
            self.obs_normalizer = Normalizer.fit(np.concatenate(episodes.observations))
        sampler = WindowSampler(episodes, self.config, self.obs_normalizer, self.action_normalizer)
        if self.target_return is None:
            self.target_return = sampler.best_return
        if log_dir is not None:
            self.set_logger(configure(str(log_dir), list(log_formats)))
        callback = init_callback(self, callback)
        callback.on_training_start(locals(), globals())
        self.model.train()
        progress = _progress(progress_bar, total_steps, self.num_timesteps)
        while self.num_timesteps < total_steps:
            batch = {k: v.to(self.device) for k, v in sampler.sample(self.config.batch_size, self._data_rng).items()}
            loss, logs = self.model.loss(batch)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
            self.optimizer.step()
            self.num_timesteps += 1
            self._update_ema()
            if self.num_timesteps % log_interval == 0:
                for name, value in logs.items():
                    self.logger.record(f"train/{name}", value)
                self.logger.record("train/grad_norm", float(grad_norm))
                self.logger.dump(self.num_timesteps)
            if progress is not None:
                progress.update(1)
                progress.set_postfix(loss=f"{logs['total']:.3f}", refresh=False)
            if checkpoint_dir is not None and self.num_timesteps % self.config.checkpoint_every == 0:
                self._save_training_state(checkpoint_dir)
            callback.update_locals(locals())
            if not callback.on_step():
                break
        if progress is not None:
            progress.close()
        if checkpoint_dir is not None:
            self._save_training_state(checkpoint_dir)
        callback.on_training_end()
        self.model.eval()
        return self

    def _update_ema(self) -> None:
        cfg = self.config
        if self.num_timesteps < cfg.ema_start:
            self.ema.load_state_dict(self.model.state_dict())
        elif self.num_timesteps % cfg.ema_every == 0:
            with torch.no_grad():
                for ema, online in zip(self.ema.parameters(), self.model.parameters(), strict=True):
                    ema.lerp_(online, 1 - cfg.ema_decay)

    # ---------------------------------------------------------------- inference
    def predict(self, observation: np.ndarray, state: AgentState | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True,
                target_return: float | None = None, guidance_weight: float | None = None,
                sampling_steps: int | None = None, sampler: str | None = None) -> tuple[np.ndarray, AgentState]:
        """SB3's recurrent-policy contract: ``state`` carries each env's history,
        ``episode_start`` clears it. ``deterministic`` takes the prior's mean for z;
        the diffusion sample itself is always drawn, from the agent's seeded generator.
        """
        if self.obs_normalizer is None:
            raise RuntimeError("the agent has not been trained or loaded: call learn() or FutureDD.load() first")
        obs, single = self._check_observation(observation)
        n, cfg = obs.shape[0], self.config
        history, lengths = self._check_state(state, n)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (n,):
                raise ValueError(f"episode_start must have one flag per env ({n}); got shape {starts.shape}")
            lengths = np.where(starts, 0, lengths)
        target = self.target_return if target_return is None else target_return
        if target is None:
            raise ValueError("no target_return: pass one, set agent.target_return, or learn() first (the default "
                             "is the best return-to-go in the training data)")
        sampler = sampler or self.sampler
        steps = sampling_steps or self.sampling_steps
        if sampler == "ddpm" and steps != cfg.diffusion_steps:
            raise ValueError(f"DDPM samples all {cfg.diffusion_steps} steps; use sampler='ddim' for {steps}")
        with torch.no_grad():
            o = torch.as_tensor(self.obs_normalizer.normalize(obs))
            z = self.ema.latent(o, target, None if deterministic else self._sample_generator)
            s = torch.cat([o, z], dim=-1).numpy()
        history = history.copy()
        full = lengths >= cfg.history
        history[full] = np.roll(history[full], -1, axis=1)  # drop the oldest row
        lengths = np.minimum(lengths + 1, cfg.history)
        history[np.arange(n), lengths - 1] = s
        actions = self.ema.plan_actions(
            torch.as_tensor(history), torch.as_tensor(lengths), target,
            self.guidance_weight if guidance_weight is None else guidance_weight,
            self._sample_generator, sampler, steps,
        )
        actions = self.action_normalizer.unnormalize(actions.numpy().clip(-1, 1))
        actions = np.clip(actions, self.action_space.low, self.action_space.high).astype(self.action_space.dtype)
        return (actions[0] if single else actions), (history, lengths)

    def _check_observation(self, observation) -> tuple[np.ndarray, bool]:
        dim = self.observation_space.shape[0]
        obs = np.asarray(observation)
        if obs.dtype.kind not in "fiu":
            raise ValueError(f"expected a float observation array; got dtype {obs.dtype}")
        if obs.ndim not in (1, 2) or obs.shape[-1] != dim:
            raise ValueError(f"expected an observation of shape ({dim},) or (n_envs, {dim}); got {obs.shape}")
        if not np.isfinite(obs).all():
            raise ValueError("observation contains NaN or inf")
        single = obs.ndim == 1
        return obs.reshape(-1, dim).astype(np.float32), single

    def _check_state(self, state, n: int) -> AgentState:
        shape = (n, self.config.history, self.model.state_dim)
        if state is None:
            return np.zeros(shape, dtype=np.float32), np.zeros(n, dtype=np.int64)
        try:
            history, lengths = state
            history, lengths = np.asarray(history, dtype=np.float32), np.asarray(lengths, dtype=np.int64)
        except (TypeError, ValueError):
            raise ValueError("state must be the (history, lengths) pair that predict returned") from None
        if history.shape != shape or lengths.shape != (n,):
            raise ValueError(f"state must hold history {shape} and lengths ({n},); got {history.shape}, "
                             f"{lengths.shape}: pass the state predict returned for the same number of envs")
        return history, lengths

    # ------------------------------------------------------------ persistence
    def _agent_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "variant": self.variant,
            "seed": self.seed,
            "config": self.config.to_dict(),
            "observation_space": box_to_dict(self.observation_space),
            "action_space": box_to_dict(self.action_space),
            "mask": self.mask.to_dict() if self.mask is not None else None,
            "obs_normalizer": self.obs_normalizer.to_dict() if self.obs_normalizer is not None else None,
            "returns_scale": self.config.returns_scale,
            "inference": {name: getattr(self, name) for name in INFERENCE_SETTINGS},
            "num_timesteps": self.num_timesteps,
            "versions": versions(),
        }

    def _weights(self) -> dict[str, torch.Tensor]:
        return {**{f"model.{k}": v for k, v in self.model.state_dict().items()},
                **{f"ema.{k}": v for k, v in self.ema.state_dict().items()}}

    def save(self, path: str | Path) -> None:
        """A directory with weights.safetensors and agent.json, written atomically."""
        with atomic_path(path) as tmp:
            tmp.mkdir()
            write_tensors(tmp / WEIGHTS, self._weights())
            (tmp / AGENT_JSON).write_text(json.dumps(self._agent_json(), indent=2))

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", env: gym.Env | None = None) -> FutureDD:
        """Load a saved agent; with ``env``, check that its spaces match the checkpoint's."""
        path = recover(path)  # a save cut off mid-swap leaves the previous version
        if not path.is_dir():
            raise FileNotFoundError(f"{path} is not a saved FutureDD agent (expected a directory with {AGENT_JSON})")
        meta = read_json(path / AGENT_JSON)
        try:
            if meta["format_version"] != FORMAT_VERSION:
                raise ValueError(f"{path} has format version {meta['format_version']}; expected {FORMAT_VERSION}")
            observation_space = box_from_dict(meta["observation_space"])
            action_space = box_from_dict(meta["action_space"])
            config = FutureDDConfig.from_dict(meta["config"])
            mask = None
            if meta["mask"] is not None:
                from pomdp_envs import ObservationMask

                mask = ObservationMask.from_dict(meta["mask"])
        except (KeyError, TypeError) as err:
            raise ValueError(f"{path / AGENT_JSON} is corrupt or not a FutureDD agent: {err!r}") from err
        if env is not None:
            for name, saved, actual in (("observation", observation_space, env.observation_space),
                                        ("action", action_space, env.action_space)):
                if not isinstance(actual, gym.spaces.Box) or not same_box(saved, actual):
                    raise ValueError(f"the env's {name} space {actual} does not match the checkpoint's {saved}")
            from futuredd_agent.checkpoint import check_env_mask

            check_env_mask(mask, env, path)  # same-size masks may keep other dims
        # The variant's overrides are already in the saved config; applying them again changes nothing.
        agent = cls(observation_space, action_space, config=config, variant=meta["variant"], seed=meta["seed"],
                    device=device, mask=mask)
        tensors = read_tensors(path / WEIGHTS)
        load_state_strict(agent.model, tensors, "model.", path / WEIGHTS)
        load_state_strict(agent.ema, tensors, "ema.", path / WEIGHTS)
        if meta["obs_normalizer"] is not None:
            agent.obs_normalizer = Normalizer.from_dict(meta["obs_normalizer"])
        agent.num_timesteps = int(meta["num_timesteps"])
        for name, value in meta.get("inference", {}).items():
            if name in INFERENCE_SETTINGS:
                setattr(agent, name, value)
        agent.model.eval()
        return agent

    def _save_training_state(self, directory: Path) -> None:
        """The agent plus optimizer and RNG states, and the fingerprint of the data: resuming continues
        exactly, on the same data."""
        structure, optimizer_tensors = flatten_state(self.optimizer.state_dict(), "optimizer")
        with atomic_path(directory) as tmp:
            tmp.mkdir()
            write_tensors(tmp / WEIGHTS, self._weights())
            (tmp / AGENT_JSON).write_text(json.dumps(self._agent_json(), indent=2))
            write_tensors(tmp / TRAINER_WEIGHTS, {**optimizer_tensors, "torch_rng": torch.get_rng_state()})
            trainer = {"optimizer": structure, "data_rng": self._data_rng.bit_generator.state,
                       "dataset": self._dataset_fingerprint}
            (tmp / TRAINER_JSON).write_text(json.dumps(trainer))

    def _load_training_state(self, directory: Path) -> None:
        """Every file is read and checked before anything is loaded: a state of another config or
        dataset, or a corrupt one, is a ValueError and leaves the agent as it was."""
        meta, trainer = read_json(directory / AGENT_JSON), read_json(directory / TRAINER_JSON)
        weights, tensors = read_tensors(directory / WEIGHTS), read_tensors(directory / TRAINER_WEIGHTS)
        try:
            config = FutureDDConfig.from_dict(meta["config"])
            obs_normalizer, num_timesteps = Normalizer.from_dict(meta["obs_normalizer"]), int(meta["num_timesteps"])
            optimizer_state = unflatten_state(trainer["optimizer"], tensors)
            torch_rng, data_rng, dataset = tensors["torch_rng"], trainer["data_rng"], trainer.get("dataset")
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"the training state in {directory} is corrupt: {err!r}") from err
        if config != self.config:
            raise ValueError(f"the checkpoint in {directory} was trained with another config: use another "
                             f"checkpoint_dir, or build the agent with its config")
        if dataset != self._dataset_fingerprint:
            raise ValueError(f"the checkpoint in {directory} was trained on another dataset (fingerprint "
                             f"{dataset}; this one's is {self._dataset_fingerprint}): use another checkpoint_dir")
        load_state_strict(self.model, weights, "model.", directory / WEIGHTS)
        load_state_strict(self.ema, weights, "ema.", directory / WEIGHTS)
        self.obs_normalizer, self.num_timesteps = obs_normalizer, num_timesteps
        self.optimizer.load_state_dict(optimizer_state)
        torch.set_rng_state(torch_rng)
        self._data_rng.bit_generator.state = data_rng


def episodes_fingerprint(episodes: Episodes) -> str:
    """The fingerprint of masked episodes (``offline_data.fingerprint``)."""
    return fingerprint([*episodes.observations, *episodes.actions, *episodes.rewards,
                        np.asarray(episodes.terminated, dtype=bool)])


def init_callback(model, callback) -> BaseCallback:
    """SB3's callback forms (None, a list, a callable, a BaseCallback) as one callback bound to
    ``model``: what SB3's ``learn`` does, for learners that train offline (FutureDD, the baselines)."""
    if isinstance(callback, list):
        callback = CallbackList(callback)
    elif callback is None:
        callback = CallbackList([])
    elif not isinstance(callback, BaseCallback):
        callback = ConvertCallback(callback)
    callback.init_callback(model)
    return callback


def DecisionDiffuser(observation_space, action_space, config="cpu", **kwargs) -> FutureDD:  # noqa: N802
    """Decision Diffuser: FutureDD with d_z = 0 (no future encoder, no prior)."""
    return FutureDD(observation_space, action_space, config=config, variant="dd", **kwargs)


def FutureDDWithoutReturn(observation_space, action_space, config="cpu", **kwargs) -> FutureDD:  # noqa: N802
    """FutureDD w/oR: the prior is conditioned on the observation only."""
    return FutureDD(observation_space, action_space, config=config, variant="futuredd_wor", **kwargs)


def _progress(enabled: bool, total: int, done: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc="FutureDD.learn", unit="step")


__all__ = ["DecisionDiffuser", "FutureDD", "FutureDDWithoutReturn", "Episodes"]
