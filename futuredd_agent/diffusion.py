"""Gaussian diffusion: the cosine schedule, the forward process, and DDPM/DDIM
sampling with in-painting and classifier-free guidance."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import nn


def cosine_beta_schedule(steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """Nichol & Dhariwal's cosine schedule, as Decision Diffuser uses it (betas clipped to 0.999)."""
    t = np.linspace(0, steps, steps + 1, dtype=np.float64) / steps
    alphas_cumprod = np.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    alphas_cumprod = alphas_cumprod / alphas_cumprod[0]
    return np.clip(1 - alphas_cumprod[1:] / alphas_cumprod[:-1], 0, max_beta)


def guided_epsilon(eps_conditional: torch.Tensor, eps_unconditional: torch.Tensor, weight: float) -> torch.Tensor:
    """Classifier-free guidance, eq. 2 of the paper: eps(empty) + w * (eps(R) - eps(empty)).

    (Line 12 of the paper's Algorithm 1 has the difference the other way round,
    which would steer away from the condition.)
    """
    return eps_unconditional + weight * (eps_conditional - eps_unconditional)


Inpaint = Callable[[torch.Tensor], torch.Tensor]
Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Draw = Callable[[tuple[int, ...]], torch.Tensor]  # standard normal noise of a shape, its first axis the envs


class Plan(NamedTuple):
    """One batch to plan: the denoiser, the in-painting and clipping of x_0, the noise source, the shape."""

    denoise: Denoiser
    inpaint: Inpaint
    clip: Inpaint
    draw: Draw
    shape: tuple[int, ...]
    temperature: float


class GaussianDiffusion(nn.Module):
    """The schedule's constants as buffers, and the two samplers."""

    def __init__(self, steps: int):
        super().__init__()
        betas = cosine_beta_schedule(steps)
        alphas_cumprod = np.cumprod(1 - betas)
        alphas_cumprod_prev = np.append(1.0, alphas_cumprod[:-1])
        posterior_variance = betas * (1 - alphas_cumprod_prev) / (1 - alphas_cumprod)
        constants = {
            "betas": betas,
            "alphas_cumprod": alphas_cumprod,
            "sqrt_alphas_cumprod": np.sqrt(alphas_cumprod),
            "sqrt_one_minus_alphas_cumprod": np.sqrt(1 - alphas_cumprod),
            "posterior_log_variance": np.log(np.maximum(posterior_variance, 1e-20)),
            "posterior_mean_x0": betas * np.sqrt(alphas_cumprod_prev) / (1 - alphas_cumprod),
            "posterior_mean_xk": (1 - alphas_cumprod_prev) * np.sqrt(1 - betas) / (1 - alphas_cumprod),
        }
        # The first posterior variance is 0: use the next one for its log (improved DDPM's choice; Diffuser clips
        # at 1e-20 instead). No matter which: step 0 adds no noise.
        constants["posterior_log_variance"][0] = constants["posterior_log_variance"][1]
        for name, value in constants.items():
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32), persistent=False)
        self.steps = steps

    @staticmethod
    def _at(values: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return values[k][:, None, None]

    def q_sample(self, x0: torch.Tensor, k: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self._at(self.sqrt_alphas_cumprod, k) * x0 + self._at(self.sqrt_one_minus_alphas_cumprod, k) * noise

    def predict_x0(self, x_k: torch.Tensor, k: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        return (x_k - self._at(self.sqrt_one_minus_alphas_cumprod, k) * eps) / self._at(self.sqrt_alphas_cumprod, k)

    @torch.no_grad()
    def ddpm(self, denoise: Denoiser, x0_guess: torch.Tensor | None, steps: int, inpaint: Inpaint, clip: Inpaint,
             temperature: float, draw: Draw, shape: tuple[int, ...] | None = None) -> torch.Tensor:
        """DDPM's last ``steps`` steps (k = steps-1 .. 0), ``inpaint`` applied at every step.

        From x_K ~ N(0, temperature^2 I) of ``shape`` when ``x0_guess`` is None
        (then ``steps`` must be K); otherwise from ``x0_guess`` re-noised to step
        ``steps - 1`` (a warm start). ``temperature`` scales the std of the start
        and of every step's noise (Decision Diffuser's 0.5).
        """
        if x0_guess is None:
            if steps != self.steps:
                raise ValueError(f"DDPM from pure noise runs all {self.steps} steps, not {steps}")
            x = temperature * draw(shape)
        else:
            if not 1 <= steps <= self.steps:
                raise ValueError(f"a warm start needs 1 <= steps <= {self.steps}, not {steps}")
            shape = tuple(x0_guess.shape)
            k = torch.full((shape[0],), steps - 1, device=x0_guess.device, dtype=torch.long)
            x = self.q_sample(x0_guess, k, temperature * draw(shape))
        for step in reversed(range(steps)):
            x = inpaint(x)
            k = torch.full((shape[0],), step, device=x.device, dtype=torch.long)
            x0 = clip(self.predict_x0(x, k, denoise(x, k)))
            mean = self._at(self.posterior_mean_x0, k) * x0 + self._at(self.posterior_mean_xk, k) * x
            if step > 0:
                x = mean + temperature * torch.exp(0.5 * self._at(self.posterior_log_variance, k)) * draw(shape)
            else:
                x = mean
        return inpaint(x)

    @torch.no_grad()
    def ddim(self, denoise: Denoiser, shape: tuple[int, ...], steps: int, inpaint: Inpaint, clip: Inpaint,
             temperature: float, draw: Draw) -> torch.Tensor:
        """DDIM (eta = 0) over ``steps`` of the K steps, evenly spaced: deterministic given x_K."""
        if not 1 <= steps <= self.steps:
            raise ValueError(f"DDIM needs 1 <= steps <= {self.steps}, not {steps}")
        x = temperature * draw(shape)
        schedule = np.linspace(self.steps - 1, 0, steps).round().astype(int)
        for i, step in enumerate(schedule):
            x = inpaint(x)
            k = torch.full((shape[0],), int(step), device=x.device, dtype=torch.long)
            x0 = clip(self.predict_x0(x, k, denoise(x, k)))
            if i == len(schedule) - 1:
                x = x0
                break
            eps = (x - self._at(self.sqrt_alphas_cumprod, k) * x0) / self._at(self.sqrt_one_minus_alphas_cumprod, k)
            k_prev = torch.full_like(k, int(schedule[i + 1]))
            x = (self._at(self.sqrt_alphas_cumprod, k_prev) * x0
                 + self._at(self.sqrt_one_minus_alphas_cumprod, k_prev) * eps)
        return inpaint(x)
