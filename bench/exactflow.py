"""Exact flow: where a world surface point seen at a pixel of frame i appears in frame j.

Generated logs carry an optional ``truth.npz`` (:func:`bench.logio.read_truth`, written by
:func:`bench.synth.generate.flight_truth`): the noise-free camera poses at the frame times
(and densely at 1 kHz), the camera model, and the static scene geometry (the floor plane
z = 0 and upright boxes). :class:`ExactFlow` maps pixels through it:

1. undistort the pixel of frame i (OpenCV's k1 k2 p1 p2 k3 model on normalised
   coordinates, inverted by fixed-point iteration to < 1e-12) into a ray;
2. intersect the ray with the boxes (tops and sides, slab test) and the floor, keep the
   nearest hit: the surface point X (world frame, m);
3. project X with frame j's pose and distort it back to pixels.

Nothing is special-cased: features on shadows, highlights, the moving object or on a
flickering patch get the true motion of the static surface under them, so they disagree
with the mapping, which is what labels of good and bad features need. Pixel coordinates
are OpenCV's (integer = pixel centre), the convention of the renderer and of LK.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

_FIXED_POINT_ITERS = 40


class ExactFlow:
    """Noise-free pixel correspondences between frames of one generated log.

    Args:
        frame_t_ns: ``(F,)`` frame timestamps (exposure mid-points).
        R_world_camera: ``(F, 3, 3)`` camera orientation per frame.
        c_world_m: ``(F, 3)`` camera centre per frame (world frame, m).
        K: ``(3, 3)`` intrinsics of the output image.
        distortion: ``(5,)`` k1 k2 p1 p2 k3.
        image_size: ``(width, height)`` px.
        boxes: ``(B, 6)`` upright boxes ``x y a b h yaw`` (centre m, half sizes m,
            height m, yaw rad) standing on z = 0; empty for a flat floor.
        dense_t_ns, dense_q_world_camera_xyzw, dense_c_world_m: optional ``(M,)``,
            ``(M, 4)``, ``(M, 3)`` camera poses at a high rate, for :meth:`map_t`.
    """

    def __init__(self, *, frame_t_ns: np.ndarray, R_world_camera: np.ndarray,
                 c_world_m: np.ndarray, K: np.ndarray, distortion: np.ndarray,
                 image_size: tuple[int, int], boxes: np.ndarray | None = None,
                 dense_t_ns: np.ndarray | None = None,
                 dense_q_world_camera_xyzw: np.ndarray | None = None,
                 dense_c_world_m: np.ndarray | None = None) -> None:
        self.frame_t_ns = np.asarray(frame_t_ns, np.int64)
        self.R_world_camera = np.asarray(R_world_camera, np.float64)
        self.c_world_m = np.asarray(c_world_m, np.float64)
        self.K = np.asarray(K, np.float64)
        self.distortion = np.zeros(5)
        d = np.asarray(distortion, np.float64).ravel()
        self.distortion[:len(d)] = d[:5]
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.boxes = np.zeros((0, 6)) if boxes is None else np.asarray(boxes, float).reshape(-1, 6)
        self._dense = None
        if dense_t_ns is not None and dense_q_world_camera_xyzw is not None \
                and dense_c_world_m is not None and len(dense_t_ns) >= 2:
            t = np.asarray(dense_t_ns, np.int64)
            self._dense = (t, Slerp((t - t[0]) * 1e-9, Rotation.from_quat(
                dense_q_world_camera_xyzw)), np.asarray(dense_c_world_m, np.float64))

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_truth(cls, arrays: dict[str, np.ndarray]) -> ExactFlow:
        """From the arrays of a ``truth.npz`` (:func:`bench.logio.read_truth`)."""
        keys = ("dense_t_ns", "dense_q_world_camera_xyzw", "dense_c_world_m")
        return cls(frame_t_ns=arrays["frame_t_ns"], R_world_camera=arrays["R_world_camera"],
                   c_world_m=arrays["c_world_m"], K=arrays["K"],
                   distortion=arrays["distortion"], image_size=tuple(arrays["image_size"]),
                   boxes=arrays.get("boxes"), **{k: arrays.get(k) for k in keys})

    @classmethod
    def from_log(cls, log) -> ExactFlow | None:
        """From a log folder (path) or an open :class:`bench.logio.FlightLog`; None when
        the log has no ``truth.npz`` (real recordings, logs generated before it existed)."""
        from bench.logio import read_truth

        folder = log.path if hasattr(log, "path") else Path(os.fspath(log))
        arrays = read_truth(folder)
        return None if arrays is None else cls.from_truth(arrays)

    def __len__(self) -> int:
        return len(self.frame_t_ns)

    # ------------------------------------------------------------------ camera model
    def distort(self, xy_n: np.ndarray) -> np.ndarray:
        """``(N, 2)`` ideal normalised coordinates -> distorted pixels."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy_n[:, 0], xy_n[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        K = self.K
        return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], 1)

    def undistort(self, points_px: np.ndarray) -> np.ndarray:
        """``(N, 2)`` distorted pixels -> ideal normalised coordinates (fixed point)."""
        K = self.K
        k1, k2, p1, p2, k3 = self.distortion
        yd = (points_px[:, 1] - K[1, 2]) / K[1, 1]
        xd = (points_px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        x, y = xd.copy(), yd.copy()
        if not self.distortion.any():
            return np.stack([x, y], 1)
        for _ in range(_FIXED_POINT_ITERS):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        return np.stack([x, y], 1)

    # ------------------------------------------------------------------ geometry
    def _pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.R_world_camera[i], self.c_world_m[i]

    def pose_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R_world_camera (3, 3), c_world_m (3,))`` at any time inside the flight."""
        if self._dense is None:
            raise ValueError("this truth has no dense poses; use map() with frame indices")
        t, slerp, c = self._dense
        s = (int(t_ns) - int(t[0])) * 1e-9
        ts = (t - t[0]) * 1e-9
        if not ts[0] <= s <= ts[-1]:
            raise ValueError(f"t_ns={t_ns} is outside the truth's span")
        R = slerp([s]).as_matrix()[0]
        return R, np.array([np.interp(s, ts, c[:, k]) for k in range(3)])

    def _hit(self, c_w: np.ndarray, d_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit ``(t (N,), box index (N,), -1 = floor)`` of rays ``c + t d``."""
        n = len(d_w)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_best = np.where(d_w[:, 2] < 0, -c_w[2] / d_w[:, 2], np.inf)
            which = np.full(n, -1)
            for k, (x, y, a, b, h, yaw) in enumerate(self.boxes):
                cs, sn = np.cos(yaw), np.sin(yaw)
                o = c_w - [x, y, 0.0]
                o_l = np.array([cs * o[0] + sn * o[1], -sn * o[0] + cs * o[1], o[2]])
                d_l = np.stack([cs * d_w[:, 0] + sn * d_w[:, 1],
                                -sn * d_w[:, 0] + cs * d_w[:, 1], d_w[:, 2]], 1)
                lo, hi = np.array([-a, -b, 0.0]), np.array([a, b, h])
                t1 = (lo - o_l) / d_l
                t2 = (hi - o_l) / d_l
                # A zero direction component: inside the slab -> (-inf, inf), else none.
                par = d_l == 0
                inside = (o_l >= lo) & (o_l <= hi)
                t1 = np.where(par, np.where(inside, -np.inf, np.inf), t1)
                t2 = np.where(par, np.where(inside, np.inf, -np.inf), t2)
                t_near = np.minimum(t1, t2).max(1)
                t_far = np.maximum(t1, t2).min(1)
                ok = (t_near <= t_far) & (t_near > 0) & (t_near < t_best)
                t_best = np.where(ok, t_near, t_best)
                which = np.where(ok, k, which)
        return t_best, which

    def surface_points(self, R_world_camera: np.ndarray, c_world_m: np.ndarray,
                       points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` seen at ``points_px`` and the box hit (-1: floor).

        Rays that hit nothing (above the horizon) give NaN.
        """
        xy = self.undistort(np.asarray(points_px, np.float64).reshape(-1, 2))
        d_w = np.c_[xy, np.ones(len(xy))] @ R_world_camera.T
        t, which = self._hit(c_world_m, d_w)
        t = np.where(np.isfinite(t), t, np.nan)
        return c_world_m + t[:, None] * d_w, which

    def project(self, R_world_camera: np.ndarray, c_world_m: np.ndarray,
                X_world_m: np.ndarray) -> np.ndarray:
        """``(N, 2)`` distorted pixels of world points (NaN behind the camera)."""
        X_c = (X_world_m - c_world_m) @ R_world_camera
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(X_c[:, 2] > 1e-9, X_c[:, 2], np.nan)
            return self.distort(X_c[:, :2] / z[:, None])

    def visible(self, R_world_camera: np.ndarray, c_world_m: np.ndarray,
                X_world_m: np.ndarray, points_px: np.ndarray) -> np.ndarray:
        """``(N,)`` True where X is the first surface on its ray and inside the image."""
        d = X_world_m - c_world_m
        t, _ = self._hit(c_world_m, d)  # X itself is at t = 1
        w, h = self.image_size
        with np.errstate(invalid="ignore"):
            inside = ((points_px[:, 0] >= -0.5) & (points_px[:, 0] <= w - 0.5)
                      & (points_px[:, 1] >= -0.5) & (points_px[:, 1] <= h - 0.5))
            return inside & (t >= 1 - 1e-6) & np.isfinite(points_px).all(1)

    # ------------------------------------------------------------------ mapping
    def _map(self, pose_i, pose_j, points_px: np.ndarray, with_visibility: bool):
        pts = np.asarray(points_px, np.float64).reshape(-1, 2)
        X, _ = self.surface_points(*pose_i, pts)
        out = self.project(*pose_j, X)
        if with_visibility:
            return out, self.visible(*pose_j, X, out)
        return out

    def map(self, i: int, j: int, points_px: np.ndarray) -> np.ndarray:
        """``(N, 2)`` pixels of frame ``j`` showing the surface seen at ``points_px``
        ``(N, 2)`` (u, v) of frame ``i``. NaN where the ray hits nothing or the point is
        behind camera j. Occlusion in frame j is not checked (see :meth:`map_visible`)."""
        return self._map(self._pose(i), self._pose(j), points_px, False)

    def map_visible(self, i: int, j: int,
                    points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`map` plus ``(N,)`` visibility in frame j (inside, not behind a box)."""
        return self._map(self._pose(i), self._pose(j), points_px, True)

    def map_t(self, t_i_ns: int, t_j_ns: int, points_px: np.ndarray) -> np.ndarray:
        """:meth:`map` between any two instants (poses interpolated from the 1 kHz truth:
        slerp and linear, error below 1e-3 px at 1 m)."""
        return self._map(self.pose_at(t_i_ns), self.pose_at(t_j_ns), points_px, False)

    def homography(self, i: int, j: int) -> np.ndarray:
        """``(3, 3)`` floor-induced map of ideal (undistorted) pixels from frame i to j."""
        def H(k: int) -> np.ndarray:
            R, c = self._pose(k)
            R_cw = R.T
            return self.K @ np.column_stack([R_cw[:, 0], R_cw[:, 1], -R_cw @ c])

        return H(j) @ np.linalg.inv(H(i))
