"""Frame conventions and rotation helpers (see ``docs/conventions.md``).

World W is z-up, body B is FLU, camera C is x-right / y-down / z-optical-axis.
Quaternions are Hamilton, scalar first (``wxyz``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -9.81])

#: Thesis eq. 1, written in the thesis's aerospace body frame (FRD).
R_FRD_CAMERA_THESIS = np.diag([-1.0, -1.0, 1.0])
#: FLU <- FRD (x kept, y and z flipped).
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
#: Thesis eq. 1 in this suite's FLU body frame: the same physical mounting.
R_BODY_CAMERA_THESIS = R_FLU_FRD @ R_FRD_CAMERA_THESIS

#: OptiTrack Motive default (y up) -> world (z up): x_W = x_M, y_W = -z_M, z_W = y_M.
R_WORLD_MOCAP_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions.

    Args:
        q_wxyz: ``(4,)`` or ``(N, 4)`` Hamilton quaternions, scalar first.

    Returns:
        ``(3, 3)`` or ``(N, 3, 3)`` rotation matrices.
    """
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternions (``wxyz``, ``w >= 0``) from ``(3, 3)`` or ``(N, 3, 3)`` rotation matrices."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()[..., [3, 0, 1, 2]]
    return np.where(q[..., :1] < 0, -q, q)


def euler_zyx_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Thesis eq. 3: ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad]).as_matrix()


def skew(w: np.ndarray) -> np.ndarray:
    """``(3, 3)`` cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(w, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
