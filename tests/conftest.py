"""Shared test fixtures: a tiny, exact synthetic log written with the real LogWriter."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.calib import CameraCalib, LogCalib
from bench.frames import R_BODY_CAMERA_THESIS, R_WORLD_MOCAP_YUP, matrix_to_quat_wxyz
from bench.logio import LogWriter


def tiny_texture(seed: int = 0, size: int = 1024) -> np.ndarray:
    """``(size, size)`` uint8 band-limited random texture (multi-scale blurred noise)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size), np.float32)
    for sigma in (1.0, 3.0, 8.0):
        acc += cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0),
                                sigma) * sigma
    acc = (acc - acc.mean()) / acc.std()
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def render_plane(texture: np.ndarray, texel_m: float, calib: CameraCalib,
                 R_world_camera: np.ndarray, c_world_m: np.ndarray) -> np.ndarray:
    """Render the ground plane z=0 (texture centred on the origin) through a pinhole camera."""
    R_cw = R_world_camera.T
    t = -R_cw @ c_world_m
    H = calib.K @ np.column_stack([R_cw[:, 0], R_cw[:, 1], t])
    n = texture.shape[0]
    A = np.array([[texel_m, 0, -texel_m * n / 2], [0, texel_m, -texel_m * n / 2], [0, 0, 1]])
    return cv2.warpPerspective(texture, H @ A, (calib.width, calib.height),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def make_tiny_log(tmp_path: Path, *, name: str = "tiny", n_frames: int = 12,
                  width: int = 160, height: int = 100, rate_hz: float = 30.0,
                  v_world_mps: tuple[float, float] = (0.3, -0.1), h_m: float = 1.0,
                  seed: int = 0) -> Path:
    """A level, constant-velocity flight over a random texture, written as a v1 log.

    Exact sensors (no noise): IMU reads +9.81 m/s^2 up and zero rate at 1 kHz, range
    reads ``h_m`` at 40 Hz, mocap (y-up frame) at 200 Hz with exact velocity.
    """
    f = 0.82 * width
    calib = LogCalib(camera=CameraCalib(width=width, height=height, fx=f, fy=f,
                                        cx=(width - 1) / 2, cy=(height - 1) / 2))
    texture = tiny_texture(seed)
    texel_m = h_m / f / 1.5
    v = np.array([v_world_mps[0], v_world_mps[1], 0.0])
    t0_ns = 1_000_000_000
    dur_ns = int(round((n_frames - 1) / rate_hz * 1e9))
    path = tmp_path / name
    meta = {"name": name, "platform": "test", "trajectory": "line2d",
            "speed_mps": float(np.hypot(*v_world_mps)), "lighting": "normal",
            "scene": "noise", "split": "eval",
            "rates_hz": {"camera": rate_hz, "imu": 1000.0, "range": 40.0, "mocap": 200.0},
            "provenance": {"generator": "tests.conftest.make_tiny_log", "seed": seed}}
    with LogWriter(path, calib=calib, meta=meta) as w:
        for k in range(n_frames):
            t_ns = t0_ns + int(round(k / rate_hz * 1e9))
            c = np.array([0.0, 0.0, h_m]) + v * (t_ns - t0_ns) * 1e-9
            w.add_frame(t_ns, render_plane(texture, texel_m, calib.camera,
                                           R_BODY_CAMERA_THESIS, c))
        margin = 50_000_000
        t_imu = np.arange(t0_ns - margin, t0_ns + dur_ns + margin, 1_000_000, dtype=np.int64)
        imu = np.zeros((len(t_imu), 6))
        imu[:, 5] = 9.81
        t_rng = np.arange(t0_ns - margin, t0_ns + dur_ns + margin, 25_000_000, dtype=np.int64)
        rng_vals = np.full((len(t_rng), 1), h_m)
        t_gt = np.arange(t0_ns - margin, t0_ns + dur_ns + margin, 5_000_000, dtype=np.int64)
        p_w = np.array([0.0, 0.0, h_m]) + np.outer((t_gt - t0_ns) * 1e-9, v)
        R_mw = R_WORLD_MOCAP_YUP.T
        q_m = np.tile(matrix_to_quat_wxyz(R_mw), (len(t_gt), 1))
        gt = np.hstack([p_w @ R_mw.T, q_m, np.tile(R_mw @ v, (len(t_gt), 1))])
        w.close(imu=(t_imu, imu), range_=(t_rng, rng_vals), groundtruth=(t_gt, gt))
    return path


@pytest.fixture
def tiny_log(tmp_path: Path) -> Path:
    """Path of a freshly written tiny log (see :func:`make_tiny_log`)."""
    return make_tiny_log(tmp_path)


@pytest.fixture(scope="session")
def synth_texture_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One floor-texture cache for every synth test of the session."""
    return tmp_path_factory.mktemp("synth-cache")


@pytest.fixture
def small_synth_floor(monkeypatch: pytest.MonkeyPatch, synth_texture_cache: Path) -> None:
    """Flight-generator tests render over a small floor cached in a temporary folder."""
    from bench.synth import phenomena

    monkeypatch.setattr(phenomena, "TEXTURE_MIN_SIZE", 512)
    monkeypatch.setenv("OFBENCH_CACHE", str(synth_texture_cache))


@pytest.fixture
def cpu_class(monkeypatch: pytest.MonkeyPatch):
    """``cpu_class("intel_avx2")`` runs the rest of the test as that CPU class, on any
    machine: every layer (torch, OpenVINO, the backend choice) sees only what it offers."""
    from bench import inference

    def use(name: str) -> inference.Capabilities:
        monkeypatch.setenv(inference.CPU_CLASS_ENV, name)
        inference._capabilities.cache_clear()  # a test may have faked the CPU's flags
        return inference.capabilities()

    yield use
    inference._capabilities.cache_clear()


@pytest.fixture
def no_bf16(cpu_class) -> None:
    """A CPU without bf16 (or VNNI): f32 everywhere."""
    cpu_class("intel_avx2")
