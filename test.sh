#!/usr/bin/env bash
# Run the whole test suite in the project's own virtual environment (created on first use).
source "$(dirname "$0")/scripts/env.sh" "synth,dev,baselines"
exec python -m pytest "$@"
