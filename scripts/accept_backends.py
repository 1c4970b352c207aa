"""The pipeline check of reduced precision: store a verdict per (net, backend, CPU class).

A reduced-precision backend (bf16, int8) of ``ours`` or ``superpoint`` is accepted when
both hold (docs/benchmarks.md, "Reduced precision"):

1. agreement with eager f32 on the probe inputs, checked at every start-up (ours: kept
   set at tau 0.5-0.8 on >= 99 % of the candidates; superpoint: >= 95 % of the top-k
   keypoints within 1 px);
2. the pipeline check, made here because it is too slow for a start-up: the method's raw
   measurement velocity RMSE (``meas_vel_rmse_mps``, mean over :data:`FLIGHTS`, first
   ``--max-frames`` frames) with the backend differs from the f32 backend's, paired by
   trial, by no more than the f32 trial spread (sample std over trials: ours' trials are
   its three training seeds), floored at the RMSE's own standard error
   ``RMSE / sqrt(2 (N - 1))`` over the N measurements (a deterministic method's trials do
   not spread).

Every available reduced-precision backend is run forced (``--set METHOD.backend=X``)
through ``bench run`` beside the f32 one; the verdicts go to ``bench/acceptance.json``
(kept for other classes), which ``auto`` reads::

    python scripts/accept_backends.py [--methods ours,superpoint] [--max-frames 120]

Run it again after retraining (a verdict names the weights it was made on).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: A fixed small set of train flights: three scenes, trajectories, speeds and lightings.
FLIGHTS = ("mat_train0_line1d_0.5mps_normal", "coins_circle_0.7mps_low",
           "camera_spiral_1.0mps_normal")
#: per method: (the net its backends serve, trials, the f32 reference backend)
METHODS = {"ours": ("ours-patch-cnn", 3, "onnx"), "superpoint": ("superpoint-det", 1, "onnx")}
REDUCED = ("openvino_bf16", "torch_bf16", "openvino_int8", "onnx_int8")
AGREE_KEY = {"ours": "kept_agreement", "superpoint": "keypoint_agreement"}


def _results(out: Path) -> list[dict]:
    from bench.results import ResultStore

    return ResultStore(out).all()


def _run(method: str, backend: str, trials: int, logs: list[Path], max_frames: int,
         out: Path, threads: int) -> list[dict]:
    """``bench run`` of one method with one forced backend; all its results (a backend
    that disagrees at start-up gives failed ones)."""
    if out.is_dir() and _results(out):  # kept from an earlier call (--runs): reused
        return _results(out)

    cmd = [sys.executable, "-m", "bench", "run", "--methods", method, "--trials", str(trials),
           "--max-frames", str(max_frames), "--set", f"{method}.backend={backend}",
           "--out", str(out), "--no-measurements", "--no-report", "--no-progress",
           "--threads", str(threads)]
    for p in logs:
        cmd += ["--suite", str(p)]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    results = _results(out)
    if res.returncode not in (0, 3) or not results:
        raise SystemExit(f"{method} / {backend}: bench run failed ({res.returncode}):\n"
                         f"{res.stderr[-2000:]}")
    return results


def _by_trial(results: list[dict]) -> dict[int, list[dict]]:
    out: dict[int, list[dict]] = {}
    for r in results:
        out.setdefault(int(r["trial"]), []).append(r)
    return out


def _rmse(rs: list[dict]) -> float:
    return sum(r["metrics"]["meas_vel_rmse_mps"] for r in rs) / len(rs)


def verdict(method: str, backend: str, f32: list[dict], red: list[dict], n_flights: int
            ) -> dict:
    """The acceptance record of ``backend`` from its results and the f32 ones. Every run
    must hold: a (weights, flight) run that the start-up agreement check refused refuses
    the backend for the method (``auto`` would switch precision between its seeds)."""
    refused = [r for r in red if r.get("status") != "ok"]
    f32 = [r for r in f32 if r.get("status") == "ok"]
    red = [r for r in red if r.get("status") == "ok"]
    a, b = _by_trial(f32), _by_trial(red)
    trials = sorted(k for k in a if k in b and len(a[k]) == len(b[k]) == n_flights)
    if not trials:
        figs = [x for r in refused for x in _figure(r.get("error", ""), AGREE_KEY[method])]
        return {"accepted": False, "reason": "no trial ran on every flight (refused at "
                f"start-up on {len(refused)} runs)", "pipeline": None,
                "agreement": {AGREE_KEY[method]: min(figs) if figs else None, "ok": False},
                "net_sha256": [], "input_shape": None}
    r32 = [_rmse(a[k]) for k in trials]
    rb = [_rmse(b[k]) for k in trials]
    delta = sum(x - y for x, y in zip(rb, r32, strict=True)) / len(trials)
    mean32 = sum(r32) / len(r32)
    spread = (math.sqrt(sum((x - mean32) ** 2 for x in r32) / (len(r32) - 1))
              if len(r32) > 1 else 0.0)
    n_meas = sum(r["metrics"]["n_meas"] for r in a[trials[0]])
    floor = mean32 / math.sqrt(2 * max(n_meas - 1, 1))
    tol = max(spread, floor)
    pipeline_ok = abs(delta) <= tol
    key = AGREE_KEY[method]
    cands = [r["method"]["identity"].get("backend_candidates", {}).get(backend, {})
             for r in red]
    agree = [c.get(key) for c in cands if c.get(key) is not None]
    agree += [x for r in refused for x in _figure(r.get("error", ""), key)]
    agree_ok = bool(agree) and all(c.get("ok") for c in cands) and not refused
    why = []
    if refused:
        why.append(f"the start-up agreement check refused it on {len(refused)} of "
                   f"{len(refused) + len(red)} (trial, flight) runs (trials "
                   f"{sorted({int(r['trial']) for r in refused})}: other weights)")
    elif not agree_ok:
        why.append(f"{key} {min(agree) if agree else 'n/a'} below the start-up threshold")
    if not pipeline_ok:
        why.append(f"raw velocity RMSE changes by {delta * 1e3:+.2f} mm/s, beyond the f32 "
                   f"trial spread {tol * 1e3:.2f} mm/s")
    ms32 = [r.get("timing", {}).get("time_median_ms") for r in f32]
    msb = [r.get("timing", {}).get("time_median_ms") for r in red]
    ident = red[0]["method"]["identity"]
    shape = ([1, 1, ident["input_height"], ident["input_width"]]
             if "input_height" in ident else None)
    return {
        "accepted": bool(agree_ok and pipeline_ok),
        "reason": "; ".join(why) or "agreement and pipeline check both hold",
        "agreement": {key: min(agree) if agree else None, "ok": agree_ok},
        "pipeline": {"metric": "meas_vel_rmse_mps (mean over flights)", "trials": trials,
                     "rmse_f32_mps": [round(x, 6) for x in r32],
                     "rmse_mps": [round(x, 6) for x in rb], "delta_mps": round(delta, 6),
                     "f32_trial_std_mps": round(spread, 6),
                     "rmse_se_floor_mps": round(floor, 6), "tolerance_mps": round(tol, 6),
                     "n_meas": int(n_meas), "ok": bool(pipeline_ok)},
        "net_sha256": sorted({r["method"]["identity"].get("net_sha256") for r in red} - {None}),
        "input_shape": shape,
        # informational: ms per frame, median over the runs, on a possibly loaded machine
        "median_ms_f32": _median([x for x in ms32 if x is not None]),
        "median_ms": _median([x for x in msb if x is not None]),
    }


def _figure(error: str, key: str) -> list[float]:
    """The agreement figure a refusal's message quotes (``'kept_agreement': 0.987``)."""
    import re

    m = re.search(rf"'{key}': ([0-9.]+)", error)
    return [float(m.group(1))] if m else []


def _median(xs: list[float]) -> float | None:
    xs = sorted(xs)
    return round(xs[len(xs) // 2], 3) if xs else None


def render(store: dict) -> str:
    """The acceptance table (Markdown) of a verdict file, every class it holds."""
    out = ["| net / backend | CPU class (CPU) | agreement | raw velocity RMSE f32 -> "
           "backend, mm/s | change | tolerance (f32 trial std; SE floor) | verdict |",
           "|---|---|---|---|---|---|---|"]
    for key, v in sorted(store.get("verdicts", {}).items()):
        net, backend, cls = key.split("/")
        p, ag = v["pipeline"] or {}, v["agreement"]
        if not p:
            out.append(f"| {net} / {backend} | {cls} ({v.get('cpu', '?')}) | n/a | n/a | n/a "
                       f"| n/a | refused: {v['reason']} |")
            continue
        fig = next((f"{k} {x:.4f}" for k, x in ag.items() if k != "ok" and x is not None),
                   "n/a")
        r32 = sum(p["rmse_f32_mps"]) / len(p["rmse_f32_mps"]) * 1e3
        rb = sum(p["rmse_mps"]) / len(p["rmse_mps"]) * 1e3
        out.append(f"| {net} / {backend} | {cls} ({v.get('cpu', '?')}) | {fig}"
                   f"{'' if ag['ok'] else ' (fails)'} | {r32:.3f} -> {rb:.3f} "
                   f"({len(p['trials'])} trial(s)) | {p['delta_mps'] * 1e3:+.3f} | "
                   f"{p['tolerance_mps'] * 1e3:.3f} ({p['f32_trial_std_mps'] * 1e3:.3f}; "
                   f"{p['rmse_se_floor_mps'] * 1e3:.3f}) | "
                   f"{'**accepted**' if v['accepted'] else 'refused: ' + v['reason']} |")
    metas = {(v.get("date_utc"), v.get("commit"), v.get("max_frames"), v.get("load_1min"))
             for v in store.get("verdicts", {}).values()}
    for date, commit, frames, load in sorted(metas, key=str):
        out.append(f"\nMeasured {date} UTC at {commit}: first {frames} frames of "
                   f"{', '.join(FLIGHTS)}; load average {load}. Speed is not part of the "
                   "verdict: it is compared interleaved in the cost table below.")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default="ours,superpoint")
    p.add_argument("--backends", default=",".join(REDUCED))
    p.add_argument("--max-frames", type=int, default=120)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="verdict file (default: "
                   "bench/acceptance.json)")
    p.add_argument("--doc", type=Path, help="write the table into this doc's 'acceptance' "
                   "block")
    p.add_argument("--render", action="store_true", help="render the verdict file; run "
                   "nothing")
    p.add_argument("--runs", type=Path, help="keep the runs in this folder (default: a "
                   "temporary one); runs already there are reused, not run again")
    a = p.parse_args(argv)
    from bench import inference as inf

    if a.render:
        table = render(json.loads((a.out or inf.ACCEPTANCE_FILE).read_text()))
        print(table)
        if a.doc:
            _write_doc(a.doc, table)
        return
    from bench.machine import cpu_model, git_commit
    from bench.suites import suite_logs

    out_file = a.out or inf.ACCEPTANCE_FILE
    logs = {x.name: x for x in suite_logs("train")}
    flights = [logs[n] for n in FLIGHTS]
    cls = inf.hardware_class()
    store = (json.loads(out_file.read_text()) if out_file.is_file()
             else {"format": inf.ACCEPTANCE_FORMAT, "verdicts": {}})
    meta = {"cpu": cpu_model(), "cpu_class": cls, "commit": git_commit() or "unknown",
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "flights": list(FLIGHTS), "max_frames": a.max_frames, "threads": a.threads,
            "load_1min": round(os.getloadavg()[0], 2),
            "runs": "reused from --runs where already there" if a.runs else "fresh"}
    with tempfile.TemporaryDirectory(prefix="ofb-accept-") as tmp:
        tmp = a.runs or tmp
        for method in a.methods.split(","):
            net, trials, ref = METHODS[method]
            f32 = _run(method, ref, trials, flights, a.max_frames, Path(tmp) / f"{method}-f32",
                       a.threads)
            for backend in a.backends.split(","):
                why = inf.unavailable_reason(backend)
                if why is not None:
                    print(f"{method} / {backend}: unavailable here ({why})")
                    continue
                red = _run(method, backend, trials, flights, a.max_frames,
                           Path(tmp) / f"{method}-{backend}", a.threads)
                v = {**verdict(method, backend, f32, red, len(flights)), "f32_backend": ref,
                     **meta}
                store["verdicts"][inf.verdict_key(net, backend, cls)] = v
                print(f"{method} / {backend} on {cls}: "
                      f"{'ACCEPTED' if v['accepted'] else 'refused'}: {v['reason']} "
                      f"(agreement {v['agreement']}, delta "
                      f"{v['pipeline']['delta_mps'] * 1e3:+.3f} mm/s vs tolerance "
                      f"{v['pipeline']['tolerance_mps'] * 1e3:.3f} mm/s)", flush=True)
                out_file.write_text(json.dumps(store, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out_file}")
    table = render(store)
    print(table)
    if a.doc:
        _write_doc(a.doc, table)


def _write_doc(doc: Path, table: str) -> None:
    from bench.report.snippet import replace_block

    replace_block(doc, "acceptance", table)
    print(f"wrote block 'acceptance' of {doc}")


if __name__ == "__main__":
    main()
