#!/bin/bash
#SBATCH --job-name=pl-demo-abaqus
#SBATCH --requeue
#SBATCH --partition=batch
#SBATCH --account=cardio
#SBATCH --mem=32G
#SBATCH --cpus-per-task=8
#SBATCH --licenses=abaqus@flex:12
# `pipeline submit --with-abaqus`: one task = the Abaqus analysis of one study's deck (studies/<id>/deck/tavr.inp).
# 1. datacheck on one core (5 licence tokens): a deck Abaqus refuses fails here, in seconds.
# 2. The analysis runs on cpus=N (the task's CPUs, 8 unless Slurm says) and checks out floor(5 * N^0.422) tokens (12 at 8).
# 3. Requeued by Slurm mid-analysis: `recover` continues from the restart files (tavr.res, tavr.abq, ...).
# Usage: sbatch --array=0-N [--dependency=…] THIS_SCRIPT OFFSET
set -euo pipefail
module load gcc/12
module load cuda/12.2
export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
module load abaqus/2023
i=$(( ${1:?chunk offset} + SLURM_ARRAY_TASK_ID ))
study=$(sed -n "$((i + 1))p" '/scratch/demo work/runs/20261213T120000Z-42/slurm/studies.txt')
[ -n "$study" ] || { echo "abaqus: no study at index $i" >&2; exit 96; }
deck='/scratch/demo work'/studies/"$study"/deck
dir='/scratch/demo work'/abaqus/"$study"
cpus=${SLURM_CPUS_PER_TASK:-8}
scratch=${TMPDIR:-/tmp}/abaqus-"${SLURM_JOB_ID:-$$}"
abaqus=abaqus
[ -f "$deck/tavr.inp" ] || { echo "abaqus: $study has no deck ($deck/tavr.inp)" >&2; exit 100; }
mkdir -p "$dir" "$scratch"
trap 'rm -rf "$scratch"' EXIT
cd "$dir"
finished() { grep -qs 'THE ANALYSIS HAS COMPLETED SUCCESSFULLY' tavr.sta; }
failed() { grep -qs 'THE ANALYSIS HAS NOT BEEN COMPLETED' tavr.sta; }
same_deck() { cmp -s "$deck/tavr.inp" tavr.inp; }
if same_deck && finished; then
    echo "abaqus: $study already done with this deck"
    exit 0
fi
rc=0
if [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ] && same_deck && [ -f tavr.res ] && [ -f tavr.abq ] && ! failed; then
    echo "abaqus: $study: requeued (restart $SLURM_RESTART_COUNT), recovering from the restart files"
    rm -f tavr.lck
    "$abaqus" job=tavr recover cpus="$cpus" scratch="$scratch" interactive || rc=$?
else
    # A new or changed deck, or a failed analysis: start clean (stale .lck/.odb files make
    # Abaqus refuse to run).
    find . -mindepth 1 -maxdepth 1 -exec rm -rf {} +
    cp -R "$deck"/. .
    "$abaqus" job=tavr_datacheck input=tavr.inp datacheck cpus=1 scratch="$scratch" interactive || {
        echo "abaqus: $study: datacheck failed (exit $?); see $dir/tavr_datacheck.dat" >&2
        exit 100
    }
    "$abaqus" job=tavr input=tavr.inp cpus="$cpus" scratch="$scratch" interactive || rc=$?
fi
if [ "$rc" -ne 0 ] || ! finished; then
    echo "abaqus: $study: the analysis did not complete (exit $rc); see $dir/tavr.sta and tavr.msg" >&2
    exit 100
fi
echo "abaqus: $study done"
