"""Where the tracked camera velocity comes out short: docs/backend.md's ``lk-shrink`` block.

For each log of a run, one method's stored front-end pass (``RUN/measurements``) is set
against the log's exact flow (:class:`bench.exactflow.ExactFlow`) at the *same* points:

* the planar camera velocity through the exact derotation from the tracked flows and
  from the exact flows of those points, both scaled by the true depth along the optical
  axis, as a ratio to the truth along the direction of travel (a least-squares slope
  over the frames): the exact one isolates the geometry (eq. 16-18), the tracked one
  adds the tracker;
* by the true mean flow per frame (px): the share of features whose tracked flow is
  more than 1 px off the exact one, the share of those pointing against the true
  motion, and the median ratio of the tracked to the exact mean flow along it.

::

    python scripts/lk_shrink.py reports/default --method orb_lk --json docs/data/lk_shrink.json
    python scripts/lk_shrink.py --from-json docs/data/lk_shrink.json --doc docs/backend.md
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: Bins of the true mean flow per frame, px.
BINS_PX = (0.0, 4.0, 8.0, np.inf)
#: A feature this far (px) from its exact flow counts as off.
OFF_PX = 1.0


def measure_log(result: dict[str, Any], rec: dict[str, Any]) -> dict[str, Any]:
    """The rows of one (log, method) pass (module docstring)."""
    from bench import geometry
    from bench.exactflow import ExactFlow
    from bench.logio import open_log

    log = open_log(result["log"]["path"])
    ex = ExactFlow.from_log(log)
    if ex is None:
        raise SystemExit(f"{log.name}: no truth.npz (not a generated log)")
    cam = log.calib.camera
    R_bc = np.asarray(cam.R_body_camera, dtype=float)
    v_gt, v_tr, v_ex, per_frame = [], [], [], []
    for k, m in enumerate(rec["measurements"]):
        if k == 0 or not m.valid or m.points_px is None or len(m.points_px) == 0:
            continue
        exact = ex.map(k - 1, k, m.points_px) - m.points_px
        ok = np.all(np.isfinite(exact), axis=1)
        if ok.sum() < 8:
            continue
        pts, fl, fe = m.points_px[ok], m.flow_px[ok], exact[ok]
        (Rc0, c0), (Rc1, c1) = ex._pose(k - 1), ex._pose(k)
        dt = (int(ex.frame_t_ns[k]) - int(ex.frame_t_ns[k - 1])) * 1e-9
        depth = -c1[2] / Rc1[2, 2]  # along the optical axis to the floor z = 0
        # the true rotation between the frames, as the body's (what the gyro would give)
        R_b0_b1 = R_bc @ (Rc1.T @ Rc0).T @ R_bc.T
        v_tr.append(geometry.measured_camera_velocity(
            calib=cam, dt_s=dt, h_m=depth, w_body_radps=np.zeros(3), R_b0_b1=R_b0_b1,
            disp_px=None, points_px=pts, flow_px=fl, derotation="exact")[0])
        v_ex.append(geometry.measured_camera_velocity(
            calib=cam, dt_s=dt, h_m=depth, w_body_radps=np.zeros(3), R_b0_b1=R_b0_b1,
            disp_px=None, points_px=pts, flow_px=fe, derotation="exact")[0])
        v_gt.append((Rc1.T @ (c1 - c0) / dt)[:2])
        u = fe.mean(axis=0)
        un = u / max(np.linalg.norm(u), 1e-9)
        off = np.linalg.norm(fl - fe, axis=1) > OFF_PX
        per_frame.append((np.linalg.norm(u), off.mean(),
                          float(np.mean((fl[off] @ un) < 0)) if off.any() else np.nan,
                          float(fl.mean(axis=0) @ u / (u @ u))))
    g, t, e = map(np.array, (v_gt, v_tr, v_ex))
    sp = np.linalg.norm(g, axis=1)
    u = g / np.maximum(sp, 1e-9)[:, None]
    pf = np.array(per_frame)
    bins = []
    for lo, hi in zip(BINS_PX[:-1], BINS_PX[1:], strict=True):
        sel = (pf[:, 0] >= lo) & (pf[:, 0] < hi)
        if sel.any():
            bins.append({"lo": lo, "hi": None if np.isinf(hi) else hi,
                         "frames": int(sel.sum()), "off_frac": float(pf[sel, 1].mean()),
                         "off_against_frac": float(np.nanmean(pf[sel, 2]))
                         if np.isfinite(pf[sel, 2]).any() else None,
                         "flow_ratio_median": float(np.median(pf[sel, 3]))})
    return {"log": log.name, "frames": len(g),
            "tracked_ratio": float((t * u).sum() / sp.sum()),
            "exact_ratio": float((e * u).sum() / sp.sum()), "bins": bins}


def measure(run: Path, method: str) -> dict[str, Any]:
    from bench.machine import cpu_model, git_commit
    from bench.results import ResultStore

    store = ResultStore(run)
    rows = []
    for r in sorted(store.all(), key=lambda r: r["log"]["name"]):
        if r["method"]["name"] != method or r.get("trial", 0) != 0 or r.get("status") != "ok":
            continue
        rec = store.get_measurements(r["mkey"]) if r.get("mkey") else None
        if rec is None:
            print(f"{r['log']['name']}: no stored measurements, skipped", file=sys.stderr)
            continue
        rows.append(measure_log(r, rec))
        print(f"{rows[-1]['log']}: tracked {rows[-1]['tracked_ratio']:.4f}, exact "
              f"{rows[-1]['exact_ratio']:.4f}", flush=True)
    return {"run": str(run), "method": method, "rows": rows,
            "machine": {"commit": git_commit(), "cpu": cpu_model(),
                        "date": time.strftime("%Y-%m-%d", time.gmtime())}}


def render(data: dict[str, Any]) -> str:
    m = data["machine"]
    lines = [f"Generated by `python scripts/lk_shrink.py --from-json docs/data/lk_shrink.json "
             f"--doc docs/backend.md` from `{data['run']}`'s stored `{data['method']}` pass, "
             f"measured at commit {m['commit']} ({m['date']}). Velocity ratio: the camera "
             "velocity along the direction of travel over the truth's (least-squares slope "
             "over the frames), from the tracked flows and from the exact flows of the same "
             f"points. By the true mean flow per frame: features more than {OFF_PX:g} px off "
             "their exact flow, the share of those pointing against the motion, and the "
             "median ratio of the tracked to the exact mean flow.", "",
             "| log | frames | velocity ratio, tracked | exact | true flow (px/frame) | "
             "frames | features off | of those, against the motion | mean-flow ratio |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        for i, b in enumerate(r["bins"]):
            head = (f"| {r['log']} | {r['frames']} | {r['tracked_ratio']:.4f} | "
                    f"{r['exact_ratio']:.4f} |") if i == 0 else "| | | | |"
            rng = f"{b['lo']:g}+" if b["hi"] is None else f"{b['lo']:g}-{b['hi']:g}"
            against = "-" if b["off_against_frac"] is None else f"{b['off_against_frac']:.0%}"
            lines.append(f"{head} {rng} | {b['frames']} | {b['off_frac']:.1%} | {against} | "
                         f"{b['flow_ratio_median']:.4f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="?", type=Path, help="run directory with stored measurements")
    p.add_argument("--method", default="orb_lk")
    p.add_argument("--json", type=Path, help="store the measurement here")
    p.add_argument("--from-json", type=Path, help="render a stored --json; measure nothing")
    p.add_argument("--doc", type=Path, help="write the 'lk-shrink' block of this doc")
    a = p.parse_args(argv)
    if a.from_json is None and a.run is None:
        p.error("give a run directory, or --from-json")
    from bench.report.snippet import stored_block

    stored_block("lk-shrink", render, from_json=a.from_json,
                 measure=lambda: measure(a.run, a.method), json_out=a.json, doc=a.doc)


if __name__ == "__main__":
    if str(ROOT) not in sys.path:  # `scripts.lk_shrink` for the tests' import
        sys.path.insert(0, str(ROOT))
    os.chdir(ROOT)
    main()
