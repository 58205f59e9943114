"""Mechanisms of the latent study, beside the core: each was measured, none beat the paper's FutureDD or Decision
Diffuser (docs/studies.md), and each still runs from the study scripts.

``StudyConfig`` adds their fields to the core config; ``StudyModel`` overrides one method of the core model per
mechanism (the future term, the diffusion loss, the prior, the planning latent, the inverse dynamics);
``StudyFutureDD`` is the agent that builds them, and refits a prior on a trained encoder. ``two_stage`` holds a
future VAE trained first and frozen, and an expressive prior over its codes (``docs/two_stage.md``);
``TwoStageFutureDD`` plans with them, choosing z among the prior's draws by a return head.
"""

from futuredd_agent.experimental.agent import PRIOR_FIELDS, StudyFutureDD
from futuredd_agent.experimental.config import StudyConfig, make_study_config
from futuredd_agent.experimental.model import StudyModel
from futuredd_agent.experimental.two_stage_planner import TwoStageFutureDD, TwoStageModel, TwoStagePlannerConfig

__all__ = ["PRIOR_FIELDS", "StudyConfig", "StudyFutureDD", "StudyModel", "TwoStageFutureDD", "TwoStageModel",
           "TwoStagePlannerConfig", "make_study_config"]
