#!/usr/bin/env bash
# The stored runs behind every measured number in the README and docs, and the command
# that regenerates those numbers from them. Resumable: a re-run reuses stored results.
#
#   bash scripts/reference_runs.sh [default] [hard] [thesis]     (default: default hard)
#
# Each suite's run goes to reports/<suite>/ (results, series, figures); its results
# (JSON, no per-frame series) are copied to reports/reference/<suite>/, which is
# committed, and the README's marked results blocks are regenerated from those copies.
set -euo pipefail
cd "$(dirname "$0")/.."
BENCH=${BENCH:-.venv/bin/bench}
SUITES=("$@")
[ ${#SUITES[@]} -eq 0 ] && SUITES=(default hard)
CONTROLS=sel_random,sel_response,sel_mineig,sel_grid,sel_oracle
# Cheap baselines run everywhere; superpoint (about 0.1 s/frame here at its half-resolution
# default) on the default and hard suites; rlof on the default suite, where `--methods all`
# is the main job.
BASELINES=orb_lk,fpc,shitomasi_lk,px4flow,dis
for suite in "${SUITES[@]}"; do
    out=reports/$suite
    if [ "$suite" = default ]; then
        "$BENCH" run --methods all --suite "$suite" --out "$out" --no-progress --no-report \
            || [ $? -eq 3 ]
    else
        # thesis: the selection question on 24 logs (10680 frames: superpoint would add
        # about 20 minutes on 2 cores); hard: 30-120 Hz.
        extra=""; [ "$suite" = hard ] && extra=",superpoint"
        "$BENCH" run --methods $BASELINES,ours,$CONTROLS$extra --suite "$suite" --out "$out" \
            --no-progress --no-report || [ $? -eq 3 ]
    fi
    # The spread the selection verdicts use: ours over its 3 training seeds (trial i runs
    # seed i), sel_random over 3 seeds (its trial); the other controls match ours' trial 0.
    "$BENCH" run --methods ours,sel_random --trials 3 --suite "$suite" --out "$out" \
        --no-progress --no-report || [ $? -eq 3 ]
    # Fusion settings or code changed since the front-ends ran? Fuse their stored
    # measurements again instead of rerunning them:
    #   bench refuse reports/$suite --out reports/$suite-fused  (then copy from there)
    mkdir -p "reports/reference/$suite/results"
    rm -f "reports/reference/$suite/results/"*.json
    cp "$out"/results/*.json "reports/reference/$suite/results/"
    "$BENCH" report "reports/reference/$suite" --quiet --out "reports/reference/$suite/report"
    "$BENCH" report "reports/reference/$suite" --snippet README.md --quiet
    "$BENCH" report "reports/reference/$suite" --snippet docs/ours.md --quiet
    # docs/superpoint.md has a default-suite block only
    if [ "$suite" = default ]; then
        "$BENCH" report "reports/reference/$suite" --snippet docs/superpoint.md --quiet
    fi
done
# Algorithm 1 on evaluation flights: tau statistics per log and the fig. 27 traces, from
# the per-frame series of every reference run present (series are not committed).
runs=()
for suite in default hard thesis; do [ -d "reports/$suite/series" ] && runs+=("reports/$suite"); done
.venv/bin/python -m methods.ours.trace "${runs[@]}" --json reports/reference/tau_trace.json \
    --figure docs/img/ours_tau_trace.png --doc docs/ours.md > /dev/null
