"""Shi-Tomasi corners with minimum-distance spacing, tracked by the shared pyramidal LK.

The detector of VINS-Mono's feature tracker and of PX4's VIO front-ends: the strongest
minimum-eigenvalue corners (Shi and Tomasi, "Good features to track", CVPR 1994), at
least ``min_distance`` px apart, via ``cv2.goodFeaturesToTrack``. Everything after the
detector is the core's shared tracker (:mod:`bench.tracking`): LK with the shared
settings by reference, the mean displacement (eq. 15) and per-feature data for exact
derotation. ``n_features`` is the corner budget (``maxCorners``), its own value. Unlike
VINS-Mono, corners are detected afresh in every frame (the shared tracker's rule), so
the comparison with ``orb_lk`` is the detector alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import ParameterError
from bench.estimator import VelocityEstimator
from bench.tracking import (
    ORB_KEYS,
    TRACKER_DEFAULTS,
    Candidates,
    CandidateTracker,
    Detector,
    TrackingEstimator,
    check_tracker_conf,
)


def detect_shitomasi(image: np.ndarray, conf: Mapping[str, Any]) -> Candidates:
    """Shi-Tomasi corners of a ``(H, W)`` uint8 image, strongest first (level-0 px)."""
    pts = cv2.goodFeaturesToTrack(image, conf["n_features"], conf["quality_level"],
                                  conf["min_distance"], blockSize=conf["block_size"])
    if pts is None:
        return Candidates.empty()
    return Candidates(pts.reshape(-1, 2), None)


class ShiTomasiLkEstimator(TrackingEstimator, VelocityEstimator):
    """Shi-Tomasi corners tracked by the shared pyramidal LK; mean displacement (eq. 15).

    Outputs as ``orb_lk``: ``disp_px`` the mean ``(du, dv)`` px from the previous frame,
    ``points_px`` / ``flow_px`` ``(N, 2)`` per tracked feature (previous-frame positions
    and displacements) for exact derotation, ``flow_std_*_px`` in ``diagnostics``.
    """

    name = "shitomasi_lk"
    description = "Shi-Tomasi corners (min-distance spacing) + the shared pyramidal LK"
    default_conf = {
        # the shared tracker's LK and aggregation by reference; ORB's keys left out
        **{k: v for k, v in TRACKER_DEFAULTS.items() if k not in ORB_KEYS},
        "n_features": 300,  # maxCorners (train sweep; VINS-Mono keeps 150)
        "quality_level": 0.01,  # corners below this fraction of the best min-eig are dropped
        "min_distance": 5.0,  # minimum spacing between corners, px (train sweep)
        "block_size": 3,  # structure-tensor window side, px
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [(0.0 < c["quality_level"] < 1.0, "quality_level must be in (0, 1)"),
                  (c["min_distance"] >= 0, "min_distance must be >= 0"),
                  (c["block_size"] >= 2, "block_size must be >= 2")]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        self._tracker = self.build_tracker()

    def make_detector(self) -> Detector:
        conf = self.conf
        return lambda image: detect_shitomasi(image, conf)

    def build_tracker(self) -> CandidateTracker:
        # the shared checks; ORB's keys (unused here) checked at their shared defaults
        check_tracker_conf({**TRACKER_DEFAULTS, **self.conf}, self.name)
        self._shape = None
        return CandidateTracker(self.conf, detect=self.make_detector(),
                                camera=getattr(self, "calib", None))

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._tracker = self.build_tracker()
