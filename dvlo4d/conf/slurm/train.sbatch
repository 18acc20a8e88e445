#!/bin/bash
# Multi-node DVLO4D training on SLURM with pre-emption and requeue.
#
#   sbatch conf/slurm/train.sbatch                        # kitti_solver, 2 nodes x 4 GPUs
#   sbatch --nodes=1 conf/slurm/train.sbatch conf/experiment/kitti_paper.yaml   # Table I's network as printed
#   sbatch --job-name=solver-s1 conf/slurm/train.sbatch conf/experiment/kitti_solver.yaml run.seed=1
#
# Submit from the folder that holds conf/ and shards/ (or pass absolute paths): SLURM starts the
# script there, every relative path is relative to it, and the log goes to <job name>-<job id>.out
# in it (SLURM does not create folders for --output). The run is runs/<job name> (RUN_NAME to
# override): a requeue, and a resubmit after an exit 2 or 74 with the same job name, resume it
# (run.ckpt_path=last); another --job-name starts a new run. DVLO4D_ENV (below) names the virtual
# environment to activate on every node.
#
# How pre-emption works: SLURM sends SIGUSR2 to every task 180 s before the time limit (or on
# pre-emption). dvlo4d only sets a flag in the signal handler; at the next batch boundary all
# ranks agree, save runs/<name>/checkpoints/last.ckpt together (written atomically), rank 0 runs
# `scontrol requeue $SLURM_JOB_ID`, and the job exits. The requeued job runs this same script
# with run.ckpt_path=last and continues from the exact batch (same run directory, same logs).
#
# Exit statuses of `dvlo4d fit` (docs/FAULT_TOLERANCE.md):
#   0   done, or stopped by a signal / trainer.max_time with last.ckpt saved (SIGUSR1/2 requeued above)
#   75  requeue: the shard server was unreachable for data.remote_retry_window_s, or a loader worker
#       was killed (out of memory: lower data.num_workers); last.ckpt is saved at the batch it
#       stopped at. This script requeues the job (at most MAX_REQUEUES times).
#   2   fix your config or data (corrupt shards past data.max_corrupt_fraction, bad keys): not requeued
#   73  another dvlo4d fit holds runs/<name>/.lock (a double sbatch): not requeued
#   74  checkpoints cannot be written (full disk, I/O error): free space, then resubmit; not requeued
# The run directory's lock is taken by global rank 0 only; a requeued job waits for its previous
# run's process to end, and a start whose run another live job holds exits 73 naming it.
#SBATCH --job-name=dvlo4d
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4          # must equal trainer.devices
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8            # per rank: 7 data-loader workers (data.num_workers) + the rank
#SBATCH --mem=0
#SBATCH --time=24:00:00
#SBATCH --signal=USR2@180            # to the srun tasks (no "B:"), 3 min before the limit
#SBATCH --requeue
#SBATCH --open-mode=append           # keep one log across requeues
#SBATCH --output=%x-%j.out            # in the submit folder (a logs/ folder would have to exist)
set -euo pipefail
CONFIG=${1:-conf/experiment/kitti_solver.yaml}
shift || true
# the environment dvlo4d is installed in (a virtual environment's folder; empty: the current one)
DVLO4D_ENV=${DVLO4D_ENV:-}
if [ -n "$DVLO4D_ENV" ]; then
  # shellcheck disable=SC1091
  source "$DVLO4D_ENV/bin/activate"
fi
RUN_NAME=${RUN_NAME:-$SLURM_JOB_NAME}  # runs/<name>: the same for a requeue and a resubmit
CPUS=${SLURM_CPUS_PER_TASK:-8}
export PYTHONFAULTHANDLER=1
export OMP_NUM_THREADS=$CPUS
# One rendezvous port per job (ranks find rank 0 at the first node of SLURM_NODELIST). Lightning's
# own default, 15000 + the job id's last 4 digits, repeats every 10000 ids; this one every 20000.
export MASTER_PORT=${MASTER_PORT:-$((15000 + SLURM_JOB_ID % 20000))}
# Real clusters (docs/MULTINODE.md): name the interface the nodes reach each other on
# when the default route is not it, and bound a hung collective (a dead rank) in seconds.
# export NCCL_SOCKET_IFNAME=ib0 GLOO_SOCKET_IFNAME=ib0
# export DVLO4D_DDP_TIMEOUT_S=1800
# Loader workers: the task's CPUs minus one for the rank's own process.
status=0
srun dvlo4d fit --config "$CONFIG" \
  run.name="$RUN_NAME" run.ckpt_path=last \
  trainer.strategy=ddp trainer.num_nodes="$SLURM_NNODES" trainer.devices="$SLURM_NTASKS_PER_NODE" \
  data.num_workers="$(( CPUS > 1 ? CPUS - 1 : 0 ))" "$@" || status=$?
# 75 = "requeue" (a transient failure, last.ckpt saved); a URL that never works would requeue
# forever, so stop after MAX_REQUEUES restarts (SLURM_RESTART_COUNT counts them).
MAX_REQUEUES=${MAX_REQUEUES:-20}
if [ "$status" -eq 75 ] && [ "${SLURM_RESTART_COUNT:-0}" -lt "$MAX_REQUEUES" ]; then
  echo "dvlo4d fit exited 75 (transient failure, last.ckpt saved): scontrol requeue $SLURM_JOB_ID" >&2
  scontrol requeue "$SLURM_JOB_ID"
fi
exit "$status"
