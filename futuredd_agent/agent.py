"""``FutureDD``: learn / predict / save / load in the Stable-Baselines3 manner."""

from __future__ import annotations

import copy
import json
import warnings
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger

from futuredd_agent.checkpoint import (
    AGENT_JSON,
    FORMAT_VERSION,
    TRAINER_JSON,
    TRAINER_WEIGHTS,
    WEIGHTS,
    box_from_dict,
    box_to_dict,
    env_spaces_and_mask,
    load_state_strict,
    open_saved,
    read_json,
    read_tensors,
    refuse_overtrained,
    same_box,
    versions,
    write_tensors,
)
from futuredd_agent.config import PRIOR_FIELDS, SAMPLERS, VARIANTS, FutureDDConfig, make_config
from futuredd_agent.data import (
    OBS_NORMALIZERS,
    CDFNormalizer,
    Episodes,
    Normalizer,
    WindowSampler,
    episodes_from,
    normalizer_from_dict,
)
from futuredd_agent.model import FutureDDModel
from rl_common.io import atomic_path, fingerprint, recover
from rl_common.logs import resumable_logger
from rl_common.state import flatten_state, unflatten_state

#: predict's defaults that an agent carries, and saves; each can be overridden per call.
INFERENCE_SETTINGS = ("target_return", "guidance_weight", "sampler", "sampling_steps")


class AgentState(NamedTuple):
    """What ``predict`` carries between calls (SB3's recurrent ``state``); each array's first axis is the env."""

    history: np.ndarray  # (n, history, state_dim): the past s rows, the first ``lengths`` valid
    lengths: np.ndarray  # (n,)
    noise_seeds: np.ndarray  # (n,) uint64: the episode's own noise stream, from the agent's seed and its first obs
    calls: np.ndarray  # (n,) predict calls of the episode so far
    plans: np.ndarray  # (n, horizon, state_dim): the last denoised plan, which sampler="warm" starts from


class FutureDD:
    """FutureDD (Decision Diffuser with ``variant="dd"``, w/oR with ``variant="futuredd_wor"``).

    ``observation_space`` is the *masked* observation space the agent acts on;
    ``mask`` (a ``pomdp_envs.ObservationMask`` or a ``pomdp_envs`` id) is how
    full-state datasets are masked for it, recorded in the checkpoint; without
    one, the first ``learn`` on masked data records the data's.
    """

    #: The variant every agent of the class is; None: any, ``variant`` (default "futuredd") says which.
    fixed_variant: str | None = None
    #: The last steps whose losses ``recent_losses`` averages.
    LOSS_WINDOW = 500

    def __init__(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box | None = None,
                 config: str | FutureDDConfig = "cpu", variant: str | None = None, seed: int = 0,
                 device: str = "cpu", mask=None, **overrides):
        from pomdp_envs import as_mask

        if isinstance(observation_space, (gym.Env, str)) or action_space is None:
            raise TypeError(f"{type(self).__name__} takes the masked observation space and the action space, "
                            f"{type(self).__name__}(env.observation_space, env.action_space, mask=...), not SB3's "
                            f"(policy, env); {type(self).__name__}.from_env(env) takes both and the mask from an env")
        box_to_dict(observation_space), box_to_dict(action_space)  # validates both
        variant = self._variant(variant)
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be an int >= 0; got {seed!r}")
        mask = as_mask(mask)
        self.observation_space, self.action_space = observation_space, action_space
        self.config = make_config(config, variant, **overrides)
        self.variant, self.mask, self.seed = variant, mask, seed
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r}, but torch.cuda.is_available() is False (a CPU build of torch, or "
                             f"no GPU): use device='cpu'")
        if mask is not None and len(mask.kept) != observation_space.shape[0]:
            raise ValueError(f"mask keeps {len(mask.kept)} dims but observation_space has {observation_space.shape[0]}")
        torch.manual_seed(seed)
        self.model = FutureDDModel(observation_space.shape[0], action_space.shape[0], self.config).to(self.device)
        self.ema = copy.deepcopy(self.model).requires_grad_(False).eval()
        self.obs_normalizer: Normalizer | CDFNormalizer | None = None
        self.action_normalizer = self._action_normalizer(action_space)
        self.optimizer = _adam(self.model.parameters(), self.config.learning_rate)
        self._ema_pairs = (list(self.ema.parameters()), list(self.model.parameters()))
        self.num_timesteps = 0
        self.logger = Logger(folder=None, output_formats=[])
        self._data_rng = np.random.default_rng(seed)
        self.set_random_seed(seed)
        # Per-call defaults of predict; set them on the agent or override per call.
        self.target_return = self.config.target_return
        self.guidance_weight = self.config.guidance_weight
        self.sampler = self.config.sampler
        self.sampling_steps = self.config.sampling_steps_of(self.sampler)
        self._stateless_calls = 0  # predict calls in a row without a state: a loop that drops it plans blind
        self._recent_logs: deque[dict[str, float]] = deque(maxlen=self.LOSS_WINDOW)
        #: The last prior refit's KL(q || p), averaged over its last LOSS_WINDOW steps (``refit_prior``); empty
        #: before one. ``recent_losses`` keeps training's, whose ``kl_prior`` is the replaced prior's.
        self.refit_losses: dict[str, float] = {}

    @classmethod
    def _variant(cls, variant: str | None) -> str:
        if cls.fixed_variant is None:
            return "futuredd" if variant is None else variant
        if variant not in (None, cls.fixed_variant):
            raise ValueError(f"{cls.__name__} is FutureDD's {cls.fixed_variant!r} variant, not {variant!r}: use "
                             f"FutureDD(..., variant={variant!r}), or FutureDD.load for a saved agent of any variant")
        return cls.fixed_variant

    @staticmethod
    def _action_normalizer(space: gym.spaces.Box) -> Normalizer:
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"FutureDD needs a bounded action space; got {space}")
        return Normalizer(space.low.astype(np.float32), space.high.astype(np.float32))

    @classmethod
    def from_env(cls, env: gym.Env, **kwargs) -> FutureDD:
        """An agent for ``env``: its spaces, and the mask it applies (None for an env that masks
        nothing); a vector env's single spaces."""
        observation_space, action_space, mask = env_spaces_and_mask(env, kwargs)
        return cls(observation_space, action_space, mask=mask, **kwargs)

    @classmethod
    def from_dataset(cls, dataset, mask=None, config: str | FutureDDConfig = "cpu", variant: str | None = None,
                     seed: int = 0, **kwargs) -> FutureDD:
        """An agent whose spaces come from a Minari dataset (the mask, an ``ObservationMask`` or a ``pomdp_envs``
        id, sets the observation space)."""
        import minari

        from pomdp_envs import as_mask

        if isinstance(dataset, str):
            dataset = minari.load_dataset(dataset)
        space, mask = dataset.observation_space, as_mask(mask)
        if mask is not None:
            if isinstance(space, gym.spaces.Dict) and mask.key in space.spaces:
                space = space[mask.key]
            if not isinstance(space, gym.spaces.Box) or space.shape != (mask.size,):
                raise ValueError(f"mask {mask.describe()} is for {mask.size}-dim observations"
                                 f"{f' under key {mask.key!r}' if mask.key else ''}, but dataset "
                                 f"{dataset.spec.dataset_id!r} has observation space {dataset.observation_space}")
            kept = list(mask.kept)
            space = gym.spaces.Box(space.low[kept], space.high[kept], dtype=space.dtype)
        return cls(space, dataset.action_space, config=config, variant=variant, seed=seed, mask=mask, **kwargs)

    def set_random_seed(self, seed: int) -> None:
        """Seeds the noise that predict draws: same seed and same episode, same actions.

        Each episode draws from its own stream, seeded from this seed and the
        episode's first observation, so an env's actions depend only on its own
        episode, not on the other envs of the batch.
        """
        self._noise_seed = int(seed) % 2**63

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
        return self._episodes_and_mask(dataset, mask)[0]

    def _episodes_and_mask(self, dataset, mask) -> tuple[Episodes, Any]:
        """``masked_episodes``, and the data's mask (None where it records none), resolved once."""
        from futuredd_agent.checkpoint import check_same_mask

        already_masked, data_mask = self._data_mask(dataset, mask)
        episodes = episodes_from(dataset, None if already_masked else data_mask)
        if episodes.obs_dim != self.observation_space.shape[0] or episodes.action_dim != self.action_space.shape[0]:
            raise ValueError(f"dataset gives observations of {episodes.obs_dim} dims and actions of "
                             f"{episodes.action_dim}; the agent expects {self.observation_space.shape[0]} and "
                             f"{self.action_space.shape[0]} (is the mask right?)")
        check_same_mask(self.mask, data_mask, "the agent acts on observations masked", "the dataset")  # other dims?
        return episodes, data_mask

    def _data_mask(self, dataset, mask):
        """Whether ``dataset`` is already masked, and its mask: a ``MaskedDataset`` records it (``Episodes`` do
        not); full-state data gets ``mask`` or the agent's."""
        from pomdp_envs import as_mask

        already_masked = isinstance(dataset, Episodes) or hasattr(dataset, "episode_starts")
        return already_masked, as_mask(getattr(dataset, "mask", None) if already_masked
                                       else (mask if mask is not None else self.mask))

    def learn(self, dataset, total_steps: int | None = None, callback=None, progress_bar: bool = True, mask=None,
              checkpoint_dir: str | Path | None = None, resume: bool = False, log_dir: str | Path | None = None,
              log_formats: tuple[str, ...] = ("csv",), log_interval: int = 100,
              total_timesteps: int | None = None) -> FutureDD:
        """Train until ``total_steps`` gradient steps in all (``resume`` continues the last checkpoint).

        Losses go to SB3's logger: to ``log_dir`` in ``log_formats`` (stdout, csv,
        tensorboard, ...), or to a logger given by ``set_logger``; a resumed run whose
        ``log_dir`` holds the earlier log logs into ``log_dir/resumed_at_<step>``. With
        ``checkpoint_dir`` (a folder of its own: a checkpoint replaces it whole), a
        training checkpoint is written there atomically every
        ``config.checkpoint_every`` steps and at the end. ``total_steps`` counts
        every step the agent has trained, as a checkpoint resumes it: to train 10k
        more, ``learn(data, agent.num_timesteps + 10_000)``. SB3's name,
        ``total_timesteps=``, is taken for it.

        ``dataset``: a Minari id or ``MinariDataset`` (full-state observations,
        masked with ``mask``, by default the agent's own), the arrays of
        ``offline_data.loading.load_masked`` (already masked), or a list of
        full-state episode dicts.
        """
        total_steps = step_count(total_steps, total_timesteps)
        if not isinstance(total_steps, (int, np.integer)) or isinstance(total_steps, bool) or total_steps < 0:
            raise ValueError(f"total_steps must be an int >= 0 (every step the agent has trained, counted as a "
                             f"checkpoint resumes it); got {total_steps!r}")
        episodes, data_mask = self._episodes_and_mask(dataset, mask)
        self._dataset_fingerprint = episodes_fingerprint(episodes)  # a training state records it
        checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        if checkpoint_dir is not None and log_dir is not None and (
                Path(log_dir).resolve().is_relative_to(checkpoint_dir.resolve())):
            raise ValueError(f"log_dir {log_dir} is inside checkpoint_dir {checkpoint_dir}, which each checkpoint "
                             f"replaces whole: give the log a folder of its own")
        if resume:
            if checkpoint_dir is None:
                raise ValueError("resume=True needs the checkpoint_dir to resume from")
            if (recover(checkpoint_dir) / TRAINER_JSON).exists():
                self._load_training_state(checkpoint_dir, total_steps)
        if not resume and self.num_timesteps >= total_steps:
            more = self.num_timesteps + total_steps
            warnings.warn(f"the agent has trained {self.num_timesteps} steps, so learn(total_steps={total_steps}) "
                          f"trains none: total_steps counts every step (learn(data, {more}) trains {total_steps} "
                          f"more)", stacklevel=2)
        if self.mask is None:  # an agent built from its spaces alone acts on the data's mask: record it
            self.mask = data_mask
        if self.obs_normalizer is None:
            self.obs_normalizer = OBS_NORMALIZERS[self.config.obs_normalization].fit(
                np.concatenate(episodes.observations))
        sampler = WindowSampler(episodes, self.config, self.obs_normalizer, self.action_normalizer)
        if self.target_return is None:
            self.target_return = sampler.best_return
        if log_dir is not None:
            self.set_logger(resumable_logger(log_dir, list(log_formats), self.num_timesteps))
        callback = init_callback(self, callback)
        callback.on_training_start(locals(), globals())
        self.model.train()
        progress = _progress(progress_bar, total_steps, self.num_timesteps)
        while self.num_timesteps < total_steps:
            batch = sampler.sample(self.config.batch_size, self._data_rng, self.device)
            loss, logs = self.model.loss(batch)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
            self.optimizer.step()
            self.num_timesteps += 1
            self._update_ema()
            self._recent_logs.append(dict(logs))  # a copy: callbacks see ``logs`` among the locals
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
            self._save_training_state(checkpoint_dir)  # before the refit: a resumed run refits it again, alike
        if self.config.prior_refit_steps and self.num_timesteps >= total_steps:
            self.refit_prior(episodes, progress_bar=progress_bar)
        callback.on_training_end()
        self.model.eval()
        return self

    @property
    def recent_losses(self) -> dict[str, float]:
        """Each loss term (``kl_standard``, KL(q ‖ N(0, I)), shows a collapsed latent near 0) averaged over the
        last ``LOSS_WINDOW`` training steps, with ``steps``, how many; a training checkpoint keeps them, so a
        resumed run counts the steps before its cut too. Empty before any, and after ``load``. A run's JSON records
        it, so that every run says what its latent did without its agent. After ``refit_prior`` its ``kl_prior``
        is the replaced prior's; ``refit_losses`` has the new one's."""
        if not self._recent_logs:
            return {}
        names = self._recent_logs[-1].keys()
        means = {name: float(np.mean([logs[name] for logs in self._recent_logs])) for name in names}
        return {"steps": len(self._recent_logs), **means}

    def refit_prior(self, dataset, steps: int | None = None, mask=None, progress_bar: bool = False,
                    **prior_overrides) -> FutureDD:
        """Fit a fresh prior on the frozen planning (EMA) encoder's q(z | future), replacing the prior of both
        networks: ``steps`` gradient steps of KL(q || p) (default ``prior_refit_steps``), on ``dataset``'s
        windows (what ``learn`` accepts), seeded by the agent's seed alone.

        ``prior_overrides`` (``PRIOR_FIELDS`` only, e.g. ``prior_history=3``) give the new prior another shape:
        nothing but the prior reads them, so the trained encoder, U-Net and inverse dynamics stay valid. The
        optimizer restarts (a further ``learn`` starts its moments afresh)."""
        cfg = self.config
        if not cfg.uses_latent:
            raise ValueError("this agent has no prior to refit (latent_dim=0, Decision Diffuser)")
        if self.obs_normalizer is None:
            raise ValueError("the agent is not trained yet: learn() or load() it first")
        wrong = set(prior_overrides) - set(PRIOR_FIELDS)
        if wrong:
            raise ValueError(f"refit_prior changes only the prior's fields {PRIOR_FIELDS}; got {sorted(wrong)}")
        fixed = {name: value for name, value in VARIANTS[self.variant].items()
                 if name in prior_overrides and prior_overrides[name] != value}
        if fixed:  # load() applies the variant again: the saved agent would not load
            raise ValueError(f"the {self.variant} variant fixes {fixed}: a refit keeps it (train another variant)")
        cfg = replace(cfg, **prior_overrides)
        steps = cfg.prior_refit_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"refit_prior needs steps >= 1 (or prior_refit_steps); got {steps}")
        sampler = WindowSampler(self.masked_episodes(dataset, mask), cfg, self.obs_normalizer,
                                self.action_normalizer)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            prior = self.model.make_prior(cfg).to(self.device)
        optimizer, rng = _adam(prior.parameters(), cfg.learning_rate), np.random.default_rng([self.seed, 1])
        progress = _progress(progress_bar, steps, 0, "FutureDD.refit_prior")
        before = self.config, self.ema.prior
        try:
            for network in (self.model, self.ema):
                network.config = cfg
            self.ema.prior = prior  # trained in place of the EMA's: planning reads the fitted weights themselves
            recent: deque[float] = deque(maxlen=self.LOSS_WINDOW)
            for _ in range(steps):
                batch = sampler.sample(cfg.batch_size, rng, self.device)
                with torch.no_grad():
                    mu_q, log_std_q = self.ema.encode(batch)
                loss, _ = self.ema.prior_kl(batch, mu_q, log_std_q)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                recent.append(loss.item())
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(kl=f"{recent[-1]:.3f}", refresh=False)
        except BaseException:  # an interrupted refit leaves the agent as it was
            for network in (self.model, self.ema):
                network.config = before[0]
            self.ema.prior = before[1]
            raise
        finally:
            if progress is not None:
                progress.close()
        prior.requires_grad_(False)
        self.model.prior = copy.deepcopy(prior).requires_grad_(True)
        self.config = cfg
        self.refit_losses = {"steps": len(recent), "kl_prior": float(np.mean(recent))}
        self.optimizer = _adam(self.model.parameters(), cfg.learning_rate)
        self._ema_pairs = (list(self.ema.parameters()), list(self.model.parameters()))
        return self

    @torch.no_grad()
    def _update_ema(self) -> None:
        cfg = self.config
        ema, online = self._ema_pairs  # the model has parameters only: no running statistics to copy
        if self.num_timesteps < cfg.ema_start:
            torch._foreach_copy_(ema, online)
        elif self.num_timesteps % cfg.ema_every == 0:
            torch._foreach_lerp_(ema, online, 1 - cfg.ema_decay)

    # ---------------------------------------------------------------- inference
    def _warn_if_stateless(self, state: AgentState | None, episode_start) -> None:
        """Warn once when a second call in a row comes with neither a state nor ``episode_start``: each such call
        starts a new episode, with no history and no future latent from it (SB3's ``evaluate_policy`` passes the
        state back, as it should; a caller that means a fresh episode says so with ``episode_start``)."""
        self._stateless_calls = self._stateless_calls + 1 if state is None and episode_start is None else 0
        if self._stateless_calls == 2 and self.config.history > 1:
            warnings.warn("FutureDD.predict was called twice in a row without state: each such call plans as an "
                          "episode's first step, with no history. Pass the state that predict returns "
                          "(`action, state = agent.predict(obs, state=state, episode_start=done)`), or "
                          "episode_start=[True, ...] where a fresh episode is meant",
                          UserWarning, stacklevel=3)

    def predict(self, observation: np.ndarray, state: AgentState | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True,
                target_return: float | None = None, guidance_weight: float | None = None,
                sampling_steps: int | None = None, sampler: str | None = None) -> tuple[np.ndarray, AgentState]:
        """SB3's recurrent-policy contract: ``state`` carries each env's history
        (and its last plan, and its noise stream), ``episode_start`` clears it.
        ``deterministic`` takes the prior's mean for z (unless ``plan_latent="sample"``);
        the diffusion sample itself is always drawn, from the episode's own seeded stream.
        """
        if self.obs_normalizer is None:
            raise RuntimeError("the agent has not been trained or loaded: call learn() or FutureDD.load() first")
        obs, single = self._check_observation(observation)
        n, cfg = obs.shape[0], self.config
        history, lengths, seeds, calls, plans = (a.copy() for a in self._check_state(state, n))
        self._warn_if_stateless(state, episode_start)
        starts = np.ones(n, dtype=bool) if state is None else np.zeros(n, dtype=bool)
        if episode_start is not None:
            flags = np.asarray(episode_start, dtype=bool).reshape(-1)
            if flags.shape != (n,):
                raise ValueError(f"episode_start must have one flag per env ({n}); got shape {flags.shape}")
            starts |= flags
        for i in np.flatnonzero(starts):
            lengths[i], calls[i], seeds[i] = 0, 0, self._episode_seed(obs[i])
        target = self.target_return if target_return is None else target_return
        if target is None:
            raise ValueError("no target_return: pass one, set agent.target_return, or learn() first (the default "
                             "is the best return-to-go in the training data)")
        sampler, steps = self._check_sampler(self.sampler if sampler is None else sampler,
                                             self.sampling_steps if sampling_steps is None else sampling_steps)
        weight = self.guidance_weight if guidance_weight is None else guidance_weight
        for name, value in (("target_return", target), ("guidance_weight", weight)):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"{name} must be a number; got {value!r}")
        if not np.isfinite(target):  # NaN would plan NaN actions
            raise ValueError(f"target_return must be finite; got {target}")
        if not (np.isfinite(weight) and weight >= 0):
            raise ValueError(f"guidance_weight must be finite and >= 0; got {weight}")
        generators = [_call_generator(seeds[i], calls[i]) for i in range(n)]
        device = self.device
        with torch.no_grad():
            o = torch.as_tensor(self.obs_normalizer.normalize(obs), device=device)
            past = None
            if cfg.prior_history:  # start_padding="first": a running episode's history is full
                past = torch.as_tensor(history[:, cfg.history - cfg.prior_history:, : o.shape[1]], device=device)
                began = torch.as_tensor(starts, device=device)
                past[began] = o[began][:, None]  # before an episode, its first observation
            z = self.ema.latent(o, target, _drawer(generators, device),
                                sample=not deterministic or cfg.plan_latent == "sample", past=past)
            s = torch.cat([o, z], dim=-1).cpu().numpy()
        full = lengths >= cfg.history
        history[full] = np.roll(history[full], -1, axis=1)  # drop the oldest row
        lengths = np.minimum(lengths + 1, cfg.history)
        history[np.arange(n), lengths - 1] = s
        if cfg.start_padding == "first":  # the past before the episode repeats its first row, as in training
            history[starts], lengths[starts] = s[starts][:, None], cfg.history
        # A warm start needs the episode's previous plan: an episode's first step plans in full.
        if sampler == "warm":
            groups = [(calls > 0, "warm", steps), (calls == 0, cfg.warm_first, cfg.sampling_steps_of(cfg.warm_first))]
        else:
            groups = [(np.ones(n, dtype=bool), sampler, steps)]
        actions = np.zeros((n, self.action_space.shape[0]), dtype=np.float32)
        for members, method, k in groups:
            idx = np.flatnonzero(members)
            if not len(idx):
                continue
            previous = torch.as_tensor(plans[idx], device=device) if method == "warm" else None
            planned, x0 = self.ema.plan(
                torch.as_tensor(history[idx], device=device), torch.as_tensor(lengths[idx], device=device), target,
                weight, _drawer([generators[i] for i in idx], device), method, k, previous,
                shift=torch.as_tensor(full[idx], device=device))  # a window that moved on: its plan, one row on
            actions[idx], plans[idx] = planned.cpu().numpy(), x0.cpu().numpy()
        actions = self.action_normalizer.unnormalize(actions.clip(-1, 1))
        actions = np.clip(actions, self.action_space.low, self.action_space.high).astype(self.action_space.dtype)
        return (actions[0] if single else actions), AgentState(history, lengths, seeds, calls + 1, plans)

    def _check_sampler(self, sampler: str, steps: int) -> tuple[str, int]:
        cfg = self.config
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, not {sampler!r}")
        if sampler == "ddpm" and steps != cfg.diffusion_steps:
            raise ValueError(f"DDPM samples all {cfg.diffusion_steps} steps; use sampler='ddim' or 'warm' for {steps}")
        if not 1 <= int(steps) <= cfg.diffusion_steps:
            raise ValueError(f"sampler {sampler!r} needs 1 <= sampling_steps <= {cfg.diffusion_steps}; got {steps}")
        return sampler, int(steps)

    def _episode_seed(self, first_observation: np.ndarray) -> np.uint64:
        words = np.ascontiguousarray(first_observation, dtype=np.float32).view(np.uint32)
        return np.random.SeedSequence([self._noise_seed, *words.tolist()]).generate_state(1, np.uint64)[0]

    def _check_observation(self, observation) -> tuple[np.ndarray, bool]:
        dim = self.observation_space.shape[0]
        if isinstance(observation, dict):  # e.g. the mazes' {"observation", "achieved_goal", "desired_goal"}
            raise ValueError(f"FutureDD plans on flat observations of {dim} dims; got a dict with keys "
                             f"{sorted(observation)} (wrap a dict env in gymnasium.wrappers.FlattenObservation, or "
                             f"pass the masked key's array)")
        obs = np.asarray(observation)
        if obs.dtype.kind not in "fiu":
            raise ValueError(f"expected a float observation array; got dtype {obs.dtype}")
        if obs.ndim not in (1, 2) or obs.shape[-1] != dim or obs.shape[0] == 0:
            raise ValueError(f"expected an observation of shape ({dim},) or (n_envs, {dim}) with n_envs >= 1; "
                             f"got {obs.shape}")
        if not np.isfinite(obs).all():
            raise ValueError("observation contains NaN or inf")
        single = obs.ndim == 1
        return obs.reshape(-1, dim).astype(np.float32), single

    def _check_state(self, state, n: int) -> AgentState:
        cfg, dim = self.config, self.model.state_dim
        expected = AgentState(np.zeros((n, cfg.history, dim), np.float32), np.zeros(n, np.int64),
                              np.zeros(n, np.uint64), np.zeros(n, np.int64),
                              np.zeros((n, cfg.horizon, dim), np.float32))
        if state is None:
            return expected
        try:
            arrays = AgentState(*(np.asarray(a, dtype=e.dtype) for a, e in zip(state, expected, strict=True)))
        except (TypeError, ValueError):
            raise ValueError("state must be the AgentState that predict returned") from None
        for name, array, want in zip(AgentState._fields, arrays, expected, strict=True):
            if array.shape != want.shape:
                raise ValueError(f"state.{name} must have shape {want.shape}; got {array.shape}: pass the state "
                                 f"predict returned for the same number of envs")
        return arrays

    # ------------------------------------------------------------ persistence
    def _agent_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "variant": self.variant,
            "seed": self.seed,
            "noise_seed": self._noise_seed,  # set_random_seed's, which predict's noise follows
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

    def _weights(self, inference_only: bool = False) -> dict[str, torch.Tensor]:
        ema = {f"ema.{k}": v for k, v in self.ema.state_dict().items()}
        return ema if inference_only else {**{f"model.{k}": v for k, v in self.model.state_dict().items()}, **ema}

    def save(self, path: str | Path, inference_only: bool = False) -> None:
        """A directory with weights.safetensors and agent.json, written atomically. ``inference_only`` keeps the
        planning (EMA) weights alone, half the size: what a shipped agent needs. Loaded, such an agent plans as
        the full one; training it further starts from the EMA weights."""
        with atomic_path(path) as tmp:
            tmp.mkdir()
            write_tensors(tmp / WEIGHTS, self._weights(inference_only))
            (tmp / AGENT_JSON).write_text(json.dumps({**self._agent_json(), "inference_only": inference_only},
                                                     indent=2))

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", env: gym.Env | None = None) -> FutureDD:
        """Load a saved agent; with ``env`` (an env, or SB3's or Gymnasium's vector env), check that its spaces and
        mask match the checkpoint's."""
        path, meta = open_saved(path, AGENT_JSON, "FutureDD agent", FORMAT_VERSION)
        try:
            observation_space = box_from_dict(meta["observation_space"])
            action_space = box_from_dict(meta["action_space"])
            config = FutureDDConfig.from_dict(meta["config"])
            mask = None
            if meta["mask"] is not None:
                from pomdp_envs import ObservationMask

                mask = ObservationMask.from_dict(meta["mask"])
            variant, seed, num_timesteps = meta["variant"], meta["seed"], int(meta["num_timesteps"])
            noise_seed = int(meta.get("noise_seed", seed))  # a file from before noise_seed was saved: the seed's
            inference = {name: value for name, value in meta.get("inference", {}).items()
                         if name in INFERENCE_SETTINGS}
            for name in ("target_return", "guidance_weight"):
                if inference.get(name) is not None:
                    inference[name] = float(inference[name])
            saved_normalizer = meta["obs_normalizer"]
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"{path / AGENT_JSON} is corrupt or not a FutureDD agent: {err!r}") from err
        if env is not None:
            for name, saved in (("observation", observation_space), ("action", action_space)):
                # a Gymnasium vector env's spaces are batched; its single_* are one env's, as SB3's VecEnv's are
                actual = getattr(env, f"single_{name}_space", None) or getattr(env, f"{name}_space")
                if not isinstance(actual, gym.spaces.Box) or not same_box(saved, actual):
                    raise ValueError(f"the env's {name} space {actual} does not match the checkpoint's {saved}")
            from futuredd_agent.checkpoint import check_env_mask

            check_env_mask(mask, env, path)  # same-size masks may keep other dims
        # The variant's overrides are already in the saved config; applying them again changes nothing.
        try:
            agent = cls(observation_space, action_space, config=config, variant=variant, seed=seed, device=device,
                        mask=mask)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path / AGENT_JSON} does not make a {cls.__name__} (a corrupt file, or another "
                             f"class's): {err}") from err
        tensors = read_tensors(path / WEIGHTS)
        load_state_strict(agent.model, tensors, "ema." if meta.get("inference_only") else "model.", path / WEIGHTS)
        load_state_strict(agent.ema, tensors, "ema.", path / WEIGHTS)
        if saved_normalizer is not None:
            try:
                agent.obs_normalizer = normalizer_from_dict(saved_normalizer, config.obs_normalization,
                                                            observation_space.shape[0])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{path / AGENT_JSON} has a corrupt observation normalizer: {err}") from err
        agent.num_timesteps = num_timesteps
        agent.set_random_seed(noise_seed)
        for name, value in inference.items():
            setattr(agent, name, value)
        try:
            agent._check_sampler(agent.sampler, agent.sampling_steps)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path / AGENT_JSON} has corrupt inference settings: {err}") from err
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
            rngs = {"torch_rng": torch.get_rng_state()}
            if self.device.type == "cuda":  # the loss draws its noise on the model's device
                rngs["cuda_rng"] = torch.cuda.get_rng_state(self.device)
            write_tensors(tmp / TRAINER_WEIGHTS, {**optimizer_tensors, **rngs})
            trainer = {"optimizer": structure, "data_rng": self._data_rng.bit_generator.state,
                       "dataset": self._dataset_fingerprint, "recent_logs": list(self._recent_logs)}
            (tmp / TRAINER_JSON).write_text(json.dumps(trainer))

    def _load_training_state(self, directory: Path, total_steps: int) -> None:
        """Every file is read and checked before anything is loaded: a state of another config or
        dataset, of more than ``total_steps``, or a corrupt one, is a ValueError and leaves the agent as it was."""
        meta, trainer = read_json(directory / AGENT_JSON), read_json(directory / TRAINER_JSON)
        weights, tensors = read_tensors(directory / WEIGHTS), read_tensors(directory / TRAINER_WEIGHTS)
        try:
            config = FutureDDConfig.from_dict(meta["config"])
            obs_normalizer = normalizer_from_dict(meta["obs_normalizer"], config.obs_normalization,
                                                  self.observation_space.shape[0])
            num_timesteps = int(meta["num_timesteps"])
            optimizer_state = unflatten_state(trainer["optimizer"], tensors)
            torch_rng, data_rng, dataset = tensors["torch_rng"], trainer["data_rng"], trainer.get("dataset")
            recent_logs = [{str(k): float(v) for k, v in logs.items()} for logs in trainer.get("recent_logs", [])]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"the training state in {directory} is corrupt: {err!r}") from err
        if config != self.config:
            raise ValueError(f"the checkpoint in {directory} was trained with another config: use another "
                             f"checkpoint_dir, or build the agent with its config")
        if dataset != self._dataset_fingerprint:
            raise ValueError(f"the checkpoint in {directory} was trained on another dataset (fingerprint "
                             f"{dataset}; this one's is {self._dataset_fingerprint}): use another checkpoint_dir")
        refuse_overtrained(directory, num_timesteps, total_steps)
        load_state_strict(self.model, weights, "model.", directory / WEIGHTS)
        load_state_strict(self.ema, weights, "ema.", directory / WEIGHTS)
        self.obs_normalizer, self.num_timesteps = obs_normalizer, num_timesteps
        self.optimizer.load_state_dict(optimizer_state)
        torch.set_rng_state(torch_rng)
        if self.device.type == "cuda" and "cuda_rng" in tensors:
            torch.cuda.set_rng_state(tensors["cuda_rng"], self.device)
        self._data_rng.bit_generator.state = data_rng
        self._recent_logs = deque(recent_logs, maxlen=self.LOSS_WINDOW)  # an older state has none: empty


def episodes_fingerprint(episodes: Episodes) -> str:
    """The fingerprint of masked episodes (``offline_data.fingerprint``)."""
    return fingerprint([*episodes.observations, *episodes.actions, *episodes.rewards,
                        np.asarray(episodes.terminated, dtype=bool)])


def step_count(total_steps, total_timesteps):
    """``learn``'s step count under our name or SB3's (``total_timesteps``), so that an SB3 user's
    ``learn(data, total_timesteps=n)`` trains n steps instead of failing on an unknown keyword."""
    if total_timesteps is None:
        if total_steps is None:
            raise TypeError("learn needs the number of gradient steps: total_steps (or SB3's name, total_timesteps)")
        return total_steps
    if total_steps is not None and total_steps != total_timesteps:
        raise TypeError(f"total_steps={total_steps!r} and total_timesteps={total_timesteps!r} name the same count; "
                        f"give one")
    return total_timesteps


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


class DecisionDiffuser(FutureDD):
    """Decision Diffuser: FutureDD with d_z = 0 (no future encoder, no prior). The class only fixes the variant,
    so that ``DecisionDiffuser.load`` and ``.from_dataset`` read as SB3's ``TD3.load`` does."""

    fixed_variant = "dd"


class FutureDDWithoutReturn(FutureDD):
    """FutureDD w/oR: the prior is conditioned on the observation only (a fixed variant, as ``DecisionDiffuser``)."""

    fixed_variant = "futuredd_wor"


def _adam(parameters, learning_rate: float) -> torch.optim.Adam:
    """Fused Adam (one kernel for all parameters: 5x faster than the per-tensor loop for the cpu preset here)."""
    parameters = list(parameters)
    try:
        return torch.optim.Adam(parameters, lr=learning_rate, fused=True)
    except (RuntimeError, TypeError):  # a device or dtype without the fused kernel
        return torch.optim.Adam(parameters, lr=learning_rate, foreach=True)


def _call_generator(episode_seed, call) -> torch.Generator:
    """The generator of one predict call of one episode: a function of the episode's seed and the call's index."""
    seed = np.random.SeedSequence([int(episode_seed), int(call)]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(seed))


def _drawer(generators: list[torch.Generator], device: torch.device):
    """draw(shape): standard normal noise whose row i (the first axis) comes from generators[i]."""

    def draw(shape: tuple[int, ...]) -> torch.Tensor:
        if shape[0] != len(generators):
            raise ValueError(f"noise for {shape[0]} envs requested from {len(generators)} streams")
        return torch.stack([torch.randn(shape[1:], generator=g) for g in generators]).to(device)

    return draw


def _progress(enabled: bool, total: int, done: int, desc: str = "FutureDD.learn"):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc=desc, unit="step")


__all__ = ["DecisionDiffuser", "FutureDD", "FutureDDWithoutReturn", "Episodes"]
