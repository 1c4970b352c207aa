"""Fourier phase correlation between consecutive frames: the non-feature baseline.

Each frame's windowed spectrum is computed once, when the frame arrives, and kept for
the next call: a real-time implementation transforms every frame exactly once, so per
frame the cost is one forward FFT, the cross-power normalisation, one inverse FFT and
the peak search.

Lens distortion: a translation of the floor is a translation of the ideal pinhole
image only, so with a distorted camera the central crop is remapped to the ideal
pinhole image of the same ``K`` before the transform (``cv2.remap`` with maps of the
crop alone from ``cv2.initUndistortRectifyMap``, computed once per camera in
``reset``); ``disp_px`` is then in ideal pixels. A pinhole camera is not remapped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, Measurement, VelocityEstimator, check_image
from bench.geometry import body_to_camera_rate
from methods.fpc import phasecorr

WINDOWS = ("hann", "none")
SUBPIXEL = ("foroosh", "upsample", "integer")


class PhaseCorrelationEstimator(VelocityEstimator):
    """Global image translation from the normalised cross-power spectrum (Kuglin-Hines).

    ``disp_px`` is the ``(du, dv)`` displacement of the image content from the previous
    frame to this one (the same sign as a feature tracker's mean flow), in full-resolution
    pixels. ``diagnostics`` carries the peak quality: ``psr`` (peak-to-sidelobe ratio) and
    ``peak`` (correlation energy within 1 px of the peak, about 1 for a pure translation);
    the measurement is valid when ``psr >= min_psr`` and ``peak >= min_peak``.
    ``sigma_px`` is ``sigma_k_px / psr`` per axis when ``sigma_k_px > 0``, else None.
    ``cov_disp_px2`` (:func:`disp_covariance`, docs/backend.md "fpc"): three terms,

    * the peak: ``diag((cov_k w^2 / psr)^2)`` (``w^2`` the squared peak width per axis,
      :class:`~methods.fpc.phasecorr.PeakResult`): a parabola through the peak and its
      neighbours, each with noise of the sidelobes' std ``C(0) / psr``, places its vertex
      within ``w^2 / (sqrt(2) psr)``; ``cov_k`` absorbs the constant;
    * the yaw smear (``cov_yaw_k``): one shift cannot follow a rotation about the optical
      axis. Over the frame interval the camera turns by ``theta = w_c,z dt`` (the gyro's
      mean rate over the frame's IMU samples, in the camera frame), so the crop's content
      moves by ``theta (-(y - c_y), x - c_x)`` besides the shift; the correlation surface
      is the histogram of those displacements weighted by the window's square, and its
      peak lies within that spread: ``cov_yaw_k^2 theta^2 [[M_yy, -M_xy], [-M_xy, M_xx]]``,
      ``M`` the window^2-weighted second moments of the crop's pixels about the principal
      point (full-resolution px^2, computed once per camera), ``cov_yaw_k`` the fraction
      of that spread the peak wanders over (1: all of it);
    * a floor ``cov_floor_px^2 I``: what neither sees (the sub-pixel estimator's bias,
      perspective across the crop).

    ``cov_k``, ``cov_floor_px`` and ``cov_yaw_k`` are calibrated on the train suite
    against the truth (``scripts/fusion_calibrate.py calibrate``); all three 0: no covariance (the
    back-end's ``cam_default_px`` applies). ``diagnostics`` carries the pieces
    (``yaw_rad``, ``cov_yaw_*_px2``) so that a stored pass can be re-weighted offline.
    ``crop`` keeps the central part of the image: under yaw the flow grows with the
    distance from the centre and smears the peak, so a smaller field of view can win.
    No ``points_px``: the back-end derotates with the first-order model (eq. 17-18).
    With a distorted camera the crop is undistorted first (module docstring).
    """

    name = "fpc"
    description = "Fourier phase correlation (Hann window, Foroosh sub-pixel peak)"
    default_conf = {
        "window": "hann",  # "hann" | "none"
        "subpixel": "foroosh",  # "foroosh" | "upsample" | "integer"
        "upsample_factor": 20,  # "upsample": grid refinement, 1/px
        "crop": 0.35,  # central fraction of each image side used (less yaw smear)
        "downscale": 1,  # process at 1/downscale resolution (INTER_AREA), integer
        "min_psr": 8.0,  # validity: peak-to-sidelobe ratio at least this
        "min_peak": 0.15,  # validity: correlation energy near the peak at least this
        "sigma_k_px": 0.0,  # sigma_px = sigma_k_px / psr; 0 = report no sigma
        # cov_disp_px2 (disp_covariance): the peak term diag((cov_k w^2 / psr)^2), the yaw
        # smear from the gyro (times cov_yaw_k^2), a floor cov_floor_px^2 I; the three
        # calibrated on the train suite against the truth (docs/backend.md)
        "cov_k": 3.0,
        "cov_floor_px": 0.15,
        "cov_yaw_k": 0.7,
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        checks = [
            (c["window"] in WINDOWS, f"window must be one of {', '.join(WINDOWS)}"),
            (c["subpixel"] in SUBPIXEL, f"subpixel must be one of {', '.join(SUBPIXEL)}"),
            (c["upsample_factor"] >= 2, "upsample_factor must be >= 2"),
            (0.0 < c["crop"] <= 1.0, "crop must be in (0, 1]"),
            (c["downscale"] >= 1, "downscale must be >= 1"),
            (c["min_peak"] >= 0, "min_peak must be >= 0"),
            (c["min_psr"] >= 0, "min_psr must be >= 0"),
            (c["sigma_k_px"] >= 0, "sigma_k_px must be >= 0"),
            (c["cov_k"] >= 0, "cov_k must be >= 0"),
            (c["cov_floor_px"] >= 0, "cov_floor_px must be >= 0"),
            (c["cov_yaw_k"] >= 0, "cov_yaw_k must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(f"{self.name}.{msg}")
        self._F_prev: np.ndarray | None = None
        self._shape: tuple[int, int] | None = None
        self._window: np.ndarray | None = None
        self._window_sum: float | None = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._moments: np.ndarray | None = None

    def reset(self, calib: CameraCalib) -> None:
        super().reset(calib)
        self._F_prev = None
        self._shape = None
        self._window = None
        self._window_sum = None
        self._maps = None
        self._moments = None
        if calib.has_distortion:
            # remap maps of the crop only: ideal crop pixel -> distorted source pixel
            (y0, x0, ch, cw) = self._crop_box((calib.height, calib.width))
            m1, m2 = calib.undistort_maps()
            self._maps = (np.ascontiguousarray(m1[y0:y0 + ch, x0:x0 + cw]),
                          np.ascontiguousarray(m2[y0:y0 + ch, x0:x0 + cw]))

    def _crop_box(self, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        """``(y0, x0, height, width)`` of the centred crop (sides multiples of ``downscale``)."""
        s, c = self.conf["downscale"], self.conf["crop"]
        h, w = shape
        ch, cw = int(h * c) // s * s, int(w * c) // s * s
        if ch // s < 16 or cw // s < 16:
            raise BenchError(f"{self.name}: crop={c}, downscale={s} leave under 16 px of a "
                             f"{w}x{h} image")
        return (h - ch) // 2, (w - cw) // 2, ch, cw

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        """The central ``crop`` of ``image`` at 1/``downscale`` resolution.

        Both are chosen so that the scale is exact and the crop stays centred: the
        displacement of the crop is the image's (a pure translation model).
        """
        s = self.conf["downscale"]
        if self._maps is not None:
            cal = self.calib
            if image.shape != (cal.height, cal.width):
                raise BenchError(f"{self.name}: a {image.shape[1]}x{image.shape[0]} frame from "
                                 f"a camera calibrated at {cal.width}x{cal.height}")
            img = cv2.remap(image, *self._maps, cv2.INTER_LINEAR)
            ch, cw = img.shape
        else:
            y0, x0, ch, cw = self._crop_box(image.shape)
            img = image[y0:y0 + ch, x0:x0 + cw]
        if s == 1:
            return img
        return cv2.resize(img, (cw // s, ch // s), interpolation=cv2.INTER_AREA)

    def process(self, frame: Frame) -> Measurement:
        """Phase-correlate ``frame`` with the previous one (its spectrum is cached)."""
        if self.calib is None:
            raise BenchError(f"{self.name}: call reset(calib) before process()")
        check_image(frame.image, self._shape, owner=self.name, index=frame.index)
        img = self._prepare(frame.image)
        if self._window is None and self.conf["window"] == "hann":
            self._window = phasecorr.hann_window(img.shape)
            self._window_sum = float(self._window.sum(dtype=np.float64))
        if self._moments is None:
            self._moments = self._crop_moments(frame.image.shape, img.shape)
        F_cur = phasecorr.spectrum(img, self._window, self._window_sum)
        F_prev, self._F_prev = self._F_prev, F_cur
        if F_prev is None:
            self._shape = frame.image.shape
            return Measurement.invalid(frame.t_ns)
        R = phasecorr.cross_power(F_prev, F_cur)
        r = phasecorr.correlation_surface(R, img.shape)
        pk = phasecorr.find_peak(r, R=R, method=self.conf["subpixel"],
                                 upsample_factor=self.conf["upsample_factor"])
        disp = pk.shift_px * self.conf["downscale"]
        s = self.conf["downscale"]
        # the peak term's 1-sigma at cov_k = 1 in full-resolution px: w^2 / psr at the
        # processed resolution, times the downscale
        sd = pk.width2_px2 * s / pk.psr
        diag = {"psr": pk.psr, "peak": pk.peak, "width2_u_px2": float(pk.width2_px2[0]) * s * s,
                "width2_v_px2": float(pk.width2_px2[1]) * s * s,
                "peak_sd_u_px": float(sd[0]), "peak_sd_v_px": float(sd[1])}
        theta = self._yaw_rad(frame)
        yaw = theta ** 2 * self._moments if np.isfinite(theta) else np.zeros((2, 2))
        diag.update(yaw_rad=theta, cov_yaw_u_px2=float(yaw[0, 0]),
                    cov_yaw_v_px2=float(yaw[1, 1]), cov_yaw_uv_px2=float(yaw[0, 1]))
        if pk.psr < self.conf["min_psr"] or pk.peak < self.conf["min_peak"]:
            return Measurement.invalid(frame.t_ns, diagnostics=diag)
        k = self.conf["sigma_k_px"]
        sigma = np.full(2, k / pk.psr) if k > 0 else None
        cov = disp_covariance(diag, k=self.conf["cov_k"], floor_px=self.conf["cov_floor_px"],
                              yaw_k=self.conf["cov_yaw_k"])
        return Measurement(t_ns=frame.t_ns, valid=True, disp_px=disp, sigma_px=sigma,
                           cov_disp_px2=cov, diagnostics=diag)

    def _yaw_rad(self, frame: Frame) -> float:
        """``theta = w_c,z dt``: the camera's turn about its optical axis since the last
        frame, from the mean gyro rate of the frame's IMU samples (NaN without them)."""
        imu = frame.imu
        if len(imu) == 0 or not frame.dt_s:
            return float("nan")
        w_b = np.asarray(imu.gyro_body_radps, dtype=np.float64).reshape(-1, 3).mean(axis=0)
        return float(body_to_camera_rate(w_b, self.calib.R_body_camera)[2] * frame.dt_s)

    def _crop_moments(self, shape: tuple[int, int], small: tuple[int, int]) -> np.ndarray:
        """``(2, 2)`` ``[[M_yy, -M_xy], [-M_xy, M_xx]]``, full-resolution px^2: the
        window^2-weighted second moments of the crop's pixels about the principal point
        (the weight each pixel has in the cross-power spectrum; uniform without a
        window). ``theta^2`` times it is the rotational flow's spread over the crop."""
        s = self.conf["downscale"]
        y0, x0, _, _ = self._crop_box(shape)
        h, w = small
        # centre of each processed pixel in full-resolution image coordinates
        xs = x0 + s * np.arange(w) + 0.5 * (s - 1) - self.calib.cx
        ys = y0 + s * np.arange(h) + 0.5 * (s - 1) - self.calib.cy
        wt = np.ones(small) if self._window is None else np.square(self._window, dtype=np.float64)
        wt = wt / wt.sum()
        mxx = float(wt.sum(axis=0) @ xs ** 2)
        myy = float(wt.sum(axis=1) @ ys ** 2)
        mxy = float(ys @ wt @ xs)
        return np.array([[myy, -mxy], [-mxy, mxx]])


def disp_covariance(diagnostics: Mapping[str, float], *, k: float, floor_px: float,
                    yaw_k: float) -> np.ndarray | None:
    """``(2, 2)`` px^2 covariance of ``disp_px`` from a frame's ``diagnostics``: the peak
    term ``diag((k w^2 / psr)^2)`` (``peak_sd_*_px``: ``w^2 / psr`` in full-resolution
    px), ``floor_px^2 I`` and the yaw smear ``yaw_k^2 cov_yaw_*_px2``; None when all
    three are 0 (class docstring)."""
    if k <= 0 and floor_px <= 0 and yaw_k <= 0:
        return None
    peak, yaw = covariance_pieces(diagnostics)
    cov = k ** 2 * peak + floor_px ** 2 * np.eye(2)
    return cov + yaw_k ** 2 * yaw if yaw_k > 0 else cov


def covariance_pieces(diagnostics: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The unit-weight pieces of :func:`disp_covariance` from a frame's ``diagnostics``:
    the peak term at ``k = 1`` and the yaw smear at ``yaw_k = 1``, each ``(2, 2)`` px^2."""
    d = diagnostics
    peak = np.diag(np.square([d["peak_sd_u_px"], d["peak_sd_v_px"]], dtype=np.float64))
    yaw = np.array([[d["cov_yaw_u_px2"], d["cov_yaw_uv_px2"]],
                    [d["cov_yaw_uv_px2"], d["cov_yaw_v_px2"]]], dtype=np.float64)
    return peak, yaw
