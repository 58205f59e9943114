"""The study mechanisms' fields, on top of the core config; each default turns its mechanism off
(``futuredd_agent.config.STUDY_DEFAULTS``, the one place the defaults are written)."""

from __future__ import annotations

from dataclasses import dataclass, field

from futuredd_agent.config import STUDY_DEFAULTS, FutureDDConfig, make_config


def _default(name: str):
    return field(default=STUDY_DEFAULTS[name])


@dataclass(frozen=True)
class StudyConfig(FutureDDConfig):
    # Stream tokens get an MLP in every encoder layer but the last (FutureEncoder's token_mlp).
    encoder_token_mlp: bool = _default("encoder_token_mlp")
    detach_latent: bool = _default("detach_latent")  # stop L_diff's and L_inv's gradients at z
    # "obs": only the observation channels of history rows are in-painted; their z is denoised with the plan, so
    # planning never asks the prior for it.
    latent_inpaint: str = _default("latent_inpaint")
    # The share of training windows whose in-painted history z is the prior's mean, as planning in-paints it.
    prior_history_prob: float = _default("prior_history_prob")
    free_bits: float = _default("free_bits")  # nats per latent dim of KL(q || N(0, I)) that go unpenalized
    prior_layers: int = _default("prior_layers")  # hidden layers of the prior's MLP
    # k > 0: the prior reads o_{t-k..t}, p(z | o_{t-k..t}, R); needs start_padding="first".
    prior_history: int = _default("prior_history")
    # n > 0: after training, a fresh prior is fitted for n steps on the frozen EMA encoder (StudyFutureDD).
    prior_refit_steps: int = _default("prior_refit_steps")
    # Sample and select: the best of N prior samples of z_t by a return head g(o, z).
    select_samples: int = _default("select_samples")
    value_hidden: int = _default("value_hidden")
    # A float w: L_diff is the observations' mean plus w times z's, instead of one mean over every entry.
    latent_loss_weight: float | None = _default("latent_loss_weight")
    # False: f(o_t, o_{t+1}) sees no z, so it cannot read the action off an encoder z that planning lacks.
    inverse_latent: bool = _default("inverse_latent")
    # k > 0: f also sees the k observations before o_t (zeros and a flag where there are none).
    inverse_history: int = _default("inverse_history")

    @property
    def inpaints_latent(self) -> bool:
        """Whether history rows' z is in-painted (and so comes from the prior when planning)."""
        return self.uses_latent and self.latent_inpaint == "full"

    def problems(self) -> list[str]:
        problems = super().problems()
        if self.latent_inpaint not in ("full", "obs"):
            problems.append(f"latent_inpaint must be 'full' or 'obs', not {self.latent_inpaint!r}")
        if not 0.0 <= self.prior_history_prob <= 1.0:
            problems.append(f"prior_history_prob must be in [0, 1], not {self.prior_history_prob}")
        if self.latent_loss_weight is not None and self.latent_loss_weight < 0:
            problems.append(f"latent_loss_weight must be None or >= 0, not {self.latent_loss_weight}")
        if self.free_bits < 0 or self.prior_layers < 1 or self.select_samples < 0 or self.value_hidden < 1:
            problems.append("need free_bits >= 0, prior_layers >= 1, select_samples >= 0 and value_hidden >= 1")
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
        if self.prior_refit_steps and not self.uses_latent:
            problems.append("prior_refit_steps refits a prior, which a config without a latent (latent_dim=0, DD) "
                            "does not have")
        return problems


def make_study_config(preset="cpu", variant: str = "futuredd", **overrides) -> StudyConfig:
    """``make_config`` with the study's fields."""
    return make_config(preset, variant, config_class=StudyConfig, **overrides)
