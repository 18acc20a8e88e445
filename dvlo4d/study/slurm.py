"""``dvlo4d study --emit-slurm FILE``: the study as a SLURM array job, one task per (row, seed).

Task ``i`` trains ``ROWS[i]`` with ``SEEDS[i]`` (the study's own order: seed by seed, ``full``
first) by running ``dvlo4d study`` for that one (row, seed) on the base config's own shards
(``--data config``), one GPU per task as the paper (batch 8 on one GPU). All tasks append to the
same ``<out>/results.json`` (under a file lock), so ``<out>`` must be on a shared file system
with working ``flock``. A pre-empted task (SIGUSR2 180 s before its time limit) saves
``last.ckpt`` and requeues itself; with a ``--steps`` budget the requeued task goes on from that
checkpoint. When every task has finished, ``dvlo4d study --report --out OUT`` (or the dependent
job printed in the script's header) writes the table and the plot.
"""

from __future__ import annotations

import shlex
from pathlib import Path

from dvlo4d.study.runner import Budget, StudySpec

TEMPLATE = """#!/bin/bash
# dvlo4d study as a SLURM array job, written by `dvlo4d study --emit-slurm`: {n} tasks, one per
# (row, seed) of rows {rows} x seeds {seeds}, {budget} each, on {config}.
#
#   jobid=$(sbatch --parsable {script})
#   sbatch --dependency=afterany:$jobid --wrap "dvlo4d study --report --out {out_q}"
#
# Every task appends its record to {out}/results.json (a file lock: put --out on a shared file
# system with flock); a finished (row, seed) is never trained again, so resubmitting the script
# trains only what is missing.
#SBATCH --job-name={job_name}
#SBATCH --array=0-{last}{throttle}
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node={gpus}
#SBATCH --cpus-per-task={cpus}
#SBATCH --mem=0
#SBATCH --time={time}
#SBATCH --signal=USR2@180
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=logs/%x-%A_%a.out
set -euo pipefail
ROWS=({row_list})
SEEDS=({seed_list})
TASK=${{SLURM_ARRAY_TASK_ID:?not an array task: submit this script with sbatch}}
if [ "$TASK" -ge "${{#ROWS[@]}}" ]; then
  echo "array task $TASK: this study has ${{#ROWS[@]}} tasks" >&2
  exit 2
fi
CPUS=${{SLURM_CPUS_PER_TASK:-{cpus}}}
export PYTHONFAULTHANDLER=1
export OMP_NUM_THREADS=$CPUS
export MASTER_PORT=${{MASTER_PORT:-$((15000 + ${{SLURM_JOB_ID:-0}} % 20000))}}
srun dvlo4d study --config {config_q} --data config --rows "${{ROWS[$TASK]}}" --seed "${{SEEDS[$TASK]}}" \\
  {budget_args} --out {out_q} --no-progress \\
  data.num_workers="$(( CPUS > 1 ? CPUS - 1 : 0 ))"{overrides}
"""


def sbatch_text(
    spec: StudySpec,
    script: str | Path,
    *,
    time: str = "48:00:00",
    cpus: int = 8,
    gpus: int = 1,
    parallel: int = 0,
    job_name: str = "dvlo4d-study",
) -> str:
    """The array job of ``spec`` (``parallel`` > 0: at most that many tasks at once)."""
    runs = spec.runs()
    budget: Budget = spec.budget
    budget_args = f"--minutes {budget.minutes:g}" if budget.minutes is not None else f"--steps {budget.steps}"
    return TEMPLATE.format(
        n=len(runs),
        rows=",".join(r.name for r in spec.rows),
        seeds=",".join(map(str, spec.seeds)),
        budget=budget.label(),
        config=spec.config,
        config_q=shlex.quote(spec.config),
        script=script,
        out=spec.out,
        out_q=shlex.quote(str(spec.out)),
        job_name=job_name,
        last=len(runs) - 1,
        throttle=f"%{parallel}" if parallel > 0 else "",
        gpus=gpus,
        cpus=cpus,
        time=time,
        row_list=" ".join(r.name for r, _ in runs),
        seed_list=" ".join(str(s) for _, s in runs),
        budget_args=budget_args,
        overrides="".join(f" {shlex.quote(o)}" for o in spec.overrides),
    )


def write_sbatch(spec: StudySpec, path: str | Path, **kwargs) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(sbatch_text(spec, path, **kwargs))
    path.chmod(0o755)
    return path
