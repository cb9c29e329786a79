#!/usr/bin/env bash
# Runs the main job end to end on the shipped defaults: generates a 3-study synthetic cohort and
# runs `pipeline run` on it (every stage, with the model shipped in the bundle's model/). Output: demo/work/studies/<id>/<stage>/ and demo/work/runs/latest/
# (report.html: the QC report).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release -p pipeline
bin=target/release/pipeline
[ -n "${CARGO_TARGET_DIR:-}" ] && bin="$CARGO_TARGET_DIR/release/pipeline"
out=${1:-demo}
"$bin" phantom --out "$out" --count 3 --seed 1 --template fea_templates/default-coarse
"$bin" run "$out/cohort.yaml"
"$bin" status "$out/cohort.yaml"
"$bin" report "$out/cohort.yaml"   # QC page: $out/work/runs/latest/report.html
