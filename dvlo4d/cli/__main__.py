"""``python -m dvlo4d.cli``: the ``dvlo4d`` command without its console script (e.g. in a job
that runs a particular interpreter)."""

import sys

from dvlo4d.cli import main

sys.exit(main())
