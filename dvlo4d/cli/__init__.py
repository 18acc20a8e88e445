"""The ``dvlo4d`` command.

Every other module of this package is one sub-command exposing ``register(subparsers)``
(:mod:`dvlo4d.cli.help` is the help formatter they share); they are discovered here, so that
adding a command touches one file.
Heavy imports (torch, Lightning) happen inside each command's handler, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import pkgutil
import sys

from dvlo4d import __version__
from dvlo4d.cli.help import HelpFormatter, examples_epilog
from dvlo4d.errors import DVLO4DError, StorageError, is_path_conflict, is_storage_error
from dvlo4d.runtime.allocator import retain_freed_memory


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dvlo4d",
        description="DVLO4D deep visual-LiDAR odometry: data, training, evaluation, benchmarks.",
        formatter_class=HelpFormatter,
        epilog=examples_epilog(
            "dvlo4d synth --out data/synth --preset tiny --sequences 00-03,08-09 --frames 300",
            "dvlo4d shards --kitti-root data/synth --sequences 00-03 --out shards/synth_tiny_train --clip-len 8",
            "dvlo4d fit --config tiny                # a packaged config by name (dvlo4d config --list)",
            "dvlo4d evaluate --ckpt runs/tiny/checkpoints/last.ckpt --shards shards/synth_tiny_val --out eval_tiny",
            "dvlo4d COMMAND --help                # every command's options, defaults and examples",
        ),
    )
    parser.add_argument("--version", action="version", version=f"dvlo4d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name not in ("help", "__main__"):  # the shared formatter; python -m dvlo4d.cli
            importlib.import_module(f"{__name__}.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    retain_freed_memory()  # freed tensors reused, not page-faulted in again (dvlo4d/runtime/allocator.py)
    try:
        return int(args.func(args) or 0)
    except DVLO4DError as exc:
        print(f"dvlo4d {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_status  # 2, or a status a batch script acts on (dvlo4d/errors.py)
    except OSError as exc:
        if not (is_storage_error(exc) or is_path_conflict(exc)):
            raise
        # a read-only folder, a full disk or a quota met by any output (shards, evaluate, logs), or
        # an output path that is a file where a folder must be made: one line naming the path, not
        # a traceback; what was written before is valid
        writing = exc.errno in (errno.EROFS, errno.ENOSPC, errno.EDQUOT)  # EACCES/EPERM: a read too
        doing = (
            "write"
            if writing
            else "access"
            if not is_path_conflict(exc)
            else "open"
            if exc.errno == errno.EISDIR
            else "create"
        )
        err = StorageError(exc.filename or "(a file)", doing, exc)
        print(f"dvlo4d {args.command}: error: {err}", file=sys.stderr)
        return err.exit_status
