"""What every command-line script of the repository shares: its help formatter, argument types and the parser of
config overrides given as text."""

from __future__ import annotations

import argparse
import copy
import json
import re
from collections.abc import Sequence
from typing import Any


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """The description as written (a module docstring with its examples), and every option's default, also for
    options without a help text; a default of None (the help says what happens then) or False (a flag) is not
    shown."""

    @staticmethod
    def _shows_default(action: argparse.Action) -> bool:
        return not (action.default is None or action.default is False or action.default is argparse.SUPPRESS)

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and action.option_strings and self._shows_default(action):
            action = copy.copy(action)
            action.help = "(default: %(default)s)"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        return super()._get_help_string(action) if self._shows_default(action) else action.help


def positive_int(text: str) -> int:
    """An argparse type: a whole number above 0 (a count of steps, episodes, ...)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number above 0, got {value}")
    return value


def parse_overrides(pairs: str | Sequence[str]) -> dict[str, Any]:
    """Config overrides from text: ``"a=1,b=obs"`` or ``["a=1", "b=obs"]`` -> ``{"a": 1, "b": "obs"}``.

    Each value is read as JSON where it parses (numbers, booleans, lists), else taken as a string; a comma splits
    pairs only where a ``key=`` follows, so ``"unet_mults=[1,2],beta=0.1"`` holds a list.
    """
    items = re.split(r",(?=\s*[A-Za-z_]\w*\s*=)", pairs) if isinstance(pairs, str) else list(pairs)
    overrides: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in items)):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"config overrides are key=value pairs; got {item!r}")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key.strip()] = value.strip()
    return overrides
