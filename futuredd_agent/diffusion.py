"""Gaussian diffusion: the cosine schedule, the forward process, and DDPM/DDIM
sampling with in-painting and classifier-free guidance."""

from __future__ import annotations

import math
from collections.abc import Callable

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
        # The first posterior variance is 0: use the next one for its log, as Diffuser does.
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
    def sample(self, denoise: Denoiser, shape: tuple[int, ...], inpaint: Inpaint, clip: Inpaint,
               temperature: float, generator: torch.Generator, sampler: str = "ddpm", ddim_steps: int | None = None,
               device="cpu") -> torch.Tensor:
        """x_K ~ N(0, temperature^2 I), denoised to x_0 with ``inpaint`` applied at every step.

        ``temperature`` scales the std of x_K and of DDPM's per-step noise
        (Decision Diffuser's 0.5). DDIM is deterministic given x_K (eta = 0).
        """
        x = temperature * torch.randn(shape, generator=generator, device=device)
        if sampler == "ddpm":
            for step in reversed(range(self.steps)):
                x = inpaint(x)
                k = torch.full((shape[0],), step, device=device, dtype=torch.long)
                x0 = clip(self.predict_x0(x, k, denoise(x, k)))
                mean = self._at(self.posterior_mean_x0, k) * x0 + self._at(self.posterior_mean_xk, k) * x
                if step > 0:
                    noise = torch.randn(shape, generator=generator, device=device)
                    x = mean + temperature * torch.exp(0.5 * self._at(self.posterior_log_variance, k)) * noise
                else:
                    x = mean
        elif sampler == "ddim":
            schedule = np.linspace(self.steps - 1, 0, ddim_steps or self.steps).round().astype(int)
            for i, step in enumerate(schedule):
                x = inpaint(x)
                k = torch.full((shape[0],), int(step), device=device, dtype=torch.long)
                x0 = clip(self.predict_x0(x, k, denoise(x, k)))
                if i == len(schedule) - 1:
                    x = x0
                    break
                eps = (x - self._at(self.sqrt_alphas_cumprod, k) * x0) / self._at(self.sqrt_one_minus_alphas_cumprod, k)
                k_prev = torch.full_like(k, int(schedule[i + 1]))
                x = self._at(self.sqrt_alphas_cumprod, k_prev) * x0 + self._at(self.sqrt_one_minus_alphas_cumprod,
                                                                              k_prev) * eps
        else:
            raise ValueError(f"sampler must be 'ddpm' or 'ddim', not {sampler!r}")
        return inpaint(x)
