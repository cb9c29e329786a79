#!/usr/bin/env bash
# One benchmark run on this machine: every figure of issue 12, with its reference measured in
# the same run, as a markdown table on stdout and in a file (BENCHMARKS.md explains each row).
#
#   bash scripts/bench.sh [--quick] [--out FILE] [--keep DIR]
#
#   --quick     fewer repetitions, 64³ forward only, one Ca study, small phantom for the whole
#               study, 100 studies for the planner (a few minutes instead of ~15)
#   --out FILE  where the markdown goes (default: bench-results.md in the repo root)
#   --keep DIR  work in DIR and keep it (default: a temp dir, removed at the end)
#   --no-stage-benches  leave out the cargo benches (crop, dicom_read, forward, ca_mesh, deck):
#               only the rows measured through the pipeline binary
#
# Environment: CARGO_TARGET_DIR (default <repo>/target); TAVR_BENCH_PYTHON (an interpreter
# with torch / nibabel+scipy / meshio; default /var/tmp/venv/bin/python, then python3 — each
# Python reference is skipped with a message when its package is missing; the DICOM read bench
# tries /usr/bin/python3 first, for Debian's python3-pydicom); RAYON_NUM_THREADS;
# TAVR_BENCH_TMP (where the DICOM bench writes its series, default /var/tmp).
# The model for the whole-study row is fea_templates/default-coarse/model when it holds
# weights.bpk, else a one-step model trained here (its timings are those of a real model of the
# same size; its mesh is the barely moved template).
set -euo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
quick=0
stage_benches=1
out="$root/bench-results.md"
keep=""
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --out) out="$2"; shift ;;
    --keep) keep="$2"; shift ;;
    --no-stage-benches) stage_benches=0 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "bench.sh: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
case "$out" in /*) ;; *) out="$PWD/$out" ;; esac
cd "$root"
target="${CARGO_TARGET_DIR:-$root/target}"
export CARGO_TARGET_DIR="$target"
if [ -n "$keep" ]; then mkdir -p "$keep"; w="$(cd "$keep" && pwd)"; else w="$(mktemp -d "${TMPDIR:-/tmp}/tavr-bench.XXXXXX")"; trap 'rm -rf "$w"' EXIT; fi
rows="$w/rows.tsv"
: > "$rows"
log="$w/bench.log"
bin="$target/release/pipeline"
coarse="$root/fea_templates/default-coarse"
t_start=$(date +%s)
load_start="$(cut -d' ' -f1-3 /proc/loadavg)"

say() { echo "== $*" >&2; }
# row FIGURE OURS REFERENCE RATIO TARGET
row() { printf '@row\t%s\t%s\t%s\t%s\t%s\n' "$1" "$2" "${3:-}" "${4:-}" "${5:-}" >> "$rows"; }
# timed NAME CMD...: runs CMD (output to the log); leaves wall seconds in $wall, peak RSS MB in $rss.
timed() {
  local name="$1"; shift
  echo "--- $name: $*" >> "$log"
  /usr/bin/time -f '%e %M' -o "$w/time.txt" "$@" >> "$log" 2>&1 || { echo "bench.sh: $name failed (see $log)" >&2; tail -20 "$log" >&2; return 1; }
  wall=$(cut -d' ' -f1 "$w/time.txt"); rss=$(( $(cut -d' ' -f2 "$w/time.txt") / 1024 ))
}
verdict() { # verdict VALUE LIMIT → "met" / "NOT met"
  awk -v v="$1" -v l="$2" 'BEGIN { print (v <= l) ? "met" : "NOT met" }'
}
# bench PKG NAME [ARGS]: cargo bench, its @row lines into the table.
bench() {
  local pkg="$1" name="$2"; shift 2
  say "cargo bench -p $pkg --bench $name $*"
  cargo bench -q -p "$pkg" --bench "$name" -- "$@" > "$w/$name.out" 2>&1 || true
  cat "$w/$name.out" >> "$log"
  grep -av '^@row' "$w/$name.out" >&2 || true
  grep -a '^@row' "$w/$name.out" >> "$rows" || echo "bench.sh: $name printed no figures (see $log)" >&2
}

say "building (release)"
cargo build -q --release -p pipeline
[ "$quick" = 1 ] && export TAVR_BENCH_QUICK=1

# 1. Stage benches (each prints its own reference and ratio).
if [ "$stage_benches" = 1 ]; then
  cargo bench -q --no-run -p tavr-volume --bench crop --bench dicom_read -p tavr-infer --bench forward \
    -p tavr-calcify --bench ca_mesh -p tavr-deck --bench write_speed 2>&1 | tail -3 >&2
  bench tavr-volume crop
  TMPDIR="${TAVR_BENCH_TMP:-/var/tmp}" bench tavr-volume dicom_read   # ~315 MB series, removed after
  if [ "$quick" = 1 ]; then sizes=64; reps=1; else sizes=64,128; reps=3; fi
  TAVR_BENCH_SIZES=$sizes TAVR_BENCH_REPS=$reps bench tavr-infer forward
  bench tavr-calcify ca_mesh
  if [ "$quick" = 1 ]; then bench tavr-deck write_speed --runs 1; else bench tavr-deck write_speed --runs 3; fi
fi

# 2. A whole study, load → deck (fea_check left out), and each stage's wall time and peak RSS.
if [ -f "$coarse/model/weights.bpk" ]; then
  model="$coarse/model"; model_note="shipped model ($(cd "$coarse/model" && jq -r '"base \(.base // "?")"' config.json 2>/dev/null || echo '?'))"
else
  say "no shipped model: training a one-step model (64³, base 16) on 2 phantoms"
  "$bin" phantom --out "$w/train" --count 2 --seed 11 --template "$coarse" >> "$log" 2>&1
  "$bin" train --data "$w/train/cohort.yaml" --bundle "$coarse" --out "$w/model" --input-size 64 \
    --base-filters 16 --steps 1 --checkpoint-every 1 --validate-every 1 --max-points 2000 >> "$log" 2>&1
  model="$w/model"; model_note="one-step model, 64³, base 16"
fi
if [ "$quick" = 1 ]; then size=small; else size=full; fi
say "whole study: phantom ($size), model: $model_note"
"$bin" phantom --out "$w/study" --count 1 --seed 2000 --size "$size" --template "$coarse" --model "$model" >> "$log" 2>&1
cohort="$w/study/cohort.yaml"
sel=deck,ca_mesh,export   # everything except fea_check
timed study "$bin" run "$cohort" --only "$sel" -q
study_wall=$wall; study_rss=$rss
ct_dims=$(jq -r '[.. | objects | .dims? // empty][0] | map(tostring) | join("×")' "$w"/study/work/studies/phantom-000/load/volume.json 2>/dev/null || true)
row "whole study load→deck (phantom $size${ct_dims:+ $ct_dims}, coarse template, $model_note; no fea_check)" "$study_wall s" "" "" "≤ 60 s: $(verdict "$study_wall" 60)"
row "peak RSS of that run (orchestrator + in-thread stages + TetGen worker)" "$study_rss MB" "" "" "≤ 2048 MB: $(verdict "$study_rss" 2048)"
# Per stage: a second work dir, one `--only STAGE` run per stage in order (upstream cached), so
# each process's peak RSS is that stage's (plus the orchestrator's few MB).
sed "s#^work_dir:.*#work_dir: $w/study/work-stages#" "$cohort" > "$w/study/stages.yaml"
worst_rss=0
for st in load crop heart ca_segment ca_mesh export qc deck; do   # pipeline order (export reads ca_mesh)
  timed "stage $st" "$bin" run "$w/study/stages.yaml" --only "$st" -q
  dur=$(jq -r --arg s "$st" '[.studies[0].stages[] | select(.stage == $s) | .duration_s] | first // empty' "$w/study/work-stages/runs/latest/summary.json")
  row "stage \`$st\`: time in stage (process wall), peak RSS" "${dur:+$(printf '%.2f' "$dur") s }($wall s), $rss MB" "" "" "RSS ≤ 2048 MB: $(verdict "$rss" 2048)"
  [ "$rss" -gt "$worst_rss" ] && worst_rss=$rss
done
tet=$(jq -r '.timings.tetgen // empty' "$w"/study/work/studies/phantom-000/ca_mesh/ca_mesh.json 2>/dev/null || true)
[ -n "$tet" ] && row "TetGen inside that study's ca_mesh" "$(printf '%.2f' "$tet") s" "" "" ""

# 3. Planner and cached re-run: N studies on one CT (load + crop, crop 32³ at 2 mm so that
# making the store is quick), all done; then the re-run that finds everything cached.
python3 scripts/tiny_ct.py "$w/tiny.nii.gz"
if [ "$quick" = 1 ]; then counts="100"; else counts="100 1000"; fi
for n in $counts; do
  c="$w/planner-$n.yaml"
  { echo "cohort: planner-$n"; echo "work_dir: $w/planner-$n"
    echo "stages: { crop: { size: 32, spacing_mm: 2.0, contrast: { required: false } } }"; echo "studies:"
    for i in $(seq 1 "$n"); do echo "  - { id: s$i, ct: $w/tiny.nii.gz, roi_centre: [0.0, 0.0, 0.0] }"; done; } > "$c"
  say "planner: $n studies"
  timed "populate $n" "$bin" run "$c" -q; first=$wall
  timed "status $n" "$bin" status "$c"; status_wall=$wall
  timed "cached re-run $n" "$bin" run "$c" -q; rerun=$wall; rerun_rss=$rss
  ran=$(jq -r '.jobs.ran' "$w/planner-$n/runs/latest/summary.json")
  if [ "$n" = 100 ]; then lim=2; else lim=10; fi
  row "cached re-run, $n studies × (load, crop) ($ran jobs ran; first run $first s)" "$rerun s, $rerun_rss MB" "" "" "≤ $lim s: $(verdict "$rerun" "$lim")"
  row "planner only (\`pipeline status\`), $n studies" "$status_wall s" "" "" ""
  # The same studies with template and model: 9 stages per study planned, 7 not built yet.
  { echo "model: $model"; echo "template: $coarse"; cat "$c"; } > "$w/planner-$n-model.yaml"
  timed "status $n model" "$bin" status "$w/planner-$n-model.yaml"
  row "planner only, $n studies × 9 stages (with model and template)" "$wall s" "" "" ""
done

# 4. The table.
cpu="$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
mem="$(awk '/MemTotal/ { printf "%.0f GiB", $2 / 1048576 }' /proc/meminfo)"
rev="$(git -C "$root" rev-parse --short HEAD 2>/dev/null || echo '?')$(git -C "$root" diff --quiet 2>/dev/null || echo '+dirty')"
{
  echo "### Bench run $(date -u +%Y-%m-%dT%H:%MZ)$([ "$quick" = 1 ] && echo ' (--quick)')"
  echo
  echo "Machine: $(nproc) cores ($cpu), $mem; rayon threads ${RAYON_NUM_THREADS:-$(nproc)}; commit $rev;"
  echo "load average at start $load_start, at end $(cut -d' ' -f1-3 /proc/loadavg); whole run $(( $(date +%s) - t_start )) s."
  echo "Command: \`bash scripts/bench.sh$([ "$quick" = 1 ] && echo ' --quick')\`"
  echo
  echo "| figure | ours | reference (same run) | ratio | target |"
  echo "|---|---|---|---|---|"
  sed 's/|/\\|/g' "$rows" | awk -F'\t' '{ printf "| %s | %s | %s | %s | %s |\n", $2, $3, $4, $5, $6 }'
} > "$out"
cat "$out"
echo >&2; echo "table written to $out; log $log" >&2
