#!/usr/bin/env bash
# The wheel outside the source tree (issue 28): build it, `twine check` it, install it with
# the pinned CPU torch into a fresh venv, then run `bench datasets` and a short main job
# (`bench run --methods all` on one generated log of the built-in default suite, 30
# frames: every method, its weights read from the wheel) from a temporary folder, with
# the cache in the user cache folder (XDG_CACHE_HOME, temporary).
#
#   bash scripts/wheel_smoke.sh            # uses .venv/bin/python to build and check
set -euo pipefail
cd "$(dirname "$0")/.."
src=$(pwd)
py=${PYTHON:-$src/.venv/bin/python}
work=$(mktemp -d "${TMPDIR:-/tmp}/ofbench-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
quiet_pip() {  # pip's notes about this machine's optional local indexes are noise here
    "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
}

echo "== build (pip wheel, no dependencies)"
quiet_pip "$py" -m pip wheel --quiet --no-deps --wheel-dir "$work/dist" "$src"
wheel=$(ls "$work"/dist/ofbench-*.whl)
echo "$(basename "$wheel"): $(du -k "$wheel" | cut -f1) kB"
echo "== twine check"
"$py" -m twine check --strict "$wheel"
echo "== what the wheel holds besides code"
"$py" - "$wheel" <<'EOF'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
suites = sorted(n for n in names if n.startswith("bench/synth/suites/"))
weights = [n for n in names if "/weights/" in n]
print(f"{len(suites)} suite manifests ({', '.join(s.rsplit('/', 1)[1] for s in suites)}); "
      f"{len(weights)} weight files")
assert {"default.yaml", "train.yaml"} <= {s.rsplit("/", 1)[1] for s in suites}, suites
EOF

echo "== fresh venv: torch==2.13.0 (the CPU build) + the wheel"
python3 -m venv "$work/venv"
quiet_pip "$work/venv/bin/pip" install --quiet --upgrade pip
quiet_pip "$work/venv/bin/pip" install --quiet torch==2.13.0 "$wheel"
echo "installed in ${SECONDS} s since the start"
"$work/venv/bin/python" -c "import torch; assert torch.version.cuda is None, torch.__version__; \
print('torch', torch.__version__)"

run="$work/elsewhere"
mkdir -p "$run"
cd "$run"  # outside the source tree: nothing of the checkout is importable from here
export XDG_CACHE_HOME="$work/xdg"
unset OFBENCH_CACHE OFBENCH_SUITES
"$work/venv/bin/python" -c "import bench, sys; assert '$src' not in bench.__file__, \
bench.__file__; print('bench from', bench.__file__)"
echo "== bench --version"
"$work/venv/bin/bench" --version
echo "== bench datasets"
"$work/venv/bin/bench" datasets
echo "== bench run --methods all (one log, 30 frames)"
"$work/venv/bin/bench" run --suite default --logs line1d_0.5mps_normal --max-frames 30 \
    --methods all --warmup 2 --out "$run/run" --no-progress
test -f "$XDG_CACHE_HOME/ofbench/default/line1d_0.5mps_normal/meta.json"
"$work/venv/bin/python" -c "import pandas as pd; from bench.registry import discover; \
t = pd.read_csv('$run/run/results.csv'); n = len(discover()); \
assert len(t) == n and (t.status == 'ok').all(), t[['method', 'status', 'error']]; \
print(f'{n} methods, {n} ok results')"
echo "wheel smoke: ok in ${SECONDS} s (cache in the user cache folder $XDG_CACHE_HOME/ofbench)"
