"""The observation mask: one value object used online and offline.

``ObservationMask`` holds the kept indices of a full observation. The
Gymnasium wrapper calls :meth:`ObservationMask.apply` on every observation, and
the same method masks recorded datasets of full states, so both give
byte-identical results.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pomdp_envs.layouts import ObservationLayout

#: The named masks every base task has, and what each keeps.
PRESETS: dict[str, str] = {
    "F": "full observation",
    "P": "positions and angles only",
    "V": "velocities only",
    "D2": "the root's two linear velocities removed (the paper's '2 dims removed')",
}

MASK_FORMS = (
    "a preset (" + ", ".join(PRESETS) + ")",
    "'keep:<items>'",
    "'drop:<items>'",
    "'random:<K>' (K dims dropped, chosen by mask_seed)",
)
_ITEMS_HELP = "items are indices, ranges 'a-b' or group names, comma-separated"


def _preset_indices(name: str, layout: ObservationLayout) -> tuple[int, ...]:
    everything = tuple(range(layout.size))
    if name == "F":
        return everything
    if name == "P":
        return layout.position
    if name == "V":
        return layout.velocity
    if name == "D2":
        dropped = set(layout.root_linear_velocity)
        return tuple(i for i in everything if i not in dropped)
    raise AssertionError(name)


def _parse_items(text: str, layout: ObservationLayout) -> set[int]:
    indices: set[int] = set()
    for item in filter(None, (part.strip() for part in text.split(","))):
        if item in layout.group_names:
            indices.update(layout.group(item))
            continue
        try:
            lo, dash, hi = item.partition("-")
            span = range(int(lo), int(hi if dash else lo) + 1)  # "5-" has no end: int("") refuses it
        except ValueError:
            raise ValueError(
                f"cannot read mask item {item!r}: {_ITEMS_HELP}; "
                f"groups are {list(layout.group_names)}"
            ) from None
        if not span:
            raise ValueError(f"mask range {item!r} runs backwards: write it low-high, "
                             f"'{int(hi)}-{int(lo)}'")
        bad = [i for i in span if not 0 <= i < layout.size]
        if bad:
            raise ValueError(
                f"mask index {item!r} is out of range: valid indices are 0..{layout.size - 1}"
            )
        indices.update(span)
    return indices


@dataclass(frozen=True)
class ObservationMask:
    """Which dims of a full observation of ``size`` dims the agent sees.

    ``key`` is set for dict observations: only ``obs[key]`` is masked and the
    other keys pass through unchanged. ``task`` is the base task whose layout
    the mask was resolved against (``None`` for masks built without one, and in
    checkpoints saved before it was recorded).
    """

    spec: str
    kept: tuple[int, ...]
    size: int
    key: str | None = None
    task: str | None = None

    def __post_init__(self):
        if not self.kept:
            raise ValueError(f"mask {self.spec!r} keeps no dims; keep at least one of {self.size}")
        if list(self.kept) != sorted(set(self.kept)) or not 0 <= self.kept[0] <= self.kept[-1] < self.size:
            raise ValueError(
                f"kept indices must be sorted, unique and in 0..{self.size - 1}; got {self.kept}"
            )

    @classmethod
    def resolve(cls, spec: str, layout: ObservationLayout, seed: int = 0, task: str | None = None) -> ObservationMask:
        """Resolve a mask spec (see ``MASK_FORMS``) against a base task's layout (``task``: its name)."""
        if not isinstance(spec, str):
            raise ValueError(f"mask must be a string: one of {', '.join(MASK_FORMS)}; got {spec!r}")
        kind, sep, rest = spec.partition(":")
        everything = set(range(layout.size))
        if spec in PRESETS:
            kept = set(_preset_indices(spec, layout))
        elif sep and kind == "keep":
            kept = _parse_items(rest, layout)
        elif sep and kind == "drop":
            kept = everything - _parse_items(rest, layout)
        elif sep and kind == "random":
            try:
                n_drop = int(rest)
            except ValueError:
                raise ValueError(f"'random:<K>' needs an integer K; got {spec!r}") from None
            if not 0 <= n_drop < layout.size:
                raise ValueError(
                    f"'random:<K>' needs 0 <= K < {layout.size} (the observation size); got K={n_drop}"
                )
            if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
                raise ValueError(f"mask_seed must be an int >= 0; got {seed!r}")
            dropped = np.random.default_rng(seed).choice(layout.size, size=n_drop, replace=False)
            kept = everything - {int(i) for i in dropped}
        else:
            raise ValueError(
                f"unknown mask {spec!r}; valid forms are {', '.join(MASK_FORMS)}; {_ITEMS_HELP}"
            )
        if seed != 0 and kind != "random":
            raise ValueError(f"mask_seed={seed} picks the dims of 'random:<K>' only; {spec!r} does not use it, so "
                             f"leave mask_seed at 0")
        return cls(spec=spec, kept=tuple(sorted(kept)), size=layout.size, key=layout.key, task=task)

    @property
    def dropped(self) -> tuple[int, ...]:
        kept = set(self.kept)
        return tuple(i for i in range(self.size) if i not in kept)

    def apply(self, observation: Any) -> Any:
        """Mask one full observation or a batch of them (last axis = dims).

        Dict observations (with ``key`` set) come back as a new dict whose
        ``key`` entry is masked.
        """
        if self.key is None:
            return self._select(observation)
        if not isinstance(observation, Mapping) or self.key not in observation:
            raise ValueError(f"expected a dict observation with key {self.key!r}; got {type(observation).__name__}")
        return {**observation, self.key: self._select(observation[self.key])}

    def _select(self, array: Any) -> np.ndarray:
        array = np.asarray(array)
        if array.ndim == 0 or array.shape[-1] != self.size:
            raise ValueError(
                f"expected full observations with {self.size} dims on the last axis; got shape {array.shape}"
            )
        return array[..., list(self.kept)]

    def matches(self, other: ObservationMask) -> bool:
        """Whether both masks give an agent the same observation: the same kept dims of the same full observation
        (and of the same base task, where both record one). Specs may differ: ``D2`` is ``drop:5,6`` on Hopper."""
        same_task = self.task is None or other.task is None or self.task == other.task
        return same_task and (self.kept, self.size, self.key) == (other.kept, other.size, other.key)

    def describe(self) -> str:
        """E.g. ``'D2' of Hopper (keeps 0-4,7-10 of 11 dims)``, for error messages."""
        spans: list[list[int]] = []
        for i in self.kept:
            if spans and spans[-1][1] == i - 1:
                spans[-1][1] = i
            else:
                spans.append([i, i])
        runs = [str(a) if a == b else f"{a}-{b}" for a, b in spans]
        where = f" of {self.task}" if self.task else ""
        under = f" under key {self.key!r}" if self.key else ""
        return f"{self.spec!r}{where} (keeps {','.join(runs)} of {self.size} dims{under})"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready form, for checkpoints and dataset metadata."""
        return {"spec": self.spec, "kept": list(self.kept), "size": self.size, "key": self.key, "task": self.task}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ObservationMask:
        try:
            return cls(
                spec=str(data["spec"]),
                kept=tuple(int(i) for i in data["kept"]),
                size=int(data["size"]),
                key=data.get("key"),
                task=data.get("task"),  # absent from checkpoints saved before it was recorded
            )
        except (KeyError, TypeError) as err:
            raise ValueError(f"not a mask dict (need spec, kept, size, key): {data!r}") from err
