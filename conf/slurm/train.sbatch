#!/bin/bash
# Multi-node DVLO4D training on SLURM with pre-emption and requeue.
#
#   sbatch conf/slurm/train.sbatch                        # paper config, 2 nodes x 4 GPUs
#   sbatch --nodes=1 conf/slurm/train.sbatch conf/experiment/ablation/no_tiu.yaml
#
# How pre-emption works: SLURM sends SIGUSR2 to every task 180 s before the time limit (or on
# pre-emption). dvlo4d only sets a flag in the signal handler; at the next batch boundary all
# ranks agree, save runs/<name>/checkpoints/last.ckpt together (written atomically), rank 0 runs
# `scontrol requeue $SLURM_JOB_ID`, and the job exits. The requeued job runs this same script
# with run.ckpt_path=last and continues from the exact batch (same run directory, same logs).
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
#SBATCH --output=logs/%x-%j.out
set -euo pipefail
CONFIG=${1:-conf/experiment/kitti_paper.yaml}
shift || true
CPUS=${SLURM_CPUS_PER_TASK:-8}
export PYTHONFAULTHANDLER=1
export OMP_NUM_THREADS=$CPUS
# One rendezvous port per job (ranks find rank 0 at the first node of SLURM_NODELIST). Lightning's
# own default, 15000 + the job id's last 4 digits, repeats every 10000 ids; this one every 20000.
export MASTER_PORT=${MASTER_PORT:-$((15000 + SLURM_JOB_ID % 20000))}
# Real clusters (README "Multi-node and SLURM"): name the interface the nodes reach each other on
# when the default route is not it, and bound a hung collective (a dead rank) in seconds.
# export NCCL_SOCKET_IFNAME=ib0 GLOO_SOCKET_IFNAME=ib0
# export DVLO4D_DDP_TIMEOUT_S=1800
# Loader workers: the task's CPUs minus one for the rank's own process.
srun dvlo4d fit --config "$CONFIG" \
  run.name="${SLURM_JOB_NAME}-${SLURM_JOB_ID}" run.ckpt_path=last \
  trainer.strategy=ddp trainer.num_nodes="$SLURM_NNODES" trainer.devices="$SLURM_NTASKS_PER_NODE" \
  data.num_workers="$(( CPUS > 1 ? CPUS - 1 : 0 ))" "$@"
