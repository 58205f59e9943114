"""FutureDD's configuration, its presets and its variants: one source of truth.

Decision Diffuser and FutureDD w/oR are not separate classes: they are ``FutureDDConfig`` values (``VARIANTS``)
of the one model. Study mechanisms that did not win live in ``futuredd_agent.experimental`` with a config class
of their own (``StudyConfig``), never as fields here.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from rl_common.fields import field_type_problems

SAMPLERS = ("ddpm", "ddim", "warm")
START_PADDINGS = ("none", "first")
PLAN_LATENTS = ("mean", "sample")
OBS_NORMALIZATIONS = ("limits", "cdf")  # futuredd_agent.data.OBS_NORMALIZERS holds their classes
PRIOR_CONDITIONS = ("obs_return", "obs")


@dataclass(frozen=True)
class FutureDDConfig:
    # Window: H rows, the first ``history`` of them in-painted (the current step is row history-1).
    horizon: int = 16
    history: int = 4
    # How an episode's first history-1 steps, which have a shorter past, are planned. "none": the short history is
    # in-painted at rows 0..t. "first": the past before the episode is its first row, repeated, in training windows
    # and in planning alike, so that the current step is always row history-1 (not in the paper).
    start_padding: str = "none"
    # Future encoder q(z_t | o, a over t+1 .. t+future_length); latent_dim 0 is Decision Diffuser.
    latent_dim: int = 8
    future_length: int = 8
    prior_condition: str = "obs_return"  # p(z | o, R); "obs": p(z | o), FutureDD w/oR
    encoder_embed: int = 32
    encoder_layers: int = 1
    encoder_heads: int = 2
    encoder_dropout: float = 0.0  # PDT uses 0.1; on the CPU dropout costs a fifth of a step
    prior_hidden: int = 128
    beta: float = 0.1  # weight of KL(q || N(0, I)) in L_future
    # How planning draws z_t from the prior: "mean" when predict is deterministic, else a sample; "sample": always a
    # sample, as training in-paints samples of q (with a broad q the mean is a z the denoiser never saw).
    plan_latent: str = "mean"
    # How observations map onto the diffusion's [-1, 1]: each dim's data range ("limits", Diffuser's), or its
    # empirical CDF ("cdf", Decision Diffuser's released code), which a rare tail cannot squeeze the common values by.
    obs_normalization: str = "limits"
    # Diffusion over s = (o, z): a temporal U-Net with classifier-free return guidance.
    diffusion_steps: int = 20
    unet_dim: int = 32
    unet_mults: tuple[int, ...] = (1, 2, 4)
    # The U-Net's up path also takes the first stage's full-resolution features (Diffuser's drops them), so that a
    # narrow U-Net need not carry eps through its bottleneck (not in the paper).
    unet_full_skip: bool = False
    condition_dropout: float = 0.25
    guidance_weight: float = 1.2
    # In units of returns_scale. None: the highest return-to-go in the training data (set by learn).
    target_return: float | None = None
    temperature: float = 0.5  # alpha: scales the std of x_K and of every step's noise
    # "ddpm", "ddim", or "warm" (the previous plan shifted, re-noised and denoised); sampling_steps None is the
    # sampler's default (``futuredd_agent.samplers.DEFAULT_STEPS``).
    sampler: str = "ddpm"
    sampling_steps: int | None = None
    # Returns: discounted return-to-go from each step, with DD's termination penalty, divided by returns_scale.
    discount: float = 0.99
    returns_scale: float = 400.0
    termination_penalty: float = -100.0
    inverse_hidden: int = 256  # inverse dynamics a_t = f(s_t, s_{t+1})
    # L = L_future + lambda_diff * L_diff + lambda_inv * L_inv.
    lambda_diff: float = 1.0
    lambda_inv: float = 1.0
    batch_size: int = 64
    learning_rate: float = 2e-4
    # EMA of the weights, which planning uses: from step ema_start, every ema_every steps.
    ema_decay: float = 0.995
    ema_every: int = 1
    ema_start: int = 200

    def __post_init__(self):
        wrong = field_type_problems(self)
        if wrong:
            raise ValueError("invalid FutureDD config: " + "; ".join(wrong))
        problems = self.problems()
        if problems:
            raise ValueError("invalid FutureDD config: " + "; ".join(problems))

    def problems(self) -> list[str]:
        """What is wrong with the values, each in words; a subclass adds its own."""
        problems = []
        floats = {f.name: getattr(self, f.name) for f in fields(self) if f.type.startswith("float")}
        not_finite = [name for name, value in floats.items() if value is not None and not math.isfinite(value)]
        if not_finite:
            problems.append(f"need finite numbers: {', '.join(not_finite)}")
        for name, allowed in (("plan_latent", PLAN_LATENTS), ("obs_normalization", OBS_NORMALIZATIONS),
                              ("start_padding", START_PADDINGS), ("prior_condition", PRIOR_CONDITIONS),
                              ("sampler", SAMPLERS)):
            if getattr(self, name) not in allowed:
                problems.append(f"{name} must be one of {allowed}, not {getattr(self, name)!r}")
        problems += self._shape_problems() + self._range_problems()
        return problems

    def _shape_problems(self) -> list[str]:
        problems = []
        if self.horizon < 2 or not 1 <= self.history < self.horizon:
            problems.append(f"need 1 <= history < horizon (history={self.history}, horizon={self.horizon})")
        if self.horizon % 2 ** (len(self.unet_mults) - 1):
            problems.append(f"horizon {self.horizon} must be divisible by 2**(len(unet_mults)-1) "
                            f"= {2 ** (len(self.unet_mults) - 1)} for the U-Net's down-sampling")
        if self.unet_dim % 8:
            problems.append(f"unet_dim {self.unet_dim} must be a multiple of 8 (GroupNorm(8))")
        if self.latent_dim < 0 or self.future_length < 1:
            problems.append("need latent_dim >= 0 and future_length >= 1")
        sizes = ("diffusion_steps", "unet_dim", "encoder_embed", "encoder_heads", "encoder_layers", "prior_hidden",
                 "inverse_hidden", "batch_size", "ema_every")
        small = [f"{name}={getattr(self, name)}" for name in sizes if getattr(self, name) < 1]
        if small or self.diffusion_steps < 2:
            problems.append(f"need diffusion_steps >= 2 and every size and interval >= 1; got {', '.join(small) or ''}"
                            f"{'' if self.diffusion_steps >= 2 else f' diffusion_steps={self.diffusion_steps}'}")
        elif self.encoder_embed % self.encoder_heads:
            problems.append(f"encoder_embed {self.encoder_embed} must be divisible by encoder_heads")
        if self.sampling_steps is not None and not 1 <= self.sampling_steps <= self.diffusion_steps:
            problems.append(f"need 1 <= sampling_steps <= diffusion_steps ({self.diffusion_steps}) or None")
        elif self.sampler == "ddpm" and self.sampling_steps not in (None, self.diffusion_steps):
            problems.append(f"DDPM samples all {self.diffusion_steps} steps; use sampler 'ddim' or 'warm' for "
                            f"{self.sampling_steps}")
        return problems

    def _range_problems(self) -> list[str]:
        bad = []
        if not 0.0 <= self.condition_dropout < 1.0:
            bad.append("0 <= condition_dropout < 1")
        positive = ("learning_rate", "returns_scale")
        at_least_zero = ("beta", "guidance_weight", "temperature", "lambda_diff", "lambda_inv", "ema_start")
        bad += [f"{name} > 0" for name in positive if not getattr(self, name) > 0]
        bad += [f"{name} >= 0" for name in at_least_zero if not getattr(self, name) >= 0]
        if not 0 <= self.ema_decay <= 1 or not 0 < self.discount <= 1 or not 0 <= self.encoder_dropout < 1:
            bad.append("0 <= ema_decay <= 1, 0 < discount <= 1 and 0 <= encoder_dropout < 1")
        return ["need " + ", ".join(bad)] if bad else []

    @property
    def uses_latent(self) -> bool:
        return self.latent_dim > 0

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["unet_mults"] = list(self.unet_mults)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FutureDDConfig:
        """A saved config; fields this class no longer has are dropped where they hold the one value every saved
        agent of the core has (``RETIRED_FIELDS``), and are an error that says where they went otherwise."""
        data = dict(data)
        for name in sorted(set(data) - {f.name for f in fields(cls)}):
            data.pop(name) if _retired_at_default(name, data[name]) else _refuse_field(name, data[name])
        if "unet_mults" in data:
            data["unet_mults"] = tuple(data["unet_mults"])
        return cls(**data)


#: Constants of the model that no preset changes (once config fields).
LOG_STD_RANGE = (-10.0, 2.0)  # the Gaussian heads' log-std clamp
FUTURE_OFFSET = 1  # q(z_t) reads the future from step t+1
LATENT_CLIP = 3.0  # predicted z_0 is clipped to +-3: z is KL-regularized towards N(0, I)
GRAD_CLIP = 1.0  # the gradient's global norm is clipped to 1

#: The study mechanisms of ``futuredd_agent.experimental.StudyConfig``, each at the value that turns it off: a
#: saved config that holds them at these values is a core config.
STUDY_DEFAULTS: dict[str, Any] = {
    "encoder_token_mlp": True, "detach_latent": False, "latent_inpaint": "full", "prior_history_prob": 0.0,
    "free_bits": 0.0, "prior_layers": 1, "prior_history": 0, "prior_refit_steps": 0, "select_samples": 0,
    "value_hidden": 128, "latent_loss_weight": None, "inverse_latent": True, "inverse_history": 0,
}
_ANY = object()
#: Retired fields of saved configs other than the study's: the value under which they load (_ANY: any value;
#: the sampler's step counts and the checkpoint interval are no part of the model) and where they went.
RETIRED_FIELDS: dict[str, tuple[Any, str]] = {
    "log_std_min": (LOG_STD_RANGE[0], "the constant LOG_STD_RANGE"),
    "log_std_max": (LOG_STD_RANGE[1], "the constant LOG_STD_RANGE"),
    "future_offset": (FUTURE_OFFSET, "the constant FUTURE_OFFSET"),
    "latent_clip": (LATENT_CLIP, "the constant LATENT_CLIP"),
    "grad_clip": (GRAD_CLIP, "the constant GRAD_CLIP"),
    "clip_denoised": (True, "planning, which always clips"),
    "warm_first": ("ddim", "futuredd_agent.samplers.WarmStart"),
    "ddim_steps": (_ANY, "sampling_steps"),
    "warm_steps": (_ANY, "sampling_steps"),
    "checkpoint_every": (_ANY, "learn(checkpoint_every=...)"),
}


def _retired_at_default(name: str, value: Any) -> bool:
    if name in STUDY_DEFAULTS:
        return value == STUDY_DEFAULTS[name]
    return name in RETIRED_FIELDS and RETIRED_FIELDS[name][0] in (_ANY, value)


def _refuse_field(name: str, value: Any) -> None:
    if name in STUDY_DEFAULTS:
        raise ValueError(f"config field {name}={value!r} is a study mechanism: it moved to "
                         f"futuredd_agent.experimental (StudyConfig; load such an agent with StudyFutureDD.load)")
    if name in RETIRED_FIELDS:
        raise ValueError(f"config field {name} is retired ({RETIRED_FIELDS[name][1]}); only "
                         f"{RETIRED_FIELDS[name][0]!r} loads, not {value!r}")
    raise ValueError(f"unknown FutureDD config keys ['{name}']")


#: ``paper``: Decision Diffuser's released defaults plus PDT's encoder.
#: ``cpu``: small enough to train on one dataset in minutes on 2 cores (tuned by measurement).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(
        horizon=100, history=20, diffusion_steps=200, unet_dim=128, unet_mults=(1, 4, 8),
        latent_dim=16, future_length=20, encoder_embed=512, encoder_layers=4, encoder_heads=4, encoder_dropout=0.1,
        batch_size=32, learning_rate=2e-4, ema_decay=0.995, ema_every=10, ema_start=2000,
        target_return=0.9, obs_normalization="cdf",
    ),
    "cpu": dict(start_padding="first", plan_latent="sample", obs_normalization="cdf", unet_full_skip=True),
}

#: The paper's three methods, as overrides of a preset.
VARIANTS: dict[str, dict[str, Any]] = {
    "futuredd": {},
    "dd": {"latent_dim": 0},
    "futuredd_wor": {"prior_condition": "obs"},
}


def make_config(preset: str | FutureDDConfig = "cpu", variant: str = "futuredd", config_class: type | None = None,
                **overrides) -> FutureDDConfig:
    """A preset, then a variant, then explicit overrides, as ``config_class`` (default: the preset's class, or
    ``FutureDDConfig``; ``futuredd_agent.experimental.StudyConfig`` for the study's fields)."""
    if isinstance(preset, FutureDDConfig):
        config_class = config_class or type(preset)
        base = preset.to_dict()
    elif not isinstance(preset, str):
        raise TypeError(f"config is a preset's name ({', '.join(sorted(PRESETS))}) or a FutureDDConfig, not "
                        f"{type(preset).__name__}; pass overrides as keywords, e.g. FutureDD(..., horizon=32)")
    elif preset in PRESETS:
        base = PRESETS[preset]
    else:
        raise ValueError(f"unknown preset {preset!r}; valid presets are {sorted(PRESETS)}")
    config_class = config_class or FutureDDConfig
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants are {sorted(VARIANTS)}")
    unknown = sorted((set(base) | set(overrides)) - {f.name for f in fields(config_class)})
    if unknown:
        study = [name for name in unknown if name in STUDY_DEFAULTS]
        where = (f" ({', '.join(study)}: study mechanisms, in futuredd_agent.experimental: StudyConfig, "
                 f"StudyFutureDD)" if study else "")
        raise ValueError(f"unknown FutureDD config keys {unknown}{where}")
    conflicts = {k: v for k, v in overrides.items() if k in VARIANTS[variant] and v != VARIANTS[variant][k]}
    if conflicts:  # load applies the variant again: such an agent would train and save, and then fail to load
        raise ValueError(f"variant {variant!r} fixes {VARIANTS[variant]}; the overrides {conflicts} contradict it "
                         f"(use the variant whose config that is)")
    return config_class(**{**base, **VARIANTS[variant], **overrides})


def preset_differences(preset: str = "cpu", reference: str = "paper") -> list[tuple[str, Any, Any]]:
    """(field, reference's value, preset's value) for every field where ``preset`` departs from ``reference``."""
    ours, theirs = make_config(preset).to_dict(), make_config(reference).to_dict()
    return [(name, theirs[name], ours[name]) for name in ours if ours[name] != theirs[name]]


def preset_differences_table(preset: str = "cpu", reference: str = "paper") -> str:
    """``preset_differences`` as the markdown table of docs/agent.md."""
    lines = [f"| field | {reference} | {preset} |", "|---|---|---|"]
    lines += [f"| `{name}` | {theirs} | {ours} |" for name, theirs, ours in preset_differences(preset, reference)]
    return "\n".join(lines)
