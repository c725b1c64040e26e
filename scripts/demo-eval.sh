#!/usr/bin/env bash
# The worked evaluation example on the demo dataset: a 40-episode demo run, two
# simulated annotators (`ptp-calib demo-labels`: ana inverts 8 % of her labels of the demo's
# ground truth, ben 12 %), then agreement, export, replay,
# sweep-alpha and ablate-noise. Everything goes under OUT (default ./demo-eval). The replay prints
# its metrics, planners and validity tables (docs: evaluation outputs); the sweep its metrics and
# its validity and stability against α; each OUT/<command>/report.md has them all.
set -euo pipefail
out=${1:-demo-eval}
bin=${PTP_BIN:-target/release/ptp-calib}
rm -rf "$out"
mkdir -p "$out"
data="$out/data"
"$bin" demo --out "$out/run" --episodes 40 --seed 7
"$bin" --data "$data" import "$out/run"
for a in ana ben; do "$bin" --data "$data" annotators add "$a" --role annotator > /dev/null; done
"$bin" demo-labels "$out/run" --noise 0.08,0.12 --seed 1 --out "$out/labels.csv"
"$bin" --data "$data" labels import "$out/labels.csv"
"$bin" --data "$data" agreement
"$bin" --data "$data" export --policy both --out "$out/export"
"$bin" --data "$data" replay --alpha 0.5 --seed 1 --out "$out/replay"
"$bin" --data "$data" sweep-alpha --alphas 0.05,0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9 --seed 1 --out "$out/sweep"
"$bin" --data "$data" ablate-noise --levels 0,0.05,0.1,0.2 --reps 100 --seed 1 --alpha 0.5 --out "$out/ablate"
