#!/usr/bin/env bash
# The package as a user installs it: build the wheel, install it (not editable) into a fresh
# virtual environment, and from a folder outside the repository run the commands a newcomer
# runs first, on tiny sizes: --help, the packaged configs by name, synth -> shards -> fit ->
# evaluate, the online API imported from a folder that holds a folder named dvlo4d, the demo's
# planning (a budget it refuses, at once, naming the budget that fits), and with
# WHEEL_DEMO_MINUTES=M the demo itself to its table (6: ~6.5 minutes; before a release). The
# suite runs the demo end to end on a short plan (tests/research/test_demo.py).
# Called by .ci/run after ./test.sh; alone: bash scripts/wheel_check.sh [WORK_DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"
WORK="${1:-$(mktemp -d "${TMPDIR:-/tmp}/dvlo4d-wheel.XXXXXX")}"
mkdir -p "$WORK"
case "$WORK" in "$ROOT"|"$ROOT"/*) echo "wheel_check: WORK_DIR must be outside the repository" >&2; exit 2;; esac
say() { echo "[wheel_check] $*" >&2; }

say "building the wheel of $ROOT"
# from a copy of the files git knows (tracked, or new and not ignored), so that the build leaves
# nothing (build/, *.egg-info) in the repository and nothing local slips into the wheel
mkdir -p "$WORK/src"
(cd "$ROOT" && git ls-files -z --cached --others --exclude-standard | xargs -0 tar -cf - --no-recursion) | tar -xf - -C "$WORK/src"
"$PY" -m pip wheel -q --no-deps -w "$WORK/dist" "$WORK/src"
WHEEL="$(ls "$WORK"/dist/dvlo4d-*.whl)"
"$PY" - "$WHEEL" <<'PYEOF'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
need = ["dvlo4d/conf/experiment/demo.yaml", "dvlo4d/conf/experiment/tiny.yaml", "dvlo4d/conf/experiment/kitti_paper.yaml",
        "dvlo4d/conf/experiment/argoverse.yaml", "dvlo4d/conf/experiment/ablation/no_tiu.yaml",
        "dvlo4d/conf/slurm/train.sbatch"]
missing = [n for n in need if n not in names]
assert not missing, f"the wheel lacks {missing}"
assert not [n for n in names if n.startswith(("tests/", "conf/"))], "the wheel ships files outside the package"
PYEOF

say "installing it into a clean virtual environment ($WORK/venv)"
"$PY" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
# the pinned torch the set-up scripts use (a CPU wheel where one lies on disk), never an unpinned one
"$VPY" -m pip install -q "torch==2.13.0"
"$VPY" -m pip install -q "$WHEEL[synth]"
export PATH="$WORK/venv/bin:$PATH" OMP_NUM_THREADS=1
unset PYTHONPATH

mkdir -p "$WORK/user"
cd "$WORK/user"
say "from $PWD: dvlo4d --help, dvlo4d config --config demo"
dvlo4d --help >/dev/null
dvlo4d config --config demo | grep -q "pose_solver: point_to_plane"
dvlo4d config --config conf/experiment/kitti_paper.yaml >/dev/null   # a clone's path, read from the package
case "$(dvlo4d config --path)" in "$WORK"/venv/*) ;; *) echo "the SLURM template is not the installed one" >&2; exit 1;; esac
if dvlo4d fit >fit_noargs.txt 2>&1; then echo "dvlo4d fit without --config succeeded?" >&2; exit 1; fi
grep -q "dvlo4d fit --config tiny" fit_noargs.txt

say "synth -> shards -> fit -> evaluate on tiny sizes"
dvlo4d synth --out data/synth --preset tiny --sequences 00-01,08 --frames 13 --seed 0 --no-progress
dvlo4d shards --kitti-root data/synth --sequences 00-01 --out shards/train --clip-len 4 --no-progress
dvlo4d shards --kitti-root data/synth --sequences 08 --out shards/val --clip-len 4 --kind sequences --no-progress
dvlo4d fit --config tiny data.train_shards=shards/train data.val_shards=shards/val data.test_shards=shards/val \
  "data.train_sequences=[00,01]" "data.val_sequences=[08]" "data.test_sequences=[08]" data.clip_len=4 \
  data.sub_clip_len=2 data.batch_size=2 data.num_workers=0 trainer.max_epochs=1 trainer.enable_progress_bar=false \
  run.name=wheel
dvlo4d evaluate --ckpt runs/wheel/checkpoints/last.ckpt --shards shards/val --out eval --no-progress | tee evaluate.txt
grep -q "| Zero motion" evaluate.txt && grep -q "| Mean velocity" evaluate.txt
test -s eval/poses/08.txt

say "the online API, from a folder that holds a folder named dvlo4d (a clone)"
mkdir -p parent/dvlo4d && cd parent
python - <<'PYEOF'
import dvlo4d
assert dvlo4d.__file__, f"'import dvlo4d' found the folder {list(dvlo4d.__path__)}, not the package"
from dvlo4d import Odometry
from dvlo4d.data.kitti import open_sequence

seq = open_sequence("../data/synth", "08")
odo = Odometry.from_checkpoint("../runs/wheel/checkpoints/last.ckpt", device="cpu")
for i in range(len(seq)):
    pose = odo.step(seq.scan(i), seq.image(i), seq.calib)
assert odo.trajectory.shape == (len(seq), 4, 4)
print("online odometry:", pose[:3, 3])
PYEOF
cd "$WORK/user"
say "the demo's plan: dvlo4d demo --minutes 2 refuses a fresh world at once"
if dvlo4d demo --out demo_plan --minutes 2 --no-progress >demo_plan.txt 2>&1; then
  echo "dvlo4d demo --minutes 2 ran on a fresh world?" >&2; exit 1
fi
grep -q "cannot fit the demo: .* use --minutes [0-9.]* or more" demo_plan.txt
test ! -e demo_plan/world   # refused before generating anything
if [ "${WHEEL_DEMO_MINUTES:-0}" != "0" ]; then
  say "the demo, as a user runs it from here: dvlo4d demo --out demo_out --minutes $WHEEL_DEMO_MINUTES"
  # the thread rule of a user's run, not the check's OMP_NUM_THREADS=1; on a busy machine the demo
  # may leave out the KISS-ICP row and the probes to keep its budget (it says so), never its table
  env -u OMP_NUM_THREADS dvlo4d demo --out demo_out --minutes "$WHEEL_DEMO_MINUTES" --no-progress | tee demo.txt
  grep -q "^| DVLO4D " demo.txt && grep -q "^| Mean velocity " demo.txt && grep -q "^mean t_rel: DVLO4D" demo.txt
fi
say "ok: the wheel works from $WORK/user"
