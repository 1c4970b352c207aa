#!/usr/bin/env bash
# Every docs/data/fusion_*.json that docs/backend.md's fusion-* blocks render from, fused
# again from stored front-end measurements with this back-end (no front-end runs), then
# the blocks re-rendered. The measurements come from
#   python scripts/fusion_calibrate.py measure --suite SUITE --methods orb_lk,fpc,ours \
#       --out DIR --conf ours.weights=methods/ours/weights/ours_v2.pt
#
#   bash scripts/fusion_stores.sh DIR [train] [default] [real]   (default: train default)
#
# "v02" and "v03" are those versions' filters (no adaptive scale, fpc without its
# covariance); every other store is the defaults with the one setting its block names.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DIR=${1:?measurement folder (the --out of measure)}
shift
SUITES=("$@")
[ ${#SUITES[@]} -eq 0 ] && SUITES=(train default)
FUSE="$PY scripts/fusion_calibrate.py fuse"
NOFPC=(--fpc-k 0 --fpc-floor 0 --fpc-yaw-k 0)
V03=(--set cam_floor_px=0.3 --set cam_default_px=0.6 --set cam_feature_corr=0
     --set cam_time_corr=0 --set cam_outlier_pull=false --set cam_derotation_bias=false
     --set cam_median_gap=false --set cam_bias_frac=0 --set cam_adapt=false)
for suite in "${SUITES[@]}"; do
    m="$DIR/$suite"
    if [ "$suite" = train ]; then
        $FUSE "$m" --store train --diag > /dev/null
        $FUSE "$m" --store train_noadapt --set cam_adapt=false --diag > /dev/null
        $FUSE "$m" --store train_nobias --set cam_bias_frac=0 --diag > /dev/null
        $FUSE "$m" --store train_norecover --set gating_recover_n=1000 --diag > /dev/null
        $FUSE "$m" --store train_fpc --methods fpc --diag > /dev/null
        $FUSE "$m" --store train_fpc_nocov --methods fpc "${NOFPC[@]}" --diag > /dev/null
        $FUSE "$m" --store train_fpc_noyaw --methods fpc --fpc-yaw-k 0 --diag > /dev/null
        $FUSE "$m" --store train_v03 "${V03[@]}" "${NOFPC[@]}" --diag > /dev/null
        # the same measurements with the in-flight IMU, under its stated spec and under
        # the datasheet's white noise
        $FUSE "$m" --store train_inflight --imu-profile in_flight --diag > /dev/null
        $FUSE "$m" --store train_inflight_dsspec --imu-profile in_flight \
            --set gyro_noise_density=1.6968e-4 --set accel_noise_density=2.0e-3 \
            --diag > /dev/null
    elif [ "$suite" = real ]; then
        # DIR/ris_flight: `python scripts/fusion_calibrate.py from-run RUN --out DIR` of
        # `bench run --suite real --methods $REAL --out RUN`; v0.4's filter, the floor the
        # log states, and the defaults
        REAL=orb_lk,fpc,px4flow,shitomasi_lk,dis,rlof,superpoint,ours,sel_random,sel_grid
        REAL=$REAL,sel_mineig,sel_response
        m="$DIR/ris_flight"
        $FUSE "$m" --methods $REAL --store real --diag > /dev/null
        $FUSE "$m" --methods $REAL --store real_noadapt --set cam_adapt=false --diag > /dev/null
        $FUSE "$m" --methods $REAL --store real_v04 --set cam_adapt=false --set ground_z_m=0 \
            --diag > /dev/null
    else
        $FUSE "$m" --store "$suite" --diag > /dev/null
        $FUSE "$m" --store "${suite}_noadapt" --set cam_adapt=false --diag > /dev/null
        $FUSE "$m" --store "${suite}_nobias" --set cam_bias_frac=0 --diag > /dev/null
        $FUSE "$m" --store "${suite}_v02" --set cam_noise=fixed --set gating=false \
            --set cam_time=instant --set cam_adapt=false "${NOFPC[@]}" --diag > /dev/null
        $FUSE "$m" --store "${suite}_v03" "${V03[@]}" "${NOFPC[@]}" --diag > /dev/null
    fi
done
$PY scripts/fusion_calibrate.py render --doc docs/backend.md
