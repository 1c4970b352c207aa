"""ORB + pyramidal Lucas-Kanade: the classical baseline (thesis 3.7, 2.5, 2.8).

Per frame: ORB (FAST + Harris ranking over a scale pyramid) proposes corners in the
previous frame, pyramidal LK tracks them into the current one (eq. 10-14), and the mean
displacement of the tracked features is the measurement (eq. 15). No learned pruning and
no adaptive threshold: that is what makes it the baseline.

Detection runs on a frame when it arrives (its corners are tracked out of it when the
next frame comes), so each ``process`` call costs one ORB detection plus one LK call,
exactly as re-detecting the previous frame would, but the work is done when a real-time
system would do it. OpenCV builds both LK pyramids inside ``calcOpticalFlowPyrLK``:
its Python binding cannot take a pyramid from ``buildOpticalFlowPyramid``
(opencv/opencv#4777), so the previous frame's pyramid cannot be reused from Python.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image


def orb_detector(conf: Mapping[str, Any]) -> cv2.ORB:
    """OpenCV ORB from the ``n_features``, ``scale_factor``, ``n_levels``, ``fast_threshold``
    parameters (shared with the methods that use ORB candidates)."""
    return cv2.ORB_create(nfeatures=conf["n_features"], scaleFactor=conf["scale_factor"],
                          nlevels=conf["n_levels"], fastThreshold=conf["fast_threshold"])


def lk_params(conf: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of ``cv2.calcOpticalFlowPyrLK`` from the ``lk_*`` parameters."""
    return {
        "winSize": (conf["lk_window"], conf["lk_window"]),
        "maxLevel": conf["lk_levels"],
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                     conf["lk_max_iter"], conf["lk_eps"]),
        "minEigThreshold": conf["lk_min_eig"],
    }


def tracked_measurement(t_ns: int, p0: np.ndarray, p1: np.ndarray, ok: np.ndarray, *,
                        min_tracked: int, scores: np.ndarray | None = None) -> Measurement:
    """Eq. 15 from tracked features: the mean displacement and the per-feature data.

    Args:
        p0, p1: ``(N, 1, 2)`` positions in the previous / current frame.
        ok: ``(N,)`` bool, tracked successfully.
        min_tracked: fewer tracked features give an invalid measurement.
        scores: ``(N,)`` per-feature scores of the detector, if any.
    """
    n_det, n_tr = len(p0), int(ok.sum())
    if n_tr < min_tracked:
        return Measurement.invalid(t_ns, n_detected=n_det, n_selected=n_det, n_tracked=n_tr)
    pts = p0[ok, 0].astype(np.float64)
    flow = p1[ok, 0].astype(np.float64) - pts
    return Measurement(t_ns=t_ns, valid=True, disp_px=flow.mean(axis=0), n_detected=n_det,
                       n_selected=n_det, n_tracked=n_tr, points_px=pts, flow_px=flow,
                       scores=None if scores is None else scores[ok],
                       diagnostics={"flow_std_u_px": float(flow[:, 0].std()),
                                    "flow_std_v_px": float(flow[:, 1].std())})


class OrbLkEstimator(VelocityEstimator):
    """ORB corners tracked by pyramidal LK; mean pixel displacement (thesis eq. 15).

    ``disp_px`` is the mean ``(du, dv)`` of the tracked features from the previous frame
    to this one, in pixels; ``points_px`` ``(N, 2)`` are their ``(u, v)`` positions in the
    previous frame and ``flow_px`` ``(N, 2)`` their displacements, so the back-end can
    derotate each feature exactly. ``diagnostics['flow_std_u_px']`` / ``['flow_std_v_px']``
    are the spread of the feature displacements (genuine flow-field variation under
    rotation or tilt included), so no ``sigma_px`` is claimed.
    """

    name = "orb_lk"
    description = "ORB detection + pyramidal Lucas-Kanade, mean displacement (classical baseline)"
    default_conf = {
        # ORB (cv2.ORB_create)
        "n_features": 1000,  # keypoints kept per frame (best Harris score over all levels)
        "fast_threshold": 10,  # FAST intensity threshold, grey levels
        "scale_factor": 1.4,  # ORB pyramid decimation ratio (inert with n_levels=1)
        "n_levels": 1,  # ORB pyramid levels
        # pyramidal LK (cv2.calcOpticalFlowPyrLK)
        "lk_window": 21,  # search window side, px (odd)
        "lk_levels": 3,  # pyramid levels above the base (0 = single level)
        "lk_max_iter": 10,  # termination: iterations per level ...
        "lk_eps": 0.03,  # ... or update below this many px
        "lk_min_eig": 1e-4,  # reject features whose gradient matrix is this degenerate
        # aggregation
        "min_tracked": 8,  # fewer tracked features -> invalid measurement
        # options (off for the faithful baseline)
        "keep_tracks": False,  # track survivors onward, detect only to top up
        "top_up_below": 0.7,  # keep_tracks: re-detect when tracks < this x n_features
        "top_up_cell_px": 16,  # keep_tracks: no new corner in a cell holding a track
        "fb_check": False,  # forward-backward consistency check
        "fb_max_px": 0.5,  # its maximal round-trip error, px
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [
            (c["n_features"] > 0, "n_features must be > 0"),
            (c["fast_threshold"] > 0, "fast_threshold must be > 0"),
            (c["scale_factor"] > 1.0, "scale_factor must be > 1"),
            (c["n_levels"] >= 1, "n_levels must be >= 1"),
            (c["lk_window"] >= 3 and c["lk_window"] % 2 == 1, "lk_window must be odd and >= 3"),
            (c["lk_levels"] >= 0, "lk_levels must be >= 0"),
            (c["lk_max_iter"] >= 1, "lk_max_iter must be >= 1"),
            (c["lk_eps"] > 0, "lk_eps must be > 0"),
            (c["lk_min_eig"] >= 0, "lk_min_eig must be >= 0"),
            (c["min_tracked"] >= 1, "min_tracked must be >= 1"),
            (0.0 < c["top_up_below"] <= 1.0, "top_up_below must be in (0, 1]"),
            (c["top_up_cell_px"] >= 1, "top_up_cell_px must be >= 1"),
            (c["fb_max_px"] > 0, "fb_max_px must be > 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        self._orb = orb_detector(c)
        self._lk = lk_params(c)
        self._prev: np.ndarray | None = None
        self._prev_pts = np.zeros((0, 1, 2), np.float32)

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._prev = None
        self._prev_pts = np.zeros((0, 1, 2), np.float32)

    # ------------------------------------------------------------------ stages
    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """ORB keypoints of ``image`` as ``(N, 1, 2)`` float32 ``(u, v)`` (level-0 px)."""
        kps = self._orb.detect(image, mask)
        if not kps:
            return np.zeros((0, 1, 2), np.float32)
        return cv2.KeyPoint_convert(kps).reshape(-1, 1, 2)

    def track(self, prev: np.ndarray, cur: np.ndarray,
              p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LK from ``prev`` to ``cur``: ``(p1 (N, 1, 2) float32, ok (N,) bool)``."""
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **self._lk)
        ok = status.ravel().astype(bool)
        if self.conf["fb_check"] and ok.any():
            p0b, status_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **self._lk)
            fb_err = np.linalg.norm((p0b - p0)[:, 0], axis=1)
            ok &= status_b.ravel().astype(bool) & (fb_err < self.conf["fb_max_px"])
        return p1, ok

    def _top_up(self, image: np.ndarray, kept: np.ndarray) -> np.ndarray:
        """``kept`` tracks plus new corners in cells of ``image`` that hold none."""
        c = self.conf
        n_missing = c["n_features"] - len(kept)
        if len(kept) >= c["top_up_below"] * c["n_features"]:
            return kept
        h, w = image.shape
        cell = c["top_up_cell_px"]
        free = np.ones((-(-h // cell), -(-w // cell)), np.uint8)
        ij = np.floor(kept[:, 0, ::-1] / cell).astype(np.intp)  # (row, col) cell of each track
        free[ij[:, 0], ij[:, 1]] = 0
        mask = cv2.resize(free, (free.shape[1] * cell, free.shape[0] * cell),
                          interpolation=cv2.INTER_NEAREST)[:h, :w] * 255
        # ORB keeps the best-scored corners itself; asking for exactly the missing number
        # avoids a Python pass over keypoint objects.
        self._orb.setMaxFeatures(n_missing)
        try:
            new = self.detect(image, mask)
        finally:
            self._orb.setMaxFeatures(c["n_features"])
        return np.concatenate([kept, new])

    # ------------------------------------------------------------------ interface
    def process(self, frame: Frame) -> Measurement:
        """Track the previous frame's corners into ``frame``; detect corners for the next."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        image = frame.image
        check_image(image, None if self._prev is None else self._prev.shape, owner=self.name,
                    index=frame.index)
        prev, p0 = self._prev, self._prev_pts
        self._prev = image
        if prev is None or len(p0) == 0:
            self._prev_pts = self.detect(image)
            return Measurement.invalid(frame.t_ns)
        p1, ok = self.track(prev, image, p0)
        if self.conf["keep_tracks"]:
            h, w = image.shape
            inside = ((p1[:, 0, 0] >= 0) & (p1[:, 0, 0] <= w - 1)
                      & (p1[:, 0, 1] >= 0) & (p1[:, 0, 1] <= h - 1))
            self._prev_pts = self._top_up(image, p1[ok & inside])
        else:
            self._prev_pts = self.detect(image)
        return tracked_measurement(frame.t_ns, p0, p1, ok, min_tracked=self.conf["min_tracked"])
