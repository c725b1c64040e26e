#!/usr/bin/env bash
# The transfer check on the demo (docs/src/evaluation/offline.md): the ECDF that
# scripts/demo-eval.sh exported from its dataset (demo seed 7) judges a second dataset (demo seed
# 8, run "express-1", labelled by the same simulated annotators with another seed), next to that
# dataset's own held-out k-fold replay. Run scripts/demo-eval.sh first; everything new goes under
# OUT (default ./demo-transfer).
set -euo pipefail
out=${1:-demo-transfer}
source_eval=${2:-demo-eval}
bin=${PTP_BIN:-target/release/ptp-calib}
ecdf="$source_eval/export/ecdf.json"
[ -f "$ecdf" ] || { echo "$ecdf: not found; run scripts/demo-eval.sh $source_eval first" >&2; exit 1; }
rm -rf "$out"
mkdir -p "$out"
data="$out/data"
"$bin" demo --out "$out/express-1" --episodes 40 --seed 8
"$bin" --data "$data" import "$out/express-1"
for a in ana ben; do "$bin" --data "$data" annotators add "$a" --role annotator > /dev/null; done
"$bin" demo-labels "$out/express-1" --noise 0.08,0.12 --seed 2 --out "$out/labels.csv"
"$bin" --data "$data" labels import "$out/labels.csv"
"$bin" --data "$data" replay --ecdf "$ecdf" --runs express-1 --alpha 0.5 --out "$out/transfer"
"$bin" --data "$data" replay --runs express-1 --alpha 0.5 --seed 1 --out "$out/own"
