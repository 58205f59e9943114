"""Stochastic observation corruptions: Gaussian noise, per-dim dropout, flicker.

The same object corrupts online (the wrapper passes a generator that ``reset(seed=...)`` seeds) and
offline (pass any seeded generator); the leading axes of an array are a batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObservationCorruption:
    """``noise_std``: Gaussian noise added to every dim (LSTM-TD3 uses 0.1).
    ``dropout_prob``: each dim zeroed independently ("random sensor missing").
    ``flicker_prob``: the whole observation zeroed (LSTM-TD3 uses 0.2).

    Applied in that order.
    """

    noise_std: float = 0.0
    dropout_prob: float = 0.0
    flicker_prob: float = 0.0

    def __post_init__(self):
        for name in ("noise_std", "dropout_prob", "flicker_prob"):  # "0.2" from a command line is 0.2
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, float(value))
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be a number; got {value!r}") from None
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"noise_std must be a finite number >= 0; got {self.noise_std}")
        for name in ("dropout_prob", "flicker_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:  # also rejects NaN
                raise ValueError(f"{name} must be a probability in [0, 1]; got {value}")

    @property
    def active(self) -> bool:
        return bool(self.noise_std or self.dropout_prob or self.flicker_prob)

    @property
    def zeroes(self) -> bool:
        """Whether an output dim can be exactly zero whatever the input."""
        return bool(self.dropout_prob or self.flicker_prob)

    def apply(self, observation: np.ndarray, rng) -> np.ndarray:
        """Corrupt ``observation`` with draws from ``rng``.

        ``rng`` is a ``np.random.Generator`` or a ``RandomState`` (Shimmy's
        dm_control envs expose the latter as ``np_random``); only methods the
        two share are used.
        """
        out = np.array(observation, copy=True)
        if self.noise_std:
            out += rng.normal(0.0, self.noise_std, size=out.shape).astype(out.dtype)
        if self.dropout_prob:
            out[rng.random(size=out.shape) < self.dropout_prob] = 0
        if self.flicker_prob:
            out[rng.random(size=out.shape[:-1]) < self.flicker_prob] = 0
        return out
