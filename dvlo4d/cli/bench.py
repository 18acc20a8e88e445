"""``dvlo4d bench NAME``: run a benchmark and print its figures as JSON."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil

from dvlo4d import benchmarks
from dvlo4d.cli.help import command_parser


def _run(args: argparse.Namespace) -> int:
    result = args.bench_run(args)
    if result:  # a DDP child of a benchmark returns nothing: rank 0 reports
        print(json.dumps(result, indent=2, sort_keys=False))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    mods = [
        importlib.import_module(f"{benchmarks.__name__}.{info.name}")
        for info in sorted(pkgutil.iter_modules(benchmarks.__path__), key=lambda m: m.name)
    ]
    p = command_parser(
        sub,
        "bench",
        help="benchmarks (JSON out)",
        description=__doc__,
        examples=[f"dvlo4d bench {mod.NAME} --help" for mod in mods]
        + ["dvlo4d bench model --config conf/experiment/tiny.yaml --threads 1"],
    )
    names = p.add_subparsers(dest="benchmark", metavar="NAME", required=True)
    for mod in mods:
        # a benchmark module gives NAME, HELP, EXAMPLES (command lines), add_arguments and run
        bp = command_parser(
            names, mod.NAME, help=mod.HELP, description=mod.__doc__ or mod.HELP, examples=getattr(mod, "EXAMPLES", ())
        )
        mod.add_arguments(bp)
        bp.set_defaults(func=_run, bench_run=mod.run)
