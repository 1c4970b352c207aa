"""Choose the adaptive-threshold parameters (tau0, N_target, alpha) on training logs.

Scores and LK tracks do not depend on the threshold (LK tracks every point on its own),
so each log is processed once with every candidate tracked, and each parameter set is
then replayed exactly (:func:`replay` gives the estimator's measurements bit for bit).
The objective is the back-end's velocity error of the camera measurement
(``meas_vel_rmse_mps``, before fusion) and of the fused state (``vel_rmse_mps``).

    python -m methods.ours.tune --suite train            # never on evaluation logs
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.errors import DatasetError
from bench.estimator import Measurement
from bench.tracking import detect_orb, lk_params, orb_detector, track_lk
from methods.ours.estimator import CnnPrunedOrbEstimator
from methods.ours.threshold import AdaptiveThreshold


@dataclass
class FrameRecord:
    """Threshold-independent work of one frame: every candidate scored and tracked."""

    t_ns: int
    points_px: np.ndarray  # (N, 2) candidates in the previous frame
    scores: np.ndarray  # (N,)
    flow_px: np.ndarray  # (N, 2) LK displacement into this frame
    ok: np.ndarray  # (N,) LK status


def record_log(flight, est: CnnPrunedOrbEstimator) -> list[FrameRecord | None]:
    """One :class:`FrameRecord` per frame (None for the first frame)."""
    est.reset(flight.calib.camera)
    c = est.conf
    orb, lk = orb_detector(c), lk_params(c)
    out: list[FrameRecord | None] = []
    prev = None
    for frame in flight.iter_frames():
        if prev is None:
            out.append(None)
        else:
            pts = detect_orb(orb, prev).points_px
            s = est.score(prev, pts)
            p1, ok = track_lk(prev, frame.image, pts, lk, fb_check=c["fb_check"],
                              fb_max_px=c["fb_max_px"])
            flow = p1.astype(np.float64) - pts.astype(np.float64)  # as tracked_measurement
            out.append(FrameRecord(frame.t_ns, pts, s, flow, ok))
        prev = frame.image
    return out


def replay(records: list[FrameRecord | None], t_ns: np.ndarray, conf) -> list[Measurement]:
    """The estimator's measurements for threshold parameters ``conf`` (a mapping)."""
    thr = AdaptiveThreshold(tau0=conf["tau0"], n_target=conf["n_target"], alpha=conf["alpha"],
                            tau_min=conf["tau_min"], tau_max=conf["tau_max"])
    out = []
    for t, r in zip(t_ns, records, strict=True):
        tau = thr.tau
        if r is None:
            out.append(Measurement.invalid(int(t)))
            continue
        keep = r.scores > tau
        n_sel = int(keep.sum())
        thr.update(n_sel)
        ok = r.ok[keep]
        n_tr = int(ok.sum())
        counts = {"n_detected": len(r.scores), "n_selected": n_sel, "diagnostics": {"tau": tau}}
        if n_sel == 0 or n_tr < conf["min_tracked"]:
            out.append(Measurement.invalid(int(t), n_tracked=n_tr, **counts))
            continue
        flow = r.flow_px[keep][ok]
        out.append(Measurement(t_ns=int(t), valid=True, disp_px=flow.mean(axis=0),
                               n_tracked=n_tr, points_px=r.points_px[keep][ok],
                               flow_px=flow, scores=r.scores[keep][ok], **counts))
    return out


def main(argv: list[str] | None = None) -> int:
    from bench.backend import run_backend
    from bench.logio import open_log
    from bench.metrics import evaluate

    p = argparse.ArgumentParser(prog="python -m methods.ours.tune", description=__doc__)
    p.add_argument("--suite", default="train")
    p.add_argument("--logs", nargs="*", default=[], help="extra training-split logs")
    p.add_argument("--n-target", type=int, nargs="+", default=[50, 100, 150, 200])
    p.add_argument("--alpha", type=float, nargs="+", default=[1e-4, 5e-4, 2e-3])
    p.add_argument("--tau0", type=float, nargs="+", default=[0.5, 0.65])
    p.add_argument("--max-logs", type=int, default=None)
    p.add_argument("--max-at-bound", type=float, default=0.2,
                   help="a setting regulates if tau sits at a bound for at most this fraction "
                        "of frames (Algorithm 1 must move tau, not pin it)")
    p.add_argument("--json", type=Path, default=None, help="write the grid's results here")
    args = p.parse_args(argv)
    paths = [Path(x) for x in args.logs]
    if args.suite != "none":
        from bench.suites import suite_logs

        paths += [Path(x) for x in suite_logs(args.suite)]
    paths = paths[:args.max_logs]
    est = CnnPrunedOrbEstimator({"keep_candidates": False})
    data = []
    for path in paths:
        flight = open_log(path)
        if str(flight.meta.get("split", "")).lower() in ("eval", "evaluation", "test"):
            raise DatasetError(f"{path}: tuning on an evaluation-split log is not allowed")
        data.append((flight, record_log(flight, est)))
        print(f"recorded {flight.name} ({len(flight)} frames)", flush=True)
    grid = list(itertools.product(args.tau0, args.n_target, args.alpha))
    rows = []
    for tau0, n_target, alpha in grid:
        conf = {**est.conf, "tau0": tau0, "n_target": n_target, "alpha": alpha}
        mv, fv, ns, at_bound, tau_sd = [], [], [], [], []
        for flight, recs in data:
            ms = replay(recs, flight.frame_t_ns, conf)
            m = evaluate(run_backend(flight, ms), flight.groundtruth)
            mv.append(m["meas_vel_rmse_mps"])
            fv.append(m["vel_rmse_mps"])
            ns.append(np.mean([x.n_selected for x in ms[1:]]))
            taus = np.array([x.diagnostics["tau"] for x in ms[2:]])
            at_bound.append(float(np.mean((taus <= conf["tau_min"] + 1e-9)
                                          | (taus >= conf["tau_max"] - 1e-9))))
            tau_sd.append(float(taus.std()))
        rows.append({"tau0": tau0, "n_target": n_target, "alpha": alpha,
                     "meas_vel_rmse_mps": float(np.mean(mv)), "vel_rmse_mps": float(np.mean(fv)),
                     "kept_mean": float(np.mean(ns)), "tau_at_bound_frac": float(np.mean(at_bound)),
                     "tau_std": float(np.mean(tau_sd))})
        r = rows[-1]
        print(f"tau0={tau0:.2f} N_target={n_target:4d} alpha={alpha:.0e}: meas vel RMSE "
              f"{r['meas_vel_rmse_mps']:.4f} m/s, fused {r['vel_rmse_mps']:.4f} m/s, mean kept "
              f"{r['kept_mean']:.0f}, tau at a bound {r['tau_at_bound_frac']:.0%} of frames, "
              f"tau sd {r['tau_std']:.3f}", flush=True)
    moving = [r for r in rows if r["tau_at_bound_frac"] <= args.max_at_bound]
    pool = moving or rows
    best = min(pool, key=lambda r: r["vel_rmse_mps"])
    print(f"best ({'among settings where tau moves' if moving else 'no setting moves tau'}; "
          f"lowest mean fused vel_rmse_mps): tau0={best['tau0']} N_target={best['n_target']} "
          f"alpha={best['alpha']}")
    if args.json:
        import json

        args.json.write_text(json.dumps({"logs": [f.name for f, _ in data], "grid": rows,
                                         "best": best, "max_at_bound": args.max_at_bound},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
