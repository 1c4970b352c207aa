"""ORB + pyramidal LK: re-detect in every frame, track into the next, mean displacement."""

from __future__ import annotations

import cv2
import numpy as np

from bench.estimator import Frame, Measurement, VelocityEstimator


class OrbLkEstimator(VelocityEstimator):
    name = "orb_lk"
    description = "ORB detection + pyramidal Lucas-Kanade, mean displacement (classical baseline)"
    default_conf = {
        "n_features": 500,
        "fast_threshold": 20,
        "scale_factor": 1.2,
        "n_levels": 8,
        "lk_window": 21,
        "lk_levels": 3,
        "lk_max_iter": 30,
        "lk_eps": 0.01,
        "min_tracked": 8,
    }

    def reset(self, calib) -> None:
        super().reset(calib)
        c = self.conf
        self._orb = cv2.ORB_create(nfeatures=c["n_features"], scaleFactor=c["scale_factor"],
                                   nlevels=c["n_levels"], fastThreshold=c["fast_threshold"])
        self._lk = {
            "winSize": (c["lk_window"], c["lk_window"]),
            "maxLevel": c["lk_levels"],
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                         c["lk_max_iter"], c["lk_eps"]),
        }
        self._prev: np.ndarray | None = None

    def process(self, frame: Frame) -> Measurement:
        prev, self._prev = self._prev, frame.image
        if prev is None:
            return Measurement.invalid(frame.t_ns)
        kps = self._orb.detect(prev, None)
        n_det = len(kps)
        if n_det == 0:
            return Measurement.invalid(frame.t_ns)
        p0 = cv2.KeyPoint_convert(kps).reshape(-1, 1, 2)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, frame.image, p0, None, **self._lk)
        ok = status.ravel() == 1
        pts, flow = p0[ok, 0], (p1 - p0)[ok, 0]
        n_tr = int(ok.sum())
        if n_tr < self.conf["min_tracked"]:
            return Measurement.invalid(frame.t_ns, n_detected=n_det, n_selected=n_det,
                                       n_tracked=n_tr)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=flow.mean(axis=0),
                           n_detected=n_det, n_selected=n_det, n_tracked=n_tr,
                           points_px=pts, flow_px=flow)
