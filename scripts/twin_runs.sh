#!/usr/bin/env bash
# The sim-to-real runs behind docs/synthetic.md's `sim-to-real` block (issue 30): the
# twin of a real log (`bench twin`), every method on both, their results (JSON, no
# frames) copied to reports/reference/<name>_real/ and <name>_twin/ (with the twin's
# twin.json: its estimates, numbers only), and the block rendered from those copies.
#
#   bash scripts/twin_runs.sh [REAL_LOG] [MAX_FRAMES]
#
# REAL_LOG: default the calibrated ris_flight import (`bench datasets generate real`);
# MAX_FRAMES: the first N frames of both logs only (default: all). The twin and the run
# folders stay outside the repo (the mosaic is made of the recording's frames).
set -euo pipefail
cd "$(dirname "$0")/.."
BENCH=${BENCH:-.venv/bin/bench}
PY=${PY:-.venv/bin/python}
REAL=${1:-$HOME/.cache/ofbench/real/ris_flight}
MAX=${2:-}
NAME=$(basename "$REAL")
WORK=${TWIN_WORK:-$HOME/.cache/ofbench/twin/$NAME}
RUNS=${TWIN_RUNS:-/tmp/ofbench-twin-runs/$NAME}
# sel_oracle needs exact flow (a real log has none): it is run on the twin only.
METHODS=${METHODS:-all}
extra=()
[ -n "$MAX" ] && extra=(--max-frames "$MAX")
"$BENCH" twin "$REAL" "$WORK"
"$BENCH" run --methods "$METHODS" --suite "$REAL" --out "$RUNS/real" --no-progress \
    --no-report "${extra[@]}" || [ $? -eq 3 ]
"$BENCH" run --methods "$METHODS" --suite "$WORK/${NAME}_twin" --out "$RUNS/twin" \
    --no-progress --no-report "${extra[@]}" || [ $? -eq 3 ]
for side in real twin; do
    dst=reports/reference/${NAME}_$side
    mkdir -p "$dst/results"
    rm -f "$dst/results/"*.json
    cp "$RUNS/$side"/results/*.json "$dst/results/"
done
cp "$WORK/twin.json" "reports/reference/${NAME}_twin/twin.json"
"$PY" scripts/sim_to_real.py --real "reports/reference/${NAME}_real" \
    --twin "reports/reference/${NAME}_twin" --doc docs/synthetic.md
