#!/usr/bin/env bash
# The main job on the built-in synthetic default, in the project's own virtual environment.
source "$(dirname "$0")/scripts/env.sh" "synth,baselines"
exec dvlo4d demo "$@"
