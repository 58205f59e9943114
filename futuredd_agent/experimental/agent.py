"""``StudyFutureDD``: the agent of the study's config and model, and the prior refit on a trained encoder."""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import replace

import numpy as np
import torch
from tqdm.auto import tqdm

from futuredd_agent.agent import FutureDD, _adam
from futuredd_agent.config import VARIANTS
from futuredd_agent.experimental.config import StudyConfig
from futuredd_agent.experimental.model import StudyModel

#: The fields that only the prior reads: ``refit_prior`` may fit a trained agent's prior under other values.
PRIOR_FIELDS = ("prior_condition", "prior_hidden", "prior_layers", "prior_history", "prior_refit_steps")


class StudyFutureDD(FutureDD):
    """FutureDD with the study mechanisms of ``StudyConfig`` (all off by default: then it plans as FutureDD)."""

    config_class = StudyConfig
    model_class = StudyModel

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        #: The last prior refit's KL(q || p), averaged over its last LOSS_WINDOW steps; empty before one.
        self.refit_losses: dict[str, float] = {}

    def _setup_learning(self, data, resumed: bool) -> None:
        super()._setup_learning(data, resumed)
        self._episodes = data[0]

    def _finish_learning(self, total: int) -> None:
        super()._finish_learning(total)
        episodes, self._episodes = self._episodes, None
        if self.config.prior_refit_steps and self.num_timesteps >= total:  # after the last checkpoint, as a
            self.refit_prior(episodes)  # resumed run then refits it again, alike

    def refit_prior(self, dataset, steps: int | None = None, mask=None, progress_bar: bool = False,
                    **prior_overrides) -> StudyFutureDD:
        """Fit a fresh prior on the frozen planning (EMA) encoder's q(z | future), replacing the prior of both
        networks: ``steps`` gradient steps of KL(q || p) (default ``prior_refit_steps``) on ``dataset``'s windows,
        seeded by the agent's seed alone. ``prior_overrides`` (``PRIOR_FIELDS`` only) give the new prior another
        shape: nothing else reads them. The optimizer restarts."""
        cfg = self._refit_config(prior_overrides)
        steps = cfg.prior_refit_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"refit_prior needs steps >= 1 (or prior_refit_steps); got {steps}")
        before = self.config, self.ema.prior
        try:
            for network in (self.model, self.ema):
                network.config, network.planning_past = cfg, cfg.prior_history
            self.config = cfg
            windows = self.window_sampler(self.masked_episodes(dataset, mask))
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                prior = self.model.make_prior(cfg).to(self.device)
            self.ema.prior = prior  # trained in place of the EMA's: planning reads the fitted weights themselves
            recent = self._fit_prior(prior, windows, steps, progress_bar)
        except BaseException:  # an interrupted refit leaves the agent as it was
            self.config = before[0]
            for network in (self.model, self.ema):
                network.config, network.planning_past = before[0], before[0].prior_history
            self.ema.prior = before[1]
            raise
        prior.requires_grad_(False)
        self.model.prior = copy.deepcopy(prior).requires_grad_(True)
        self.refit_losses = {"steps": len(recent), "kl_prior": float(np.mean(recent))}
        self._new_optimizer()
        return self

    def _refit_config(self, prior_overrides) -> StudyConfig:
        if not self.config.uses_latent:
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
        return replace(self.config, **prior_overrides)

    def _fit_prior(self, prior, windows, steps: int, progress_bar: bool) -> deque[float]:
        optimizer, rng = _adam(prior.parameters(), self.config.learning_rate), np.random.default_rng([self.seed, 1])
        recent: deque[float] = deque(maxlen=self.LOSS_WINDOW)
        with tqdm(total=steps, desc="FutureDD.refit_prior", unit="step", disable=not progress_bar) as bar:
            for _ in range(steps):
                batch = windows.sample(self.config.batch_size, rng, self.device)
                with torch.no_grad():
                    mu_q, log_std_q = self.ema.encode(batch)
                loss, _ = self.ema.prior_kl(batch, mu_q, log_std_q)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                recent.append(loss.item())
                bar.update(1)
        return recent
