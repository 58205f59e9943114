"""FutureDD's configuration, its presets and its variants: one source of truth.

Decision Diffuser and FutureDD w/oR are not separate classes: they are
``FutureDDConfig`` values (``VARIANTS``) of the one model.
"""

from __future__ import annotations

import json
import math
import numbers
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

SAMPLERS = ("ddpm", "ddim", "warm")
START_PADDINGS = ("none", "first")
OBS_NORMALIZATIONS = ("limits", "cdf")  # futuredd_agent.data.OBS_NORMALIZERS holds their classes


@dataclass(frozen=True)
class FutureDDConfig:
    # Window: H rows, the first ``history`` of them in-painted (the current step is row history-1).
    horizon: int = 16
    history: int = 4
    # Beyond the paper (off in its preset). An episode's first history-1 steps have a shorter past. "none": they plan
    # with the short history in-painted at rows 0..t and the rows after it denoised, rows that training (whose windows
    # all start inside an episode) never denoises. "first": the past before the episode is its first row, repeated,
    # in training windows (which may then start before the episode) and in planning: the current step is always row
    # history-1.
    start_padding: str = "none"
    # Future encoder q(z_t | o, a over t+future_offset .. t+future_offset+future_length-1).
    latent_dim: int = 8  # 0 = Decision Diffuser: no encoder, no prior
    future_offset: int = 1
    future_length: int = 8
    prior_condition: str = "obs_return"  # or "obs" (FutureDD w/oR)
    encoder_embed: int = 32
    encoder_layers: int = 1
    encoder_heads: int = 2
    encoder_dropout: float = 0.0  # PDT uses 0.1; on the CPU dropout costs a fifth of a step
    encoder_token_mlp: bool = True  # an MLP on the stream's tokens in every layer but the last (FutureEncoder)
    prior_hidden: int = 128
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    beta: float = 0.1  # weight of KL(q || N(0, I))
    detach_latent: bool = False  # stop L_diff and L_inv gradients at z
    # Beyond the paper: each is off in the paper preset (docs/studies.md, "The latent study").
    # "obs": only the observation channels of history rows are in-painted; their z channels are noised and denoised
    # with the plan, so planning infers z from the observed history and never asks the prior for it.
    latent_inpaint: str = "full"
    # With latent_inpaint="full": the share of training windows whose in-painted history z (and so the inverse
    # dynamics' z on those rows) is the prior's mean, as planning in-paints it, instead of an encoder sample.
    prior_history_prob: float = 0.0
    free_bits: float = 0.0  # nats per latent dim: KL(q || N(0, I)) below it is not penalized (against collapse)
    prior_layers: int = 1  # hidden layers of the prior's MLP (the paper's: 1)
    # k > 0: the prior also reads the k observations before o_t, p(z | o_{t-k..t}, R). The encoder's z holds what
    # the future says of the state; under a mask o_t alone cannot (velocities), its recent past can. Needs
    # start_padding="first", so that planning's past is always k rows (the episode's first, repeated, before it).
    prior_history: int = 0
    # n > 0: when training ends, a fresh prior is fitted for n steps on the frozen planning (EMA) encoder's q
    # (as TAP and LDCQ fit theirs on a trained encoder), replacing the jointly trained one, which chased a moving q.
    prior_refit_steps: int = 0
    # How planning gets z_t from the prior. "mean": its mean when predict is deterministic (the team's design
    # notes), a sample otherwise. "sample": always a sample, from the episode's seeded noise stream, as the paper's
    # text has it ("the prior future sampled from the prior model") and as training in-paints samples of q: with a
    # broad q, the mean (a zero vector when q is N(0, I)) is a history z the denoiser never saw.
    plan_latent: str = "mean"
    # Sample and select (PDT, Dichotomy of Control): N prior samples of z_t, the best by a return head g(o, z).
    select_samples: int = 0
    value_hidden: int = 128
    # None: L_diff is one mean over every denoised entry, o's and z's alike (the paper's). A float w: the mean over
    # the observation entries plus w times the mean over the z entries, so that z's larger errors do not take the
    # shared U-Net's gradient from the observations that the actions are read from.
    latent_loss_weight: float | None = None
    # How observations map onto the diffusion's [-1, 1]. "limits": each dim's data [min, max] (Diffuser's; the
    # default, so that a config saved before the field existed keeps its meaning). "cdf": each dim's empirical CDF
    # (Decision Diffuser's released code; both presets'), which a rare tail such as a flipped HalfCheetah's root
    # angle cannot squeeze the common values by (docs/studies.md, "The observation normalizer").
    obs_normalization: str = "limits"
    # Diffusion over s = (o, z), temporal U-Net with classifier-free return guidance.
    diffusion_steps: int = 20
    unet_dim: int = 32
    unet_mults: tuple[int, ...] = (1, 2, 4)
    # Beyond the paper (off in its preset): the U-Net's up path also takes the first stage's full-resolution
    # features, which Diffuser's drops (TemporalUnet), so that a narrow U-Net need not carry eps through its bottleneck.
    unet_full_skip: bool = False
    condition_dropout: float = 0.25
    guidance_weight: float = 1.2
    # In units of returns_scale. None: the highest return-to-go in the training data (set by learn). Decision
    # Diffuser's 0.9 suits D4RL hopper data at returns_scale 400; far above a dataset's best, planning fails.
    target_return: float | None = None
    temperature: float = 0.5  # alpha: scales the std of x_K and of every step's noise
    clip_denoised: bool = True  # clip predicted x_0: observations to the normalizer's [-1, 1], z to +-latent_clip
    latent_clip: float = 3.0  # z is KL-regularized towards N(0, I); unclipped, DDPM's last steps blow it up
    sampler: str = "ddpm"  # or "ddim", or "warm": the previous plan shifted, re-noised to step k, denoised in k
    ddim_steps: int = 10
    warm_steps: int = 3  # k of sampler="warm"
    warm_first: str = "ddim"  # how a warm sampler plans an episode's first step ("ddim" or "ddpm")
    # Returns: discounted return-to-go from each step, divided by returns_scale.
    discount: float = 0.99
    returns_scale: float = 400.0
    termination_penalty: float = -100.0
    # Inverse dynamics f(s_t, s_{t+1}).
    inverse_hidden: int = 256
    # Beyond the paper (off in its preset). False: f sees the observations only, f(o_t, o_{t+1}), so it cannot read
    # the action off an encoder z that planning will not have (the encoder's future holds a_{t+1}).
    inverse_latent: bool = True
    # k > 0: f also sees the k observations before o_t (zeros and a flag where the window or episode has none),
    # f(o_{t-k..t}, o_{t+1}): what a POMDP's inverse dynamics lacks in two observations. Needs k < history.
    inverse_history: int = 0
    # Losses: L_future + lambda_diff * L_diff + lambda_inv * L_inv.
    lambda_diff: float = 1.0
    lambda_inv: float = 1.0
    # Optimization.
    batch_size: int = 64
    learning_rate: float = 2e-4
    grad_clip: float = 1.0
    # EMA of the weights, which planning uses. Every step from step 200: a time constant of 200 steps, which suits
    # runs of a few thousand steps (DD's every-10-from-2000, kept by the paper preset, would lag them by 2000 steps).
    ema_decay: float = 0.995
    ema_every: int = 1
    ema_start: int = 200
    checkpoint_every: int = 1000

    def __post_init__(self):
        self._check_types()
        problems = []
        floats = {f.name: getattr(self, f.name) for f in fields(self) if f.type.startswith("float")}
        not_finite = [name for name, value in floats.items() if value is not None and not math.isfinite(value)]
        if not_finite:
            problems.append(f"need finite numbers: {', '.join(not_finite)}")
        if self.plan_latent not in ("mean", "sample"):
            problems.append(f"plan_latent must be 'mean' or 'sample', not {self.plan_latent!r}")
        if self.obs_normalization not in OBS_NORMALIZATIONS:
            problems.append(f"obs_normalization must be one of {OBS_NORMALIZATIONS}, not {self.obs_normalization!r}")
        if self.start_padding not in START_PADDINGS:
            problems.append(f"start_padding must be one of {START_PADDINGS}, not {self.start_padding!r}")
        if self.horizon < 2 or not 1 <= self.history < self.horizon:
            problems.append(f"need 1 <= history < horizon (history={self.history}, horizon={self.horizon})")
        if self.horizon % 2 ** (len(self.unet_mults) - 1):
            problems.append(f"horizon {self.horizon} must be divisible by 2**(len(unet_mults)-1) "
                            f"= {2 ** (len(self.unet_mults) - 1)} for the U-Net's down-sampling")
        if self.unet_dim % 8:
            problems.append(f"unet_dim {self.unet_dim} must be a multiple of 8 (GroupNorm(8))")
        if self.latent_dim < 0 or self.future_offset < 1 or self.future_length < 1:
            problems.append("need latent_dim >= 0, future_offset >= 1, future_length >= 1")
        if self.prior_condition not in ("obs_return", "obs"):
            problems.append(f"prior_condition must be 'obs_return' or 'obs', not {self.prior_condition!r}")
        if self.sampler not in SAMPLERS:
            problems.append(f"sampler must be one of {SAMPLERS}, not {self.sampler!r}")
        if self.warm_first not in ("ddpm", "ddim"):
            problems.append(f"warm_first must be 'ddpm' or 'ddim', not {self.warm_first!r}")
        for name in ("ddim_steps", "warm_steps"):
            if not 1 <= getattr(self, name) <= self.diffusion_steps:
                problems.append(f"need 1 <= {name} <= diffusion_steps ({self.diffusion_steps})")
        if self.latent_inpaint not in ("full", "obs"):
            problems.append(f"latent_inpaint must be 'full' or 'obs', not {self.latent_inpaint!r}")
        if not 0.0 <= self.prior_history_prob <= 1.0:
            problems.append(f"prior_history_prob must be in [0, 1], not {self.prior_history_prob}")
        if self.latent_loss_weight is not None and self.latent_loss_weight < 0:
            problems.append(f"latent_loss_weight must be None or >= 0, not {self.latent_loss_weight}")
        if self.free_bits < 0 or self.prior_layers < 1 or self.select_samples < 0:
            problems.append("need free_bits >= 0, prior_layers >= 1 and select_samples >= 0")
        if self.uses_latent and self.latent_inpaint == "obs" and (self.select_samples or self.prior_history_prob):
            problems.append("select_samples and prior_history_prob act on in-painted z: they need "
                            "latent_inpaint='full'")
        if not 0 <= self.prior_history <= self.history or self.prior_refit_steps < 0:
            problems.append(f"need 0 <= prior_history <= history ({self.history}; planning keeps that many past "
                            f"observations) and prior_refit_steps >= 0; got {self.prior_history}, "
                            f"{self.prior_refit_steps}")
        if self.prior_history and self.start_padding != "first":
            problems.append("prior_history needs start_padding='first': with 'none' an episode's first steps "
                            "have fewer past observations than the prior reads")
        if not 0 <= self.inverse_history < self.history:
            problems.append(f"need 0 <= inverse_history < history ({self.history}): planning knows only the "
                            f"history rows' past; got {self.inverse_history}")
        if not 0.0 <= self.condition_dropout < 1.0:
            problems.append(f"condition_dropout must be in [0, 1), not {self.condition_dropout}")
        sizes = ("diffusion_steps", "unet_dim", "encoder_embed", "encoder_heads", "encoder_layers", "prior_hidden",
                 "value_hidden", "inverse_hidden", "batch_size", "ema_every", "checkpoint_every")
        small = [f"{name}={getattr(self, name)}" for name in sizes if getattr(self, name) < 1]
        if small or self.diffusion_steps < 2:
            problems.append(f"need diffusion_steps >= 2 and every size and interval >= 1; got {', '.join(small) or ''}"
                            f"{'' if self.diffusion_steps >= 2 else f' diffusion_steps={self.diffusion_steps}'}")
        elif self.encoder_embed % self.encoder_heads:
            problems.append(f"encoder_embed {self.encoder_embed} must be divisible by encoder_heads")
        positive = ("learning_rate", "returns_scale", "grad_clip", "latent_clip")
        at_least_zero = ("beta", "guidance_weight", "temperature", "lambda_diff", "lambda_inv", "ema_start")
        bad = [f"{name} > 0" for name in positive if not getattr(self, name) > 0]
        bad += [f"{name} >= 0" for name in at_least_zero if not getattr(self, name) >= 0]
        if not 0 <= self.ema_decay <= 1 or not 0 < self.discount <= 1 or not 0 <= self.encoder_dropout < 1:
            bad.append("0 <= ema_decay <= 1, 0 < discount <= 1 and 0 <= encoder_dropout < 1")
        if not self.log_std_min < self.log_std_max:
            bad.append("log_std_min < log_std_max")
        if bad:
            problems.append("need " + ", ".join(bad))
        if self.prior_refit_steps and not self.uses_latent:
            problems.append("prior_refit_steps refits a prior, which a config without a latent (latent_dim=0, DD) "
                            "does not have")
        if problems:
            raise ValueError("invalid FutureDD config: " + "; ".join(problems))

    def _check_types(self) -> None:
        """Each field of its annotated kind (an int is no bool; ``unet_mults`` a tuple of positive ints, a list
        taken as one), before any check compares them: "beta=abc" would fail deep in training otherwise."""
        wrong = []
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "tuple[int, ...]":
                if isinstance(value, list):
                    value = tuple(value)
                    object.__setattr__(self, f.name, value)
                if not (isinstance(value, tuple) and value and all(_is_kind(v, "int") and v >= 1 for v in value)):
                    wrong.append(f"{f.name} must be a non-empty tuple of positive ints, not {value!r}")
                continue
            kind, optional = f.type.removesuffix(" | None"), f.type.endswith(" | None")
            if not (optional and value is None) and not _is_kind(value, kind):
                wrong.append(f"{f.name} must be {'an' if kind == 'int' else 'a'} {kind}"
                             f"{' or None' if optional else ''}, not {value!r}")
        if wrong:
            raise ValueError("invalid FutureDD config: " + "; ".join(wrong))

    @property
    def uses_latent(self) -> bool:
        return self.latent_dim > 0

    @property
    def inpaints_latent(self) -> bool:
        """Whether history rows' z is in-painted (and so must come from the prior when planning)."""
        return self.uses_latent and self.latent_inpaint == "full"

    def sampling_steps_of(self, sampler: str) -> int:
        return {"ddpm": self.diffusion_steps, "ddim": self.ddim_steps, "warm": self.warm_steps}[sampler]

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["unet_mults"] = list(self.unet_mults)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FutureDDConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown FutureDD config keys {sorted(unknown)}")
        data = dict(data)
        if "unet_mults" in data:
            data["unet_mults"] = tuple(data["unet_mults"])
        return cls(**data)


def _is_kind(value: Any, kind: str) -> bool:
    """Whether ``value`` is of an annotation's kind: "int" (not a bool), "float" (an int too), "bool" or "str"."""
    if kind == "bool":
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind == "int":
        return isinstance(value, numbers.Integral)
    if kind == "float":
        return isinstance(value, numbers.Real)
    return isinstance(value, str) if kind == "str" else True


#: The fields that only the prior reads: ``FutureDD.refit_prior`` may fit a trained agent's prior under other values.
PRIOR_FIELDS = ("prior_condition", "prior_hidden", "prior_layers", "prior_history", "prior_refit_steps")


#: ``paper``: Decision Diffuser's released defaults plus PDT's encoder.
#: ``cpu``: small enough to train on one dataset in minutes on 2 cores (tuned by measurement).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(
        horizon=100, history=20, diffusion_steps=200, unet_dim=128, unet_mults=(1, 4, 8),
        latent_dim=16, future_length=20, encoder_embed=512, encoder_layers=4, encoder_heads=4, encoder_dropout=0.1,
        batch_size=32, learning_rate=2e-4, ema_decay=0.995, ema_every=10, ema_start=2000,
        ddim_steps=20, checkpoint_every=10_000, target_return=0.9, obs_normalization="cdf",
    ),
    "cpu": dict(start_padding="first", plan_latent="sample", obs_normalization="cdf", unet_full_skip=True),
}

#: The paper's three methods, as overrides of a preset.
VARIANTS: dict[str, dict[str, Any]] = {
    "futuredd": {},
    "dd": {"latent_dim": 0},
    "futuredd_wor": {"prior_condition": "obs"},
}


def make_config(preset: str | FutureDDConfig = "cpu", variant: str = "futuredd", **overrides) -> FutureDDConfig:
    """A preset, then a variant, then explicit overrides."""
    if isinstance(preset, FutureDDConfig):
        base = preset
    elif not isinstance(preset, str):
        raise TypeError(f"config is a preset's name ({', '.join(sorted(PRESETS))}) or a FutureDDConfig, not "
                        f"{type(preset).__name__}; pass overrides as keywords, e.g. FutureDD(..., horizon=32)")
    elif preset in PRESETS:
        base = FutureDDConfig(**PRESETS[preset])
    else:
        raise ValueError(f"unknown preset {preset!r}; valid presets are {sorted(PRESETS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants are {sorted(VARIANTS)}")
    unknown = set(overrides) - {f.name for f in fields(FutureDDConfig)}
    if unknown:
        raise ValueError(f"unknown FutureDD config keys {sorted(unknown)}")
    conflicts = {k: v for k, v in overrides.items() if k in VARIANTS[variant] and v != VARIANTS[variant][k]}
    if conflicts:  # load applies the variant again: such an agent would train and save, and then fail to load
        raise ValueError(f"variant {variant!r} fixes {VARIANTS[variant]}; the overrides {conflicts} contradict it "
                         f"(use the variant whose config that is)")
    return replace(base, **{**VARIANTS[variant], **overrides})


def parse_overrides(pairs: str | Sequence[str]) -> dict[str, Any]:
    """Config overrides from text: ``"a=1,b=obs"`` or ``["a=1", "b=obs"]`` -> ``{"a": 1, "b": "obs"}``.

    Each value is read as JSON where it parses (numbers, booleans, lists), else taken as a string; a comma splits
    pairs only where a ``key=`` follows, so ``"unet_mults=[1,2],beta=0.1"`` holds a list.
    """
    items = re.split(r",(?=\s*[A-Za-z_]\w*\s*=)", pairs) if isinstance(pairs, str) else list(pairs)
    overrides: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in items)):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"config overrides are key=value pairs; got {item!r}")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key.strip()] = value.strip()
    return overrides


def preset_differences(preset: str = "cpu", reference: str = "paper") -> list[tuple[str, Any, Any]]:
    """(field, reference's value, preset's value) for every field where ``preset`` departs from ``reference``."""
    ours, theirs = make_config(preset).to_dict(), make_config(reference).to_dict()
    return [(name, theirs[name], ours[name]) for name in ours if ours[name] != theirs[name]]


def preset_differences_table(preset: str = "cpu", reference: str = "paper") -> str:
    """``preset_differences`` as the README's markdown table."""
    lines = [f"| field | {reference} | {preset} |", "|---|---|---|"]
    lines += [f"| `{name}` | {theirs} | {ours} |" for name, theirs, ours in preset_differences(preset, reference)]
    return "\n".join(lines)
