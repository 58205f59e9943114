"""Reference scores for normalization: one source of truth.

D4RL's constants (d4rl/infos.py, the same for v0, v1 and v2): the return of a
random policy and of D4RL's expert. normalized = 100 * (return - min) / (max - min).
"""

from __future__ import annotations

D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}


def reference_scores(task: str) -> tuple[float, float]:
    try:
        return D4RL_REF_SCORES[task]
    except KeyError:
        raise ValueError(f"no D4RL reference scores for {task!r}; known: {sorted(D4RL_REF_SCORES)}") from None


def normalized_score(task: str, episode_return: float) -> float:
    """D4RL-normalized score, x100."""
    low, high = reference_scores(task)
    return 100.0 * (episode_return - low) / (high - low)
