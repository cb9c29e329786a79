#!/bin/bash
#SBATCH --job-name=pl-demo-report
#SBATCH --no-requeue
#SBATCH --partition=batch
#SBATCH --account=cardio
#SBATCH --time=00:15:00
#SBATCH --mem=2G
#SBATCH --cpus-per-task=1
# `pipeline submit`: cohort report, after every array of this submission (afterany).
set -euo pipefail
module load gcc/12
module load cuda/12.2
export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
/opt/pipeline/bin/pipeline status /data/cohorts/demo/cohort.yaml --json > '/scratch/demo work/runs/20261213T120000Z-42/.report.json.tmp'
mv '/scratch/demo work/runs/20261213T120000Z-42/.report.json.tmp' '/scratch/demo work/runs/20261213T120000Z-42/report.json'
/opt/pipeline/bin/pipeline report /data/cohorts/demo/cohort.yaml --out '/scratch/demo work/runs/20261213T120000Z-42/report.html'
