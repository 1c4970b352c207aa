"""Every alignment recovers a known transform applied to a trajectory."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.align import Alignment, compute_alignment, umeyama
from bench.errors import BenchError
from bench.frames import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.trajectory import Trajectory


def fake_trajectory(n: int = 200, seed: int = 0) -> Trajectory:
    """A 3-D wiggle with varying attitude and its velocity."""
    t = np.linspace(0.0, 10.0, n)
    p = np.stack([np.sin(0.7 * t) * 2, np.cos(0.4 * t), 1 + 0.3 * np.sin(1.3 * t)], 1)
    rng = np.random.default_rng(seed)
    q = matrix_to_quat_wxyz(Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix())
    v = np.gradient(p, t, axis=0)
    return Trajectory((t * 1e9).astype(np.int64) + 5, p, q, v)


def _moved(traj: Trajectory, R: np.ndarray, t: np.ndarray, s: float) -> Trajectory:
    return Alignment("known", R, t, s).apply(traj)


CASES = {
    "se3": (Rotation.from_euler("zyx", [40, -20, 10], degrees=True).as_matrix(), 1.0),
    "sim3": (Rotation.from_euler("zyx", [-70, 5, 30], degrees=True).as_matrix(), 1.7),
    "posyaw": (Rotation.from_euler("z", 123, degrees=True).as_matrix(), 1.0),
    "origin": (Rotation.from_euler("zyx", [10, 20, 30], degrees=True).as_matrix(), 1.0),
}


@pytest.mark.parametrize("method", sorted(CASES))
def test_alignment_recovers_known_transform(method):
    gt = fake_trajectory()
    R, s = CASES[method]
    t = np.array([1.5, -2.0, 0.4])
    # est is gt moved by the inverse: aligning est onto gt must recover (R, t, s)
    est = _moved(gt, R.T / 1.0, -R.T @ t / s, 1.0 / s)
    al = compute_alignment(est, gt, method)
    np.testing.assert_allclose(al.R, R, atol=1e-9)
    np.testing.assert_allclose(al.t, t, atol=1e-9)
    assert np.isclose(al.s, s)
    back = al.apply(est)
    np.testing.assert_allclose(back.p_world_m, gt.p_world_m, atol=1e-9)
    np.testing.assert_allclose(back.v_world_mps, gt.v_world_mps, atol=1e-9)
    dR = quat_wxyz_to_matrix(back.q_world_body) @ np.swapaxes(
        quat_wxyz_to_matrix(gt.q_world_body), 1, 2)
    np.testing.assert_allclose(dR, np.broadcast_to(np.eye(3), dR.shape), atol=1e-9)


def test_none_is_identity_and_posyaw_keeps_roll_pitch():
    gt = fake_trajectory()
    al = compute_alignment(gt, gt, "none")
    assert np.allclose(al.R, np.eye(3)) and np.allclose(al.t, 0) and al.s == 1.0
    # a tilt cannot be explained by posyaw: residual remains; se3 removes it
    R = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    est = _moved(gt, R, np.zeros(3), 1.0)
    res = compute_alignment(est, gt, "posyaw").apply(est).p_world_m - gt.p_world_m
    assert np.abs(res).max() > 0.05
    res = compute_alignment(est, gt, "se3").apply(est).p_world_m - gt.p_world_m
    assert np.abs(res).max() < 1e-9


def test_noisy_umeyama_close_and_degenerate_inputs_raise():
    gt = fake_trajectory()
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    src = gt.p_world_m @ R.T + rng.normal(0, 1e-3, gt.p_world_m.shape)
    R_est, _, s = umeyama(src, gt.p_world_m, with_scale=True)
    assert np.allclose(R_est, R.T, atol=1e-3) and abs(s - 1) < 1e-3
    line = Trajectory(gt.t_ns, np.outer(np.arange(len(gt)), [1.0, 0, 0]), gt.q_world_body)
    with pytest.raises(BenchError, match="degenerate"):
        compute_alignment(line, line, "se3")
    with pytest.raises(BenchError, match="unknown alignment"):
        compute_alignment(gt, gt, "affine")
