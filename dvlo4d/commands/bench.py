"""``dvlo4d bench NAME``: run a benchmark and print its figures as JSON."""
from __future__ import annotations

import argparse
import importlib
import json
import pkgutil

from dvlo4d import benchmarks


def _run(args: argparse.Namespace) -> int:
    result = args.bench_run(args)
    if result:  # a DDP child of a benchmark returns nothing: rank 0 reports
        print(json.dumps(result, indent=2, sort_keys=False))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON out)", description=__doc__)
    names = p.add_subparsers(dest="benchmark", metavar="NAME", required=True)
    for info in sorted(pkgutil.iter_modules(benchmarks.__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"{benchmarks.__name__}.{info.name}")
        bp = names.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(bp)
        bp.set_defaults(func=_run, bench_run=mod.run)
