"""The shared back-end: one ESKF IMU step, one camera update, and a short fusion run.

These are excluded from every method's ms/frame and reported here instead.
"""

from __future__ import annotations

import numpy as np
import pytest


def _filter():
    eskf = pytest.importorskip("bench.fusion.eskf")
    noise = eskf.ImuNoise(1e-3, 2e-2, 1e-5, 1e-3)
    return eskf.ErrorStateEKF(p=np.array([0.0, 0.0, 1.0]), v=np.array([0.5, 0.2, 0.0]),
                              q=np.array([1.0, 0.0, 0.0, 0.0]), P0=np.eye(15) * 1e-4,
                              noise=noise)


N_IMU_PER_FRAME = 33  # 1 kHz IMU, 30 Hz camera
# Sub-millisecond rounds: their normalised ratio spread up to 1.37x between identical runs
# on the shared machine (the reference op's 1.04x), so the guard gives them more room.
MICRO_GUARD_THRESHOLD = 1.75


def test_ekf_propagate_frame(benchmark, perf) -> None:
    """Propagation over one camera interval: 33 IMU samples at 1 kHz (batched if the
    filter has ``propagate_batch``, else one ``propagate`` per sample)."""
    ekf = _filter()
    rng = np.random.default_rng(0)
    gyro = 0.02 * rng.standard_normal((N_IMU_PER_FRAME, 3))
    accel = np.array([0.0, 0.0, 9.81]) + 0.1 * rng.standard_normal((N_IMU_PER_FRAME, 3))
    dt = np.full(N_IMU_PER_FRAME, 1e-3)
    batched = hasattr(ekf, "propagate_batch")

    def step() -> None:
        if batched:
            ekf.propagate_batch(gyro, accel, dt)
        else:
            for i in range(N_IMU_PER_FRAME):
                ekf.propagate(gyro[i], accel[i], dt[i])

    benchmark.group = "backend:ekf"
    perf.run(benchmark, step, "micro", backend="numpy", state_dim=15,
             n_imu=N_IMU_PER_FRAME, propagation="batch" if batched else "loop",
             guard_threshold=MICRO_GUARD_THRESHOLD)


def test_ekf_camera_update(benchmark, perf) -> None:
    """One camera-velocity update: eq. 22 prediction + Jacobian, then the EKF update."""
    models = pytest.importorskip("bench.fusion.models")
    from bench.frames import R_BODY_CAMERA_THESIS

    ekf = _filter()
    w, t_bc = np.zeros(3), np.zeros(3)
    R = np.diag([0.05 ** 2, 0.05 ** 2])
    z = np.array([-0.2, 0.5])

    def update() -> None:
        hx, H, _ = models.camera_velocity(ekf, R_BODY_CAMERA_THESIS, w, t_bc)
        ekf.update(z - hx, H, R)

    benchmark.group = "backend:ekf"
    perf.run(benchmark, update, "micro", backend="numpy", state_dim=15, meas_dim=2,
             guard_threshold=MICRO_GUARD_THRESHOLD)


@pytest.fixture(scope="module")
def fusion_inputs(tiny_log_640, calib):
    """The 640x400 tiny log and orb_lk's measurements on it (computed once, untimed)."""
    from bench.logio import open_log
    from bench.registry import discover

    info = discover().get("orb_lk")
    if info is None or not info.available:
        pytest.skip("orb_lk unavailable: no measurements to fuse")
    log = open_log(tiny_log_640)
    est = info.load()()
    est.reset(log.calib.camera)
    return log, [est.process(f) for f in log.iter_frames()]


def test_fusion_run(benchmark, perf, fusion_inputs) -> None:
    """``run_backend`` over the 12-frame log (0.37 s: ~470 IMU steps, 15 range and 11
    camera updates), measurements given."""
    backend = pytest.importorskip("bench.backend")
    log, ms = fusion_inputs
    benchmark.group = "backend:fusion"
    res = perf.run(benchmark, backend.run_backend, "fusion", args_fn=lambda: (log, ms),
                   backend="numpy", n_frames=len(ms), n_imu=int(len(log.imu.t_ns)))
    assert np.isfinite(res.estimate.v_world_mps).all()
