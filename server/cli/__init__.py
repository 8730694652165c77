"""The command line's sub-commands (``serve``, ``track``, ``takes``) and what they share."""

from __future__ import annotations

import argparse


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help unless the text already gives its default, or
    there is nothing to show (None, or an on/off switch, whose default the flag's name says)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if (d is None or isinstance(d, bool) or d is argparse.SUPPRESS or "default" in text
                or action.option_strings == [] and action.nargs in ("+", "*")):
            return text
        return f"{text} (default: %(default)s)"
