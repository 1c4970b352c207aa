"""Robust local optical flow (RLOF) on the shared ORB candidates.

RLOF (Senst, Eiselein, Sikora, "Robust local optical flow for feature tracking",
IEEE TCSVT 2012; with the illumination model and global motion prior of Senst et al.,
ICIP 2016 / 2017) replaces LK's least squares by a robust (shrinked Hampel) norm and
optionally adapts the support region to the image content. OpenCV contrib's
``optflow`` module implements it; this plug-in calls it on the candidates of the core's
shared ORB detector (:data:`bench.tracking.TRACKER_DEFAULTS` by reference), its 300
strongest by default (``n_features``, from the train-suite sweep; ``orb_lk`` tracks
1000), so against ``orb_lk`` at the same ``n_features`` only the tracker differs. The
measurement is eq. 15 with per-feature data (:func:`bench.tracking.tracked_measurement`),
as for every tracker here.

Needs ``opencv-contrib-python-headless`` (the project's OpenCV build): with the plain
build the method is refused at construction with one line saying so.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.tracking import (
    ORB_KEYS,
    TRACKER_DEFAULTS,
    StageClock,
    check_tracker_conf,
    detect_orb,
    orb_detector,
    tracked_measurement,
)

SOLVERS = ("bilinear", "standard")
SUPPORT = ("fixed", "cross")


def has_rlof() -> bool:
    """True when the OpenCV build has contrib's ``optflow`` RLOF."""
    return hasattr(cv2, "optflow") and hasattr(cv2.optflow, "calcOpticalFlowSparseRLOF")


def rlof_parameters(conf: Mapping[str, Any]) -> Any:
    """``cv2.optflow.RLOFOpticalFlowParameter`` from the plug-in's parameters."""
    p = cv2.optflow.RLOFOpticalFlowParameter_create()
    p.setSolverType(cv2.optflow.ST_BILINEAR if conf["solver"] == "bilinear"
                    else cv2.optflow.ST_STANDART)  # (sic: OpenCV's spelling)
    p.setSupportRegionType(cv2.optflow.SR_FIXED if conf["support_region"] == "fixed"
                           else cv2.optflow.SR_CROSS)
    p.setSmallWinSize(conf["small_window"])
    p.setLargeWinSize(conf["large_window"])
    p.setMaxLevel(conf["levels"])
    p.setMaxIteration(conf["max_iter"])
    p.setMinEigenValue(conf["min_eig"])
    p.setNormSigma0(conf["norm_sigma0"])
    p.setNormSigma1(conf["norm_sigma1"])
    p.setUseIlluminationModel(conf["illumination_model"])
    p.setUseGlobalMotionPrior(conf["global_motion_prior"])
    p.setUseInitialFlow(False)
    return p


class RlofEstimator(VelocityEstimator):
    """ORB candidates of frame ``k-1`` tracked into frame ``k`` by sparse RLOF; eq. 15.

    ``disp_px`` is the mean ``(du, dv)`` px of the tracked features, ``points_px`` /
    ``flow_px`` ``(N, 2)`` their previous-frame positions and displacements (exact
    derotation), ``diagnostics`` the stage times (``stage_detect_ms``, ``stage_track_ms``)
    and the flow spread. With ``fb_threshold_px > 0`` OpenCV tracks back and drops a
    feature whose round trip misses by more than that.
    """

    name = "rlof"
    description = "ORB candidates tracked by robust local optical flow (OpenCV contrib RLOF)"
    default_conf = {
        # the shared ORB detector settings and aggregation, by reference ...
        **{k: TRACKER_DEFAULTS[k] for k in ORB_KEYS},
        "min_tracked": TRACKER_DEFAULTS["min_tracked"],
        # ... but its own candidate budget: ORB's 300 strongest (train sweep,
        # docs/baselines.md: tied with 1000 in accuracy at well under half the cost)
        "n_features": 300,
        # RLOF (OpenCV's documented values unless noted)
        "solver": "bilinear",  # "bilinear" | "standard"
        "support_region": "fixed",  # "fixed" | "cross" (cross needs colour: grey is
        # replicated to 3 channels)
        "small_window": 9,  # support window side of the robust norm's refinement, px
        "large_window": 15,  # support window side, px (train sweep; OpenCV: 21)
        "levels": 3,  # pyramid levels above the base (the shared LK's count)
        "max_iter": 30,  # iterations per level
        "min_eig": 1e-4,  # reject windows whose gradient matrix is this degenerate
        "norm_sigma0": 3.2,  # shrinked Hampel norm: inner threshold, grey levels
        "norm_sigma1": 7.0,  # ... outer threshold, grey levels
        "illumination_model": False,  # gain/offset illumination model (train sweep: tied
        # without it, cheaper; OpenCV: on)
        "global_motion_prior": False,  # initial flow from a RANSAC global motion (train
        # sweep: less accurate with it, and its RANSAC costs more than the tracking)
        "fb_threshold_px": 0.0,  # forward-backward check, px (0: off)
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        check_tracker_conf({**TRACKER_DEFAULTS, **{k: c[k] for k in (*ORB_KEYS,
                                                                       "min_tracked")}},
                           self.name)
        checks = [
            (c["solver"] in SOLVERS, f"solver must be one of {', '.join(SOLVERS)}"),
            (c["support_region"] in SUPPORT,
             f"support_region must be one of {', '.join(SUPPORT)}"),
            (c["small_window"] >= 3, "small_window must be >= 3"),
            (c["large_window"] >= c["small_window"], "large_window must be >= small_window"),
            (c["levels"] >= 0, "levels must be >= 0"),
            (c["max_iter"] >= 1, "max_iter must be >= 1"),
            (c["min_eig"] >= 0, "min_eig must be >= 0"),
            (0 < c["norm_sigma0"] <= c["norm_sigma1"],
             "norm_sigma0 must be > 0 and <= norm_sigma1"),
            (c["fb_threshold_px"] >= 0, "fb_threshold_px must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        if not has_rlof():
            raise BenchError(f"{self.name}: this OpenCV build ({cv2.__version__}) has no "
                             "cv2.optflow; install opencv-contrib-python-headless")
        self._orb = orb_detector(c)
        self._param = rlof_parameters(c)
        self._colour = c["support_region"] == "cross"
        self._reset_state()

    def _reset_state(self) -> None:
        self._prev: np.ndarray | None = None
        self._p0 = np.zeros((0, 2), np.float32)
        self._shape: tuple[int, int] | None = None

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._orb = orb_detector(self.conf)
        self._reset_state()

    def process(self, frame: Frame) -> Measurement:
        """Track the previous frame's ORB candidates into ``frame``; detect in it."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        check_image(frame.image, self._shape, owner=self.name, index=frame.index)
        self._shape = frame.image.shape
        clock = StageClock()
        # RLOF's cross-based support region reads colour; the fixed one grey
        img = cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR) if self._colour else frame.image
        prev, p0 = self._prev, self._p0
        p1 = ok = None
        if prev is not None and len(p0):
            # (1, N, 2), not LK's (N, 1, 2): the binding misreads that layout and returns
            # garbage positions with status 1 (opencv/opencv_contrib#2663, open)
            p1, status, _ = cv2.optflow.calcOpticalFlowSparseRLOF(
                prev, img, p0.reshape(1, -1, 2), None, rlofParam=self._param,
                forwardBackwardThreshold=float(self.conf["fb_threshold_px"]))
            p1 = p1.reshape(-1, 2)
            ok = status.ravel().astype(bool) & np.isfinite(p1).all(axis=1)
            clock.lap("track")
        cand = detect_orb(self._orb, frame.image, with_response=False)
        clock.lap("detect")
        self._prev, self._p0 = img, cand.points_px
        stages = clock.diagnostics()
        if p1 is None:
            return Measurement.invalid(frame.t_ns, n_detected=len(p0), n_selected=len(p0),
                                       diagnostics=stages)
        return tracked_measurement(frame.t_ns, p0, p1, ok, min_tracked=self.conf["min_tracked"],
                                   camera=self.calib, diagnostics=stages)
