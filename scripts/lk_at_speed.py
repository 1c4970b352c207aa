"""Why the LK methods lose the velocity at speed: is it LK's start, or the images?

On the hard suite's lab flights (1.0 / 1.5 m/s at 30 / 60 / 120 Hz) every frame pair is
tracked with the shared tracker's ORB candidates and LK three ways:

* ``plain``: as every LK method runs it (no initial flow);
* ``rotation``: LK started at the flow the frames' true relative rotation predicts (an
  ideal gyro: ``K R K^-1``), the usual gyro-aided start of VIO front-ends;
* ``exact``: LK started at the exact flow (an oracle start; the best any prediction can do).

Frame pairs are spread evenly over each flight.

For each it reports the error of eq. 15's mean flow against the exact mean flow (px),
and the share of tracked features ending more than 2 px from their exact position. Each
log's true mean flow per frame and its motion-blur length (flow x exposure x rate) say
what the images hold. The exact flow is the generator's (``bench.exactflow``)::

    python scripts/lk_at_speed.py --json docs/data/lk_at_speed.json --doc docs/lk_at_speed.md
    python scripts/lk_at_speed.py --from-json docs/data/lk_at_speed.json --doc docs/lk_at_speed.md
    # the same on the default suite's slow flights (block lk-at-speed-default)
    python scripts/lk_at_speed.py --suite default --match "" --block lk-at-speed-default \
        --json docs/data/lk_at_speed_default.json --doc docs/lk_at_speed.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS = ("plain", "rotation", "exact")
OFF_PX = 2.0


def measure_log(path: Path, n_pairs: int) -> dict:
    from bench.errors import BenchError
    from bench.exactflow import ExactFlow
    from bench.geometry import infinite_homography
    from bench.logio import open_log
    from bench.tracking import TRACKER_DEFAULTS, detect_orb, lk_params, orb_detector, track_lk

    log = open_log(path)
    ex = ExactFlow.from_log(log)
    if ex is None:
        raise BenchError(f"{path}: no exact flow (a generated log is needed)")
    orb, lk = orb_detector(TRACKER_DEFAULTS), lk_params(TRACKER_DEFAULTS)
    out = {v: {"err": [], "off": []} for v in VARIANTS}
    true_mag = []
    # pairs spread evenly over the whole flight (its fast and its slow parts)
    for i in np.unique(np.linspace(0, len(log) - 2, n_pairs).astype(int)):
        img_a, img_b = log.read_image(int(i)), log.read_image(int(i) + 1)
        P = detect_orb(orb, img_a).points_px.astype(np.float64)
        true = ex.map(i, i + 1, P)
        R = ex.R_world_camera[i + 1].T @ ex.R_world_camera[i]  # camera i -> i + 1
        q = np.c_[P, np.ones(len(P))] @ infinite_homography(ex.K, R).T
        starts = {"plain": None, "rotation": q[:, :2] / q[:, 2:],
                  "exact": np.where(np.isfinite(true), true, P)}
        for v, s in starts.items():
            p1, ok = track_lk(img_a, img_b, P, lk, init_px=s)  # the deployed LK
            ok &= np.isfinite(true).all(axis=1)
            if ok.sum() < TRACKER_DEFAULTS["min_tracked"]:
                continue
            f, ft = p1[ok] - P[ok], true[ok] - P[ok]
            out[v]["err"].append(float(np.linalg.norm(f.mean(0) - ft.mean(0))))
            out[v]["off"].append(float((np.linalg.norm(f - ft, axis=1) > OFF_PX).mean()))
        ok = np.isfinite(true).all(axis=1)
        true_mag.append(float(np.linalg.norm((true[ok] - P[ok]).mean(0))))
    rate = float(log.meta["rates_hz"]["camera"])
    exp_s = float(log.meta.get("camera_exposure", {}).get("exposure_ms_median", np.nan)) * 1e-3
    flow = float(np.mean(true_mag))
    row = {"log": log.name, "speed_mps": log.meta.get("speed_mps"), "camera_hz": rate,
           "pairs": len(true_mag), "flow_px": flow, "exposure_ms": exp_s * 1e3,
           "blur_px": flow * rate * exp_s}
    for v in VARIANTS:
        row[f"{v}_err_px"] = float(np.mean(out[v]["err"])) if out[v]["err"] else None
        row[f"{v}_err_median_px"] = float(np.median(out[v]["err"])) if out[v]["err"] else None
        row[f"{v}_off"] = float(np.mean(out[v]["off"])) if out[v]["off"] else None
    return row


def render(data: dict) -> str:
    lines = [f"Measured {data['date']} at {data['commit']} by `python scripts/lk_at_speed.py "
             f"{data.get('args', '--json docs/data/lk_at_speed.json')} --doc "
             f"docs/lk_at_speed.md` on the {data['suite']} suite, "
             f"{data['n_pairs']} frame pairs spread over each log (the shared tracker's ORB "
             "candidates and LK 21x21, 3 levels).", "",
             "| log | true flow (px/frame) | blur (px) | eq. 15 error: plain | rotation start "
             "| exact start | > 2 px off: plain | rotation | exact |",
             "|---|---|---|---|---|---|---|---|---|"]
    def err(r: dict, v: str) -> str:
        x = r[f"{v}_err_px"]
        return "n/a" if x is None else f"{x:.2f} ({r[f'{v}_err_median_px']:.2f})"

    def off(r: dict, v: str) -> str:
        x = r[f"{v}_off"]
        return "n/a" if x is None else f"{x:.0%}"

    for r in data["rows"]:
        lines.append(f"| {r['log']} | {r['flow_px']:.1f} | {r['blur_px']:.1f} | "
                     + " | ".join(err(r, v) for v in VARIANTS) + " | "
                     + " | ".join(off(r, v) for v in VARIANTS) + " |")
    lines += ["", "Error cells: mean (median) over frame pairs of |mean LK flow - mean exact "
              "flow| in px (eq. 15's error; 1 px/frame is 0.057 m/s at 1 m, 30 Hz). Blur: the "
              "true flow per frame x camera rate x the log's median exposure."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="hard")
    ap.add_argument("--match", default="lab_", help="logs whose name contains this")
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--from-json", type=Path, default=None)
    ap.add_argument("--doc", type=Path, default=None)
    ap.add_argument("--block", default="lk-at-speed", help="the doc's block to write")
    args = ap.parse_args(argv)
    if args.from_json:
        data = json.loads(args.from_json.read_text())
    else:
        from bench.machine import git_commit
        from bench.suites import suite_logs

        paths = [p for p in suite_logs(args.suite, generate=False, progress=False)
                 if args.match in Path(p).name]
        rows = [measure_log(Path(p), args.pairs) for p in paths]
        rows.sort(key=lambda r: (r["speed_mps"] or 0, r["camera_hz"]))
        data = {"date": time.strftime("%Y-%m-%d", time.gmtime()), "commit": git_commit(),
                "suite": args.suite, "n_pairs": args.pairs, "rows": rows,
                "args": " ".join(a for a in (
                    f"--suite {args.suite}" if args.suite != "hard" else "",
                    f'--match "{args.match}"' if args.match != "lab_" else "",
                    f"--block {args.block}" if args.block != "lk-at-speed" else "",
                    f"--json {args.json}" if args.json else "") if a)}
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(data, indent=1) + "\n")
    text = render(data)
    if args.doc:
        from bench.report.snippet import replace_block

        replace_block(args.doc, args.block, text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
