"""Dense inverse search (DIS) optical flow, reduced to one robust displacement.

DIS (Kroeger, Timofte, Dai, Van Gool, "Fast optical flow using dense inverse search",
ECCV 2016) is OpenCV's fast dense flow (``cv2.DISOpticalFlow``, in the main modules):
inverse-compositional patch alignment on a coarse-to-fine pyramid, patches densified
by weighted averaging, then optional variational refinement. Its ultrafast / fast /
medium presets trade accuracy for time; ``preset`` picks one and ``finest_scale`` /
``variational_iters`` may override the preset's values.

Per frame: the flow of the previous frame into this one on the whole image (DIS needs
the context of its pyramid), sampled every ``stride`` px over the central ``crop`` of
the frame; samples farther than ``outlier_k`` robust standard deviations (1.4826 MAD)
from the per-axis median are dropped, and the mean of the rest is ``disp_px``, with its
covariance from their spread (:func:`bench.fusion.noise.mean_flow_cov_px2`, as the
feature trackers'; without it the back-end gave DIS the default of a method that
reports nothing, well above its error, and the fused velocity fell behind the raw
one). The
kept samples go out as ``points_px`` / ``flow_px`` so the back-end removes each one's
rotational flow exactly (its mean of derotated flow is then over the same samples).

Lens distortion: with a distorted camera ``disp_px`` is the mean of the kept samples'
flow undistorted at both ends (:func:`bench.tracking.ideal_flow`, as for the feature
trackers), so that it is in ideal pinhole pixels, and samples outside the lens model's
invertible region are dropped; ``points_px`` / ``flow_px`` stay as observed, since the
back-end undistorts them itself. The dense flow is computed on the
distorted image: undistorting the whole frame would cost a full remap per frame, and the
per-sample correction is exact for the displacement of each sample.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.fusion.noise import mean_flow_cov_px2
from bench.tracking import StageClock, ideal_flow

PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
           "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
           "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
#: Floor of the robust spread, px: on a pure translation the MAD is ~0 and would reject
#: samples for differences far below DIS's own accuracy.
MIN_SPREAD_PX = 0.01
#: Samples the covariance's spread is taken from, at most (an even subset of the kept).
COV_SAMPLES = 2000


def robust_inliers(flow_px: np.ndarray, k: float) -> np.ndarray:
    """``(N,)`` bool: samples within ``k`` robust sigmas (1.4826 MAD) of the median, per axis.

    ``k <= 0`` keeps every sample (the plain mean).
    """
    if k <= 0 or len(flow_px) == 0:
        return np.ones(len(flow_px), bool)
    med = np.median(flow_px, axis=0)
    dev = np.abs(flow_px - med)
    sigma = np.maximum(1.4826 * np.median(dev, axis=0), MIN_SPREAD_PX)
    return np.all(dev <= k * sigma, axis=1)


class DisEstimator(VelocityEstimator):
    """DIS dense flow, robust mean over a central region (eq. 15 on dense samples).

    ``disp_px`` is the mean ``(du, dv)`` px of the kept samples from the previous frame
    to this one; ``points_px`` ``(N, 2)`` their previous-frame ``(u, v)`` positions and
    ``flow_px`` ``(N, 2)`` their flow. ``n_detected`` counts the samples, ``n_tracked``
    the kept ones; valid when at least ``min_inlier_frac`` of the samples are kept.
    ``diagnostics``: ``inlier_frac``, the flow spread of the kept samples
    (``flow_std_u_px``, ``flow_std_v_px``) and the stage times (``flow``, ``reduce``).
    """

    name = "dis"
    description = "OpenCV DIS dense flow, robust (MAD-trimmed) mean over a central region"
    default_conf = {
        "preset": "ultrafast",  # "ultrafast" | "fast" | "medium" (train sweep)
        "finest_scale": -1,  # finest pyramid level DIS computes (0 = full res); -1: preset's
        "variational_iters": -1,  # variational refinement iterations; -1: preset's
        "crop": 1.0,  # central fraction of each image side the measurement uses (sweep)
        "stride": 4,  # sampling step over that region, px
        "outlier_k": 3.0,  # robust sigmas from the median beyond which a sample is dropped
        "min_inlier_frac": 0.5,  # fewer kept samples than this fraction: invalid
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [
            (c["preset"] in PRESETS, f"preset must be one of {', '.join(PRESETS)}"),
            (c["finest_scale"] >= -1, "finest_scale must be >= 0 (or -1: the preset's)"),
            (c["variational_iters"] >= -1,
             "variational_iters must be >= 0 (or -1: the preset's)"),
            (0.0 < c["crop"] <= 1.0, "crop must be in (0, 1]"),
            (c["stride"] >= 1, "stride must be >= 1"),
            (c["outlier_k"] >= 0, "outlier_k must be >= 0 (0: plain mean)"),
            (0.0 <= c["min_inlier_frac"] <= 1.0, "min_inlier_frac must be in [0, 1]"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        self._reset_state()

    def _make_dis(self) -> cv2.DISOpticalFlow:
        c = self.conf
        dis = cv2.DISOpticalFlow_create(PRESETS[c["preset"]])
        if c["finest_scale"] >= 0:
            dis.setFinestScale(c["finest_scale"])
        if c["variational_iters"] >= 0:
            dis.setVariationalRefinementIterations(c["variational_iters"])
        return dis

    def _reset_state(self) -> None:
        self._dis = self._make_dis()
        self._prev: np.ndarray | None = None
        self._shape: tuple[int, int] | None = None
        self._grid: tuple[slice, slice, np.ndarray] | None = None

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._reset_state()

    def _sampling(self, shape: tuple[int, int]) -> tuple[slice, slice, np.ndarray]:
        """Row / column slices of the central samples and their ``(M, 2)`` ``(u, v)`` px."""
        h, w = shape
        c, s = self.conf["crop"], self.conf["stride"]
        ch, cw = max(int(h * c), 1), max(int(w * c), 1)
        y0, x0 = (h - ch) // 2, (w - cw) // 2
        rows, cols = slice(y0, y0 + ch, s), slice(x0, x0 + cw, s)
        vv, uu = np.mgrid[rows, cols]
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
        return rows, cols, pts

    def process(self, frame: Frame) -> Measurement:
        """Dense flow from the previous frame to ``frame``; robust mean over the centre."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        check_image(frame.image, self._shape, owner=self.name, index=frame.index)
        prev, self._prev = self._prev, frame.image
        if prev is None:
            self._shape = frame.image.shape
            self._grid = self._sampling(frame.image.shape)
            return Measurement.invalid(frame.t_ns)
        clock = StageClock()
        flow = self._dis.calc(prev, frame.image, None)  # (H, W, 2): prev(x) ~ cur(x + f)
        clock.lap("flow")
        rows, cols, pts = self._grid
        f = flow[rows, cols].reshape(-1, 2).astype(np.float64)
        keep = robust_inliers(f, self.conf["outlier_k"]) & np.isfinite(f).all(axis=1)
        p_ideal, f_ideal, inside = ideal_flow(pts, f, self.calib)  # f itself when pinhole
        if inside is not None:  # samples outside the lens model's invertible region
            keep &= inside
        n, n_in = len(f), int(keep.sum())
        diag = {"inlier_frac": n_in / max(n, 1)}
        counts = {"n_detected": n, "n_selected": n, "n_tracked": n_in}
        if n_in == 0 or n_in < self.conf["min_inlier_frac"] * n:
            clock.lap("reduce")
            return Measurement.invalid(frame.t_ns, diagnostics={**diag, **clock.diagnostics()},
                                       **counts)
        f_in, p_ideal, f_ideal = f[keep], p_ideal[keep], f_ideal[keep]
        diag["flow_std_u_px"] = float(f_ideal[:, 0].std())
        diag["flow_std_v_px"] = float(f_ideal[:, 1].std())
        disp = f_ideal.mean(axis=0)
        # the covariance of that mean from the samples' spread about their affine field,
        # as the feature trackers report theirs (the back-end's feature correlation
        # covers the neighbouring samples of a dense field sharing their errors). The
        # spread from an even subset (its cost grows with the count: ~11 ms at the
        # default's 16k samples), scaled to the mean of all n_in
        sub = slice(None, None, max(1, -(-n_in // COV_SAMPLES)))
        f_sub = f_ideal[sub]
        cov = mean_flow_cov_px2(p_ideal[sub], f_sub) * (len(f_sub) / n_in)
        clock.lap("reduce")
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=disp, points_px=pts[keep],
                           flow_px=f_in, cov_disp_px2=cov,
                           diagnostics={**diag, **clock.diagnostics()}, **counts)
