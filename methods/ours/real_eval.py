"""``ours`` on a real recording: CNN scores, AUC on real patches, kept count, valid frames.

For each weight file, on one segment of an imported real log (frames ``--test-frames``):

* the CNN's score distribution on the segment's ORB candidates, beside the train
  suite's (the shipped tracker's candidates of every 40th frame), and what the
  threshold's lower bound ``tau_min`` lets through;
* the held-out AUC on real patches: forward-backward survival labels (the recipe of
  imported logs, :mod:`methods.ours.labels`; no ground truth needed) of the segment,
  for the CNN, min-eig and the ORB response;
* the estimator replayed exactly (:func:`methods.ours.tune.replay`) on the segment with
  its default threshold parameters, and with each ``--tau-min``: features kept per
  frame and the fraction of frames with a valid measurement.

    python -m methods.ours.real_eval --log ~/.cache/ofbench/real/ris_flight \\
        --test-frames 0:600 --weights ours_v2 --json methods/ours/weights/real_eval.json

The segment used for any training (``bench train ours --logs LOG --log-frames A:B``)
must not overlap ``--test-frames``; the record names both.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.synth import cache_root
from methods.ours.train import (
    DEFAULT_CACHE,
    cached_tracks,
    frame_auc,
    log_source,
    min_eig_score,
    roc_auc,
)


def _quantiles(s: np.ndarray) -> dict[str, float]:
    q = np.quantile(s, [0.1, 0.5, 0.9]) if len(s) else [np.nan] * 3
    return {"q10": float(q[0]), "median": float(q[1]), "q90": float(q[2]),
            "above_0.5": float(np.mean(s > 0.5)) if len(s) else float("nan"),
            "above_0.8": float(np.mean(s > 0.8)) if len(s) else float("nan")}


def blur_probe(est, size: tuple[int, int] = (240, 320), square_px: int = 20,
               sigmas: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)) -> dict[str, Any]:
    """Scores of the deployed candidates of a synthetic checkerboard (a floor like the
    real flight's, rotated 10 deg, grey 40/220, 2 grey levels of noise) at each Gaussian
    blur: does blur alone move the CNN's scores below ``tau_min``?"""
    import cv2

    from bench.tracking import detect_orb, orb_detector

    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    a = np.deg2rad(10.0)
    u = (xx * np.cos(a) + yy * np.sin(a)) / square_px
    v = (-xx * np.sin(a) + yy * np.cos(a)) / square_px
    board = np.where((np.floor(u) + np.floor(v)) % 2 == 0, 40.0, 220.0)
    noise = np.random.default_rng(0).normal(0.0, 2.0, board.shape)
    orb, out = orb_detector(est.conf), {}
    for sg in sigmas:
        img = cv2.GaussianBlur(board, (0, 0), sg) if sg > 0 else board
        img = np.clip(img + noise, 0, 255).astype(np.uint8)
        pts = detect_orb(orb, img).points_px
        sc = est.score(img, pts)
        out[f"{sg:g}"] = {"blur_sigma_px": sg, "candidates": int(len(sc)), **_quantiles(sc)}
    return out


def synthetic_scores(est, suite_dir: Path, every: int = 40) -> dict[str, float]:
    """Score quantiles of the deployed candidates of every ``every``-th frame of the
    train suite's flights (the domain the network was trained on)."""
    from bench.logio import open_log
    from bench.tracking import detect_orb, orb_detector

    orb, sc = orb_detector(est.conf), []
    for d in sorted(p for p in Path(suite_dir).iterdir() if (p / "meta.json").is_file()):
        lg = open_log(d)
        for i in range(0, len(lg), every):
            img = lg.read_image(i)
            sc.append(est.score(img, detect_orb(orb, img).points_px))
    return _quantiles(np.concatenate(sc)) if sc else {}


def replay_segment(flight, est, lo: int, hi: int) -> tuple[list, np.ndarray]:
    """Threshold-independent records of frames ``lo..hi-1`` (:func:`tune.record_log`)."""
    from bench.tracking import detect_orb, lk_params, orb_detector, track_lk
    from methods.ours.tune import FrameRecord

    est.reset(flight.calib.camera)
    c = est.conf
    orb, lk = orb_detector(c), lk_params(c)
    out, prev = [], None
    t_ns = flight.frame_t_ns[lo:hi]
    for i in range(lo, hi):
        img = flight.read_image(i)
        if prev is None:
            out.append(None)
        else:
            pts = detect_orb(orb, prev).points_px
            s = est.score(prev, pts) if len(pts) else np.zeros(0, np.float32)
            p1, ok = track_lk(prev, img, pts, lk, fb_check=c["fb_check"],
                              fb_max_px=c["fb_max_px"])
            out.append(FrameRecord(int(t_ns[i - lo]), pts, s,
                                   p1.astype(np.float64) - pts.astype(np.float64), ok))
        prev = img
    return out, t_ns


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m methods.ours.real_eval",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--log", type=Path, required=True, help="imported real log folder")
    ap.add_argument("--test-frames", default="0:600", metavar="START:STOP")
    ap.add_argument("--train-frames", default="", metavar="START:STOP",
                    help="the segment a weight file was trained on (recorded; must not "
                         "overlap --test-frames)")
    ap.add_argument("--weights", nargs="+", default=["ours_v2"],
                    help="names in methods/ours/weights or .pt paths")
    ap.add_argument("--tau-min", type=float, nargs="*", default=[0.3, 0.2],
                    help="extra lower threshold bounds to replay")
    ap.add_argument("--labels", choices=("fb", "mocap"), default="mocap",
                    help="fb: forward-backward only (imported logs' recipe); mocap: also "
                         "the drift from the track the mocap poses predict over the floor "
                         "plane with the log's calibrated camera (gross bound, "
                         "labels.MOCAP_CUM_MAX_PX)")
    ap.add_argument("--synthetic", type=Path, default=cache_root() / "train",
                    help="train-suite folder whose score distribution is shown beside")
    ap.add_argument("--json", type=Path, help="record to write (one key per weight file)")
    a = ap.parse_args(argv)
    from bench.logio import open_log
    from methods.ours.estimator import CnnPrunedOrbEstimator, resolve_weights
    from methods.ours.labels import LabelConf, labels_of
    from methods.ours.tune import replay

    lo, hi = (int(v) for v in a.test_frames.split(":"))
    if a.train_frames:
        tlo, thi = (int(v) for v in a.train_frames.split(":"))
        if tlo < hi and lo < thi:
            raise SystemExit(f"--train-frames {a.train_frames} overlaps --test-frames "
                             f"{a.test_frames}")
    flight = open_log(a.log)
    hi = min(hi, len(flight))
    conf = replace(LabelConf())
    t0 = time.perf_counter()
    src = log_source(a.log, "log", (lo, hi), allow_eval=True)  # scored, never trained on
    if a.labels == "mocap":
        src = replace(src, flow=_Shifted(_ground(flight), lo), ref="mocap",
                      fingerprint=src.fingerprint + "|mocap")
    tr = cached_tracks(src, conf, DEFAULT_CACHE, 40)
    y, cen, _ = labels_of(tr, conf)
    keep = ~cen
    patches, y = tr.patches[keep], y[keep]
    window, response = tr.window[keep], tr.response[keep]
    print(f"{src.name}: {len(y)} labelled real candidates, survival {y.mean():.3f} "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    rec: dict[str, Any] = json.loads(a.json.read_text()) if a.json and a.json.is_file() else {}
    base = {"auc_min_eig": roc_auc(y, min_eig_score(patches)),
            "auc_orb_response": roc_auc(y, response),
            "frame_auc_min_eig": frame_auc(y, min_eig_score(patches), window)[0],
            "frame_auc_orb_response": frame_auc(y, response, window)[0]}
    for w in a.weights:
        path = resolve_weights(w)
        est = CnnPrunedOrbEstimator({"weights": str(path), "keep_candidates": False})
        est.reset(flight.calib.camera)
        s = est._scorer.score(_norm(patches))
        fa, nf = frame_auc(y, s, window)
        probe = blur_probe(est)
        syn = synthetic_scores(est, a.synthetic) if a.synthetic.is_dir() else {}
        records, t_ns = replay_segment(flight, est, lo, hi)
        allsc = np.concatenate([r.scores for r in records if r is not None])
        runs = {}
        for tmin in [est.conf["tau_min"], *a.tau_min]:
            c = {**est.conf, "tau_min": tmin, "tau0": max(est.conf["tau0"], tmin)
                 if tmin >= est.conf["tau0"] else tmin}
            ms = replay(records, t_ns, c)
            runs[f"{tmin:g}"] = {
                "tau_min": tmin, "kept_per_frame": float(np.mean([m.n_selected for m in ms[1:]])),
                "valid_fraction": float(np.mean([m.valid for m in ms[1:]])),
                "candidates_per_frame": float(np.mean([m.n_detected for m in ms[1:]]))}
        key = f"{path.stem}, {a.labels} labels"
        rec[key] = {
            "weights": path.name, "log": str(a.log), "test_frames": [lo, hi],
            "log_frames": len(flight),
            "train_frames": a.train_frames or None, "labels": a.labels,
            "candidates": int(len(y)), "survival": float(y.mean()),
            "auc_cnn": roc_auc(y, s), "frame_auc_cnn": fa, "frames": nf, **base,
            "scores_real": _quantiles(allsc), "replay": runs,
            "checkerboard_blur_probe": probe, "scores_train_suite": syn,
            "command": "python -m methods.ours.real_eval "
                       + " ".join(sys.argv[1:] if argv is None else argv)}
        r = rec[key]
        print(f"{path.name}: real AUC {r['auc_cnn']:.3f} (min-eig {base['auc_min_eig']:.3f}, "
              f"ORB {base['auc_orb_response']:.3f}), frame AUC {fa:.3f}; scores median "
              f"{r['scores_real']['median']:.3f}, >0.5 {r['scores_real']['above_0.5']:.3f}; "
              + "; ".join(f"tau_min {k}: kept {v['kept_per_frame']:.1f}/"
                          f"{v['candidates_per_frame']:.0f}, valid {v['valid_fraction']:.1%}"
                          for k, v in runs.items()), flush=True)
    if a.json:
        a.json.write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
    return 0


def _ground(flight):
    """The mocap ground-plane reprojector at the floor height ``bench calibrate`` found."""
    from methods.ours.groundtruth import GroundReprojector

    cal = (flight.meta.get("provenance") or {}).get("calibrated") or []
    z = (cal[-1].get("estimates", {}).get("floor_z_m", {}).get("value", 0.0) if cal else 0.0)
    return GroundReprojector(flight, ground_z_m=float(z))


class _Shifted:
    """A flow map of a log seen from a segment starting at frame ``lo``."""

    def __init__(self, flow, lo: int) -> None:
        self.flow, self.lo = flow, lo

    def map(self, i: int, j: int, points_px: np.ndarray) -> np.ndarray:
        return self.flow.map(i + self.lo, j + self.lo, points_px)


def _norm(patches: np.ndarray) -> np.ndarray:
    from methods.ours.patches import normalise_patches

    return normalise_patches(patches)


if __name__ == "__main__":
    sys.exit(main())
