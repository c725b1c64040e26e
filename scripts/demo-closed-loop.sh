#!/usr/bin/env bash
# The closed loop of Prune-Then-Plan end to end on the demo, on one machine (the guide's
# worked example, docs/src/evaluation/closed-loop.md):
#
#   1. the demo agent explores with 3D-Mem's rule, the VLM's favourite (--planner vlm);
#   2. two simulated annotators label that run from the demo's ground truth (demo-labels: ana
#      inverts 8 % of her labels, ben 12 %), imported into a fresh data folder;
#   3. export builds the ECDF of the bad pool (policy both: bad when both said so);
#   4. the same houses and questions are explored again with Prune-Then-Plan on that ECDF at
#      α = 0.5 (--planner ptp), and with the closest frontier (--planner closest);
#   5. compare-runs reads the three run folders, the VLM run as the baseline.
#
# Everything goes under OUT (default ./demo-closed-loop); OUT/compare/report.md has the table
# and OUT/compare/coverage.svg the coverage plot. Same binary, same files: every step is seeded.
set -euo pipefail
out=${1:-demo-closed-loop}
bin=${PTP_CALIB:-target/release/ptp-calib}
episodes=40
seed=7
alpha=0.5
rm -rf "$out"
mkdir -p "$out"
data="$out/data"
"$bin" demo --planner vlm --episodes "$episodes" --seed "$seed" --out "$out/runs/vlm"
for a in ana ben; do "$bin" --data "$data" annotators add "$a" --role annotator > /dev/null; done
"$bin" demo-labels "$out/runs/vlm" --noise 0.08,0.12 --seed 1 --out "$out/labels.csv"
"$bin" --data "$data" import "$out/runs/vlm"
"$bin" --data "$data" labels import "$out/labels.csv"
"$bin" --data "$data" export --policy both --out "$out/export"
"$bin" demo --planner ptp --ecdf "$out/export/ecdf.json" --alpha "$alpha" --episodes "$episodes" --seed "$seed" --out "$out/runs/ptp"
"$bin" demo --planner closest --episodes "$episodes" --seed "$seed" --out "$out/runs/closest"
"$bin" compare-runs "$out/runs/vlm" "$out/runs/ptp" "$out/runs/closest" --seed 1 --out "$out/compare"
