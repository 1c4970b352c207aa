"""Pixel flow -> metric planar velocity -> world velocity (thesis eq. 1-5, 15-18).

Sign conventions (docs/conventions.md, docs/backend.md):

* eq. 16 with its sign explicit: features move opposite to the camera, so the camera's
  own velocity in C is ``v_cam = -(h / f) * disp_px / dt``;
* eq. 17-18 in the camera frame, ``w_cam = R_body_camera^T @ w_body``:
  ``v_corr_x = v_opt_x - w_y h``, ``v_corr_y = v_opt_y + w_x h`` (first order, from the
  motion field at the principal point);
* eq. 2, 4-5: ``v_body = R_body_camera @ v_cam``, ``v_world = R_world_body @ v_body``.

The exact alternative to eq. 17-18 removes, per feature, the flow predicted by the
infinite homography ``K R_c1_c0 K^-1`` (pure rotation between the frames, from the
integrated gyro) before averaging; what is left is translational flow only.

Everything here is pure NumPy / OpenCV on arrays; the per-frame loop lives in
:mod:`bench.backend`.
"""

from __future__ import annotations

import cv2
import numpy as np

from bench.calib import CameraCalib
from bench.errors import BenchError


def flow_to_velocity(disp_px: np.ndarray, dt_s: float | np.ndarray, h_m: float | np.ndarray,
                     fx: float, fy: float) -> np.ndarray:
    """Thesis eq. 16 with the sign explicit: mean pixel displacement -> camera velocity.

    Args:
        disp_px: ``(..., 2)`` mean displacement ``(du, dv)`` previous -> current frame.
        dt_s: frame interval(s), broadcastable to ``(...)``.
        h_m: altitude above the plane, broadcastable to ``(...)``.
        fx, fy: focal lengths in pixels.

    Returns:
        ``(..., 2)`` planar camera-frame velocity ``(vx, vy)`` in m/s (camera C: x right,
        y down): ``v = -(h / f) * disp / dt``.
    """
    disp = np.asarray(disp_px, dtype=float)
    scale = -np.asarray(h_m, dtype=float) / np.asarray(dt_s, dtype=float)
    return disp / np.array([fx, fy]) * np.asarray(scale)[..., None]


def compensate_rotation(v_opt_mps: np.ndarray, w_cam_radps: np.ndarray,
                        h_m: float | np.ndarray) -> np.ndarray:
    """Thesis eq. 17-18 in the camera frame: remove rotation-induced velocity.

    ``v_rot = w x (0, 0, h) = (w_y h, -w_x h, 0)``, ``v_corr = v_opt - v_rot[:2]``.

    Args:
        v_opt_mps: ``(..., 2)`` velocity from eq. 16, camera frame.
        w_cam_radps: ``(..., 3)`` angular rate in the camera frame (mean over the interval).
        h_m: altitude, broadcastable to ``(...)``.

    Returns:
        ``(..., 2)`` corrected planar camera-frame velocity.
    """
    w = np.asarray(w_cam_radps, dtype=float)
    h = np.asarray(h_m, dtype=float)
    v = np.asarray(v_opt_mps, dtype=float)
    return np.stack([v[..., 0] - w[..., 1] * h, v[..., 1] + w[..., 0] * h], axis=-1)


def body_to_camera_rate(w_body_radps: np.ndarray, R_body_camera: np.ndarray) -> np.ndarray:
    """``(..., 3)`` body rates -> camera rates: ``w_cam = R_body_camera^T @ w_body``."""
    return np.asarray(w_body_radps, dtype=float) @ np.asarray(R_body_camera)


def camera_to_world(v_cam_mps: np.ndarray, R_body_camera: np.ndarray,
                    R_world_body: np.ndarray, *, w_body_radps: np.ndarray | None = None,
                    t_body_camera_m: np.ndarray | None = None) -> np.ndarray:
    """Thesis eq. 2, 4, 5: ``v_world = R_world_body @ (R_body_camera @ v_cam - w x t_bc)``.

    The lever-arm term ``w x t_body_camera`` (zero for the thesis's centred camera)
    removes the camera's extra velocity when it sits off the centre of mass.

    Args:
        v_cam_mps: ``(..., 3)`` camera velocity in C.
        R_body_camera: ``(3, 3)`` mounting rotation (eq. 1).
        R_world_body: ``(3, 3)`` or ``(..., 3, 3)`` attitude (eq. 3).
        w_body_radps: ``(..., 3)`` body rates for the lever arm, optional.
        t_body_camera_m: ``(3,)`` camera centre in B, optional.

    Returns:
        ``(..., 3)`` body velocity in W.
    """
    v_body = np.asarray(v_cam_mps, dtype=float) @ np.asarray(R_body_camera).T
    if w_body_radps is not None and t_body_camera_m is not None:
        v_body = v_body - np.cross(w_body_radps, t_body_camera_m)
    return np.einsum("...ij,...j->...i", np.asarray(R_world_body), v_body)


def range_cos_tilt(R_world_body: np.ndarray, axis_body: np.ndarray) -> np.ndarray:
    """Cosine between the range sensor's ray and world down: ``-(R_world_body @ a)_z``.

    Args:
        R_world_body: ``(3, 3)`` or ``(N, 3, 3)``.
        axis_body: ``(3,)`` unit ray direction in B (``(0, 0, -1)``: body down).

    Returns:
        scalar or ``(N,)``; 1 at level flight, 0 when the ray is horizontal.
    """
    R = np.asarray(R_world_body)
    return -(R[..., 2, :] @ np.asarray(axis_body, dtype=float))


def altitude(range_m: float, *, mode: str, R_world_body: np.ndarray | None = None,
             axis_body: np.ndarray = (0.0, 0.0, -1.0)) -> float:
    """Altitude ``h`` for eq. 16-18 from a range reading.

    Args:
        range_m: the range reading along the sensor's ray.
        mode: ``"range"`` (the thesis: h = r) or ``"range_cos_tilt"`` (h = r cos(tilt),
            the vertical distance to a flat floor, tilt from ``R_world_body``).
    """
    if mode == "range":
        return float(range_m)
    if mode == "range_cos_tilt":
        if R_world_body is None:
            raise BenchError("altitude mode 'range_cos_tilt' needs an attitude")
        return float(range_m) * float(range_cos_tilt(R_world_body, np.asarray(axis_body)))
    raise BenchError(f"unknown altitude mode {mode!r} (range, range_cos_tilt)")


def infinite_homography(K: np.ndarray, R_c1_c0: np.ndarray) -> np.ndarray:
    """``(3, 3)`` pixel mapping of a pure rotation: ``x1 ~ K R_c1_c0 K^-1 x0``."""
    return K @ R_c1_c0 @ np.linalg.inv(K)


def camera_rotation_between(R_b0_b1: np.ndarray, R_body_camera: np.ndarray) -> np.ndarray:
    """``R_c1_c0`` from the body rotation over the interval.

    ``R_world_body(t1) = R_world_body(t0) @ R_b0_b1`` (gyro integrated in B), hence
    ``R_c1_c0 = R_body_camera^T @ R_b0_b1^T @ R_body_camera``.
    """
    return R_body_camera.T @ R_b0_b1.T @ R_body_camera


def derotate_flow(points_px: np.ndarray, flow_px: np.ndarray, K: np.ndarray,
                  R_c1_c0: np.ndarray) -> np.ndarray:
    """Remove each feature's rotational flow (exact derotation).

    Args:
        points_px: ``(N, 2)`` feature positions in the previous frame (undistorted).
        flow_px: ``(N, 2)`` their displacements into the current frame.
        K: ``(3, 3)`` intrinsics.
        R_c1_c0: ``(3, 3)`` rotation previous camera -> current camera.

    Returns:
        ``(N, 2)`` translational flow ``x1 - proj(H_inf x0)`` in current-frame pixels.
    """
    p0 = np.asarray(points_px, dtype=float)
    H = infinite_homography(K, R_c1_c0)
    rotated = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), H).reshape(-1, 2)
    return p0 + np.asarray(flow_px, dtype=float) - rotated


def undistort_flow(points_px: np.ndarray, flow_px: np.ndarray,
                   calib: CameraCalib) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted ``(points, flow)``, both ``(N, 2)`` pixels (ideal pinhole with K).

    A no-op copy when every distortion coefficient is zero.
    """
    p0 = np.asarray(points_px, dtype=float).reshape(-1, 2)
    f = np.asarray(flow_px, dtype=float).reshape(-1, 2)
    dist = np.asarray(calib.distortion, dtype=float)
    if not np.any(dist) or len(p0) == 0:
        return p0.copy(), f.copy()
    both = np.concatenate([p0, p0 + f]).reshape(-1, 1, 2)
    und = cv2.undistortPoints(both, calib.K, dist, P=calib.K).reshape(-1, 2)
    n = len(p0)
    return und[:n], und[n:] - und[:n]


def has_per_feature(points_px: np.ndarray | None, flow_px: np.ndarray | None) -> bool:
    """True when a measurement carries usable per-feature data (same, non-zero length)."""
    return (points_px is not None and flow_px is not None and len(points_px) > 0
            and np.shape(points_px) == np.shape(flow_px))


def measured_camera_velocity(*, calib: CameraCalib, dt_s: float, h_m: float,
                             w_body_radps: np.ndarray, R_b0_b1: np.ndarray,
                             disp_px: np.ndarray | None, points_px: np.ndarray | None = None,
                             flow_px: np.ndarray | None = None,
                             derotation: str = "thesis") -> tuple[np.ndarray, str]:
    """Planar camera-frame velocity of one frame pair, rotation removed.

    Args:
        calib: camera intrinsics, distortion and mounting.
        dt_s: frame interval; h_m: altitude.
        w_body_radps: ``(3,)`` mean body rate over the interval (for eq. 17-18).
        R_b0_b1: ``(3, 3)`` integrated body rotation over the interval (exact mode).
        disp_px: ``(2,)`` the method's mean displacement (eq. 15) or None.
        points_px, flow_px: ``(N, 2)`` per-feature data or None.
        derotation: ``"thesis"`` (eq. 17-18) or ``"exact"`` (infinite homography);
            exact falls back to thesis without per-feature data.

    Returns:
        ``((2,) v_cam_mps, how)`` with ``how`` in ``{"thesis", "exact"}``.
    """
    if derotation not in ("thesis", "exact"):
        raise BenchError(f"unknown derotation {derotation!r} (thesis, exact)")
    per_feature = has_per_feature(points_px, flow_px)
    if per_feature and (derotation == "exact" or np.any(calib.distortion)):
        p0, f = undistort_flow(points_px, flow_px, calib)
        if derotation == "exact":
            R_c1_c0 = camera_rotation_between(R_b0_b1, np.asarray(calib.R_body_camera))
            trans = derotate_flow(p0, f, calib.K, R_c1_c0).mean(axis=0)
            return flow_to_velocity(trans, dt_s, h_m, calib.fx, calib.fy), "exact"
        disp = f.mean(axis=0)
    elif disp_px is not None:
        disp = np.asarray(disp_px, dtype=float).reshape(2)
    elif per_feature:
        disp = np.asarray(flow_px, dtype=float).mean(axis=0)
    else:
        raise BenchError("measurement is valid but carries neither disp_px, per-feature "
                         "flow nor v_camera_mps")
    v_opt = flow_to_velocity(disp, dt_s, h_m, calib.fx, calib.fy)
    w_cam = body_to_camera_rate(w_body_radps, np.asarray(calib.R_body_camera))
    return compensate_rotation(v_opt, w_cam, h_m), "thesis"
