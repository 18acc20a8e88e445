"""Benchmarks for ``dvlo4d bench NAME``: one module each, with ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> dict`` (printed as JSON)."""
