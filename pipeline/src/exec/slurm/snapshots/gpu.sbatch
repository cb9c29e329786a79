#!/bin/bash
#SBATCH --job-name=pl-demo-gpu
#SBATCH --no-requeue
#SBATCH --partition=gpu
#SBATCH --account=cardio
#SBATCH --time=02:00:00
#SBATCH --mem=16G
#SBATCH --cpus-per-task=4
#SBATCH --gres=gpu:1
# `pipeline submit`: one task = the `gpu` stages (a, b) of K consecutive studies.
# Task i runs studies.txt lines OFFSET+i*K+1 .. OFFSET+i*K+K, each under its own lease: finished jobs are skipped
# (requeues are idempotent) and a failing study does not stop the others.
# Usage: sbatch --array=0-N [--dependency=…] THIS_SCRIPT OFFSET K
set -euo pipefail
module load gcc/12
module load cuda/12.2
export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
k=${2:-1}
exec /opt/pipeline/bin/pipeline exec-task --cohort /data/cohorts/demo/cohort.yaml --studies '/scratch/demo work/runs/20261213T120000Z-42/slurm/studies.txt' --group gpu --index "$(( ${1:?chunk offset} + SLURM_ARRAY_TASK_ID * k ))" --count "$k"
