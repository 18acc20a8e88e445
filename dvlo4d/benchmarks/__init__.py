"""Benchmarks for ``dvlo4d bench NAME``: one module each, with ``NAME``, ``HELP``,
``EXAMPLES`` (command lines for the help's epilog), ``add_arguments(parser)`` and
``run(args) -> dict`` (printed as JSON)."""
