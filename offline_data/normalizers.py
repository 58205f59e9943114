"""Per-dim normalizers of observations and actions onto [-1, 1], fitted on a dataset and saved as JSON.

``LimitsNormalizer`` maps each dim's data range (Diffuser's); ``CDFNormalizer`` each dim's empirical CDF (Decision
Diffuser's released code), which a rare tail cannot squeeze the common values by.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass(frozen=True)
class LimitsNormalizer:
    """Maps each dim's [low, high] to [-1, 1] (Diffuser's limits normalizer)."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> LimitsNormalizer:
        return cls(data.min(axis=0).astype(np.float32), data.max(axis=0).astype(np.float32))

    @property
    def _scale(self) -> np.ndarray:
        span = self.high - self.low
        return np.where(span > 1e-8, span, 1.0).astype(np.float32)

    def normalize(self, x):
        if isinstance(x, torch.Tensor):
            return 2 * (x - torch.as_tensor(self.low)) / torch.as_tensor(self._scale) - 1
        return (2 * (x - self.low) / self._scale - 1).astype(np.float32)

    def unnormalize(self, x):
        if isinstance(x, torch.Tensor):
            return (x + 1) / 2 * torch.as_tensor(self._scale) + torch.as_tensor(self.low)
        return ((x + 1) / 2 * self._scale + self.low).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "limits", "low": self.low.tolist(), "high": self.high.tolist()}

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def from_dict(cls, data) -> LimitsNormalizer:
        low, high = (np.asarray(data[k], dtype=np.float32) for k in ("low", "high"))
        if low.ndim != 1 or low.shape != high.shape or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("a limits normalizer needs finite low and high lists of one length")
        return cls(low, high)


#: Probabilities at which CDFNormalizer keeps each dim's quantiles: a piecewise-linear CDF of 1024 pieces.
CDF_KNOTS = 1025


@dataclass(frozen=True)
class CDFNormalizer:
    """Maps each dim through its empirical CDF onto [-1, 1], as Decision Diffuser's released code does. A rare
    tail takes only its share of [-1, 1]: under the limits normalizer a few flipped HalfCheetah episodes (root
    angle near pi) squeeze the upright angles into a sliver of it, where a small error is a large rotation.

    Each dim keeps its distinct quantiles (``values``) and the CDF there (``probs``), both increasing; ties (a
    dim's point masses) are merged at their mid probability, and a constant dim maps to 0."""

    values: tuple[np.ndarray, ...]
    probs: tuple[np.ndarray, ...]

    @classmethod
    def fit(cls, data: np.ndarray, n_knots: int = CDF_KNOTS) -> CDFNormalizer:
        grid = np.linspace(0.0, 1.0, n_knots)
        quantiles = np.quantile(np.asarray(data, dtype=np.float64), grid, axis=0)
        values, probs = [], []
        for q in quantiles.T:
            distinct, first, counts = np.unique(q, return_index=True, return_counts=True)
            values.append(distinct.astype(np.float32))
            probs.append(((grid[first] + grid[first + counts - 1]) / 2).astype(np.float32))
        return cls(tuple(values), tuple(probs))

    def normalize(self, x):
        return 2 * self._interp(x, self.values, self.probs) - 1

    def unnormalize(self, x):
        return self._interp((x + 1) / 2, self.probs, self.values)

    def _interp(self, x, xp, fp):
        """Each dim of ``x`` through np.interp(xp[d], fp[d]), clipped at the ends (a constant dim has one knot, at
        probability 1/2); a tensor comes back as one."""
        tensor = isinstance(x, torch.Tensor)
        arr = x.detach().cpu().numpy() if tensor else np.asarray(x, dtype=np.float32)
        if arr.shape[-1] != len(xp):
            raise ValueError(f"expected {len(xp)} dims in the last axis; got shape {arr.shape}")
        out = np.empty(arr.shape, dtype=np.float32)
        for d, (xd, fd) in enumerate(zip(xp, fp, strict=True)):
            out[..., d] = np.interp(arr[..., d], xd, fd)
        return torch.as_tensor(out, device=x.device) if tensor else out

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "cdf", "values": [v.tolist() for v in self.values], "probs": [p.tolist() for p in self.probs]}

    @classmethod
    def from_dict(cls, data) -> CDFNormalizer:
        values = tuple(np.asarray(v, dtype=np.float32) for v in data["values"])
        probs = tuple(np.asarray(p, dtype=np.float32) for p in data["probs"])
        if len(values) != len(probs) or any(v.shape != p.shape or v.ndim != 1 or not len(v)
                                            for v, p in zip(values, probs, strict=True)):
            raise ValueError("a CDF normalizer needs, per dim, equally long non-empty lists of values and probs")
        if not all(np.isfinite(v).all() and np.isfinite(p).all() for v, p in zip(values, probs, strict=True)):
            raise ValueError("a CDF normalizer's values and probs must be finite")
        return cls(values, probs)

    @property
    def dim(self) -> int:
        return len(self.values)


#: A normalizer's ``kind`` (``FutureDDConfig.obs_normalization``) -> its class.
OBS_NORMALIZERS = {"limits": LimitsNormalizer, "cdf": CDFNormalizer}


def normalizer_from_dict(data, expected: str, dim: int) -> LimitsNormalizer | CDFNormalizer:
    """A saved observation normalizer, which must be of the ``expected`` kind (the config's
    ``obs_normalization``) and cover ``dim`` dims; one without a ``kind`` is a limits normalizer, as every one
    saved before the CDF's."""
    if not isinstance(data, dict):
        raise ValueError(f"a saved normalizer is a JSON object; got {type(data).__name__}")
    kind = data.get("kind", "limits")
    if kind != expected:
        raise ValueError(f"the saved observation normalizer is {kind!r} where the config's obs_normalization is "
                         f"{expected!r}")
    normalizer = OBS_NORMALIZERS[kind].from_dict(data)
    if normalizer.dim != dim:
        raise ValueError(f"it covers {normalizer.dim} dims; the observation space has {dim}")
    return normalizer
