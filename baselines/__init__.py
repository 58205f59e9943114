"""TD baselines from Stable-Baselines3, trained on the same masked datasets as
FutureDD and scored by the same harness (``benchmarking.evaluate``).

- ``TD3BC``: TD3+BC (alpha 2.5, observation normalization), a subclass of SB3's TD3;
  ``TD3BC(alpha=None)`` is plain offline TD3 and ``TD3BC(alpha=0)`` behaviour cloning; with ``frame_stack=k``
  (any offline baseline) it acts on the last k masked observations (``baselines.frames``).
- ``OfflineSAC``: SB3's SAC from the dataset alone.
- ``OnlineSAC``: SB3's SAC online on the masked env, with optional frame stacking.

Each saves to, and loads from, safetensors plus JSON, like the FutureDD agent.
"""

from baselines.sac import OfflineSAC, OnlineSAC
from baselines.td3bc import TD3BC

__all__ = ["OfflineSAC", "OnlineSAC", "TD3BC"]
