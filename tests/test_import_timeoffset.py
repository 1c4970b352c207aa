"""Time-offset estimation recovers a known injected camera-to-IMU / -mocap offset."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import render_plane, tiny_texture
from scipy.spatial.transform import Rotation

from bench.calib import CameraCalib
from bench.errors import LogError
from bench.frames import R_BODY_CAMERA_THESIS
from bench.importers import timeoffset


def _attitude(t_s: np.ndarray) -> Rotation:
    """A wobbling hover: roll, pitch and yaw as sums of incommensurate sines (rad)."""
    roll = 0.06 * np.sin(2 * np.pi * 1.3 * t_s) + 0.03 * np.sin(2 * np.pi * 2.9 * t_s + 1)
    pitch = 0.05 * np.sin(2 * np.pi * 1.7 * t_s + 0.5) + 0.03 * np.sin(2 * np.pi * 3.7 * t_s)
    yaw = 0.15 * np.sin(2 * np.pi * 0.9 * t_s + 2) + 0.05 * np.sin(2 * np.pi * 2.3 * t_s)
    return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))


@pytest.fixture(scope="module")
def wobble():
    """Frames (30 Hz, 4 s, 160x120) and exact 500 Hz body rates of a wobbling hover."""
    calib = CameraCalib(width=160, height=120, fx=130.0, fy=130.0, cx=79.5, cy=59.5)
    tex = tiny_texture(3)
    t_cam_ns = 2_000_000_000 + np.round(np.arange(120) / 30.0 * 1e9).astype(np.int64)
    c = np.array([0.0, 0.0, 1.0])
    frames = [render_plane(tex, 1.0 / 130 / 1.5, calib,
                           _attitude(np.array([(t - 2e9) * 1e-9])).as_matrix()[0]
                           @ R_BODY_CAMERA_THESIS,
                           c + np.array([0.1, 0.05, 0.0]) * (t - 2e9) * 1e-9) for t in t_cam_ns]
    t_ref_ns = np.arange(1_000_000_000, 7_000_000_000, 2_000_000, dtype=np.int64)
    R = _attitude((t_ref_ns - 2e9) * 1e-9)
    w_body = (R[:-1].inv() * R[1:]).as_rotvec() / 2e-3  # rate over each 2 ms step
    t_mid = t_ref_ns[:-1] + 1_000_000
    return calib, t_cam_ns, frames, t_mid, w_body, t_ref_ns, R


@pytest.fixture(scope="module")
def flow(wobble):
    """Rotation rates the camera sees over the wobble frames (computed once)."""
    calib, t_cam, frames = wobble[:3]
    return timeoffset.flow_rates(iter(frames), t_cam, calib)


@pytest.mark.parametrize("offset_ms", [-37.0, 0.0, 23.4])
def test_recovers_injected_gyro_offset(wobble, flow, offset_ms):
    calib, t_cam, frames, t_mid, w_body, _, _ = wobble
    t_late = t_mid + int(offset_ms * 1e6)  # gyro stamped late by offset_ms
    est = timeoffset.estimate_offset(flow, t_late, w_body @ R_BODY_CAMERA_THESIS,
                                     max_offset_s=0.1)
    err_ms = abs(est.offset_ns / 1e6 - offset_ms)
    assert est.peak_corr > 0.8
    assert err_ms < 1.0, f"estimated {est.offset_ns / 1e6:.2f} ms, true {offset_ms} ms"


def test_recovers_injected_mocap_offset(wobble, flow):
    calib, t_cam, frames, _, _, t_ref, R = wobble
    q = R.as_quat()[:, [3, 0, 1, 2]]
    t_m, w_m = timeoffset.mocap_body_rates(t_ref + 15_000_000, q)
    est = timeoffset.estimate_offset(flow, t_m, w_m @ R_BODY_CAMERA_THESIS, max_offset_s=0.1)
    assert abs(est.offset_ns / 1e6 - 15.0) < 1.0


def test_refuses_without_rotation(wobble, flow):
    calib, t_cam, frames, t_mid, w_body, _, _ = wobble
    rng = np.random.default_rng(0)
    with pytest.raises(LogError, match="correlate only|edge"):
        timeoffset.estimate_offset(flow, t_mid, rng.standard_normal(w_body.shape) * 1e-3,
                                   max_offset_s=0.1)


def test_edge_of_search_is_refused(wobble, flow):
    calib, t_cam, frames, t_mid, w_body, _, _ = wobble
    with pytest.raises(LogError, match="edge|beyond"):
        timeoffset.estimate_offset(flow, t_mid + 300_000_000, w_body @ R_BODY_CAMERA_THESIS,
                                   max_offset_s=0.1)


def test_noisy_biased_gyro(wobble, flow):
    """ADIS16448-class white noise (1.7e-4 rad/s/sqrt(Hz) at 500 Hz) plus a constant bias."""
    calib, t_cam, frames, t_mid, w_body, _, _ = wobble
    rng = np.random.default_rng(7)
    noisy = w_body + rng.standard_normal(w_body.shape) * 1.6968e-4 / np.sqrt(2e-3) \
        + np.array([0.01, -0.02, 0.005])
    est = timeoffset.estimate_offset(flow, t_mid + 12_000_000, noisy @ R_BODY_CAMERA_THESIS,
                                     max_offset_s=0.1)
    print(f"noisy gyro: estimated {est.offset_ns / 1e6:.3f} ms, true 12 ms, "
          f"corr {est.peak_corr:.3f}")
    assert abs(est.offset_ns / 1e6 - 12.0) < 1.0
