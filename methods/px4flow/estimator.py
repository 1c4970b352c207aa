"""PX4Flow-style block-matching flow: the plug-in (the algorithm: :mod:`.blockmatch`).

Per frame: bin the image by ``downscale`` (``cv2.INTER_AREA``, PX4Flow bins 4x), take a
``grid x grid`` lattice of ``block_px`` blocks ``spacing_px`` apart at the centre of
the previous frame, and find each in the current frame by SAD within ``search_px`` of
its predicted displacement (:func:`~methods.px4flow.blockmatch.match_blocks`). With
``gyro_aided`` the prediction is the rotational flow of the frame's gyro samples at the
block's centre (infinite homography ``K R_c1_c0 K^-1``, :mod:`bench.geometry`), so the
window follows the rotation and its radius is left for the translation; without gyro
samples (or with ``gyro_aided=False``) it is zero. The measured flow still contains the
rotation: the shared back-end removes it (exactly, per block, from ``points_px`` /
``flow_px``), as PX4Flow removes it with its gyro after matching.

Lens distortion: with a distorted camera each accepted block's displacement is
undistorted at both ends (its centre in the previous frame and where it landed,
:func:`bench.tracking.ideal_flow`) before the aggregate, so ``disp_px`` is in ideal
pinhole pixels; the per-block ``points_px`` / ``flow_px`` stay as observed (the
back-end undistorts them itself). The matching itself runs on the distorted image, as
on the sensor.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.geometry import camera_rotation_between, infinite_homography
from bench.tracking import StageClock, ideal_flow
from methods.px4flow.blockmatch import SUBPIXEL, lattice, match_blocks

AGGREGATES = ("mean", "median")


class Px4FlowEstimator(VelocityEstimator):
    """SAD block matching of a central lattice of blocks (PX4Flow), gyro-aided search.

    ``disp_px`` is the ``aggregate`` (mean as PX4Flow, or median) of the accepted blocks'
    ``(du, dv)`` from the previous frame to this one, full-resolution px; ``points_px``
    ``(N, 2)`` are the accepted blocks' centres in the previous frame and ``flow_px``
    ``(N, 2)`` their displacements (exact derotation; with ``aggregate="median"`` the
    per-block data are left out so that the back-end uses the median). Valid when at
    least ``min_blocks`` blocks (at most all of them) are accepted. A frame too small for
    the ``grid x grid`` lattice gets the largest square one that fits. ``diagnostics``:
    ``quality`` (accepted fraction, PX4Flow's quality / 255), ``grid_used``, ``sad_px``
    (median best SAD per pixel of the accepted blocks) and the stage times.
    """

    name = "px4flow"
    description = "PX4Flow-style SAD block matching, sub-pixel refinement, gyro-aided search"
    default_conf = {
        "downscale": 4,  # binning before matching (PX4Flow: 4x)
        "grid": 5,  # blocks per side of the central lattice (PX4Flow: 5 x 5)
        "block_px": 8,  # block side, binned px (PX4Flow: 8)
        "spacing_px": 14,  # distance between block origins, binned px (PX4Flow: 10; sweep)
        "search_px": 8,  # search radius around the prediction, binned px (PX4Flow: 4; sweep)
        "subpixel": "equiangular",  # "half" (PX4Flow) | "equiangular" | "none" (train sweep)
        "gyro_aided": True,  # centre each search on the gyro's rotational flow
        "min_texture": 5.0,  # block's mean |gradient| at least this, grey levels / px
        "max_sad": 40.0,  # best SAD per pixel at most this, grey levels
        "aggregate": "median",  # "mean" (PX4Flow) | "median" (train sweep)
        "min_blocks": 5,  # fewer accepted blocks: invalid
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [
            (c["downscale"] >= 1, "downscale must be >= 1"),
            (c["grid"] >= 1, "grid must be >= 1"),
            (c["block_px"] >= 2, "block_px must be >= 2"),
            (c["spacing_px"] >= 1, "spacing_px must be >= 1"),
            (c["search_px"] >= 1, "search_px must be >= 1"),
            (c["subpixel"] in SUBPIXEL, f"subpixel must be one of {', '.join(SUBPIXEL)}"),
            (c["min_texture"] >= 0, "min_texture must be >= 0"),
            (c["max_sad"] > 0, "max_sad must be > 0"),
            (c["aggregate"] in AGGREGATES,
             f"aggregate must be one of {', '.join(AGGREGATES)}"),
            (1 <= c["min_blocks"] <= c["grid"] ** 2, "min_blocks must be in [1, grid**2]"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        self._reset_state()

    def _reset_state(self) -> None:
        self._prev: np.ndarray | None = None
        self._shape: tuple[int, int] | None = None
        self._origins: np.ndarray | None = None

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._reset_state()

    def _bin(self, image: np.ndarray) -> np.ndarray:
        s = self.conf["downscale"]
        if s == 1:
            return image
        h, w = image.shape[0] // s, image.shape[1] // s
        return cv2.resize(image[:h * s, :w * s], (w, h), interpolation=cv2.INTER_AREA)

    def _setup(self, shape: tuple[int, int]) -> None:
        """Block lattice of the working image: ``grid x grid`` blocks, or on a frame too
        small for them the largest square lattice that fits (``grid_used``)."""
        c = self.conf
        margin = c["search_px"] + 1  # +1: the half-pixel step reads one more pixel
        B, P = c["block_px"], c["spacing_px"]
        fits = [g for g in range(c["grid"], 0, -1)
                if min(shape) >= (g - 1) * P + B + 2 * margin]
        if not fits:
            raise BenchError(
                f"{self.name}: one {B} px block with search {c['search_px']} px needs "
                f"{B + 2 * margin} px per side, the binned image is {shape[1]}x{shape[0]}")
        self._grid = fits[0]
        self._origins = lattice(shape, self._grid, B, P)
        h, w = shape
        # predicted offsets are clipped so that every search window stays inside
        self._off_lo = margin - self._origins
        self._off_hi = np.array([h, w]) - B - margin - self._origins
        s = c["downscale"]
        centres = self._origins[:, ::-1] + (B - 1) / 2.0  # (u, v), binned px
        self._centres_px = (centres + 0.5) * s - 0.5  # full-resolution px

    def _predicted_offsets(self, frame: Frame) -> np.ndarray:
        """``(nb, 2)`` int ``(drow, dcol)``: the gyro's rotational flow, binned px."""
        nb = len(self._origins)
        imu = frame.imu
        if not self.conf["gyro_aided"] or len(imu) == 0 or not frame.dt_s:
            return np.zeros((nb, 2), np.int64)
        rotvec = np.asarray(imu.gyro_body_radps, float).mean(axis=0) * frame.dt_s
        R_b0_b1, _ = cv2.Rodrigues(rotvec)
        cal = self.calib
        H = infinite_homography(cal.K, camera_rotation_between(
            R_b0_b1, np.asarray(cal.R_body_camera, float)))
        p0 = self._centres_px.reshape(-1, 1, 2)
        rot = (cv2.perspectiveTransform(p0, H) - p0).reshape(-1, 2) / self.conf["downscale"]
        off = np.rint(rot[:, ::-1]).astype(np.int64)
        return np.clip(off, self._off_lo, self._off_hi)

    def process(self, frame: Frame) -> Measurement:
        """Block-match the previous frame's central lattice into ``frame``."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        check_image(frame.image, self._shape, owner=self.name, index=frame.index)
        clock = StageClock()
        img = self._bin(frame.image)
        if self._prev is None:
            self._setup(img.shape)
            self._shape = frame.image.shape
            self._prev = img
            return Measurement.invalid(frame.t_ns)
        prev, self._prev = self._prev, img
        off = self._predicted_offsets(frame)
        clock.lap("prepare")
        c = self.conf
        bf = match_blocks(prev, img, self._origins, off, block_px=c["block_px"],
                          search_px=c["search_px"], subpixel=c["subpixel"],
                          min_texture=c["min_texture"], max_sad=c["max_sad"])
        clock.lap("match")
        ok = bf.accepted
        n_ok, nb = int(ok.sum()), len(ok)
        diag = {"quality": n_ok / nb, "grid_used": float(self._grid), **clock.diagnostics()}
        counts = {"n_detected": nb, "n_selected": nb, "n_tracked": n_ok}
        if n_ok < min(c["min_blocks"], nb):
            return Measurement.invalid(frame.t_ns, diagnostics=diag, **counts)
        flow = bf.flow_px[ok] * c["downscale"]
        centres = self._centres_px[ok]
        _, flow_ideal, inside = ideal_flow(centres, flow, self.calib)  # flow when pinhole
        if inside is not None and not inside.all():  # outside the lens model's region
            flow, centres, flow_ideal = flow[inside], centres[inside], flow_ideal[inside]
            sad = bf.sad_px[ok][inside]
            counts["n_tracked"] = len(flow)
            if len(flow) < min(c["min_blocks"], nb):
                return Measurement.invalid(frame.t_ns, diagnostics=diag, **counts)
        else:
            sad = bf.sad_px[ok]
        diag["sad_px"] = float(np.median(sad))
        if c["aggregate"] == "median":
            return Measurement(t_ns=frame.t_ns, valid=True,
                               disp_px=np.median(flow_ideal, axis=0), diagnostics=diag,
                               **counts)
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=flow_ideal.mean(axis=0),
                           points_px=centres.copy(), flow_px=flow, diagnostics=diag, **counts)
