"""Sub-commands of ``dvlo4d``: one module each, with ``register(subparsers)``."""
