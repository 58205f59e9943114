"""FutureDD: an offline diffusion planner for POMDPs, with an SB3-style API.

    agent = FutureDD(observation_space, action_space, config="cpu", seed=0)
    agent.learn(dataset, total_steps=20_000)
    action, state = agent.predict(obs, state=state, episode_start=episode_start)
"""

from futuredd_agent.agent import DecisionDiffuser, FutureDD, FutureDDWithoutReturn  # noqa: E402
from futuredd_agent.config import PRESETS, VARIANTS, FutureDDConfig, make_config  # noqa: E402
from futuredd_agent.data import Episodes  # noqa: E402
from futuredd_agent.version import __version__  # noqa: E402

__all__ = ["__version__", "DecisionDiffuser", "Episodes", "FutureDD", "FutureDDConfig", "FutureDDWithoutReturn",
           "PRESETS", "VARIANTS", "make_config"]
