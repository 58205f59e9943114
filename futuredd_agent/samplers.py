"""Samplers as objects, chosen per ``predict`` call without a flag in the model: how a plan x_0 is drawn from the
diffusion model. ``WarmStart`` starts from the previous plan shifted by one row, and plans an episode's first
step with ``first``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from futuredd_agent.diffusion import GaussianDiffusion, Plan

#: The denoising steps of each sampler when none are given; DDPM's are all K (None).
DEFAULT_STEPS = {"ddpm": None, "ddim": 10, "warm": 3}


@dataclass(frozen=True)
class DDPM:
    """Ancestral sampling over all K steps, from N(0, temperature^2 I)."""

    steps: int
    name = "ddpm"

    def sample(self, diffusion: GaussianDiffusion, plan: Plan, previous=None, shift=None) -> torch.Tensor:
        return diffusion.ddpm(plan.denoise, None, self.steps, plan.inpaint, plan.clip, plan.temperature, plan.draw,
                              plan.shape)


@dataclass(frozen=True)
class DDIM:
    """Deterministic DDIM (eta = 0) over ``steps`` evenly spaced steps of the K."""

    steps: int
    name = "ddim"

    def sample(self, diffusion: GaussianDiffusion, plan: Plan, previous=None, shift=None) -> torch.Tensor:
        p = plan
        return diffusion.ddim(p.denoise, p.shape, self.steps, p.inpaint, p.clip, p.temperature, p.draw)


@dataclass(frozen=True)
class WarmStart:
    """The previous plan, shifted one row where the window moved on (``shift``), re-noised to step ``steps`` and
    denoised in ``steps``; an episode's first step has no previous plan and is planned with ``first``."""

    steps: int
    first: DDPM | DDIM
    name = "warm"

    def sample(self, diffusion: GaussianDiffusion, plan: Plan, previous=None, shift=None) -> torch.Tensor:
        if previous is None:
            raise ValueError("sampler='warm' needs the previous plans")
        shifted = torch.cat([previous[:, 1:], previous[:, -1:]], dim=1)
        if shift is not None:
            shifted = torch.where(shift[:, None, None], shifted, previous)
        return diffusion.ddpm(plan.denoise, shifted, self.steps, plan.inpaint, plan.clip, plan.temperature, plan.draw)


Sampler = DDPM | DDIM | WarmStart


def default_steps(name: str, diffusion_steps: int) -> int:
    """The denoising steps of sampler ``name`` when none are given (never more than K)."""
    if name not in DEFAULT_STEPS:
        raise ValueError(f"sampler must be one of {tuple(DEFAULT_STEPS)}, not {name!r}")
    steps = DEFAULT_STEPS[name]
    return diffusion_steps if steps is None else min(steps, diffusion_steps)


def make_sampler(name: str, steps: int | None, diffusion_steps: int) -> Sampler:
    """Sampler ``name`` over ``steps`` denoising steps (None: its default), checked against K."""
    if name not in DEFAULT_STEPS:
        raise ValueError(f"sampler must be one of {tuple(DEFAULT_STEPS)}, not {name!r}")
    steps = default_steps(name, diffusion_steps) if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, int):
        raise ValueError(f"sampling_steps must be an int; got {steps!r}")
    if name == "ddpm" and steps != diffusion_steps:
        raise ValueError(f"DDPM samples all {diffusion_steps} steps; use sampler='ddim' or 'warm' for {steps}")
    if not 1 <= steps <= diffusion_steps:
        raise ValueError(f"sampler {name!r} needs 1 <= sampling_steps <= {diffusion_steps}; got {steps}")
    if name == "ddpm":
        return DDPM(steps)
    if name == "ddim":
        return DDIM(steps)
    return WarmStart(steps, DDIM(default_steps("ddim", diffusion_steps)))
