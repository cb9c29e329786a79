#!/bin/bash
# The sbatch calls of this submission, in order (written by `pipeline submit`). Clients need SLURM_CONF if the cluster has no /etc/slurm.
set -euo pipefail
gpu_0=$(sbatch --parsable --array=0-1000%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append '/scratch/demo work/runs/20261213T120000Z-42/slurm/gpu.sbatch' 0 1)
echo "gpu_0 ${gpu_0}"
gpu_1=$(sbatch --parsable --array=0-498%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append '/scratch/demo work/runs/20261213T120000Z-42/slurm/gpu.sbatch' 1001 1)
echo "gpu_1 ${gpu_1}"
cpu_0=$(sbatch --parsable --array=0-1000%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append --dependency=aftercorr:$gpu_0 --kill-on-invalid-dep=yes '/scratch/demo work/runs/20261213T120000Z-42/slurm/cpu.sbatch' 0 1)
echo "cpu_0 ${cpu_0}"
cpu_1=$(sbatch --parsable --array=0-498%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append --dependency=aftercorr:$gpu_1 --kill-on-invalid-dep=yes '/scratch/demo work/runs/20261213T120000Z-42/slurm/cpu.sbatch' 1001 1)
echo "cpu_1 ${cpu_1}"
abaqus_0=$(sbatch --parsable --array=0-1000%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append --dependency=afterany:$cpu_0 --kill-on-invalid-dep=yes '/scratch/demo work/runs/20261213T120000Z-42/slurm/abaqus.sbatch' 0)
echo "abaqus_0 ${abaqus_0}"
abaqus_1=$(sbatch --parsable --array=0-498%50 '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%A_%a.log' --open-mode=append --dependency=afterany:$cpu_1 --kill-on-invalid-dep=yes '/scratch/demo work/runs/20261213T120000Z-42/slurm/abaqus.sbatch' 1001)
echo "abaqus_1 ${abaqus_1}"
report=$(sbatch --parsable '--output=/scratch/demo work/runs/20261213T120000Z-42/slurm/%x-%j.log' --open-mode=append --dependency=afterany:$gpu_0:$gpu_1:$cpu_0:$cpu_1:$abaqus_0:$abaqus_1 --kill-on-invalid-dep=yes '/scratch/demo work/runs/20261213T120000Z-42/slurm/report.sbatch')
echo "report ${report}"
