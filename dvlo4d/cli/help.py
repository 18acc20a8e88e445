"""Plain-text ``--help`` for every ``dvlo4d`` sub-command: one formatter, one epilog style.

Every sub-command (and every ``bench`` benchmark) is created with :func:`command_parser`, so
that its help

* keeps the line breaks of its description and of its ``examples:`` epilog,
* shows every option's default (appended as "(default: X)" unless the help already says it),
* has no reST markup: docstrings used as descriptions go through :func:`plain_text`.

``tests/cli/test_cli_help.py`` walks every sub-command's ``--help`` and checks all of this.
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


def at_least(low: int):
    """An argparse ``type``: an integer >= ``low`` (argparse names the flag in its error, exit 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def resolve_device(device: str) -> str:
    """``--device auto``: ``cuda`` where torch sees a GPU, else ``cpu``; any other value as given."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def add_shared_run_flags(p: argparse.ArgumentParser) -> None:
    """The flags every training command shares, each the same as its config key (:func:`run_flag_overrides`)."""
    p.add_argument("--seed", type=int, default=None, help="run.seed (default: the config's)")
    p.add_argument(
        "--device",
        default=None,
        choices=["auto", "cpu", "gpu", "cuda"],
        help="trainer.accelerator (cuda = gpu; auto: a GPU if there is one; default: the config's)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="trainer.cpu_threads: torch threads on a CPU, 0 = the rule (default: the config's)",
    )
    p.add_argument(
        "--out", default=None, help="run.root, the folder of the run folders <out>/<run.name>/ (default: the config's)"
    )
    p.add_argument("--no-progress", action="store_true", help="trainer.enable_progress_bar=false")


def run_flag_overrides(args: argparse.Namespace) -> list[str]:
    """The ``key=value`` overrides of the shared flags that were given (after the user's own, so a flag wins)."""
    out = []
    if args.seed is not None:
        out.append(f"run.seed={args.seed}")
    if args.device is not None:
        out.append(f"trainer.accelerator={'gpu' if args.device == 'cuda' else args.device}")
    if args.threads is not None:
        out.append(f"trainer.cpu_threads={args.threads}")
    if args.out is not None:
        out.append(f"run.root={args.out}")
    if args.no_progress:
        out.append("trainer.enable_progress_bar=false")
    return out
