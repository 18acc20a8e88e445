# Sourced by ./setup.sh, ./demo.sh and ./test.sh: create (once) and activate the local virtual environment.
# Installs torch==2.13.0 only when the environment has no torch (a CPU wheel on most machines;
# a user's own torch build is never replaced), then the package with the requested extras.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${DVLO4D_VENV:-$ROOT/.venv}"
EXTRAS="${1:-synth}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[dvlo4d] creating virtual environment in $VENV" >&2
  "$PY" -m venv "$VENV"
fi
# shellcheck disable=SC1091
source "$VENV/bin/activate"
if ! python -c "import torch" >/dev/null 2>&1; then
  echo "[dvlo4d] no torch found: installing torch==2.13.0" >&2
  python -m pip install -q "torch==2.13.0"
fi
STAMP="$VENV/.dvlo4d-installed-$EXTRAS"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
  echo "[dvlo4d] installing dvlo4d[$EXTRAS] (editable)" >&2
  # compat mode puts the clone on sys.path through a .pth file: `import dvlo4d` then finds the
  # package even from a folder that holds a folder named dvlo4d (the clone itself), which the
  # default editable finder loses to a namespace package of that name
  python -m pip install -q -e "$ROOT[$EXTRAS]" --config-settings editable_mode=compat
  touch "$STAMP"
fi
cd "$ROOT"
