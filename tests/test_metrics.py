"""Metrics: RMSE by hand, resampling (linear / slerp / max gap), drift, NEES, evaluate keys."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2
from test_align import fake_trajectory

from bench.errors import BenchError
from bench.frames import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from bench.metrics import (
    attitude_error,
    evaluate_trajectories,
    nees,
    relative_drift,
    resample,
    rmse,
)
from bench.trajectory import Trajectory


def test_rmse_hand_computed():
    # errors (3, 4, 0) and (0, 0, 0): sqrt((25 + 0) / 2)
    assert np.isclose(rmse(np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])), np.sqrt(12.5))
    assert np.isclose(rmse(np.array([1.0, -1.0, 1.0, -1.0])), 1.0)
    assert np.isnan(rmse(np.zeros((0, 3))))


def _two_sample_gt(gap_s: float) -> Trajectory:
    q0 = matrix_to_quat_wxyz(np.eye(3))
    q1 = matrix_to_quat_wxyz(Rotation.from_euler("z", 90, degrees=True).as_matrix())
    t = np.array([0, int(gap_s * 1e9)], np.int64) + 10**18  # epoch-like ns survive
    return Trajectory(t, np.array([[0.0, 0, 0], [2.0, 4.0, -2.0]]), np.stack([q0, q1]),
                      np.array([[0.0, 0, 0], [1.0, 1.0, 1.0]]))


def test_resample_linear_slerp_and_gaps():
    gt = _two_sample_gt(0.04)
    t = gt.t_ns[0] + np.array([0, 10_000_000, 30_000_000, 40_000_000, 50_000_000])
    out, mask = resample(gt, t, max_gap_s=0.05)
    assert mask.tolist() == [True, True, True, True, False]  # past the end: dropped
    np.testing.assert_allclose(out.p_world_m[1], [0.5, 1.0, -0.5])  # linear, 1/4 of the way
    np.testing.assert_allclose(out.v_world_mps[2], [0.75, 0.75, 0.75])
    yaw = Rotation.from_matrix(quat_wxyz_to_matrix(out.q_world_body)).as_euler("zyx")[:, 0]
    np.testing.assert_allclose(np.rad2deg(yaw), [0.0, 22.5, 67.5, 90.0], atol=1e-9)  # slerp
    # a 0.2 s GT dropout: nothing is interpolated across it, even near one end
    gt = _two_sample_gt(0.2)
    _, mask = resample(gt, gt.t_ns[0] + np.array([0, 20_000_000, 100_000_000, 200_000_000]),
                       max_gap_s=0.05)
    assert mask.tolist() == [True, False, False, True]
    _, mask = resample(gt, gt.t_ns[0] + np.array([100_000_000]), max_gap_s=None)
    assert mask.all()


def test_drift_hand_computed():
    # straight 10 m line; the estimate over-scales by 2 %: every segment errs 2 % of length
    s = np.linspace(0.0, 10.0, 101)
    gt = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    drift, path = relative_drift(gt * 1.02, gt)
    assert np.isclose(path, 10.0) and np.isclose(drift, 2.0)
    assert np.isnan(relative_drift(gt[:3] * 0.01, gt[:3] * 0.01)[0])  # 2 cm: too short


def test_nees_hand_computed_and_attitude_error_convention():
    err = np.array([[1.0, 2.0], [0.0, 3.0]])
    P = np.stack([np.diag([1.0, 4.0]), np.diag([2.0, 9.0])])
    np.testing.assert_allclose(nees(err, P), [1.0 + 1.0, 1.0])
    R_e = Rotation.from_euler("zyx", [10, 20, 30], degrees=True).as_matrix()
    d = np.array([0.01, -0.02, 0.03])
    R_g = R_e @ Rotation.from_rotvec(d).as_matrix()  # true = nominal Exp(dtheta)
    np.testing.assert_allclose(attitude_error(matrix_to_quat_wxyz(R_e)[None],
                                              matrix_to_quat_wxyz(R_g)[None])[0], d, atol=1e-12)


def test_evaluate_trajectories_keys_and_values():
    gt = fake_trajectory()
    rng = np.random.default_rng(0)
    off = np.array([0.1, -0.2, 0.05])
    est = Trajectory(gt.t_ns, gt.p_world_m + off, gt.q_world_body,
                     gt.v_world_mps + rng.normal(0, 0.1, gt.v_world_mps.shape))
    m = evaluate_trajectories(est, gt)
    assert m["align"] == "none" and m["n_samples"] == len(gt)
    assert np.isclose(m["pos_rmse_m"], np.linalg.norm(off))
    assert np.isclose(m["pos_rmse_xy_m"], np.linalg.norm(off[:2]))
    for k, v in zip(("x", "y", "z"), off, strict=True):
        assert np.isclose(m[f"pos_rmse_{k}_m"], abs(v))
    assert 0.12 < m["vel_rmse_mps"] < 0.16  # planar: sqrt(2) * 0.1
    assert np.isnan(m["nees_mean"]) and np.isnan(m["meas_vel_rmse_mps"])
    assert np.isclose(m["drift_pct"], 0.0)  # a constant offset does not drift
    # origin alignment removes the offset; NEES needs the unaligned estimate
    m = evaluate_trajectories(est, gt, align="origin")
    assert m["pos_rmse_m"] < 1e-9 and m["align"] == "origin"


def test_evaluate_nees_fraction_with_consistent_errors():
    gt = fake_trajectory(n=2000)
    rng = np.random.default_rng(3)
    sig = np.repeat([0.05, 0.02, 0.01], 3)
    P = np.tile(np.diag(np.concatenate([sig, np.full(6, 1e-3)]) ** 2), (len(gt), 1, 1))
    e = rng.normal(0, 1, (len(gt), 9)) * sig
    R = quat_wxyz_to_matrix(gt.q_world_body) @ Rotation.from_rotvec(-e[:, 6:]).as_matrix()
    est = Trajectory(gt.t_ns, gt.p_world_m - e[:, :3], matrix_to_quat_wxyz(R),
                     gt.v_world_mps - e[:, 3:6])
    m = evaluate_trajectories(est, gt, P=P)
    assert abs(m["nees_mean"] - 9) < 0.5 and abs(m["nees_pos_mean"] - 3) < 0.25
    assert abs(m["nees_frac_in_95"] - 0.95) < 0.02
    assert np.isclose(chi2.ppf(0.975, 9), 19.0228, atol=1e-3)
    m = evaluate_trajectories(est, gt, P=P * 4)  # over-cautious by 2x in sigma
    assert abs(m["nees_mean"] - 9 / 4) < 0.2


def test_evaluate_refuses_disjoint_clocks():
    gt = fake_trajectory()
    est = Trajectory(gt.t_ns + 10**12, gt.p_world_m, gt.q_world_body)
    with pytest.raises(BenchError, match="clocks"):
        evaluate_trajectories(est, gt)


def test_a_flow_measurement_is_scored_against_the_intervals_mean():
    """On a circle at 1 m/s, 1 m radius, 30 Hz: a measurement equal to the frame
    interval's mean velocity scores zero against the interval mean (``meas_interval``),
    and half an interval of centripetal acceleration, 1/60 m/s, against the instant."""
    t = np.arange(0, 3.0, 1e-3)
    ang = t  # 1 rad/s on a 1 m circle: 1 m/s, centripetal 1 m/s^2
    p = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(t)], axis=1)
    v = np.stack([-np.sin(ang), np.cos(ang), np.zeros_like(t)], axis=1)
    q = np.tile(matrix_to_quat_wxyz(np.eye(3)), (len(t), 1))
    gt = Trajectory((t * 1e9).astype(np.int64), p, q, v)
    tf = np.arange(0.1, 2.9, 1 / 30)
    i = np.searchsorted(t, tf - 1e-9)
    est = Trajectory(gt.t_ns[i], p[i], q[i], v[i])
    meas = np.full((len(i), 3), np.nan)
    meas[1:] = 0.5 * (v[i[1:]] + v[i[:-1]])
    inst = evaluate_trajectories(est, gt, v_meas_world_mps=meas)
    mean = evaluate_trajectories(est, gt, v_meas_world_mps=meas, meas_interval=True)
    assert mean["meas_vel_rmse_mps"] < 1e-6
    assert inst["meas_vel_rmse_mps"] == pytest.approx(1 / 60, rel=0.01)
