"""TD3+BC (Fujimoto & Gu, 2021) as a subclass of SB3's TD3, trained offline.

The actor maximises ``lambda * Q(s, pi(s)) - (pi(s) - a)^2`` with
``lambda = alpha / mean|Q|``. Two more baselines are configurations of it:
``alpha=None`` drops the BC term (plain offline TD3, known to diverge), and
``alpha=0`` keeps only the BC term (behaviour cloning; the critics are then not
trained at all).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F  # noqa: N812
from stable_baselines3 import TD3
from stable_baselines3.common.utils import polyak_update

from baselines.offline import OfflineAlgorithm


class TD3BC(OfflineAlgorithm, TD3):
    """Defaults are TD3+BC's paper settings: alpha 2.5, batch 256, lr 3e-4, policy delay 2,
    target noise 0.2 clipped at 0.5, tau 0.005, gamma 0.99, 256x256 networks."""

    def __init__(self, observation_space, action_space=None, *, alpha: float | None = 2.5, seed: int = 0,
                 normalize_observations: bool = True, device: str = "cpu", **kwargs: Any):
        if alpha is not None and not (np.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be a non-negative number or None (plain TD3); got {alpha}")
        self.alpha = alpha
        settings = {"learning_rate": 3e-4, "batch_size": 256, "policy_delay": 2, "target_policy_noise": 0.2,
                    "target_noise_clip": 0.5, "tau": 0.005, "gamma": 0.99,
                    "policy_kwargs": {"net_arch": [256, 256]}, **kwargs}
        super().__init__(observation_space, action_space, seed=seed, normalize_observations=normalize_observations,
                         device=device, **settings)

    def _saved_kwargs(self) -> dict[str, Any]:
        return {**super()._saved_kwargs(), "alpha": self.alpha}

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses, bc_losses = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size)
            if self.alpha != 0:
                critic_losses.append(self._critic_step(data))
            if self._n_updates % self.policy_delay:
                continue
            actions = self.actor(data.observations)
            bc_loss = F.mse_loss(actions, data.actions)
            if self.alpha == 0:
                actor_loss = bc_loss
            else:
                q = self.critic.q1_forward(data.observations, actions)
                if self.alpha is None:
                    actor_loss = -q.mean()
                else:
                    actor_loss = -(self.alpha / q.abs().mean().detach()) * q.mean() + bc_loss
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            actor_losses.append(actor_loss.item())
            bc_losses.append(bc_loss.item())
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
            self.logger.record("train/bc_loss", np.mean(bc_losses))
        if critic_losses:
            self.logger.record("train/critic_loss", np.mean(critic_losses))

    def _critic_step(self, data) -> float:
        """TD3's clipped double-Q target with target-policy smoothing."""
        with th.no_grad():
            noise = (th.randn_like(data.actions) * self.target_policy_noise).clamp(-self.target_noise_clip,
                                                                                   self.target_noise_clip)
            next_actions = (self.actor_target(data.next_observations) + noise).clamp(-1, 1)
            next_q = th.min(th.cat(self.critic_target(data.next_observations, next_actions), dim=1), dim=1,
                            keepdim=True).values
            target = data.rewards + (1 - data.dones) * self.gamma * next_q
        loss = sum(F.mse_loss(q, target) for q in self.critic(data.observations, data.actions))
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()
        return loss.item()
