"""Plain-text ``--help`` for every ``dvlo4d`` sub-command: one formatter, one epilog style.

Every sub-command (and every ``bench`` benchmark) is created with :func:`command_parser`, so
that its help

* keeps the line breaks of its description and of its ``examples:`` epilog,
* shows every option's default (appended as "(default: X)" unless the help already says it),
* has no reST markup: docstrings used as descriptions go through :func:`plain_text`.

``tests/test_cli_help.py`` walks every sub-command's ``--help`` and checks all of this.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterable

_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")  # :class:`Foo`, :mod:`~a.b` -> Foo, a.b


def plain_text(text: str | None) -> str:
    """``text`` (a docstring) without reST markup: roles and double/single backticks removed."""
    if not text:
        return ""
    text = _ROLE.sub(r"\1", text)
    return text.replace("``", "").replace("`", "")


def examples_epilog(*lines: str) -> str | None:
    """The ``examples:`` epilog: one command per line, indented like argparse's own sections
    (None without lines: the help test then names the command that lacks examples)."""
    if not lines:
        return None
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's and the epilog's line breaks; appends an option's default to its
    help unless the help already states it. Flags (store_true) and positional arguments have no
    default to show; a default of None must be explained by the help text itself."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            not action.option_strings
            or action.required
            or action.nargs == 0
            or action.default in (None, argparse.SUPPRESS)
            or "default" in text
        ):
            return text
        return f"{text} (default: %(default)s)"


def command_parser(
    sub: argparse._SubParsersAction, name: str, *, help: str, description: str | None, examples: Iterable[str]
) -> argparse.ArgumentParser:
    """A sub-command parser with the project's formatter, a plain-text description (a docstring
    is fine) and an ``examples:`` epilog."""
    return sub.add_parser(
        name,
        help=help,
        description=plain_text(description) or help,
        epilog=examples_epilog(*examples),
        formatter_class=HelpFormatter,
    )
