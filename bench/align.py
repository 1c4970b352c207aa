"""Trajectory alignment, stated with every metric: none / origin / posyaw / se3 / sim3.

Each method returns the similarity ``x_gt ~= s R x_est + t`` that best maps the estimate
onto ground truth sampled at the same times:

* ``none``: identity; the thesis's setting (initial pose known) and the default.
* ``origin``: the first estimated pose is moved onto the first ground-truth pose (SE(3)).
* ``posyaw``: 4-DoF, translation + rotation about world z, least squares; the
  unobservable directions of a visual-inertial estimate (gravity fixes roll and pitch).
* ``se3``: 6-DoF rigid least squares (Umeyama 1991 without scale).
* ``sim3``: 7-DoF similarity (Umeyama 1991), for scale-ambiguous estimates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError
from bench.frames import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.trajectory import Trajectory

ALIGNMENTS = ("none", "origin", "posyaw", "se3", "sim3")


@dataclass(frozen=True)
class Alignment:
    """``x_gt = s * R @ x_est + t``: ``R (3, 3)``, ``t (3,)`` metres, ``s`` scale."""

    method: str
    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory moved by this alignment (positions, attitudes, velocities)."""
        p = self.s * traj.p_world_m @ self.R.T + self.t
        q = matrix_to_quat_wxyz(self.R[None] @ quat_wxyz_to_matrix(traj.q_world_body))
        v = None if traj.v_world_mps is None else self.s * traj.v_world_mps @ self.R.T
        return Trajectory(traj.t_ns, p, q, v)

    def apply_vectors(self, v: np.ndarray) -> np.ndarray:
        """``(N, 3)`` free vectors (velocities) moved by this alignment."""
        return self.s * np.asarray(v) @ self.R.T


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool) -> tuple[np.ndarray,
                                                                            np.ndarray, float]:
    """Least-squares ``dst ~= s R src + t`` (Umeyama 1991).

    Args:
        src, dst: ``(N, 3)`` corresponding points.
        with_scale: estimate ``s`` (Sim(3)) or fix it to 1 (SE(3)).

    Returns:
        ``(R (3, 3), t (3,), s)``.
    """
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise BenchError("alignment is degenerate: the trajectory is (nearly) a line or a "
                         "point; use --align none, origin or posyaw")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs ** 2).sum() / len(src))
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def posyaw(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares yaw rotation about z and translation: ``dst ~= Rz src + t``.

    Closed form: the yaw maximising ``sum(dst_xy . Rz src_xy)`` over centred points.
    """
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    num = float(np.sum(xs[:, 0] * xd[:, 1] - xs[:, 1] * xd[:, 0]))
    den = float(np.sum(xs[:, 0] * xd[:, 0] + xs[:, 1] * xd[:, 1]))
    yaw = np.arctan2(num, den) if (abs(num) + abs(den)) > 1e-12 else 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, mu_d - R @ mu_s


def compute_alignment(est: Trajectory, gt: Trajectory, method: str) -> Alignment:
    """Alignment of ``est`` onto ``gt`` (same length, same timestamps).

    Raises:
        BenchError: unknown method, or too few samples for it.
    """
    if method not in ALIGNMENTS:
        raise BenchError(f"unknown alignment {method!r} (choose from {', '.join(ALIGNMENTS)})")
    n = len(est)
    need = {"none": 0, "origin": 1, "posyaw": 2, "se3": 3, "sim3": 3}[method]
    if n < need:
        raise BenchError(f"alignment {method} needs at least {need} samples, got {n}")
    if method == "none":
        return Alignment(method, np.eye(3), np.zeros(3))
    if method == "origin":
        R_g = quat_wxyz_to_matrix(gt.q_world_body[0])
        R_e = quat_wxyz_to_matrix(est.q_world_body[0])
        R = R_g @ R_e.T
        return Alignment(method, R, gt.p_world_m[0] - R @ est.p_world_m[0])
    if method == "posyaw":
        R, t = posyaw(est.p_world_m, gt.p_world_m)
        return Alignment(method, R, t)
    R, t, s = umeyama(est.p_world_m, gt.p_world_m, with_scale=method == "sim3")
    return Alignment(method, R, t, s)
