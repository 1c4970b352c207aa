"""Ground-plane reprojection from a log's ground truth (for survival labels).

A pixel of frame i is back-projected (through the distortion model) onto the floor
z = ``ground_z_m`` in W with frame i's true camera pose, then projected into frame j.
A feature on the floor lands where LK should track it; one on the drone's shadow, a
moving highlight or a 3-D object does not. Ground truth is mocap (noisy: 1e-3 rad of
attitude noise is about 0.5 px at f = 525), so only gross disagreements are meaningful.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class GroundReprojector:
    """Maps pixels between frames of one log through the ground plane.

    Args:
        flight: an open :class:`~bench.logio.FlightLog` with ground truth.
        ground_z_m: floor height in W.
    """

    def __init__(self, flight, *, ground_z_m: float = 0.0) -> None:
        gt = flight.groundtruth
        cam = flight.calib.camera
        t = flight.frame_t_ns.astype(np.float64)
        tg = gt.t_ns.astype(np.float64)
        p_wb = np.column_stack([np.interp(t, tg, gt.p_world_m[:, k]) for k in range(3)])
        q = gt.q_world_body
        slerp = Slerp(tg, Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])))
        R_wb = slerp(np.clip(t, tg[0], tg[-1])).as_matrix()
        R_bc = np.asarray(cam.R_body_camera)
        self.R_world_camera = R_wb @ R_bc  # (F, 3, 3)
        self.c_world_m = p_wb + R_wb @ np.asarray(cam.t_body_camera_m)  # (F, 3)
        self.K = cam.K
        self.dist = np.asarray(cam.distortion, np.float64)
        self.z = float(ground_z_m)

    def map(self, i: int, j: int, points_px: np.ndarray) -> np.ndarray:
        """``(N, 2)`` pixels of frame ``i`` -> ``(N, 2)`` pixels in frame ``j``."""
        pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(pts, self.K, self.dist).reshape(-1, 2)
        rays_c = np.column_stack([xy, np.ones(len(xy))])
        rays_w = rays_c @ self.R_world_camera[i].T
        c_i = self.c_world_m[i]
        s = (self.z - c_i[2]) / rays_w[:, 2]
        X_w = c_i + s[:, None] * rays_w
        R_cw = self.R_world_camera[j].T
        rvec, _ = cv2.Rodrigues(R_cw)
        tvec = -R_cw @ self.c_world_m[j]
        out, _ = cv2.projectPoints(X_w.reshape(-1, 1, 3), rvec, tvec, self.K, self.dist)
        return out.reshape(-1, 2)

