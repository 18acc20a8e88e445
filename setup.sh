#!/usr/bin/env bash
# Install only: the virtual environment .venv/ with dvlo4d and the extras of the demo and the
# tests (synthetic world, KISS-ICP, pytest, MLflow). Afterwards `source .venv/bin/activate`
# gives the `dvlo4d` command. ./demo.sh and ./test.sh run this set-up themselves first.
source "$(dirname "$0")/scripts/env.sh" "synth,dev,baselines"
echo "[dvlo4d] ready: source .venv/bin/activate && dvlo4d --help" >&2
