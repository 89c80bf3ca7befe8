"""``--help`` of the command lines: one formatter, so every option states its default once.

argparse's `ArgumentDefaultsHelpFormatter` appends ``(default: X)`` to every option, which
contradicts help texts that explain a default computed at run time (``--weight-decay``: "default
0.01, or the checkpoint's" then "(default: None)"). This formatter appends it only where it adds
something: not for a None default (the help says what happens), not for on/off flags, not when
the help already speaks of its default. It also drops reStructuredText's double backticks from
the description taken from a module docstring.
"""
from __future__ import annotations

import argparse
import dataclasses

__all__ = ["HelpFormatter", "field_names"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """`argparse.ArgumentDefaultsHelpFormatter` without the contradictions (see the module)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction))
        if action.default is None or action.default is argparse.SUPPRESS or flag or "default" in text.lower():
            return text
        return super()._get_help_string(action)

    def _format_text(self, text: str) -> str:
        return super()._format_text(text.replace("``", ""))

    def _expand_help(self, action: argparse.Action) -> str:
        return super()._expand_help(action).replace("``", "")


def field_names(config_class) -> str:
    """The field names of a dataclass, comma-separated (what ``--set FIELD=VALUE`` accepts)."""
    return ", ".join(field.name for field in dataclasses.fields(config_class))
