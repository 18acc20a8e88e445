#!/usr/bin/env bash
# The paper network's GPU figures in one JSON (dvlo4d/benchmarks/gpu_figures/), in under 8 minutes
# on one CUDA device: bench model at batch 1/2/4/8 in fp32 and bf16-mixed, bench grouping, online
# odometry ms/frame with the memory carried, and a 2-minute fit on kitti-preset shards made here.
#
#   scripts/gpu_figures.sh                                   # -> docs/paper_scale/gpu_figures.json
#   scripts/gpu_figures.sh out.json --device cuda:1          # another file, another device
#   scripts/gpu_figures.sh cpu.json --device cpu --config conf/experiment/tiny.yaml --preset tiny \
#       --batch-size 1 --fit-seconds 10 --frames 9 --sequences 2   # the CPU check (tests/research/test_gpu_figures_script.py)
#
# GPU_FIGURES_TIMEOUT (seconds, default 470) bounds the whole run; every part writes the JSON as it ends.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
if ! python3 -c "import dvlo4d, embreex" >/dev/null 2>&1; then
  if [ -f .venv/bin/activate ]; then
    # shellcheck disable=SC1091
    source .venv/bin/activate
  else
    # shellcheck disable=SC1091
    source scripts/env.sh synth
  fi
fi
OUT="${1:-docs/paper_scale/gpu_figures.json}"
[ "$#" -gt 0 ] && shift
has_device=0
for arg in "$@"; do [ "$arg" = "--device" ] && has_device=1; done
device=()
[ "$has_device" = 1 ] || device=(--device cuda)
export PYTHONUNBUFFERED=1
exec timeout --signal=TERM --kill-after=10 "${GPU_FIGURES_TIMEOUT:-470}" \
  python -c "import sys; from dvlo4d.cli import main; sys.exit(main())" bench gpu-figures --out "$OUT" "${device[@]}" "$@"
