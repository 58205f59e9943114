"""Silences two third-party notices that a user of pomdp_envs cannot act on.

- MuJoCo's "compiler attribute 'settotalmass' is deprecated": Gymnasium's
  HalfCheetah-v5 and dm_control's cheetah use it in their own XML assets, so
  building either printed it (and wrote ``MUJOCO_LOG.TXT`` into the working
  directory) every time. Only that message is dropped, and only while a base
  env is built; any other MuJoCo warning is shown as before.
- Gymnasium-Robotics' notice about the Adroit hand tasks' rewards, printed on
  every import of ``gymnasium_robotics`` (pomdp_envs uses only its mazes).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import sys
from collections.abc import Iterator
from types import ModuleType

#: Warnings about third-party XML assets, dropped while a base env is built.
ASSET_DEPRECATIONS = ("compiler attribute 'settotalmass' is deprecated",)


class _DropAssetDeprecations(logging.Filter):
    """dm_control logs MuJoCo's warnings through absl."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(text in record.getMessage() for text in ASSET_DEPRECATIONS)


def _mujoco_handler(message: str) -> None:
    if not any(text in message for text in ASSET_DEPRECATIONS):
        print(f"WARNING: {message}", file=sys.stderr)  # as MuJoCo's default handler shows it


@contextlib.contextmanager
def quiet_asset_deprecations() -> Iterator[None]:
    """Drop ``ASSET_DEPRECATIONS`` while building a model. MuJoCo's warning handler is replaced only when
    none is installed (dm_control installs its own, which logs through absl, filtered here)."""
    import mujoco

    replaced = mujoco.get_mju_user_warning() is None
    if replaced:
        mujoco.set_mju_user_warning(_mujoco_handler)
    absl_filter, absl_logger = _DropAssetDeprecations(), logging.getLogger("absl")
    absl_logger.addFilter(absl_filter)
    try:
        yield
    finally:
        absl_logger.removeFilter(absl_filter)
        if replaced:
            mujoco.set_mju_user_warning(None)


def import_without_notice(name: str) -> ModuleType:
    """Import ``name`` and drop the Farama notification it prints to stderr at import (its package's entry in
    ``farama_notifications``); anything else it prints is passed on."""
    if name in sys.modules:
        return sys.modules[name]
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            module = importlib.import_module(name)
    finally:
        text = captured.getvalue()
        for notice in _farama_notices(name.partition(".")[0]):
            text = text.replace(notice + "\n", "")
        sys.stderr.write(text)
    return module


def _farama_notices(package: str) -> list[str]:
    try:
        from farama_notifications import notifications
    except ImportError:
        return []
    return [str(message) for message in notifications.get(package, {}).values()]
