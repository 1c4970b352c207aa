"""Error-state EKF: Jacobians, propagation, Joseph update, consistency (NEES), back-end."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import make_tiny_log
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from bench.backend import DEFAULT_BACKEND_CONF, run_backend
from bench.calib import CameraCalib, ImuSpec, LogCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Measurement
from bench.frames import GRAVITY_WORLD_MPS2, R_BODY_CAMERA_THESIS, matrix_to_quat_wxyz
from bench.fusion import models
from bench.fusion.eskf import ErrorStateEKF, ImuNoise, quat_exp, quat_mul
from bench.logio import SensorSeries, open_log
from bench.metrics import evaluate, nees
from bench.trajectory import Trajectory

NOISE = ImuNoise(1.7e-4, 2e-3, 1.9e-5, 3e-3)


def _ekf(seed: int = 0) -> ErrorStateEKF:
    rng = np.random.default_rng(seed)
    q = matrix_to_quat_wxyz(Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix())
    return ErrorStateEKF(p=rng.normal(0, 1, 3) + [0, 0, 1.5], v=rng.normal(0, 1, 3), q=q,
                         P0=np.eye(15) * 1e-4, noise=NOISE, b_g=rng.normal(0, 0.01, 3),
                         b_a=rng.normal(0, 0.1, 3))


def _perturbed(ekf: ErrorStateEKF, dx: np.ndarray) -> ErrorStateEKF:
    e = _ekf()
    e.p, e.v, e.b_g, e.b_a = ekf.p + dx[:3], ekf.v + dx[3:6], ekf.b_g + dx[9:12], ekf.b_a + dx[12:]
    e.q = quat_mul(ekf.q, quat_exp(dx[6:9]))
    return e


def _numeric_jacobian(fn, ekf: ErrorStateEKF, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(15):
        dx = np.zeros(15)
        dx[i] = eps
        cols.append((fn(_perturbed(ekf, dx)) - fn(_perturbed(ekf, -dx))) / (2 * eps))
    return np.stack(cols, axis=1)


def test_camera_velocity_jacobian():
    ekf = _ekf(1)
    w, t = np.array([0.2, -0.4, 0.9]), np.array([0.05, -0.02, 0.01])

    def h_of(e):
        return models.camera_velocity(e, R_BODY_CAMERA_THESIS, w - (e.b_g - ekf.b_g), t)[0]

    h, H, v_cam = models.camera_velocity(ekf, R_BODY_CAMERA_THESIS, w, t)
    np.testing.assert_allclose(H, _numeric_jacobian(h_of, ekf), atol=1e-6)
    # eq. 22 at level, no lever arm: the first two components of R_cb v
    lvl = _ekf()
    lvl.q = np.array([1.0, 0, 0, 0])
    h0, _, _ = models.camera_velocity(lvl, R_BODY_CAMERA_THESIS, w, np.zeros(3))
    np.testing.assert_allclose(h0, (R_BODY_CAMERA_THESIS.T @ lvl.v)[:2])


def test_range_models_and_jacobians():
    ekf = _ekf(2)
    axis = np.array([0.0, 0.0, -1.0])
    h, H = models.range_height(ekf, axis, 0.1)
    np.testing.assert_allclose(H, _numeric_jacobian(
        lambda e: models.range_height(e, axis, 0.1)[0], ekf), atol=1e-6)
    # hand case: level at p_z = 1.5 above a floor at 0.1 reads 1.4; 30 deg roll 1.4 / cos30
    e = _ekf()
    e.p = np.array([0.0, 0.0, 1.5])
    e.q = np.array([1.0, 0, 0, 0])
    assert np.isclose(models.range_height(e, axis, 0.1)[0][0], 1.4)
    e.q = matrix_to_quat_wxyz(Rotation.from_euler("x", 30, degrees=True).as_matrix())
    assert np.isclose(models.range_height(e, axis, 0.1)[0][0], 1.4 / np.cos(np.pi / 6))
    hv, Hv = models.range_vertical_velocity(ekf)
    assert hv[0] == ekf.v[2] and Hv[0, 5] == 1.0 and Hv.sum() == 1.0


def test_batch_propagation_equals_single_steps():
    rng = np.random.default_rng(3)
    gyro, acc = rng.normal(0, 0.5, (37, 3)), rng.normal(0, 1, (37, 3)) + [0, 0, 9.81]
    dt = rng.uniform(5e-4, 2e-3, 37)
    a, b = _ekf(4), _ekf(4)
    a.propagate_batch(gyro, acc, dt)
    for i in range(37):
        b.propagate(gyro[i], acc[i], dt[i])
    for name in ("p", "v", "q", "P", "acc_q", "acc_w_dt"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-10,
                                   atol=1e-13, err_msg=name)


def test_gauss_markov_states_propagate_exactly_and_are_updated():
    """The optional states: stationary variance kept, mean decaying as exp(-T / tau),
    batch = single steps, not coupled to the IMU states, and an update with ``H`` on
    them moves them."""
    rng = np.random.default_rng(5)
    gyro, acc = rng.normal(0, 0.5, (50, 3)), rng.normal(0, 1, (50, 3)) + [0, 0, 9.81]
    dt = rng.uniform(5e-4, 2e-3, 50)
    tau, sig = np.array([0.3, 2.0]), np.array([1.0, 0.5])

    def gm():
        e = _ekf(4)
        return ErrorStateEKF(p=e.p, v=e.v, q=e.q, P0=e.P, noise=NOISE, b_g=e.b_g, b_a=e.b_a,
                             gm_tau_s=tau, gm_sigma=sig)

    a, b, plain = gm(), gm(), _ekf(4)
    assert a.P.shape == (17, 17) and np.allclose(np.diag(a.P)[15:], sig ** 2)
    a.gm = b.gm = np.array([0.7, -0.2])
    a.propagate_batch(gyro, acc, dt)
    plain.propagate_batch(gyro, acc, dt)
    for i in range(50):
        b.propagate(gyro[i], acc[i], dt[i])
    for name in ("p", "v", "q", "P", "gm"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-10,
                                   atol=1e-13, err_msg=name)
    np.testing.assert_allclose(a.gm, [0.7, -0.2] * np.exp(-dt.sum() / tau), rtol=1e-12)
    np.testing.assert_allclose(np.diag(a.P)[15:], sig ** 2, rtol=1e-9)
    np.testing.assert_allclose(a.P[:15, :15], plain.P, rtol=1e-10, atol=1e-15)
    assert np.all(a.P[:15, 15:] == 0.0)
    # z = v_x + gm_0: the update splits the innovation between the two by their variances
    H = np.zeros((1, 17))
    H[0, 3], H[0, 15] = 1.0, 1.0
    before = a.gm.copy()
    out = a.update(np.array([0.5]), H, np.array([[1e-4]]))
    assert out.accepted and a.gm[0] > before[0] and a.gm[1] == before[1]
    # a 15-column H does not see them
    assert ErrorStateEKF.update(b, np.array([0.1]), H[:, :15], np.array([[1e-2]])).accepted
    np.testing.assert_allclose(b.gm, before)


def test_noise_free_imu_reproduces_a_circle():
    # constant yaw rate w, body x along the velocity: specific force from the exact motion
    r, w, h, dt, n = 1.0, 0.8, 1.0, 1e-3, 3000
    t = np.arange(n) * dt

    def state(tt):
        yaw = w * tt + np.pi / 2
        p = np.array([r * np.cos(w * tt), r * np.sin(w * tt), h])
        v = r * w * np.array([-np.sin(w * tt), np.cos(w * tt), 0.0])
        a = -r * w * w * np.array([np.cos(w * tt), np.sin(w * tt), 0.0])
        return p, v, a, Rotation.from_euler("z", yaw).as_matrix()

    p0, v0, _, R0 = state(0.0)
    ekf = ErrorStateEKF(p=p0, v=v0, q=matrix_to_quat_wxyz(R0), P0=np.eye(15) * 1e-6,
                        noise=NOISE)
    # sample each interval at its midpoint (second order), held for dt
    mids = t + dt / 2
    acc = np.stack([state(tm)[3].T @ (state(tm)[2] - GRAVITY_WORLD_MPS2) for tm in mids])
    ekf.propagate_batch(np.tile([0.0, 0.0, w], (n, 1)), acc, np.full(n, dt))
    p_end, v_end, _, R_end = state(n * dt)
    assert np.linalg.norm(ekf.p - p_end) < 2e-3  # 3 s of open-loop integration
    assert np.linalg.norm(ekf.v - v_end) < 2e-3
    assert np.allclose(ekf.R, R_end, atol=1e-9)


def test_update_is_eq26_28_joseph_form():
    ekf = _ekf(5)
    A = np.random.default_rng(5).normal(size=(15, 15))
    ekf.P = A @ A.T * 1e-3 + np.eye(15) * 1e-4
    P0, v0 = ekf.P.copy(), ekf.v.copy()
    H = np.zeros((1, 15))
    H[0, 3] = 1.0
    Rm = np.array([[0.01]])
    y = np.array([0.2])
    out = ekf.update(y, H, Rm)
    S = P0[3, 3] + 0.01
    K = P0[:, 3] / S  # eq. 26 by hand
    assert np.isclose(out.S[0, 0], S) and np.isclose(out.nis, 0.04 / S)
    assert np.isclose(ekf.v[0], v0[0] + K[3] * 0.2)  # eq. 27
    P_plain = P0 - np.outer(K, P0[3])  # eq. 28; Joseph equals it for the optimal gain
    G = np.eye(15)  # attitude reset Jacobian, tiny here
    dth = K[6:9] * 0.2
    G[6:9, 6:9] -= 0.5 * np.array([[0, -dth[2], dth[1]], [dth[2], 0, -dth[0]],
                                   [-dth[1], dth[0], 0]])
    np.testing.assert_allclose(ekf.P, G @ P_plain @ G.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


def test_gating_rejects_outliers_only_when_enabled():
    for prob, accepted in ((None, True), (0.99, False)):
        ekf = _ekf(6)
        ekf.gate_prob = prob
        H = np.zeros((2, 15))
        H[0, 3] = H[1, 4] = 1.0
        v0 = ekf.v.copy()
        out = ekf.update(np.array([5.0, -5.0]), H, np.eye(2) * 0.01)
        assert out.accepted is accepted
        assert np.allclose(ekf.v, v0) is not accepted


# ------------------------------------------------------------------ synthetic flights
@dataclass
class FakeLog:
    """What run_backend reads from a FlightLog, without frames on disk."""

    calib: LogCalib
    frame_t_ns: np.ndarray
    imu: SensorSeries
    range: SensorSeries
    groundtruth: Trajectory
    path: Path = Path("fake")
    meta: dict = field(default_factory=dict)
    name: str = "fake"

    def __len__(self) -> int:
        return len(self.frame_t_ns)


def simulate(seed: int, *, duration_s: float = 4.0, sigma_cam: float = 0.05,
             b_g_sigma: float = 0.005, b_a_sigma: float = 0.05,
             spec: ImuSpec | None = None) -> tuple[FakeLog, list]:
    """A moving, rotating flight; truth integrated independently of the filter.

    IMU (1 kHz): the true signal plus white noise and bias random walks at the densities
    of ``spec`` (default ImuSpec, stated in the log's calib); range (40 Hz) plus
    N(0, sigma_m); camera (25 Hz): ground-truth planar camera velocity plus
    N(0, sigma_cam), given as ``v_camera_mps``.
    """
    rng = np.random.default_rng(seed)
    spec = spec or ImuSpec()
    dt = 1e-3
    n = int(duration_s / dt) + 200
    t = np.arange(n) * dt
    gyro = np.stack([0.3 * np.sin(1.1 * t), 0.25 * np.sin(0.7 * t + 1), 0.2 * np.cos(0.5 * t)], 1)
    a_w = np.stack([0.5 * np.sin(0.8 * t), 0.4 * np.cos(0.6 * t), 0.1 * np.sin(1.3 * t)], 1)
    R = np.zeros((n, 3, 3))
    p, v = np.zeros((n, 3)), np.zeros((n, 3))
    R[0], p[0], v[0] = np.eye(3), [0.0, 0.0, 1.2], [0.2, -0.1, 0.0]
    step = Rotation.from_rotvec(gyro * dt).as_matrix()
    for i in range(n - 1):  # zero-order hold, as the filter integrates
        R[i + 1] = R[i] @ step[i]
        p[i + 1] = p[i] + v[i] * dt + 0.5 * a_w[i] * dt * dt
        v[i + 1] = v[i] + a_w[i] * dt
    f_b = np.einsum("nji,nj->ni", R, a_w - GRAVITY_WORLD_MPS2)
    b_g = rng.normal(0, b_g_sigma, 3) + np.cumsum(
        rng.normal(0, spec.gyro_random_walk * np.sqrt(dt), (n, 3)), 0)
    b_a = rng.normal(0, b_a_sigma, 3) + np.cumsum(
        rng.normal(0, spec.accel_random_walk * np.sqrt(dt), (n, 3)), 0)
    gyro_m = gyro + b_g + rng.normal(0, spec.gyro_noise_density / np.sqrt(dt), (n, 3))
    acc_m = f_b + b_a + rng.normal(0, spec.accel_noise_density / np.sqrt(dt), (n, 3))
    t_ns = (1_000_000_000 + np.arange(n) * 1_000_000).astype(np.int64)
    calib = LogCalib(camera=CameraCalib(width=320, height=240, fx=262.0, fy=262.0,
                                        cx=159.5, cy=119.5), imu=spec)
    cam_i = np.arange(100, n - 50, 40)  # 25 Hz on the IMU grid
    rng_i = np.arange(100, n - 50, 25)  # 40 Hz
    cos_t = R[rng_i, 2, 2]  # ray (0, 0, -1) in B against world down
    r = p[rng_i, 2] / cos_t + rng.normal(0, calib.range.sigma_m, len(rng_i))
    v_cam = np.einsum("ij,nkj,nk->ni", R_BODY_CAMERA_THESIS.T, R[cam_i], v[cam_i])[:, :2]
    z = v_cam + rng.normal(0, sigma_cam, v_cam.shape)
    ms = [Measurement.invalid(int(t_ns[cam_i[0]]))] + [
        Measurement(t_ns=int(t_ns[i]), valid=True, v_camera_mps=z[k])
        for k, i in enumerate(cam_i) if k > 0]
    gt = Trajectory(t_ns, p, matrix_to_quat_wxyz(R), v)
    log = FakeLog(calib, t_ns[cam_i], SensorSeries(t_ns, np.hstack([gyro_m, acc_m])),
                  SensorSeries(t_ns[rng_i], r[:, None]), gt)
    return log, ms


CONSISTENT = {"sigma_cam_mps": 0.05, "init_sigma_p_m": 1e-5, "init_sigma_v_mps": 1e-5,
              "init_sigma_att_rad": 1e-5}


def test_ekf_is_consistent_on_ground_truth_velocity_plus_noise():
    runs, per_k = 6, []
    for seed in range(runs):
        log, ms = simulate(seed)
        res = run_backend(log, ms, CONSISTENT)
        assert res.stats["n_cam_updates"] == len(ms) - 1
        m = evaluate(res, log.groundtruth)
        assert m["pos_rmse_m"] < 0.1
        per_k.append(_nees9(res, log.groundtruth))
    avg = np.mean(per_k, axis=0)[5:]  # Monte-Carlo average NEES at each camera time
    lo, hi = chi2.ppf([0.025, 0.975], 9 * runs) / runs
    inside = np.mean((avg >= lo) & (avg <= hi))
    assert inside > 0.85, (inside, avg.mean())
    assert 0.75 * 9 < avg.mean() < 1.25 * 9


def _nees9(res, gt: Trajectory) -> np.ndarray:
    from bench.metrics import attitude_error, resample

    g, ok = resample(gt, res.t_ns)
    assert ok.all()
    est = res.estimate
    err = np.concatenate([g.p_world_m - est.p_world_m, g.v_world_mps - est.v_world_mps,
                          attitude_error(est.q_world_body, g.q_world_body)], axis=1)
    return nees(err, res.P[:, :9, :9])


def test_overconfident_filter_fails_the_nees_check():
    # the same check must flag a filter told the camera is 10x better than it is (and
    # kept from scaling the camera by its innovations: tests/test_fusion_adapt.py)
    log, ms = simulate(0)
    res = run_backend(log, ms, {**CONSISTENT, "sigma_cam_mps": 0.005, "cam_adapt": False})
    assert _nees9(res, log.groundtruth)[5:].mean() > 2 * 9


def test_range_vz_model_and_gating_run():
    log, ms = simulate(1, duration_s=2.0)
    res = run_backend(log, ms, {**CONSISTENT, "range_model": "vz", "gating": True})
    assert res.stats["n_range_updates"] > 50
    assert res.conf["range_model"] == "vz" and res.conf["noise_source"]["sigma_range_m"] == "log"
    assert evaluate(res, log.groundtruth)["vel_rmse_z_mps"] < 0.2


# ------------------------------------------------------------------ the real log format
def _disp_measurements(log, v_cam: np.ndarray, h: float) -> list[Measurement]:
    cam = log.calib.camera
    ms = [Measurement.invalid(int(log.frame_t_ns[0]))]
    for k in range(1, len(log)):
        dt = (log.frame_t_ns[k] - log.frame_t_ns[k - 1]) * 1e-9
        disp = -np.array([cam.fx, cam.fy]) * v_cam * dt / h  # eq. 16 inverted
        ms.append(Measurement(t_ns=int(log.frame_t_ns[k]), valid=True, disp_px=disp))
    return ms


def test_backend_on_tiny_log_exact_disp(tmp_path):
    log = open_log(make_tiny_log(tmp_path, n_frames=20, v_world_mps=(0.3, -0.1)))
    ms = _disp_measurements(log, np.array([-0.3, -0.1]), 1.0)  # R_cb @ (0.3, -0.1, 0)
    res = run_backend(log, ms)
    assert res.P.shape == (20, 15, 15) and res.estimate.p_world_m.shape == (20, 3)
    assert np.isnan(res.v_camera_mps[0]).all()
    np.testing.assert_allclose(res.v_world_meas_mps[1:], np.tile([0.3, -0.1, 0.0], (19, 1)),
                               atol=1e-9)
    m = evaluate(res, log.groundtruth)
    assert m["pos_rmse_m"] < 1e-6 and m["meas_vel_rmse_mps"] < 1e-9
    assert res.stats["n_thesis"] == 19 and res.ekf_time_s > 0
    for k in DEFAULT_BACKEND_CONF:
        assert k in res.conf
    assert res.conf["gyro_noise_density"] == log.calib.imu.gyro_noise_density


def test_backend_uses_sigma_px_and_rejects_bad_input(tmp_path):
    log = open_log(make_tiny_log(tmp_path, n_frames=8))
    ms = _disp_measurements(log, np.array([-0.3, -0.1]), 1.0)
    with pytest.raises(BenchError, match="measurements"):
        run_backend(log, ms + ms[-1:])
    with pytest.raises(BenchError, match="has t_ns"):
        run_backend(log, ms[1:])
    short = run_backend(log, ms[:5])  # a prefix of the frames (--max-frames)
    assert short.P.shape == (5, 15, 15) and len(short.estimate) == 5
    with pytest.raises(ParameterError):
        run_backend(log, ms, {"derotation": "wrong"})
    with pytest.raises(ParameterError):
        run_backend(log, ms, {"sigma_cam_mps": -1.0})
    with pytest.raises(ParameterError):
        run_backend(log, ms, {"no_such_key": 1})
    # the method's sigma_px sets the noise: 0.5 px at 1 m, f = 131 px, 30 Hz is 0.11 m/s
    ms2 = [ms[0]] + [Measurement(t_ns=m.t_ns, valid=True, disp_px=m.disp_px,
                                 sigma_px=np.array([0.5, 0.5])) for m in ms[1:]]
    fixed = {"cam_noise": "fixed"}  # v0.2: sigma_cam_mps, or sigma_px converted
    a, b = run_backend(log, ms, fixed), run_backend(log, ms2, fixed)
    assert np.isclose(a.stats["sigma_cam_mean_mps"], 0.05)
    cam = log.calib.camera
    assert np.isclose(b.stats["sigma_cam_mean_mps"], 1.0 * 0.5 / (cam.fx / 30.0), rtol=1e-6)
    assert b.P[-1, 3, 3] > a.P[-1, 3, 3]
    # per-frame noise (default): the same conversion, plus the (here small) range term,
    # times the frame-to-frame correlation's factor sqrt((1 + rho) / (1 - rho))
    c = run_backend(log, ms2, {"cam_floor_px": 0.0, "cam_time_corr": 0.0})
    assert np.isclose(c.stats["sigma_cam_mean_mps"], 1.0 * 0.5 / (cam.fx / 30.0), rtol=1e-2)
    c5 = run_backend(log, ms2, {"cam_floor_px": 0.0, "cam_time_corr": 0.5})
    assert np.isclose(c5.stats["sigma_cam_mean_mps"], c.stats["sigma_cam_mean_mps"] * 3 ** 0.5,
                      rtol=1e-2)
    assert c.stats["n_cam_cov"] == len(ms) - 1
    # an invalid frame is skipped, not fused
    ms3 = list(ms)
    ms3[4] = Measurement.invalid(ms[4].t_ns)
    d = run_backend(log, ms3)
    assert d.stats["n_cam_invalid"] == 1 and np.isnan(d.v_camera_mps[4]).all()


@pytest.mark.slow
def test_default_suite_groundtruth_velocity_plus_noise():
    """The fusion alone on default-suite logs: ``pytest -m slow -s`` prints the figures.

    Generates the default suite where it is missing or stale (about a minute, cached), so
    the check always runs: CI runs it on a fresh machine (``.ci/run``).
    """
    from bench.backend import groundtruth_measurements
    from bench.suites import suite_logs

    paths = suite_logs("default", generate=True, progress=False)
    assert len(paths) == 4
    for path in paths:
        log = open_log(path)
        for seed in range(3):
            # the oracle's noise is white: the slow-error states are off, as the model
            # that matches it (tests/test_fusion_model.py has the slow case)
            res = run_backend(log, groundtruth_measurements(log, sigma_mps=0.05, seed=seed),
                              {"sigma_cam_mps": 0.05, "cam_bias_frac": 0.0})
            m = evaluate(res, log.groundtruth)
            print(f"{log.name} seed {seed}: pos_rmse_m {m['pos_rmse_m']:.4f} "
                  f"(x {m['pos_rmse_x_m']:.4f} y {m['pos_rmse_y_m']:.4f} "
                  f"z {m['pos_rmse_z_m']:.4f}) vel_rmse_mps {m['vel_rmse_mps']:.4f} "
                  f"nees_mean {m['nees_mean']:.2f} in95 {m['nees_frac_in_95']:.2f} "
                  f"ekf {res.ekf_time_s:.2f} s wall / {res.stats['loop_cpu_s']:.2f} s cpu "
                  f"for {res.stats['n_imu_samples']} IMU samples")
            assert m["pos_rmse_m"] < 0.15, (log.name, m["pos_rmse_m"])
            assert m["nees_frac_in_95"] > 0.7 and m["nees_mean"] < 2 * 9, (log.name, m)


def test_backend_exact_derotation_uses_per_feature_data(tmp_path):
    log = open_log(make_tiny_log(tmp_path, n_frames=10))
    base = _disp_measurements(log, np.array([-0.3, -0.1]), 1.0)
    pts = np.random.default_rng(0).uniform([10, 10], [150, 90], (40, 2))
    ms = [base[0]] + [Measurement(t_ns=m.t_ns, valid=True, disp_px=m.disp_px, points_px=pts,
                                  flow_px=np.tile(m.disp_px, (40, 1))) for m in base[1:]]
    res = run_backend(log, ms, {"derotation": "exact"})
    assert res.stats["n_exact"] == 9 and res.conf["derotation"] == "exact"
    np.testing.assert_allclose(res.v_camera_mps[1:], np.tile([-0.3, -0.1], (9, 1)), atol=1e-9)
    res = run_backend(log, base, {"derotation": "exact"})  # no per-feature data: fallback
    assert res.stats["n_exact"] == 0 and res.stats["n_thesis"] == 9
