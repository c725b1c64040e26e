#!/usr/bin/env bash
# Regenerates the pictures of the docs (docs/src/images/, or the folder given) from the demo, so
# they show what the code draws today:
#
#   step-1440x900.png, step-1280x720.png, step-390x844.png   the annotator's step page
#   adjudicate-1440x900.png                                   the adjudication page
#   agreement-1440x900.png, calibration-1440x900.png          the researcher's pages
#   sweep-alpha.svg                                           scripts/demo-eval.sh's tuning plot
#   closed-loop-coverage.svg                                  scripts/demo-closed-loop.sh's plot
#
# The browser pages come from the dataset `serve --demo` prepares (12 episodes, seed 7), labelled
# by the two simulated annotators of `demo-labels` (ana and ben) and exported once; the step
# pages are those of a third annotator, dana, who has labelled nothing yet (the server asks
# for three annotators per step, so she still has every step to do). Headless Chromium is
# driven over WebDriver by scripts/screenshots.py (python3, standard library only) at device
# pixel ratio 1; the server and chromedriver listen on free loopback ports and are stopped at
# the end. Needs the release binary (cargo build --release; PTP_CALIB names another), chromium
# and chromedriver (CHROMIUM and CHROMEDRIVER name others). Takes a minute or two.
set -euo pipefail
cd "$(dirname "$0")/.."
images=${1:-docs/src/images}
bin=${PTP_CALIB:-target/release/ptp-calib}
chromium=${CHROMIUM:-$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)}
chromedriver=${CHROMEDRIVER:-$(command -v chromedriver || true)}
[[ -x $bin ]] || { echo "no ptp-calib at $bin: run cargo build --release, or set PTP_CALIB" >&2; exit 1; }
[[ -n $chromium && -n $chromedriver ]] || { echo "needs chromium and chromedriver on PATH (or CHROMIUM, CHROMEDRIVER)" >&2; exit 1; }
mkdir -p "$images"

work=$(mktemp -d)
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2> /dev/null || true; done
  wait 2> /dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# The demo dataset, labelled and exported.
data="$work/data"
"$bin" demo --out "$work/demo-run" --episodes 12 --seed 7
"$bin" --data "$data" import "$work/demo-run"
: > "$work/tokens"
for who in ana:annotator ben:annotator dana:annotator cleo:adjudicator admin:admin; do
  token=$("$bin" --data "$data" annotators add "${who%%:*}" --role "${who#*:}" --json | python3 -c 'import json, sys; print(json.load(sys.stdin)["token"])')
  case ${who%%:*} in
    dana) echo "annotator $token" >> "$work/tokens" ;;
    cleo) echo "adjudicator $token" >> "$work/tokens" ;;
    admin) echo "admin $token" >> "$work/tokens" ;;
  esac
done
"$bin" demo-labels "$work/demo-run" --noise 0.08,0.12 --seed 1 --out "$work/labels.csv"
"$bin" --data "$data" labels import "$work/labels.csv"
"$bin" --data "$data" export --policy both --out "$work/exports/demo-v1"

# The server and the browser: once asking three annotators per step, so that dana has every step
# to do, then as a campaign runs, two per step, for the researcher's pages (their counts and
# queues follow the server's setting).
dport=$(free_port)
"$chromedriver" --port="$dport" > "$work/chromedriver.log" 2>&1 &
pids+=($!)
shoot() { # PAGES PER_STEP
  local port server
  port=$(free_port)
  PTP_LOG=warn "$bin" --data "$data" serve --addr "127.0.0.1:$port" --per-step "$2" --exports "$work/exports" > "$work/serve.log" 2>&1 &
  server=$!
  for _ in $(seq 100); do
    curl -fs -o /dev/null "http://127.0.0.1:$port/login" && break
    sleep 0.1
  done
  curl -fs -o /dev/null "http://127.0.0.1:$port/login" || { cat "$work/serve.log" >&2; exit 1; }
  python3 scripts/screenshots.py --pages "$1" --driver "http://127.0.0.1:$dport" --chromium "$chromium" \
    --base "http://127.0.0.1:$port" --tokens "$work/tokens" --profiles "$work/profiles" --out "$images"
  kill "$server"
  wait "$server" || true
}
shoot step 3
shoot review 2

# The plots, from the worked examples of the evaluation pages.
PTP_BIN=$bin scripts/demo-eval.sh "$work/eval" > /dev/null
cp "$work/eval/sweep/sweep.svg" "$images/sweep-alpha.svg"
PTP_CALIB=$bin scripts/demo-closed-loop.sh "$work/loop" > /dev/null
cp "$work/loop/compare/coverage.svg" "$images/closed-loop-coverage.svg"
echo "wrote $images/sweep-alpha.svg and $images/closed-loop-coverage.svg"
