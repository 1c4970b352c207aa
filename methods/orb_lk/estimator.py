"""ORB + pyramidal Lucas-Kanade: the classical baseline (thesis 3.7, 2.5, 2.8).

Per frame: ORB (FAST + Harris ranking) proposes corners, pyramidal LK tracks them into
the next frame (eq. 10-14), and the mean displacement of the tracked features is the
measurement (eq. 15). No pruning and no adaptive threshold: that is what makes it the
baseline. The pipeline and its defaults are the core's shared tracker
(:mod:`bench.tracking`), which ``ours``, ``superpoint`` and the selection controls run
too, so every difference between them is their detector or selector.

OpenCV builds both LK pyramids inside ``calcOpticalFlowPyrLK``: its Python binding
cannot take a pyramid from ``buildOpticalFlowPyramid`` (opencv/opencv#4777), so the
previous frame's pyramid cannot be reused from Python.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bench.calib import CameraCalib
from bench.estimator import VelocityEstimator
from bench.tracking import TRACKER_DEFAULTS, TrackingEstimator


class OrbLkEstimator(TrackingEstimator, VelocityEstimator):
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
    default_conf = {**TRACKER_DEFAULTS}

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        self._tracker = self.build_tracker()

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._tracker = self.build_tracker()
