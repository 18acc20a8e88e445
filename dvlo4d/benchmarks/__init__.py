"""Benchmarks for ``dvlo4d bench NAME``: one module (or package, as ``registration``) each, with
``NAME``, ``HELP``, ``EXAMPLES`` (command lines for the help's epilog), ``add_arguments(parser)``
and ``run(args) -> dict`` (printed as JSON). Every module or package found here is one benchmark
(:mod:`dvlo4d.cli.bench`): helpers shared by several go inside one of them, not beside them."""
