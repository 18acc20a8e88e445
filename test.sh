#!/usr/bin/env bash
# Run the whole test suite in the project's own virtual environment (created on first use).
source "$(dirname "$0")/scripts/env.sh" "synth,dev,baselines"
# one worker per CPU (pytest-xdist), a test file per worker: the suite's wall time on a 2-core
# machine is about half of a serial run; pass -n 0 for a serial run (the last -n wins)
exec python -m pytest -n auto --dist loadfile "$@"
