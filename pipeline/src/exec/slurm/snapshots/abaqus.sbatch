#!/bin/bash
#SBATCH --job-name=pl-demo-abaqus
#SBATCH --requeue
#SBATCH --partition=batch
#SBATCH --account=cardio
#SBATCH --mem=32G
#SBATCH --cpus-per-task=8
#SBATCH --licenses=abaqus@flex:12
# `pipeline submit --with-abaqus`: one task = the Abaqus analysis of one deck (studies/<id>/deck/tavr.inp, or a variant's studies/<id>/deck/<variant>/tavr.inp).
# 1. datacheck on one core (5 licence tokens): a deck Abaqus refuses fails here, in seconds.
# 2. The analysis runs on cpus=N (the task's CPUs, 8 unless Slurm says) and checks out floor(5 * N^0.422) tokens (12 at 8).
# 3. An analysis of this deck interrupted (requeued, or its job cancelled or timed out): `recover` continues from the restart files (tavr.res, tavr.abq, ...).
# Usage: sbatch --array=0-N [--dependency=…] THIS_SCRIPT OFFSET
set -euo pipefail
module load gcc/12
module load cuda/12.2
export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
module load abaqus/2023
i=$(( ${1:?chunk offset} + SLURM_ARRAY_TASK_ID ))
read -r study variant <<< "$(sed -n "$((i + 1))p" '/scratch/demo work/runs/20261213T120000Z-42/slurm/decks.txt')"
[ -n "$study" ] || { echo "abaqus: no deck at index $i" >&2; exit 96; }
label=$study${variant:+/$variant}
deck='/scratch/demo work'/studies/"$study"/deck${variant:+/"$variant"}
dir='/scratch/demo work'/abaqus/"$study"${variant:+@"$variant"}
cpus=${SLURM_CPUS_PER_TASK:-8}
scratch=${TMPDIR:-/tmp}/abaqus-"${SLURM_JOB_ID:-$$}"
abaqus=abaqus
tools='/scratch/demo work/runs/20261213T120000Z-42/slurm/abaqus'
[ -f "$deck/tavr.inp" ] || { echo "abaqus: $label has no deck ($deck/tavr.inp)" >&2; exit 100; }
me=${SLURM_JOB_ID:-}
[ -z "${SLURM_ARRAY_JOB_ID:-}" ] || me=${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}
mkdir -p "$dir" "$scratch"
trap 'rm -rf "$scratch"' EXIT
cd "$dir"
finished() { grep -qs 'THE ANALYSIS HAS COMPLETED SUCCESSFULLY' tavr.sta; }
failed() { grep -qs 'THE ANALYSIS HAS NOT BEEN COMPLETED' tavr.sta; }
same_deck() { cmp -s "$deck/tavr.inp" tavr.inp; }
# The Slurm job that last ran Abaqus here (tavr.slurm-job) is over: this is its requeue, or
# squeue no longer lists it (cancelled, timed out, node failure).
previous_over() {
    [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ] && return 0
    local job states
    job=$(cat tavr.slurm-job 2>/dev/null) && [ -n "$job" ] || return 0
    if states=$(squeue -h -j "$job" -o %T 2>"$scratch/squeue.err"); then
        [ -z "$states" ]
    else
        grep -qs 'Invalid job id' "$scratch/squeue.err"
    fi
}
# The metrics of a finished analysis (tavr_metrics.json, which `pipeline report` plots), when
# missing or older than the results; a failed extraction leaves the analysis standing.
metrics() {
    [ -f tavr.odb ] || return 0
    [ tavr_metrics.json -nt tavr.odb ] && return 0
    "$abaqus" python "$tools/extract_odb.py" tavr.odb deck.json tavr_metrics.json ||
        echo "abaqus: $label: metrics not extracted (exit $?); see $tools/extract_odb.py" >&2
}
if same_deck && finished; then
    echo "abaqus: $label already done with this deck"
    metrics
    exit 0
fi
if ! previous_over; then
    echo "abaqus: $label: Slurm job $(cat tavr.slurm-job) still runs Abaqus in $dir (or squeue cannot tell); not touching it" >&2
    exit 97
fi
rc=0
if same_deck && [ -f tavr.res ] && [ -f tavr.abq ] && ! failed; then
    # An analysis of this deck was interrupted (requeue, kill, time limit): go on from its
    # restart files. Its Abaqus is dead, so its lock file is stale.
    if [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ]; then
        echo "abaqus: $label: requeued (restart $SLURM_RESTART_COUNT), recovering from the restart files"
    else
        echo "abaqus: $label: the analysis of Slurm job $(cat tavr.slurm-job) is over unfinished, recovering from the restart files"
    fi
    rm -f tavr.lck
    echo "$me" > tavr.slurm-job
    "$abaqus" job=tavr recover cpus="$cpus" scratch="$scratch" interactive || rc=$?
else
    # A new or changed deck, or a failed analysis: start clean (stale .lck/.odb files make
    # Abaqus refuse to run).
    find . -mindepth 1 -maxdepth 1 -exec rm -rf {} +
    cp -R "$deck"/. .
    "$abaqus" job=tavr_datacheck input=tavr.inp datacheck cpus=1 scratch="$scratch" interactive || {
        echo "abaqus: $label: datacheck failed (exit $?); see $dir/tavr_datacheck.dat" >&2
        exit 100
    }
    echo "$me" > tavr.slurm-job
    "$abaqus" job=tavr input=tavr.inp cpus="$cpus" scratch="$scratch" interactive || rc=$?
fi
if [ "$rc" -ne 0 ] || ! finished; then
    echo "abaqus: $label: the analysis did not complete (exit $rc); see $dir/tavr.sta and tavr.msg" >&2
    exit 100
fi
metrics
echo "abaqus: $label done"
