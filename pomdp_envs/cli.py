"""The help formatter of every command-line script in this repository."""

from __future__ import annotations

import argparse
import copy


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
