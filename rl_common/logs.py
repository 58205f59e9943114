"""SB3 loggers that a resumed run cannot truncate."""

from __future__ import annotations

from pathlib import Path

from stable_baselines3.common.logger import Logger, configure

#: what SB3's ``configure`` opens for writing, and so empties: the earlier part of a resumed run's log
TRUNCATED_LOGS = ("progress.csv", "progress.json", "log.txt")


def resumable_logger(folder: str | Path, formats: list[str], start_step: int) -> Logger:
    """SB3's ``configure(folder, formats)``, except for a run resumed at ``start_step`` > 0 whose ``folder`` holds
    an earlier log: that run logs into the first free ``folder/resumed_at_<start_step>[_<i>]``, so that the log of
    the steps before is kept. (Tensorboard's event files have unique names and would survive either way.)"""
    folder = Path(folder)
    if start_step > 0 and any((folder / name).exists() for name in TRUNCATED_LOGS):
        candidate, i = folder / f"resumed_at_{start_step}", 1
        while candidate.exists():
            i += 1
            candidate = folder / f"resumed_at_{start_step}_{i}"
        folder = candidate
    return configure(str(folder), list(formats))
