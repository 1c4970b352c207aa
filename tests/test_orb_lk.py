"""orb_lk: interface, sub-pixel accuracy on real photographs, options, a tiny log."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import fourier_shift
from skimage import data

from bench.calib import CameraCalib
from bench.errors import BenchError, ParameterError
from bench.estimator import Frame, ImuBatch, Measurement
from bench.logio import open_log
from methods.orb_lk import OrbLkEstimator
from tests.conftest import make_tiny_log


def shifted(image: np.ndarray, du: float, dv: float, margin: int = 64) -> np.ndarray:
    """Central crop of ``image`` exactly shifted by ``(du, dv)`` px (content moves +du)."""
    moved = np.fft.ifft2(fourier_shift(np.fft.fft2(image.astype(float)), (dv, du))).real
    return np.clip(np.rint(moved[margin:-margin, margin:-margin]), 0, 255).astype(np.uint8)


def crop(image: np.ndarray, margin: int = 64) -> np.ndarray:
    return np.ascontiguousarray(image[margin:-margin, margin:-margin])


def calib_for(image: np.ndarray) -> CameraCalib:
    h, w = image.shape
    return CameraCalib(width=w, height=h, fx=400.0, fy=400.0, cx=(w - 1) / 2, cy=(h - 1) / 2)


def frame(k: int, image: np.ndarray) -> Frame:
    return Frame(index=k, t_ns=k * 10_000_000, image=image, imu=ImuBatch.empty(),
                 dt_s=None if k == 0 else 0.01)


def run_pair(est: OrbLkEstimator, a: np.ndarray, b: np.ndarray) -> Measurement:
    est.reset(calib_for(a))
    first = est.process(frame(0, a))
    assert not first.valid
    return est.process(frame(1, b))


@pytest.mark.parametrize("name", ["gravel", "brick", "grass", "camera"])
def test_subpixel_accuracy_on_photographs(name: str) -> None:
    img = getattr(data, name)()
    rng = np.random.default_rng(1)
    est = OrbLkEstimator()
    for du, dv in rng.uniform(-3, 3, (3, 2)):
        m = run_pair(est, crop(img), shifted(img, du, dv))
        assert m.valid and m.n_tracked > 100
        err = np.hypot(*(m.disp_px - [du, dv]))
        assert err < 0.06, f"{name}: shift ({du:.3f}, {dv:.3f}) measured {m.disp_px}"


def test_measurement_fields_are_consistent() -> None:
    img = data.gravel()
    m = run_pair(OrbLkEstimator(), crop(img), shifted(img, 1.25, -0.5))
    assert m.points_px.shape == m.flow_px.shape == (m.n_tracked, 2)
    np.testing.assert_allclose(m.disp_px, m.flow_px.mean(axis=0))
    assert m.n_detected == m.n_selected >= m.n_tracked
    assert m.n_detected <= OrbLkEstimator.default_conf["n_features"]
    # each feature's flow matches the true shift, not only the mean
    assert np.median(np.abs(m.flow_px - [1.25, -0.5])) < 0.05
    assert m.diagnostics["flow_std_u_px"] < 0.2


def test_textureless_frames_are_invalid() -> None:
    flat = np.full((200, 300), 128, np.uint8)
    m = run_pair(OrbLkEstimator(), flat, flat)
    assert not m.valid and m.n_tracked == 0


def test_bad_configuration_and_input_raise_clear_errors() -> None:
    with pytest.raises(ParameterError, match="lk_window"):
        OrbLkEstimator({"lk_window": 20})
    with pytest.raises(ParameterError, match="no parameter"):
        OrbLkEstimator({"n_feature": 10})
    with pytest.raises(ParameterError, match="must be int"):
        OrbLkEstimator({"n_features": "many"})
    est = OrbLkEstimator()
    img = crop(data.gravel())
    with pytest.raises(BenchError, match="reset"):
        est.process(frame(0, img))
    est.reset(calib_for(img))
    with pytest.raises(BenchError, match="uint8"):
        est.process(frame(0, img.astype(np.float32)))
    est.process(frame(0, img))
    with pytest.raises(BenchError, match="expected"):
        est.process(frame(1, img[:100]))


def test_reset_forgets_the_previous_log() -> None:
    img = crop(data.gravel())
    est = OrbLkEstimator()
    est.reset(calib_for(img))
    est.process(frame(0, img))
    est.reset(calib_for(img))
    assert not est.process(frame(0, img)).valid


def test_forward_backward_check_rejects_inconsistent_tracks() -> None:
    img = data.gravel()
    a, b = crop(img), shifted(img, 1.4, -0.7)
    b[50:200, 50:200] = np.random.default_rng(0).integers(0, 256, (150, 150))  # occluder
    plain = run_pair(OrbLkEstimator(), a, b)
    fb = run_pair(OrbLkEstimator({"fb_check": True}), a, b)
    assert fb.n_tracked < plain.n_tracked
    err_plain = np.hypot(*(plain.disp_px - [1.4, -0.7]))
    err_fb = np.hypot(*(fb.disp_px - [1.4, -0.7]))
    assert err_plain > 0.1  # the occluder's garbage tracks bias the plain mean
    assert err_fb < err_plain / 3


def test_tiny_log_displacement_matches_the_flight(tmp_path) -> None:
    # level flight at v_world = (0.3, -0.1) m/s, h = 1 m, 30 Hz: with R_body_camera of
    # eq. 1 the camera moves (-0.3, -0.1) m/s in C, so features move (+0.3, +0.1) f/30 px
    log = open_log(make_tiny_log(tmp_path, n_frames=6, width=320, height=200))
    cam = log.calib.camera
    est = OrbLkEstimator()
    est.reset(cam)
    ms = [est.process(f) for f in log.iter_frames()]
    assert not ms[0].valid and all(m.valid for m in ms[1:])
    expected = np.array([0.3 * cam.fx, 0.1 * cam.fy]) / 30.0
    disp = np.array([m.disp_px for m in ms[1:]])
    np.testing.assert_allclose(disp, np.broadcast_to(expected, disp.shape), atol=0.05)
