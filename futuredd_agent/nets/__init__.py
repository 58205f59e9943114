"""The four networks of FutureDD."""

from futuredd_agent.nets.future import FutureEncoder, Prior
from futuredd_agent.nets.inverse import InverseDynamics
from futuredd_agent.nets.unet import TemporalUnet

__all__ = ["FutureEncoder", "InverseDynamics", "Prior", "TemporalUnet"]
