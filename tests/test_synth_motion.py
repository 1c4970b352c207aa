"""Motion and sensors: smoothness, the dynamics' attitude, IMU integrates back, range."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.calib import ImuSpec, MocapSpec, RangeSpec
from bench.errors import DatasetError
from bench.frames import GRAVITY_WORLD_MPS2
from bench.synth.motion import KINDS, Motion, MotionParams
from bench.synth.sensors import imu_samples, mocap_samples, range_samples


@pytest.mark.parametrize("kind", KINDS)
def test_derivatives_are_consistent(kind: str) -> None:
    m = Motion(MotionParams(kind, 0.7, 8.0, seed=3))
    t = np.arange(0.0, 8.0, 1e-3)
    p, v, a = m.kinematics(t)
    assert np.abs(np.gradient(p, t, axis=0) - v)[2:-2].max() < 1e-5
    assert np.abs(np.gradient(v, t, axis=0) - a)[2:-2].max() < 1e-4
    # C2 and smooth jerk: no jumps in acceleration between samples.
    assert np.abs(np.diff(a, axis=0)).max() < 0.02


@pytest.mark.parametrize(("kind", "speed"), [("line1d", 0.3), ("circle", 0.5), ("spiral", 0.7)])
def test_commanded_speed_and_altitude(kind: str, speed: float) -> None:
    m = Motion(MotionParams(kind, speed, 12.0, jitter_pos_m=0.0, jitter_att_rad=0.0))
    t = np.arange(4.0, 12.0, 0.01)
    p, v, _ = m.kinematics(t)
    hs = np.linalg.norm(v[:, :2], axis=1)
    if kind == "line1d":
        assert hs.max() == pytest.approx(speed, rel=1e-3)  # peak of the back-and-forth
    else:
        assert np.allclose(hs, speed, rtol=1e-6)  # cruise
    assert abs(p[:, 2].mean() - 1.0) < 0.1
    assert Motion(MotionParams(kind, speed, 12.0)).kinematics(np.zeros(1))[1][0] == \
        pytest.approx(np.zeros(3), abs=0.05)  # starts from hover


def test_attitude_tilts_to_accelerate() -> None:
    m = Motion(MotionParams("circle", 0.7, 10.0, jitter_pos_m=0.0, jitter_att_rad=0.0))
    t = np.linspace(0.0, 10.0, 500)
    _, _, a = m.kinematics(t)
    z_body = m.rotation(t).apply([0.0, 0.0, 1.0])
    thrust = a - GRAVITY_WORLD_MPS2
    assert np.allclose(z_body, thrust / np.linalg.norm(thrust, axis=1, keepdims=True), atol=1e-9)
    # Circle: body x along the velocity (heading follows the path) once cruising.
    _, v, _ = m.kinematics(t[t > 4])
    x_body = m.rotation(t[t > 4]).apply([1.0, 0.0, 0.0])
    cosang = np.sum(x_body[:, :2] * v[:, :2], 1) / np.linalg.norm(v[:, :2], axis=1)
    assert cosang.min() > 0.99


def test_body_rates_match_attitude_derivative() -> None:
    m = Motion(MotionParams("spiral", 0.5, 6.0, seed=1))
    t = np.arange(1.0, 5.0, 0.05)
    w = m.body_rates(t)
    dt = 1e-4
    dR = (m.rotation(t).inv() * m.rotation(t + dt)).as_rotvec() / dt
    assert np.abs(w - dR).max() < 1e-3  # forward difference of step 1e-4 s


@pytest.mark.parametrize("kind", KINDS)
def test_imu_integrates_back_to_ground_truth(kind: str) -> None:
    """Noise-free IMU from the true initial state reproduces 1 s of flight."""
    m = Motion(MotionParams(kind, 0.7, 8.0, seed=2))
    spec = ImuSpec()
    dt = 1.0 / spec.rate_hz
    t = np.arange(3.0, 4.0 + dt / 2, dt)
    p, v, a = m.kinematics(t)
    rot = m.rotation(t)
    imu, _ = imu_samples(t, rot, a, m.body_rates(t), spec, np.random.default_rng(0),
                         noise=False)
    R = rot[0]
    pi, vi = p[0].copy(), v[0].copy()
    for k in range(len(t) - 1):
        # Trapezoidal rates and specific force: second-order accurate.
        R_next = R * Rotation.from_rotvec(0.5 * (imu[k, :3] + imu[k + 1, :3]) * dt)
        acc0 = R.apply(imu[k, 3:]) + GRAVITY_WORLD_MPS2
        acc1 = R_next.apply(imu[k + 1, 3:]) + GRAVITY_WORLD_MPS2
        pi = pi + vi * dt + (2 * acc0 + acc1) / 6 * dt**2
        vi = vi + 0.5 * (acc0 + acc1) * dt
        R = R_next
    assert np.linalg.norm(pi - p[-1]) < 1e-4
    assert np.linalg.norm(vi - v[-1]) < 1e-4
    assert (R.inv() * rot[-1]).magnitude() < 1e-5


def test_imu_noise_has_datasheet_density() -> None:
    spec = ImuSpec()
    t = np.arange(0.0, 20.0, 1e-3)
    rot = Rotation.identity(len(t))
    imu, _ = imu_samples(t, rot, np.zeros((len(t), 3)), np.zeros((len(t), 3)), spec,
                         np.random.default_rng(1), bias_init_sigma=(0.0, 0.0))
    white = np.diff(imu, axis=0) / np.sqrt(2)  # differencing removes the slow bias walk
    assert np.std(white[:, :3]) == pytest.approx(spec.gyro_noise_density / np.sqrt(1e-3),
                                                 rel=0.05)
    assert np.std(white[:, 3:]) == pytest.approx(spec.accel_noise_density / np.sqrt(1e-3),
                                                 rel=0.05)
    assert np.allclose(imu[:, 3:].mean(0), [0, 0, 9.81], atol=0.05)  # +g up at rest


def test_range_is_altitude_over_cos_tilt() -> None:
    m = Motion(MotionParams("circle", 0.7, 6.0, seed=4))
    t = np.arange(0.0, 6.0, 0.025)
    p = m.kinematics(t)[0]
    rot = m.rotation(t)
    valid, r = range_samples(p, rot, RangeSpec(), np.random.default_rng(0), noise=False)
    cos_tilt = rot.apply([0.0, 0.0, 1.0])[:, 2]
    assert valid.all()
    assert np.allclose(r * cos_tilt, p[:, 2], atol=1e-12)
    assert (r > p[:, 2]).any()  # tilt lengthens the slant range
    spec = RangeSpec(max_m=1.0)
    valid, _ = range_samples(p, rot, spec, np.random.default_rng(0), noise=False)
    assert not valid.all() and valid.any()  # readings beyond max_m are dropped
    # A box under the sensor shortens the reading.
    valid, rb = range_samples(p, rot, RangeSpec(), np.random.default_rng(0), noise=False,
                              height_fn=lambda xy: np.full(len(xy), 0.2))
    assert np.allclose(rb * cos_tilt, p[:, 2] - 0.2, atol=1e-9)


def test_mocap_frame_and_noise() -> None:
    m = Motion(MotionParams("line2d", 0.5, 4.0))
    t = np.arange(0.0, 4.0, 1 / 120)
    p, v, _ = m.kinematics(t)
    rot = m.rotation(t)
    spec = MocapSpec()
    gt = mocap_samples(p, rot, v, spec, np.random.default_rng(0))
    R_wm = spec.R_world_mocap
    assert np.allclose(gt[:, :3] @ R_wm.T, p, atol=2e-3)  # sub-mm noise, y-up frame
    assert 1e-4 < np.std(gt[:, :3] @ R_wm.T - p) < 1e-3
    assert np.allclose(gt[:, 7:] @ R_wm.T, v, atol=1e-12)  # exact velocity
    assert np.allclose(gt[:, 1], p[:, 2], atol=2e-3)  # mocap y is world up


def test_bad_trajectory_is_a_dataset_error() -> None:
    with pytest.raises(DatasetError, match="unknown trajectory"):
        Motion(MotionParams("zigzag", 0.5, 5.0))


@pytest.mark.parametrize("speed", [1.0, 1.5])
def test_aggressive_path_speed_extent_and_body_rates(speed: float) -> None:
    m = Motion(MotionParams("aggressive", speed, 30.0, hover_s=0.3, ramp_s=0.7,
                            amplitude_m=0.6, jitter_pos_m=0.0, seed=13))
    t = np.arange(1.0, 30.0, 2e-3)
    p, v, a = m.kinematics(t)
    hs = np.linalg.norm(v[:, :2], axis=1)
    assert np.sqrt(np.mean(hs**2)) == pytest.approx(speed, rel=0.1)  # rms = commanded
    assert np.abs(p[:, :2]).max() <= 0.6 + 1e-9
    w = np.linalg.norm(m.body_rates(t), axis=1)
    # Aggressive but flyable: rates of a few rad/s, tilt below 50 degrees.
    assert 0.5 * speed < w.max() < 4.0 * speed
    up = m.rotation(t).apply([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(up[:, 2])).max() < 50
    thrust = (a - GRAVITY_WORLD_MPS2) / np.linalg.norm(a - GRAVITY_WORLD_MPS2, axis=1)[:, None]
    assert np.abs(up - thrust).max() < 0.02  # body z along a - g (attitude jitter only)
    other = Motion(MotionParams("aggressive", speed, 30.0, seed=14)).kinematics(t)[0]
    assert np.abs(other - p).max() > 0.1  # the seed shapes the path
